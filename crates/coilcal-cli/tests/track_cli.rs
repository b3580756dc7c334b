//! End-to-end tests of `coilcal track`: the real binary on a synthesized moving-array recording of the
//! paper lab, offline and `--follow` on a file being written, and its refusals of bad inputs.

use std::io::Write;
use std::path::Path;

use coilcal::io::{self, Table};
use coilcal::model::{self, FitParams};
use coilcal_sim::paper::{truth_rows, PaperConfig, PaperLab};
use coilcal_sim::recording::{Fault, Trajectory};

use crate::common;
use common::coilcal;

/// The lab, its fitted model, a 6 s moving recording and its trajectory, written to `dir`:
/// `model.json`, `calibration.tsv` (the truth at t = 0), `motion.npy` + `.json`.
fn setup(dir: &Path) -> (PaperLab, Trajectory, coilcal::types::Recording) {
    let mut config = PaperConfig {
        seed: 31,
        ..Default::default()
    };
    config.recording.motion_duration = 6.0;
    let lab = PaperLab::new(&config).unwrap();
    let (m, report) = model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap();
    io::write_model(&dir.join("model.json"), &m.to_file(&report)).unwrap();
    io::write_calibration(&dir.join("calibration.tsv"), &truth_rows(&lab.opm)).unwrap();
    let (s, traj) = lab.motion_recording().unwrap();
    io::raw::write_recording(&dir.join("motion.npy"), &s.recording).unwrap();
    (lab, traj, s.recording)
}

const ARGS: [&str; 11] = [
    "track",
    "motion.npy",
    "--model",
    "model.json",
    "--calibration",
    "calibration.tsv",
    "--step",
    "0.25",
    "--rigid",
    "head.tsv",
    "-o",
];

#[test]
fn track_follows_a_moving_recording_offline_and_while_it_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (lab, traj, rec) = setup(d);
    let run = coilcal(d, ARGS.iter().copied().chain(["track.tsv"]));
    run.assert_code(0);
    assert!(run.stdout.contains("head movement"), "{}", run.stdout);
    let t = Table::read(&d.join("track.tsv")).unwrap();
    let header: Vec<&str> = t.columns.iter().map(String::as_str).collect();
    assert_eq!(header, coilcal::schema::TRACK_COLUMNS);
    // Windows of 1 s every 0.25 s over 6 s: 21; 48 channels each.
    assert_eq!(t.rows.len(), 21 * 48);
    // Sensor S1A follows the trajectory within the models' millimetre (the static error there).
    let (time, x) = (t.require("time").unwrap(), t.require("x").unwrap());
    let ch = t.require("channel").unwrap();
    let mut worst = 0.0f64;
    for r in 0..t.rows.len() {
        if t.text(r, ch) != lab.opm[0].name {
            continue;
        }
        let p = coilcal::Vec3::new(
            t.number(r, x).unwrap(),
            t.number(r, x + 1).unwrap(),
            t.number(r, x + 2).unwrap(),
        );
        let truth = traj
            .pose(t.number(r, time).unwrap())
            .apply(&lab.opm[0].position);
        worst = worst.max((p - truth).norm());
    }
    assert!(worst < 2e-3, "S1A off by {worst} m");
    let h = Table::read(&d.join("head.tsv")).unwrap();
    assert_eq!(h.rows.len(), 21);
    assert_eq!(h.columns, coilcal::schema::HEAD_COLUMNS);

    // --follow on the same samples written bit by bit in Fortran order, the header declaring the final
    // shape, each write ending inside a sample: the same track.tsv.
    let path = d.join("live.npy");
    std::fs::copy(d.join("motion.json"), d.join("live.json")).unwrap();
    let (rows, cols) = rec.data.dim();
    let mut header =
        format!("{{'descr': '<f8', 'fortran_order': True, 'shape': ({rows}, {cols}), }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend((header.len() as u16).to_le_bytes());
    bytes.extend(header.as_bytes());
    let start = bytes.len();
    for c in 0..cols {
        for r in 0..rows {
            bytes.extend(rec.data[(r, c)].to_le_bytes());
        }
    }
    // The first part: the header and half a sample.
    let mut file = std::fs::File::create(&path).unwrap();
    file.write_all(&bytes[..start + 100]).unwrap();
    file.flush().unwrap();
    let writer = {
        let bytes = bytes.clone();
        std::thread::spawn(move || {
            let mut at = start + 100;
            // 0.5 s of samples and a bit every 50 ms: about 12 real-time speed.
            let chunk = rows * 8 * 500 + 13;
            while at < bytes.len() {
                let end = (at + chunk).min(bytes.len());
                file.write_all(&bytes[at..end]).unwrap();
                file.flush().unwrap();
                at = end;
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
        })
    };
    let mut args: Vec<&str> = ARGS.to_vec();
    args[1] = "live.npy";
    args[9] = "live_head.tsv";
    let live = coilcal(
        d,
        args.iter()
            .copied()
            .chain(["live.tsv", "--follow", "--idle", "20"]),
    );
    writer.join().unwrap();
    live.assert_code(0);
    // Each update was printed as it came.
    assert_eq!(live.stdout.matches("t = ").count(), 21, "{}", live.stdout);
    // The file was read in pieces, each byte once: "read N samples (B bytes) of … in K reads".
    let report = live
        .stderr
        .lines()
        .find(|l| l.starts_with("read "))
        .unwrap_or_else(|| panic!("no read report in {}", live.stderr));
    let number = |after: &str| -> u64 {
        let rest = &report[report.find(after).unwrap() + after.len()..];
        rest.split(|c: char| !c.is_ascii_digit())
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    let (read, reads) = (number("("), number(" in "));
    assert!(read >= bytes.len() as u64, "{report}");
    assert!(read < (bytes.len() + rows * 8) as u64, "{report}");
    assert!(reads >= 3, "{report}");
    assert_eq!(
        std::fs::read_to_string(d.join("live.tsv")).unwrap(),
        std::fs::read_to_string(d.join("track.tsv")).unwrap()
    );
}

#[test]
fn track_refuses_sequential_recordings_unknown_channels_and_short_windows() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (lab, _, _) = setup(d);
    // A sequential recording: the coils one after another.
    let (name, seq) = lab.opm_recordings(None).unwrap().remove(0);
    io::raw::write_recording(&d.join("seq.npy"), &seq.recording).unwrap();
    let mut args: Vec<&str> = ARGS.to_vec();
    args[1] = "seq.npy";
    let mut cal = truth_rows(&lab.opm);
    cal.retain(|c| seq.recording.channels.contains(&c.channel));
    io::write_calibration(&d.join("calibration.tsv"), &cal).unwrap();
    let run = coilcal(d, args.iter().copied().chain(["out.tsv"]));
    run.assert_code(2);
    assert!(
        run.stderr.contains("multiplexed") && run.stderr.contains("one after another"),
        "{name}: {}",
        run.stderr
    );
    assert!(!d.join("out.tsv").exists());

    // A channel of the recording missing from the calibration.
    let mut cal = truth_rows(&lab.opm);
    let gone = cal.remove(5).channel;
    io::write_calibration(&d.join("calibration.tsv"), &cal).unwrap();
    let run = coilcal(d, ARGS.iter().copied().chain(["out.tsv"]));
    run.assert_code(2);
    assert!(
        run.stderr.contains(&gone) && run.stderr.contains("calibration.tsv"),
        "{}",
        run.stderr
    );
    assert!(!d.join("out.tsv").exists() && !d.join("head.tsv").exists());

    // A window shorter than a cycle of the slowest drive (11 Hz).
    io::write_calibration(&d.join("calibration.tsv"), &truth_rows(&lab.opm)).unwrap();
    let run = coilcal(
        d,
        ARGS.iter().copied().chain(["out.tsv", "--window", "0.05"]),
    );
    run.assert_code(2);
    assert!(run.stderr.contains("less than one cycle"), "{}", run.stderr);
    // A window too short to tell drives 2 Hz apart.
    let run = coilcal(
        d,
        ARGS.iter().copied().chain(["out.tsv", "--window", "0.3"]),
    );
    run.assert_code(2);
    assert!(
        run.stderr.contains("cannot be told apart"),
        "{}",
        run.stderr
    );
    assert!(!d.join("out.tsv").exists());
    // A mains frequency that is not one.
    for bad in ["0", "-50", "inf", "fifty"] {
        let flag = format!("--line-frequency={bad}");
        let run = coilcal(d, ARGS.iter().copied().chain(["out.tsv", flag.as_str()]));
        run.assert_code(2);
        assert!(
            run.stderr.contains("--line-frequency") && run.stderr.contains(&format!("`{bad}`")),
            "{}",
            run.stderr
        );
    }
}

/// A coil that dies mid-recording: exit 0, the coil named on stderr, every row after it not `ok`
/// with the coil as its reason; a drive that stops early and a recording of one drive: exit 1
/// with the reason, nothing written.
#[test]
fn track_names_a_dead_coil_and_refuses_a_short_or_one_drive_recording() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (lab, _, rec) = setup(d);
    let coil = rec.excitations[3].name.clone();
    let write = |name: &str, faults: &[Fault]| {
        let (s, _) = lab.faulty_motion_recording(faults).unwrap();
        io::raw::write_recording(&d.join(name), &s.recording).unwrap();
        s.recording
    };
    write(
        "dead.npy",
        &[Fault::Current {
            drive: 3,
            factor: 0.0,
            from: 3.0,
        }],
    );
    let mut args: Vec<&str> = ARGS.to_vec();
    args[1] = "dead.npy";
    let run = coilcal(d, args.iter().copied().chain(["dead.tsv"]));
    run.assert_code(0);
    assert!(
        run.stderr.contains(&format!("coil `{coil}`")) && run.stderr.contains("faulty from"),
        "{}",
        run.stderr
    );
    let t = Table::read(&d.join("dead.tsv")).unwrap();
    let (time, status, reason) = (
        t.require("time").unwrap(),
        t.require("status").unwrap(),
        t.require("reason").unwrap(),
    );
    let after: Vec<usize> = (0..t.rows.len())
        .filter(|&r| t.number(r, time).unwrap() > 3.5)
        .collect();
    assert!(!after.is_empty());
    for r in after {
        assert_eq!(t.text(r, status), "poor-fit");
        assert_eq!(t.text(r, reason), format!("coil:{coil}"));
    }

    // A drive that stops at 4 s of 6.
    write("short.npy", &[Fault::Stops { drive: 3, at: 4.0 }]);
    args[1] = "short.npy";
    let run = coilcal(d, args.iter().copied().chain(["short.tsv"]));
    run.assert_code(1);
    assert!(
        run.stderr.contains(&format!("drive `{coil}`")) && run.stderr.contains("short.json"),
        "{}",
        run.stderr
    );
    assert!(!d.join("short.tsv").exists());

    // One drive.
    let mut one = rec.clone();
    one.excitations.truncate(1);
    io::raw::write_recording(&d.join("one.npy"), &one).unwrap();
    args[1] = "one.npy";
    let run = coilcal(d, args.iter().copied().chain(["one.tsv"]));
    run.assert_code(1);
    assert!(run.stderr.contains("cannot determine"), "{}", run.stderr);
    assert!(!d.join("one.tsv").exists());
}
