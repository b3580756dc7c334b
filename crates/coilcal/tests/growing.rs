//! Reading a recording while it is written (`coilcal::io::raw::GrowingReader`, FORMATS.md "A
//! recording being written"): a Fortran-order .npy appended to in pieces of random sizes, partial
//! samples included, is read piece by piece with each byte read once (counted), and the samples
//! read are bitwise the recording's.

use std::io::Write;

use coilcal::io::raw::{parse_recording, write_recording_as, GrowingReader, NpyDtype, NpyOrder};
use coilcal::types::{Drive, Recording};
use ndarray::Array2;
use rand::Rng;

fn recording(channels: usize, samples: usize, seed: u64) -> Recording {
    let mut rng = coilcal_sim::lab::rng(seed);
    let fs = 1000.0;
    Recording {
        sampling_frequency: fs,
        channels: (0..channels).map(|c| format!("ch{c}")).collect(),
        excitations: vec![Drive {
            name: "coil".into(),
            start: 0.0,
            stop: samples as f64 / fs,
            frequency: 17.0,
            amplitude: 1.0,
            phase: 0.0,
        }],
        data: Array2::from_shape_fn((channels, samples), |_| rng.random_range(-1.0..1.0)),
    }
}

/// The complete file's bytes and where its payload starts.
fn file_bytes(dir: &std::path::Path, rec: &Recording, dtype: NpyDtype) -> (Vec<u8>, usize) {
    let full = dir.join("full.npy");
    write_recording_as(&full, rec, dtype, NpyOrder::Fortran).unwrap();
    let bytes = std::fs::read(&full).unwrap();
    let item = if dtype == NpyDtype::Float32 { 4 } else { 8 };
    let start = bytes.len() - rec.data.len() * item;
    (bytes, start)
}

/// A long recording (16 channels × 100 000 samples, float32: 6.4 MB) appended in 300 pieces of
/// random sizes: every read returns the complete samples appended since the last, the whole is
/// bitwise the recording, and the bytes read are the file's size (plus at most the partial sample
/// that came with the header's read), where re-reading the file at every poll would read about
/// 300 / 2 times as much.
#[test]
fn a_long_growing_file_is_read_in_pieces_each_byte_once() {
    let dir = tempfile::tempdir().unwrap();
    let rec = recording(16, 100_000, 1);
    let (bytes, start) = file_bytes(dir.path(), &rec, NpyDtype::Float32);
    std::fs::copy(dir.path().join("full.json"), dir.path().join("live.json")).unwrap();
    let live = dir.path().join("live.npy");
    let per_sample = 16 * 4;
    // The header and a sample and a half.
    let mut written = start + per_sample + per_sample / 2;
    let mut f = std::fs::File::create(&live).unwrap();
    f.write_all(&bytes[..written]).unwrap();
    f.flush().unwrap();
    let mut reader = GrowingReader::open(&live).unwrap();
    assert_eq!(reader.declared_samples(), 100_000);
    assert_eq!(reader.header().channels, rec.channels);
    let mut pieces = vec![reader.read_new().unwrap()];
    assert_eq!(pieces[0].ncols(), 1);
    let mut rng = coilcal_sim::lab::rng(2);
    let mut polls = 0;
    while written < bytes.len() {
        let n = rng
            .random_range(1..2 * (bytes.len() - start) / 300)
            .min(bytes.len() - written);
        f.write_all(&bytes[written..written + n]).unwrap();
        f.flush().unwrap();
        written += n;
        let before = reader.samples();
        let piece = reader.read_new().unwrap();
        assert_eq!(reader.samples(), before + piece.ncols());
        assert_eq!(reader.samples(), (written - start) / per_sample);
        pieces.push(piece);
        polls += 1;
    }
    // Nothing new: nothing read.
    let (b0, r0) = reader.bytes_read();
    assert_eq!(reader.read_new().unwrap().ncols(), 0);
    assert_eq!(reader.bytes_read(), (b0, r0));
    let views: Vec<_> = pieces.iter().map(|p| p.view()).collect();
    let all = ndarray::concatenate(ndarray::Axis(1), &views).unwrap();
    let expected = rec.data.mapv(|v| v as f32 as f64);
    assert_eq!(all, expected);
    let (read, reads) = reader.bytes_read();
    eprintln!(
        "{} bytes in {polls} polls: read {read} bytes in {reads} reads",
        bytes.len()
    );
    assert!(read >= bytes.len() as u64);
    assert!(
        read < (bytes.len() + per_sample) as u64,
        "read {read} bytes"
    );
    assert!(polls >= 250, "{polls} polls");
}

/// A non-finite sample in an appended piece is an error naming its channel and sample; a file that
/// is complete when opened is read whole at once, in C order too.
#[test]
fn bad_samples_and_complete_files() {
    let dir = tempfile::tempdir().unwrap();
    let rec = recording(3, 50, 3);
    let (mut bytes, start) = file_bytes(dir.path(), &rec, NpyDtype::Float64);
    // Channel 2 of sample 40 (the writer refuses non-finite samples: patch the bytes).
    let at = start + (40 * 3 + 2) * 8;
    bytes[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
    std::fs::copy(dir.path().join("full.json"), dir.path().join("live.json")).unwrap();
    let live = dir.path().join("live.npy");
    std::fs::write(&live, &bytes[..start + 24 * 10]).unwrap();
    let mut reader = GrowingReader::open(&live).unwrap();
    assert_eq!(reader.read_new().unwrap().ncols(), 10);
    std::fs::write(&live, &bytes).unwrap();
    let e = reader.read_new().unwrap_err().to_string();
    assert!(e.contains("row 2") && e.contains("sample 40"), "{e}");

    let rec = recording(4, 30, 4);
    let c = dir.path().join("c.npy");
    write_recording_as(&c, &rec, NpyDtype::Float64, NpyOrder::C).unwrap();
    let mut reader = GrowingReader::open(&c).unwrap();
    let all = reader.read_new().unwrap();
    assert_eq!(all, rec.data);
    assert_eq!(reader.read_new().unwrap().ncols(), 0);
    let json = std::fs::read_to_string(dir.path().join("c.json")).unwrap();
    let again = parse_recording(&std::fs::read(&c).unwrap(), &json, &c).unwrap();
    assert_eq!(again.data, all);
}
