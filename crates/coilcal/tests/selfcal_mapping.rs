//! The self-calibration on the simulated paper lab (17 coils, 48 OPM channels in 24 cells, a
//! 108-placement fluxgate mapping) against its truth: the degrees the array can carry, the mapping
//! model as information (module doc of `calibrate::selfcal`, "The mapping as information"), the
//! reference check with references at their truth and one given 3 mm off, and the start from the
//! CAD geometry by a continuation in the degree. Single-coil responses (the designed excitations'
//! DAC errors are `selfcal_dac`'s subject).

use coilcal::calibrate::selfcal::{self, Reference, SelfCalParams, SelfCalibration, SelfStart};
use coilcal::calibrate::{self, Assembled, CalibrateParams, ChannelResult, Status};
use coilcal::model::{self, FitParams, Model};
use coilcal::types::ChannelInfo;
use coilcal::{Error, Refused, Vec3};
use coilcal_sim::lab::{self, sensor_infos, TrueChannel};
use coilcal_sim::paper::{PaperConfig, PaperLab};

/// The paper lab of `seed`, its mapping's lmax-5 model, and its OPMs' single-coil responses
/// assembled with `info` (sensors only, or the CAD geometry).
struct Lab {
    lab: PaperLab,
    mapped: Model,
}

impl Lab {
    fn new(seed: u64) -> Lab {
        let lab = PaperLab::new(&PaperConfig {
            seed,
            ..Default::default()
        })
        .unwrap();
        let (mapped, _) = model::fit(
            &lab.mapping,
            &FitParams {
                lmax: 5,
                origin: None,
            },
        )
        .unwrap();
        Lab { lab, mapped }
    }

    fn truth(&self) -> &[TrueChannel] {
        &self.lab.opm
    }

    fn assembled(&self, info: &[ChannelInfo]) -> Assembled {
        let resp = self.lab.opm_responses(None).unwrap();
        calibrate::assemble(&self.mapped, &resp, None, Some(info)).unwrap()
    }

    /// `cells` reference cells spread over the array, at their truth; the free channels.
    fn references(&self, cells: usize) -> (Vec<Option<Reference>>, Vec<usize>) {
        lab::reference_cells(self.truth(), cells)
    }

    /// The self-calibration of the single-coil responses (one session per OPM axis, as the lab
    /// records them).
    fn selfcal(
        &self,
        a: &Assembled,
        refs: &[Option<Reference>],
        start: SelfStart,
        lmax: usize,
        information: bool,
    ) -> Result<SelfCalibration, Error> {
        let sessions = calibrate::session_indices(&self.lab.opm_sessions()).0;
        selfcal::self_calibrate(
            &self.mapped.coils,
            &a.excitations,
            &a.channels,
            refs,
            start,
            &SelfCalParams {
                lmax,
                sessions,
                mapping_information: information,
                ..Default::default()
            },
        )
    }
}

/// RMS position (m), angle (rad) and relative gain error over `which`, and the RMS of error / sd
/// (position per axis, angle, gain).
fn score(res: &[ChannelResult], truth: &[TrueChannel], which: &[usize]) -> ([f64; 3], [f64; 3]) {
    let (mut e, mut z) = ([0.0; 3], [0.0; 3]);
    for &i in which {
        let (r, t) = (&res[i], &truth[i]);
        let d = [
            (r.position - t.position).norm(),
            r.axis().angle(&t.axis),
            r.gain() / t.gain - 1.0,
        ];
        let sd = [3f64.sqrt() * r.sd_pos, r.sd_angle, r.sd_gain];
        for q in 0..3 {
            e[q] += d[q] * d[q];
            z[q] += (d[q] / sd[q]).powi(2);
        }
    }
    let n = which.len() as f64;
    (e.map(|x| (x / n).sqrt()), z.map(|x| (x / n).sqrt()))
}

/// Free channels `ok` and more than 1 mm, 1° or 1 % off.
fn ok_far_off(res: &[ChannelResult], truth: &[TrueChannel], which: &[usize]) -> Vec<String> {
    which
        .iter()
        .filter(|&&i| {
            let (r, t) = (&res[i], &truth[i]);
            r.status == Status::Ok
                && ((r.position - t.position).norm() > 1e-3
                    || r.axis().angle(&t.axis) > 1f64.to_radians()
                    || (r.gain() / t.gain - 1.0).abs() > 0.01)
        })
        .map(|&i| res[i].channel.clone())
        .collect()
}

/// At lmax 5 the 595 coefficients leave 221 of the 816 responses for 162 geometric unknowns (6
/// reference cells): refused, naming lmax 4 (on main the fit ran 1000 iterations and did not
/// converge, 2.5-4.4 mm off); the mapping model's covariance informs the 595 coefficients, which
/// then count as data, and the same degree is accepted.
#[test]
fn a_degree_the_array_cannot_carry_is_refused_unless_the_mapping_informs_it() {
    let l = Lab::new(2022);
    let a = l.assembled(&sensor_infos(l.truth()));
    let (refs, _) = l.references(6);
    let start = SelfStart::Prior(&l.mapped);
    match l.selfcal(&a, &refs, start, 5, false) {
        Err(Error::Refused(Refused::SelfCalDegree {
            lmax: 5,
            coefficients: 595,
            responses: 816,
            spare: 221,
            geometry: 162,
            carries: Some(4),
            ..
        })) => {}
        other => panic!("{:?}", other.map(|o| o.report)),
    }
    // The CAD start asks the same of the data: refused before its continuation fits lmax 3.
    let cad = l.assembled(&l.lab.opm_cad);
    assert!(matches!(
        l.selfcal(&cad, &refs, SelfStart::Nominal, 5, true),
        Err(Error::Refused(Refused::SelfCalDegree {
            carries: Some(4),
            ..
        }))
    ));
}

/// The acceptance list of the mapping as information (lmax 5, the mapping model's degree), with
/// the mapping's own calibration (`calibrate` with the same model) beside it.
#[test]
#[ignore = "acceptance run (minutes in a debug build): scripts/test-slow.sh, which CI runs"]
fn the_mapping_as_information_beats_the_mapping_and_the_reference_check_is_honest() {
    let l = Lab::new(2022);
    let truth = l.truth();
    let a = l.assembled(&sensor_infos(truth));
    let mapping = calibrate::calibrate(
        &l.mapped,
        &a.excitations,
        &a.channels,
        &CalibrateParams::default(),
    );
    let start = SelfStart::Prior(&l.mapped);
    // Six reference cells at the truth: the check passes, the free channels beat the mapping's
    // calibration, and their sd are honest.
    let (refs, free) = l.references(6);
    let out = l.selfcal(&a, &refs, start, 5, true).unwrap();
    assert_eq!(out.report.informed, 595);
    assert_eq!(out.report.references_consistent, Some(true));
    let ok = free
        .iter()
        .filter(|&&i| out.results[i].status == Status::Ok)
        .count();
    assert!(10 * ok >= 9 * free.len(), "{ok} of {} ok", free.len());
    let (e, z) = score(&out.results, truth, &free);
    let (em, _) = score(&mapping, truth, &free);
    eprintln!("self-calibration {e:?}, z {z:?}; the mapping's calibration {em:?}");
    for q in 0..3 {
        assert!(e[q] <= em[q], "{q}: {e:?} against the mapping's {em:?}");
    }
    for (what, zq) in [("position", z[0]), ("angle", z[1])] {
        assert!((0.7..=1.4).contains(&zq), "{what}: error / sd {zq:.2}");
    }
    // Two reference cells: the check cannot run, and nothing is `ok` far off.
    let (refs2, free2) = l.references(2);
    let two = l.selfcal(&a, &refs2, start, 5, true).unwrap();
    assert_eq!(two.report.references_consistent, None);
    let far = ok_far_off(&two.results, truth, &free2);
    assert!(far.is_empty(), "ok and far off: {far:?}");
    // One reference cell 3 mm off: it is named, and no free channel is `ok`.
    let mut off = refs.clone();
    let first = off.iter().position(Option::is_some).unwrap();
    let moved = truth[first].sensor.clone();
    for r in off.iter_mut().flatten().take(2) {
        r.position += Vec3::new(1.0, 1.0, 0.0).normalize() * 3e-3;
    }
    let bad = l.selfcal(&a, &off, start, 5, true).unwrap();
    assert_eq!(bad.report.references_consistent, Some(false));
    let (worst, _) = bad.report.largest_reference_deviate().unwrap();
    assert_eq!(worst.sensor, moved);
    assert!(free.iter().all(|&i| bad.results[i].status != Status::Ok));
}

/// From the CAD geometry, no mapping model (lmax 4, 6 reference cells): the continuation from lmax
/// 3 converges where on main the coefficient solve at the CAD geometry failed ("too few
/// channels?"), to within 1.5 times the position error of the start from the mapping model (at
/// the same degree), and nothing `ok` is far off.
#[test]
#[ignore = "acceptance run (minutes in a debug build): scripts/test-slow.sh, which CI runs"]
fn from_the_cad_geometry_a_continuation_in_the_degree_converges() {
    let l = Lab::new(2022);
    let truth = l.truth();
    let (refs, free) = l.references(6);
    let cad = l
        .selfcal(
            &l.assembled(&l.lab.opm_cad),
            &refs,
            SelfStart::Nominal,
            4,
            false,
        )
        .unwrap();
    let mapped = l
        .selfcal(
            &l.assembled(&sensor_infos(truth)),
            &refs,
            SelfStart::Prior(&l.mapped),
            4,
            false,
        )
        .unwrap();
    assert!(cad.report.converged && mapped.report.converged);
    let (ec, _) = score(&cad.results, truth, &free);
    let (em, _) = score(&mapped.results, truth, &free);
    eprintln!("from the CAD {ec:?}, from the mapping model {em:?}");
    assert!(ec[0] <= 1.5 * em[0], "{ec:?} against {em:?}");
    let far = ok_far_off(&cad.results, truth, &free);
    assert!(far.is_empty(), "ok and far off: {far:?}");
}
