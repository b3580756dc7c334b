//! Array self-calibration (`coilcal::calibrate::selfcal`) on the paper's simulated lab: its 48 OPM
//! channels (24 cells, 8 of their channels as references), 17 coils at lmax 4, the single-coil and
//! 8 designed (l ≤ 2) responses, started from the fluxgate mapping's model (lmax 5). Three cases:
//! the plain joint fit (one recording, residual-scaled sd), with the truncation term in the sd (the
//! default), with the designed currents' DAC error too (`current_sd` at the lab's DAC error), and
//! with the B_x / B_y sessions' drift (4 runs, a scale per coil) as well.

use std::hint::black_box;
use std::time::Duration;

use coilcal::calibrate::selfcal::{self, Reference, SelfCalParams, SelfStart};
use coilcal::calibrate::{self};
use coilcal::currents::{self, CurrentsParams};
use coilcal::model::{self, FitParams};
use coilcal_sim::acceptance::dac_error_rms;
use coilcal_sim::lab::{self, sensor_infos};
use coilcal_sim::paper::{PaperConfig, PaperLab};
use criterion::{criterion_group, criterion_main, Criterion};

fn bench_selfcal(c: &mut Criterion) {
    let lab = PaperLab::new(&PaperConfig::default()).expect("the paper lab");
    let (mapped, _) = model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .expect("the mapping fits");
    let exc = currents::design(
        &mapped,
        &lab.mapping.positions,
        &CurrentsParams {
            components: currents::parse_components("l1,l2", mapped.lmax()).expect("components"),
            peak: 12.5e-9,
            max_current: None,
        },
    )
    .expect("a design")
    .excitations(&mapped.coils, 1.0);
    let resp = lab.opm_responses(Some(&exc)).expect("responses");
    let a = calibrate::assemble(&mapped, &resp, Some(&exc), Some(&sensor_infos(&lab.opm)))
        .expect("assembled");
    let cells = lab::spread_indices(lab.opm.len() / 2, 4);
    let refs: Vec<Option<Reference>> = lab
        .opm
        .iter()
        .enumerate()
        .map(|(i, t)| {
            cells.contains(&(i / 2)).then_some(Reference {
                position: t.position,
                axis: t.axis,
                gain: t.gain,
            })
        })
        .collect();
    let sessions = coilcal::calibrate::session_indices(&lab.opm_sessions()).0;
    // The fit alone; `reference_check` costs one refit per reference sensor on top.
    let plain = SelfCalParams {
        lmax: 4,
        tail_degrees: 0,
        reference_check: None,
        ..Default::default()
    };
    let tail = SelfCalParams {
        tail_degrees: 3,
        ..plain.clone()
    };
    let checked = SelfCalParams {
        reference_check: Some(7.0),
        ..tail.clone()
    };
    let sd = dac_error_rms(&lab, &exc, lab.config.opm.drive_peak).expect("the DAC's error");
    let current = SelfCalParams {
        current_sd: selfcal::designed_current_sd(&a.excitations, sd),
        ..tail.clone()
    };
    let drift = SelfCalParams {
        sessions,
        separate_runs: true,
        ..tail.clone()
    };
    let mut group = c.benchmark_group("selfcal_paper_lab_8_refs");
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(20));
    for (name, params) in [
        ("plain", &plain),
        ("truncation_term", &tail),
        ("truncation_and_current_terms", &current),
        ("drift_and_truncation_term", &drift),
        ("truncation_term_and_reference_check", &checked),
    ] {
        group.bench_function(name, |b| {
            b.iter(|| {
                selfcal::self_calibrate(
                    &mapped.coils,
                    black_box(&a.excitations),
                    &a.channels,
                    &refs,
                    SelfStart::Prior(&mapped),
                    params,
                )
                .expect("self-calibrates")
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_selfcal);
criterion_main!(benches);
