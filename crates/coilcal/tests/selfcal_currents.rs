//! Self-calibration with the designed excitations' coil currents as unknowns (`calibrate::selfcal`,
//! module doc "The excitations' currents"): on the paper's simulated lab the drive's DAC sets
//! every designed current off by its quantization, an error common to all 48 channels of an
//! excitation. Taken as a known error of the sd it is left in the estimates; taken as unknowns with
//! a prior of the DAC's sd, the array's channels estimate it, and the free channels land nearer
//! the truth than the mapping-based calibration.

use coilcal::calibrate::selfcal::{self, SelfCalParams, SelfCalibration, SelfStart};
use coilcal::calibrate::{self, CalibrateParams, ChannelResult};
use coilcal_sim::acceptance::{dac_current_errors, dac_error_rms, designed_lab};
use coilcal_sim::lab::{self, sensor_infos, TrueChannel};
use coilcal_sim::paper::PaperConfig;

/// RMS position (m), angle (rad) and relative gain errors of `fitted` against the truth, and the
/// RMS z-scores of position (per axis component) and angle.
fn errors(res: &[ChannelResult], truth: &[TrueChannel], fitted: &[usize]) -> ([f64; 3], [f64; 2]) {
    let (mut s, mut z) = ([0.0; 3], [0.0; 2]);
    for &i in fitted {
        let (r, t) = (&res[i], &truth[i]);
        assert!(r.status.is_estimated(), "{}: {:?}", r.channel, r.message);
        let d = r.position - t.position;
        let da = r.axis().angle(&t.axis);
        s[0] += d.norm_squared();
        s[1] += da * da;
        s[2] += (r.gain() / t.gain - 1.0).powi(2);
        z[0] += d.iter().map(|x| (x / r.sd_pos).powi(2)).sum::<f64>() / 3.0;
        z[1] += (da / r.sd_angle).powi(2);
    }
    let n = fitted.len() as f64;
    (s.map(|x| (x / n).sqrt()), z.map(|x| (x / n).sqrt()))
}

/// The paper lab of seed 2022 (its 48 OPM channels, the single coils and the l = 1, 2 designs of
/// its mapped lmax-5 model, the B_x and B_y sessions each in a single-coil and a designed run),
/// self-calibrated at lmax 5 from the mapped model as information with 3 reference cells, the
/// designed currents' sd at the size of the lab's DAC error, with and without them as unknowns.
/// Returns the two fits, the mapping-based calibration, the truth, the fitted channels and, per
/// input excitation of the fits, per coil, the DAC's true error of its current (0 for a single
/// coil).
#[allow(clippy::type_complexity)]
fn paper_lab() -> (
    [SelfCalibration; 2],
    Vec<ChannelResult>,
    Vec<TrueChannel>,
    Vec<usize>,
    Vec<Vec<f64>>,
) {
    let config = PaperConfig {
        seed: 2022,
        ..Default::default()
    };
    let (lab, mapped, exc) = designed_lab(&config, 5).unwrap();
    let truth = lab.opm.clone();
    let resp = lab.opm_responses(Some(&exc)).unwrap();
    let a = calibrate::assemble(&mapped, &resp, Some(&exc), Some(&sensor_infos(&truth))).unwrap();
    let mapping = calibrate::calibrate(
        &mapped,
        &a.excitations,
        &a.channels,
        &CalibrateParams::default(),
    );
    let (refs, fitted) = lab::reference_cells(&truth, 3);
    let peak = lab.config.opm.drive_peak;
    let sd = dac_error_rms(&lab, &exc, peak).unwrap();
    let fits = [false, true].map(|unknowns| {
        selfcal::self_calibrate(
            &mapped.coils,
            &a.excitations,
            &a.channels,
            &refs,
            SelfStart::Prior(&mapped),
            &SelfCalParams {
                lmax: 5,
                sessions: calibrate::session_indices(&lab.opm_sessions()).0,
                separate_runs: true,
                current_sd: selfcal::designed_current_sd(&a.excitations, sd),
                fit_designed_currents: unknowns,
                // The estimates against the truth are measured here, not the references.
                reference_check: None,
                ..Default::default()
            },
        )
        .unwrap()
    });
    let dac = dac_current_errors(&lab, &exc, peak).unwrap();
    let errors = a
        .excitations
        .iter()
        .map(|e| match exc.names.iter().position(|n| *n == e.name) {
            Some(k) => dac[k].clone(),
            None => vec![0.0; e.currents.len()],
        })
        .collect();
    (fits, mapping, truth, fitted, errors)
}

/// Seed 2022, 6 reference channels, lmax 5: with the designed currents as a known error the free
/// channels are 0.28 mm / 0.33° / 0.35 % off (the mapping-based calibration 0.26 mm / 0.11° /
/// 0.86 %); with them as unknowns 0.08 mm / 0.12° / 0.23 %, the RMS z of position and angle 0.96
/// and 1.22, and the fitted offsets follow the DAC's true errors in part (correlation 0.44: some combinations of an excitation's currents the channels hardly tell apart, and the designed run's drifts share their sum). Asserted:
/// within 0.15 mm / 0.15° / 0.3 % and below the mapping's position and gain errors with the
/// unknowns, beyond 0.15 mm or 0.15° without; z within 0.7–1.4; correlation above 0.3.
#[test]
#[ignore = "acceptance run (13 s in a debug build): scripts/test-slow.sh, which CI runs"]
fn the_designed_currents_as_unknowns_take_the_dacs_error_out_of_the_estimates() {
    let ([known, unknowns], mapping, truth, fitted, dac) = paper_lab();
    for f in [&known, &unknowns] {
        assert!(f.report.converged, "{:?}", f.report);
    }
    let (e_known, _) = errors(&known.results, &truth, &fitted);
    let (e_fit, z_fit) = errors(&unknowns.results, &truth, &fitted);
    let (e_map, _) = errors(&mapping, &truth, &fitted);
    let show = |e: &[f64; 3]| {
        format!(
            "{:.3} mm / {:.3} deg / {:.3} %",
            e[0] * 1e3,
            e[1].to_degrees(),
            e[2] * 100.0
        )
    };
    eprintln!(
        "known error: {}; unknowns: {} (z {z_fit:.2?}); mapping: {}",
        show(&e_known),
        show(&e_fit),
        show(&e_map)
    );
    assert_eq!(known.report.fitted_currents, 0);
    assert!(
        unknowns.report.fitted_currents > 100,
        "{:?}",
        unknowns.report
    );
    // The currents' errors are in the fit, not in the sd's error term.
    assert_eq!(unknowns.report.current_error_share, 0.0);
    assert!(known.report.current_error_share > 0.5);
    assert!(
        e_fit[0] < 0.15e-3 && e_fit[1] < 0.15f64.to_radians() && e_fit[2] < 0.003,
        "with the unknowns: {}",
        show(&e_fit)
    );
    assert!(
        e_fit[0] < e_map[0] && e_fit[2] < e_map[2],
        "{}",
        show(&e_map)
    );
    assert!(
        e_known[0] > 0.15e-3 || e_known[1] > 0.15f64.to_radians(),
        "without the unknowns: {}",
        show(&e_known)
    );
    for z in z_fit {
        assert!((0.7..=1.4).contains(&z), "RMS z {z_fit:?}");
    }
    // The fitted offsets against the DAC's errors of the same currents.
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    assert_eq!(unknowns.report.current_offsets.len(), dac.len());
    for (row, err) in unknowns.report.current_offsets.iter().zip(&dac) {
        for (x, y) in row.iter().zip(err) {
            if *x != 0.0 {
                sxy += x * y;
                sxx += x * x;
                syy += y * y;
            }
        }
    }
    let corr = sxy / (sxx * syy).sqrt();
    eprintln!("correlation of the fitted offsets with the DAC's errors: {corr:.2}");
    assert!(corr > 0.3, "correlation {corr}");
}
