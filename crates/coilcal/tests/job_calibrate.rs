//! The model and calibration jobs (`coilcal::jobs`) on the paper's simulated lab: the chain from the
//! mapping to calibrated OPMs against the simulator's truth, the refusals as typed variants, and a
//! broken coil named in a structured warning.

use std::path::Path;

use coilcal::calibrate::{DesignedTilt, Status};
use coilcal::jobs::calibrate::{self as job, ScaleOptions, Warning};
use coilcal::jobs::fit_model::{self, Lmax};
use coilcal::jobs::CoilModel;
use coilcal::types::Responses;
use coilcal::{Error, Refused};
use coilcal_sim::paper::{PaperConfig, PaperLab};

fn lab() -> PaperLab {
    PaperLab::new(&PaperConfig {
        seed: 3,
        ..Default::default()
    })
    .expect("the default configuration is valid")
}

/// The lab, its model and its OPMs' single-coil responses: what each calibration here starts from.
struct Fixture {
    lab: PaperLab,
    model: CoilModel,
    responses: Responses,
}

impl Fixture {
    fn new() -> Self {
        let lab = lab();
        let model = model(&lab);
        let responses = lab.opm_responses(None).expect("single-coil responses");
        Fixture {
            lab,
            model,
            responses,
        }
    }

    /// The calibration job's input, with the OPMs' CAD table as the channels.
    fn input(&self) -> job::Input<'_> {
        job::Input {
            model: &self.model,
            responses: &self.responses,
            excitations: None,
            channels: Some(&self.lab.opm_cad),
        }
    }
}

fn model(lab: &PaperLab) -> CoilModel {
    let input = fit_model::Input {
        mapping: &lab.mapping,
        source: Path::new("mapping.tsv"),
    };
    let fitted = fit_model::run(&input, &fit_model::Options::default()).expect("an lmax 5 model");
    CoilModel::from_vsh(fitted.model, fitted.file)
}

#[test]
fn the_jobs_calibrate_the_paper_labs_opms_near_the_truth() {
    let f = Fixture::new();
    let lab = &f.lab;
    let out = job::run(&f.input(), &job::Options::default()).expect("a calibration");
    assert_eq!(out.ok(), lab.opm.len(), "{:?}", out.warnings);
    assert!(out.excluded.is_empty() && out.inconsistent.is_empty());
    let mut worst: f64 = 0.0;
    for (r, t) in out.results.iter().zip(&lab.opm) {
        assert_eq!(r.channel, t.name);
        worst = worst.max((r.position - t.position).norm());
    }
    assert!(worst < 5e-3, "largest position error {:.2} mm", worst * 1e3);
    assert_eq!(out.rows().len(), lab.opm.len());
}

#[test]
fn a_broken_coil_is_left_out_and_named() {
    let mut f = Fixture::new();
    let broken = 4;
    let name = f.responses.excitations[broken].clone();
    for row in &mut f.responses.values {
        if let Some(v) = &mut row[broken] {
            *v *= 0.3;
        }
    }
    let input = f.input();
    let out = job::run(&input, &job::Options::default()).expect("a calibration");
    let named: Vec<&str> = out
        .warnings
        .iter()
        .filter_map(|w| match w {
            Warning::Broken(x) => Some(x.name.as_str()),
            _ => None,
        })
        .collect();
    assert_eq!(named, [name.as_str()]);
    assert!(out.warnings.iter().any(|w| w.to_string().contains(&name)));
    assert!(out.results.iter().all(|r| r.status == Status::Ok));
    // Kept, the same coil spoils the calibration: the limit is reached and said so.
    let kept = job::Options {
        max_excluded: 0,
        keep_all_excitations: true,
        ..Default::default()
    };
    let spoiled = job::run(&input, &kept).expect("a calibration");
    assert!(spoiled.excluded.is_empty());
    assert!(
        spoiled.ok() < out.ok(),
        "a 70 % error in one coil must show"
    );
}

#[test]
fn contradictory_options_and_poor_models_are_refused_by_kind() {
    let f = Fixture::new();
    let input = f.input();
    let refused = |options: job::Options| match job::run(&input, &options) {
        Err(Error::Refused(r)) => r,
        Err(e) => panic!("refused as {e}"),
        Ok(_) => panic!("not refused"),
    };
    let tilt_gain = job::Options {
        tilt_gain: true,
        designed_tilt: DesignedTilt::Off,
        ..Default::default()
    };
    assert_eq!(refused(tilt_gain), Refused::TiltGainWithoutTilt);
    let strict = job::Options {
        max_model_nrmse: Some(1e-9),
        ..Default::default()
    };
    match refused(strict) {
        Refused::PoorModels { coils, max } => {
            assert_eq!(coils.len(), 17);
            assert_eq!(max, 1e-9);
        }
        other => panic!("{other}"),
    }
    let no_prior = job::Options {
        coil_scales: Some(ScaleOptions {
            prior: None,
            current_sd: Some(1e-5),
            ..Default::default()
        }),
        ..Default::default()
    };
    assert_eq!(refused(no_prior), Refused::CurrentSdWithoutPrior);
    // No message of the library names a flag of a front-end.
    for r in [
        Refused::TiltGainWithoutTilt,
        Refused::CurrentSdWithoutPrior,
        Refused::CurrentSdWithHeldScales,
    ] {
        assert!(!r.to_string().contains("--"), "{r}");
    }
}

#[test]
fn the_model_job_checks_units_and_judges_by_held_out_error() {
    let lab = lab();
    let source = Path::new("mapping.tsv");
    let mut mm = lab.mapping.clone();
    for p in &mut mm.positions {
        *p *= 1e3;
    }
    let input = fit_model::Input {
        mapping: &mm,
        source,
    };
    match fit_model::run(&input, &fit_model::Options::default()) {
        Err(Error::File(e)) => assert!(e.to_string().contains("millimetres"), "{e}"),
        Err(e) => panic!("refused as {e}"),
        Ok(_) => panic!("a mapping in millimetres was fitted"),
    }
    let input = fit_model::Input {
        mapping: &lab.mapping,
        source,
    };
    let auto = fit_model::Options {
        lmax: Lmax::Auto(7),
        ..Default::default()
    };
    let fitted = fit_model::run(&input, &auto).expect("a model by cross-validation");
    let cv = fitted
        .cross_validation
        .as_ref()
        .expect("the CV that chose it");
    assert_eq!(fitted.lmax, cv.best);
    assert!((2..=7).contains(&fitted.lmax), "lmax {}", fitted.lmax);
    let strict = fit_model::Options {
        max_model_nrmse: 1e-9,
        ..Default::default()
    };
    match fit_model::run(&input, &strict) {
        Err(Error::Refused(Refused::PoorHeldOut {
            coils, of, lmax, ..
        })) => {
            assert_eq!((coils.len(), of, lmax), (17, 17, 5));
        }
        Err(e) => panic!("refused as {e}"),
        Ok(_) => panic!("accepted"),
    }
}
