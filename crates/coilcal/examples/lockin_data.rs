//! Writes the lock-in speed recording: the paper lab's 48 OPM channels at 1 kHz for 60 s, 8 coils
//! driven at once at 23–89 Hz (white and 1/f noise, mains, offsets, drift), its sidecar's schedule
//! cut into 0.25 s windows side by side (8 × 240 = 1920 excitations, `coilNN@k`), as `coilcal
//! lockin` reads a cHPI-style amplitude track. `OUT_DIR/windows.npy` (float64, C order) and
//! `OUT_DIR/windows.json`. The `lockin/windows_8_coils_60s` benchmark fits the same recording.
//!
//! Run: `cargo run --release -p coilcal --example lockin_data -- OUT_DIR`

use std::path::PathBuf;

use coilcal::io::raw::{self, NpyDtype, NpyOrder};
use coilcal_sim::paper::{PaperConfig, PaperLab};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "lockin".into()));
    std::fs::create_dir_all(&dir)?;
    let rec = PaperLab::new(&PaperConfig::default())?.windowed_recording()?;
    let path = dir.join("windows.npy");
    raw::write_recording_as(&path, &rec, NpyDtype::Float64, NpyOrder::C)?;
    println!(
        "wrote {} channels × {} samples, {} excitations to {}",
        rec.channels.len(),
        rec.n_samples(),
        rec.excitations.len(),
        path.display()
    );
    Ok(())
}
