//! Issue 24's table on a recording like the issue's own: the paper lab's 48 OPM channels at 1 kHz
//! for 60 s, 8 coils driven at once at 23–89 Hz, white and 1/f noise, mains, offsets and drift, and
//! a first-order sensor response with a 135 Hz cut-off (10–33° of lag). Per estimate, the RMS
//! relative error of the amplitudes over the strong responses, in 0.25 s windows and over the whole 60 s: the noise floor (the lock-in's own sd), the
//! in-phase part and sign(I)·hypot(I, Q) against the amplitude at the drive frequency |H(f)|·κ (the
//! issue's truth), and the responses read on each channel's phase with |H(f)| divided out against
//! the DC response κ (the lock-in job over 60 s; in the windows, as tracking reads them through the
//! job's fitted response).
//! `cargo run --release -p coilcal --example lag_table`

use coilcal::jobs::lockin;
use coilcal::lockin::{fit_window, LockinOptions};
use coilcal_sim::paper::{PaperConfig, PaperLab};
use coilcal_sim::recording::synthesize;

const FREQUENCIES: [f64; 8] = [23.0, 29.0, 37.0, 43.0, 57.0, 67.0, 79.0, 89.0];

fn main() {
    let mut c = PaperConfig {
        seed: 2024,
        ..Default::default()
    };
    c.opm.bandwidth = 135.0;
    c.opm.bandwidth_spread = 0.0;
    let lab = PaperLab::new(&c).unwrap();
    let mut drives = lab.multiplexed_drives(60.0, 7).unwrap();
    drives.truncate(FREQUENCIES.len());
    for (d, f) in drives.iter_mut().zip(FREQUENCIES) {
        d.drive.frequency = f;
    }
    let rc = &lab.config.recording;
    let fs = rc.sampling_frequency;
    let n = (60.0 * fs) as usize;
    let noise = rc.noise(lab.config.opm.noise);
    let s = synthesize(&lab, &lab.opm, &drives, n, fs, &noise, None, 5, 78).unwrap();
    let rec = &s.recording;
    let whole = lockin::run(&lockin::Input { recording: rec }, &Default::default()).unwrap();
    let strong = |c: usize, e: usize| {
        let sd = whole.result.in_phase.sd.as_ref().unwrap()[c][e].unwrap();
        s.responses[c][e].abs() > 1000.0 * sd
    };
    // Sums of squared relative errors, and the count: the noise floor, the in-phase part and
    // sign(I)·hypot(I, Q) against the amplitude at the drive frequency |H(f)|·κ (the truth),
    // and the response read at DC against κ.
    let mut long = [0.0; 4];
    let mut count = 0.0;
    for (c, row) in s.responses.iter().enumerate() {
        for (e, kappa) in row.iter().enumerate() {
            if !strong(c, e) {
                continue;
            }
            let r = &whole.result;
            let at_f = s.sensors[c].at(rec.excitations[e].frequency).0 * kappa;
            let (i, q) = (
                r.in_phase.values[c][e].unwrap(),
                r.quadrature.values[c][e].unwrap(),
            );
            long[0] += (r.responses.sd.as_ref().unwrap()[c][e].unwrap() / kappa).powi(2);
            long[1] += (i / at_f - 1.0).powi(2);
            long[2] += (i.signum() * i.hypot(q) / at_f - 1.0).powi(2);
            long[3] += (r.responses.values[c][e].unwrap() / kappa - 1.0).powi(2);
            count += 1.0;
        }
    }
    let win = (0.25 * fs) as usize;
    let mut short = [0.0; 4];
    let mut short_count = 0.0;
    for w in 0..(n / win) {
        let first = w * win;
        let view = rec.data.slice(ndarray::s![.., first..first + win]);
        let fit = fit_window(view, first, fs, &rec.excitations, &LockinOptions::default()).unwrap();
        for (c, row) in s.responses.iter().enumerate() {
            let model = whole.frequency_response[c].first_order();
            for (e, kappa) in row.iter().enumerate() {
                if !strong(c, e) {
                    continue;
                }
                let x = &fit.amplitudes[c][e];
                let (gain, phase) = model.at(rec.excitations[e].frequency);
                let read = (x.in_phase * phase.cos() + x.quadrature * phase.sin()) / gain;
                let at_f = s.sensors[c].at(rec.excitations[e].frequency).0 * kappa;
                let hypot = x.in_phase.signum() * x.in_phase.hypot(x.quadrature);
                short[0] += (x.sd_in_phase / gain / kappa).powi(2);
                short[1] += (x.in_phase / at_f - 1.0).powi(2);
                short[2] += (hypot / at_f - 1.0).powi(2);
                short[3] += (read / kappa - 1.0).powi(2);
                short_count += 1.0;
            }
        }
    }
    let pct = |x: f64, n: f64| 100.0 * (x / n).sqrt();
    println!("| amplitude estimate | 0.25 s windows | 60 s |");
    println!("|---|---|---|");
    let rows = [
        "noise floor (the lock-in's sd)",
        "in-phase amplitude, against \\|H(f)\\|·κ",
        "sign(I)·hypot(I, Q), against \\|H(f)\\|·κ",
        "read on the channel's phase, \\|H(f)\\| divided out, against κ (DC)",
    ];
    for (k, name) in rows.iter().enumerate() {
        println!(
            "| {name} | {:.2} % | {:.3} % |",
            pct(short[k], short_count),
            pct(long[k], count)
        );
    }
    println!(
        "({} strong responses of {} channels x {} coils)",
        count,
        rec.channels.len(),
        FREQUENCIES.len()
    );
}
