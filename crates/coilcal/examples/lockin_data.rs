//! Writes the lock-in speed recording: the paper lab's 48 OPM channels at 1 kHz for 60 s, 8 coils
//! driven at once at 23–89 Hz (white and 1/f noise, mains, offsets, drift), its sidecar's schedule
//! cut into 0.25 s windows side by side (8 × 240 = 1920 excitations, `coilNN@k`), as `coilcal
//! lockin` reads a cHPI-style amplitude track. `OUT_DIR/windows.npy` (float64, C order),
//! `OUT_DIR/windows.json` and the simulator's truth `OUT_DIR/windows_truth.tsv` (each channel's
//! response to each coil, V/A: what a noiseless lock-in reports in every window). The
//! `lockin/windows_8_coils_60s` benchmark fits the same recording; `scripts/peers/mne_chpi.py`
//! times it against MNE-Python's cHPI amplitude fit.
//!
//! Run: `cargo run --release -p coilcal --example lockin_data -- OUT_DIR`

use std::path::PathBuf;

use coilcal::io::raw::{self, NpyDtype, NpyOrder};
use coilcal::types::Responses;
use coilcal_sim::paper::{PaperConfig, PaperLab};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "lockin".into()));
    std::fs::create_dir_all(&dir)?;
    let syn = PaperLab::new(&PaperConfig::default())?.windowed()?;
    let rec = &syn.recording;
    let path = dir.join("windows.npy");
    raw::write_recording_as(&path, rec, NpyDtype::Float64, NpyOrder::C)?;
    // The coils, in the order of the truth's columns: each excitation's name before `@`.
    let mut coils: Vec<String> = Vec::new();
    for e in &rec.excitations {
        let coil = e.name.split('@').next().unwrap_or_default().to_string();
        if !coils.contains(&coil) {
            coils.push(coil);
        }
    }
    let truth = Responses {
        channels: rec.channels.clone(),
        excitations: coils,
        values: syn
            .responses
            .iter()
            .map(|row| row.iter().map(|&v| Some(v)).collect())
            .collect(),
        sd: None,
    };
    coilcal::io::write_responses(&dir.join("windows_truth.tsv"), &truth)?;
    println!(
        "wrote {} channels × {} samples, {} excitations to {} (truth: windows_truth.tsv)",
        rec.channels.len(),
        rec.n_samples(),
        rec.excitations.len(),
        path.display()
    );
    Ok(())
}
