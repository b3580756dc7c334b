//! Raw recordings for `coilcal lockin`: `NAME.npy`, a (channels × samples) float32 or float64 array, and
//! its `NAME.json` sidecar (sampling frequency, channel names, coil drives), as in `FORMATS.md`.
//!
//! The `.npy` reader is our own small one rather than `ndarray_npy::ReadNpyExt`, for three reasons: its
//! error for a wrong dtype does not say which dtype it found, its header reader allocates whatever length
//! the header claims before reading it (up to 4 GiB from eight fuzzed bytes), and its header parser
//! recurses into nested Python literals. Ours reads format versions 1.0, 2.0 and 3.0, little- and
//! big-endian `f4`/`f8`, C and Fortran order; everything else is an error that names what was found.
//! Writing ([`write_recording_as`]) goes through `ndarray_npy`, so the tests check one against the other.
//!
//! Time is counted from the first sample: sample `i` is at `t = i / sampling_frequency`, the recording
//! lasts `samples / sampling_frequency` seconds, and a drive's window holds the samples with
//! `start ≤ t < stop` ([`Recording::window`]).

use std::path::{Path, PathBuf};

use ndarray::Array2;
use serde_json::Value;

use super::{FileError, Outputs};
use crate::types::{window_of, Drive, Recording};

/// The sidecar of `NAME.npy`: `NAME.json` in the same folder.
pub fn sidecar_json(npy: &Path) -> PathBuf {
    npy.with_extension("json")
}

/// Reads `NAME.npy` and its sidecar `NAME.json` (see [`parse_recording`] for the checks).
///
/// The samples are read in one pass: the header first, then the payload in chunks decoded straight
/// into the array (one copy of the samples in memory, not the file's bytes beside them). A file
/// whose header or length is not that of a complete array is read whole and parsed by
/// [`parse_recording`], whose errors say what is wrong.
pub fn read_recording(npy: &Path) -> Result<Recording, FileError> {
    use std::io::Read;
    let io_err = |e: std::io::Error| FileError::from_io(npy, "read", &e);
    super::tsv::check_not_device(npy).map_err(io_err)?;
    if !std::fs::metadata(npy).map_err(io_err)?.is_file() {
        // A pipe is read once, whole.
        let bytes = super::tsv::read_input(npy).map_err(io_err)?;
        return parse_recording(&bytes, &read_sidecar_text(npy)?, npy);
    }
    let mut file = std::fs::File::open(npy).map_err(io_err)?;
    let len = file.metadata().map_err(io_err)?.len();
    let mut prefix = Vec::new();
    (&mut file)
        .take(HEADER_PREFIX)
        .read_to_end(&mut prefix)
        .map_err(io_err)?;
    let text = read_sidecar_text(npy)?;
    match complete_head(&prefix, len, npy) {
        Some(head) => recording_of(&head, |h| stream_payload(&mut file, h, npy), &text, npy),
        None => {
            let bytes = super::tsv::read_input(npy).map_err(io_err)?;
            parse_recording(&bytes, &text, npy)
        }
    }
}

/// The header of a complete array of `len` bytes whose header lies in `prefix`: `None` for any
/// other file (an error, a header longer than the prefix, a payload shorter or longer than the
/// shape), which [`parse_recording`] then reads and explains.
fn complete_head(prefix: &[u8], len: u64, path: &Path) -> Option<NpyHead> {
    let (hend, layout) = npy_header(prefix, path).ok()?;
    let nbytes = layout.shape[0]
        .checked_mul(layout.shape[1])?
        .checked_mul(layout.itemsize)
        .filter(|&n| n <= isize::MAX as u64)?;
    (len.checked_sub(hend as u64)? == nbytes).then(|| NpyHead {
        rows: layout.shape[0] as usize,
        cols: layout.shape[1] as usize,
        fortran: layout.fortran,
        big_endian: layout.big_endian,
        itemsize: layout.itemsize,
        data_start: hend,
    })
}

/// The payload of `file` after its header `head`, read in chunks of [`PAYLOAD_CHUNK`] bytes and
/// decoded as it comes ([`decode_into`]).
fn stream_payload(
    file: &mut std::fs::File,
    head: &NpyHead,
    path: &Path,
) -> Result<Array2<f64>, FileError> {
    use std::io::{Read, Seek, SeekFrom};
    let io_err = |e: std::io::Error| FileError::from_io(path, "read", &e);
    let n = head.rows * head.cols;
    file.seek(SeekFrom::Start(head.data_start as u64))
        .map_err(io_err)?;
    let mut vals = Vec::with_capacity(n);
    let mut buf = vec![0u8; PAYLOAD_CHUNK];
    let mut left = n * head.itemsize as usize;
    while left > 0 {
        let chunk = &mut buf[..left.min(PAYLOAD_CHUNK)];
        file.read_exact(chunk).map_err(io_err)?;
        decode_into(&mut vals, chunk, head.itemsize, head.big_endian);
        left -= chunk.len();
    }
    Ok(head.array(vals))
}

/// The bytes [`stream_payload`] reads at a time: a multiple of both item sizes, small enough to
/// stay in cache between the read and the decoding.
const PAYLOAD_CHUNK: usize = 256 * 1024;

/// The channels and drives of a recording read from its sidecar alone (`NAME.json`, or the sidecar
/// of a `NAME.npy`), without its samples: who recorded what was driven, at which amplitude
/// (`calibrate --drives`). The sidecar's checks are [`parse_recording`]'s but the one that needs
/// the samples' count (each window inside the recording).
pub fn read_drives(path: &Path) -> Result<(Vec<String>, Vec<Drive>), FileError> {
    let npy = if path.extension().is_some_and(|e| e == "json") {
        path.with_extension("npy")
    } else {
        path.to_path_buf()
    };
    let json = sidecar_json(&npy);
    let side = parse_sidecar(&read_sidecar_text(&npy)?, &json)?;
    // Without the samples, no window can end after the recording.
    check_drives(
        &side.excitations,
        side.sampling_frequency,
        usize::MAX,
        &json,
    )?;
    Ok((side.channels, side.excitations))
}

/// The text of `npy`'s sidecar `NAME.json`.
fn read_sidecar_text(npy: &Path) -> Result<String, FileError> {
    let json = sidecar_json(npy);
    match super::tsv::read_input(&json) {
        Ok(b) => String::from_utf8(b).map_err(|e| {
            FileError::new(&json, "not UTF-8 text")
                .at_byte(e.utf8_error().valid_up_to() as u64)
                .with_hint("save the sidecar as UTF-8 JSON")
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(FileError::new(
            &json,
            format!(
                "the sidecar of `{}` is missing: no such file",
                npy.display()
            ),
        )
        .with_hint(
            "write the JSON sidecar beside the .npy, with the same name: \
                 {\"sampling_frequency\": ..., \"channels\": [...], \"excitations\": [...]} \
                 (FORMATS.md, \"Raw recordings\")",
        )),
        Err(e) => Err(FileError::from_io(&json, "read", &e)),
    }
}

/// Parses a recording from the bytes of `NAME.npy` and the text of `NAME.json`; `npy_path` (and the
/// sidecar path derived from it) are only used in errors. Never panics.
///
/// Checks, each failure a [`FileError`] naming the file, the place and what to do: the `.npy` magic,
/// version and header; dtype float32 or float64 (else says which was found); two dimensions
/// (channels, samples), neither empty; a payload exactly as long as the header says; the JSON syntax
/// (line and column), the keys and their types (JSON path, e.g. `excitations[2].frequency`);
/// sampling frequency > 0; as many channel names as array rows; unique, non-empty channel and
/// excitation names that fit in a table cell; each drive window inside the recording
/// (0 ≤ start < stop ≤ duration) and holding at least one sample; 0 < frequency < Nyquist; amplitude ≠ 0;
/// every sample finite (names channel, sample index and byte offset).
pub fn parse_recording(
    npy_bytes: &[u8],
    json_text: &str,
    npy_path: &Path,
) -> Result<Recording, FileError> {
    let npy = parse_npy(npy_bytes, npy_path)?;
    recording_of(&npy.head(), |_| Ok(npy.decode()), json_text, npy_path)
}

/// [`parse_recording`]'s checks past the `.npy` header `npy`, with the samples from `decode` (run
/// once the sidecar's checks passed).
fn recording_of(
    npy: &NpyHead,
    decode: impl FnOnce(&NpyHead) -> Result<Array2<f64>, FileError>,
    json_text: &str,
    npy_path: &Path,
) -> Result<Recording, FileError> {
    let json_path = sidecar_json(npy_path);
    let side = parse_sidecar(json_text, &json_path)?;
    let (rows, cols) = (npy.rows, npy.cols);
    if side.channels.len() != rows {
        let mut e = FileError::new(
            &json_path,
            format!(
                "lists {} channel name(s), but `{}` has {rows} row(s) (shape ({rows}, {cols}))",
                side.channels.len(),
                npy_path.display()
            ),
        )
        .at_json("channels");
        e = if cols == side.channels.len() {
            e.with_hint("the array looks transposed: save `array.T`, shape (channels, samples)")
        } else {
            e.with_hint("give one name per row of the array, in row order")
        };
        return Err(e);
    }
    let fs = side.sampling_frequency;
    check_drives(&side.excitations, fs, cols, &json_path)?;
    let data = decode(npy)?;
    // Every sample finite; report the first bad one in file order.
    if let Some((r, c)) = first_non_finite(&data) {
        let k = if npy.fortran {
            c * rows + r
        } else {
            r * cols + c
        };
        let offset =
            (npy.data_start as u64).saturating_add((k as u64).saturating_mul(npy.itemsize));
        let x = data[(r, c)];
        return Err(FileError::new(
            npy_path,
            format!(
                "channel `{}` (row {r}) has the non-finite value {x} at sample {c} (t = {} s)",
                side.channels[r],
                c as f64 / fs
            ),
        )
        .at_byte(offset)
        .with_hint(
            "remove or interpolate the bad samples (dropouts, saturation) before lock-in, \
             or mark the channel bad and leave it out of the array",
        ));
    }
    Ok(Recording {
        sampling_frequency: fs,
        channels: side.channels,
        excitations: side.excitations,
        data,
    })
}

/// A recording being written ([`parse_recording_growing`]).
#[derive(Debug, Clone, PartialEq)]
pub struct GrowingRecording {
    /// The complete samples so far (`data` may have no columns), with the sidecar's fields.
    pub recording: Recording,
    /// The number of samples the header declares: the recording's final length.
    pub declared_samples: usize,
}

/// Parses a recording that may still be being written (`coilcal track --follow`; FORMATS.md, "A
/// recording being written"): the header declares the final shape (channels, samples), the payload
/// holds the samples written so far, in Fortran order (each sample's channels together), and a
/// partially written last sample is ignored. The drives are checked against the declared duration.
/// A complete file parses as with [`parse_recording`]. Never panics.
pub fn parse_recording_growing(
    npy_bytes: &[u8],
    json_text: &str,
    npy_path: &Path,
) -> Result<GrowingRecording, FileError> {
    let npy = parse_npy_as(npy_bytes, npy_path, true)?;
    let json_path = sidecar_json(npy_path);
    let side = parse_sidecar(json_text, &json_path)?;
    let declared = npy.declared_cols;
    if side.channels.len() != npy.rows {
        return Err(FileError::new(
            &json_path,
            format!(
                "lists {} channel name(s), but `{}` has {} row(s)",
                side.channels.len(),
                npy_path.display(),
                npy.rows
            ),
        )
        .at_json("channels")
        .with_hint("give one name per row of the array, in row order"));
    }
    let fs = side.sampling_frequency;
    check_drives(&side.excitations, fs, declared, &json_path)?;
    let data = npy.decode();
    if let Some((r, c)) = first_non_finite(&data) {
        return Err(FileError::new(
            npy_path,
            format!(
                "channel `{}` (row {r}) has the non-finite value {} at sample {c} (t = {} s)",
                side.channels[r],
                data[(r, c)],
                c as f64 / fs
            ),
        )
        .at_byte(npy.data_start as u64 + (c * npy.rows + r) as u64 * npy.itemsize)
        .with_hint(
            "remove or interpolate the bad samples (dropouts, saturation) before tracking",
        ));
    }
    Ok(GrowingRecording {
        recording: Recording {
            sampling_frequency: fs,
            channels: side.channels,
            excitations: side.excitations,
            data,
        },
        declared_samples: declared,
    })
}

fn first_non_finite(data: &Array2<f64>) -> Option<(usize, usize)> {
    if data.as_slice_memory_order().is_some_and(all_finite) {
        return None;
    }
    data.rows()
        .into_iter()
        .enumerate()
        .find_map(|(r, row)| row.iter().position(|x| !x.is_finite()).map(|c| (r, c)))
}

/// Whether every sample is finite (its exponent bits not all ones): an OR over the samples,
/// which the compiler vectorizes, unlike a search that stops at the first bad sample (which then
/// finds it).
fn all_finite(v: &[f64]) -> bool {
    const EXPONENT: u64 = 0x7ff0_0000_0000_0000;
    v.chunks(4096).all(|c| {
        c.iter().fold(0u64, |bad, x| {
            bad | u64::from(x.to_bits() & EXPONENT == EXPONENT)
        }) == 0
    })
}

/// The most bytes [`GrowingReader::open`] reads to find the header: a NumPy header is at most a
/// few hundred bytes; a longer one (or a C-order file) is read whole.
const HEADER_PREFIX: u64 = 64 * 1024;

/// Reads a recording while it is being written (FORMATS.md, "A recording being written"), each byte
/// once: the header and sidecar when opened, then at every [`GrowingReader::read_new`] only the
/// complete samples appended since, from where the last read ended (a Fortran-order file grows
/// sample after sample, so the new samples are one contiguous range of bytes). A file that is
/// complete when opened, in either order, is read whole at once.
pub struct GrowingReader {
    path: PathBuf,
    file: std::fs::File,
    /// The sidecar's fields, with no samples.
    header: Recording,
    declared: usize,
    rows: usize,
    itemsize: u64,
    big_endian: bool,
    data_start: u64,
    /// Complete samples read so far.
    samples: usize,
    /// Samples read at `open` not yet returned (a complete file, or samples in the header's read).
    pending: Option<Array2<f64>>,
    bytes_read: u64,
    reads: usize,
}

impl GrowingReader {
    /// Opens `npy` and its sidecar and reads the header (and whatever complete samples came with
    /// it).
    ///
    /// # Errors
    /// As [`parse_recording_growing`] for the header and sidecar (a file not yet readable is an error
    /// the caller may retry), and the file's I/O errors.
    pub fn open(npy: &Path) -> Result<Self, FileError> {
        use std::io::Read;
        let json = read_sidecar_text(npy)?;
        let mut file = std::fs::File::open(npy).map_err(|e| FileError::from_io(npy, "read", &e))?;
        let mut prefix = Vec::new();
        (&mut file)
            .take(HEADER_PREFIX)
            .read_to_end(&mut prefix)
            .map_err(|e| FileError::from_io(npy, "read", &e))?;
        let mut bytes_read = prefix.len() as u64;
        let (g, data_start, rows, itemsize, big_endian) = match parse_npy_as(&prefix, npy, true) {
            Ok(h) if h.fortran || h.rows == 1 => {
                let g = parse_recording_growing(&prefix, &json, npy)?;
                (g, h.data_start as u64, h.rows, h.itemsize, h.big_endian)
            }
            _ => {
                // A long header or a C-order file: only a complete one can be read, whole.
                let all =
                    super::tsv::read_input(npy).map_err(|e| FileError::from_io(npy, "read", &e))?;
                bytes_read += all.len() as u64;
                let h = parse_npy_as(&all, npy, true)?;
                let g = parse_recording_growing(&all, &json, npy)?;
                (g, h.data_start as u64, h.rows, h.itemsize, h.big_endian)
            }
        };
        let samples = g.recording.n_samples();
        let mut header = g.recording;
        let pending =
            (samples > 0).then(|| std::mem::replace(&mut header.data, Array2::zeros((rows, 0))));
        Ok(GrowingReader {
            path: npy.to_path_buf(),
            file,
            header,
            declared: g.declared_samples,
            rows,
            itemsize,
            big_endian,
            data_start,
            samples,
            pending,
            bytes_read,
            reads: 1,
        })
    }

    /// The recording's sampling frequency, channels and drives (its `data` has no samples).
    pub fn header(&self) -> &Recording {
        &self.header
    }

    /// The samples the header declares: the recording's final length.
    pub fn declared_samples(&self) -> usize {
        self.declared
    }

    /// Complete samples read so far.
    pub fn samples(&self) -> usize {
        self.samples
    }

    /// Bytes read from the recording so far, and the number of reads.
    pub fn bytes_read(&self) -> (u64, usize) {
        (self.bytes_read, self.reads)
    }

    /// The complete samples appended since the last call (channels × new samples, possibly none);
    /// their first column is sample [`GrowingReader::samples`] before the call.
    ///
    /// # Errors
    /// The file's I/O errors; a non-finite sample (naming its channel, sample and byte); a file that
    /// shrank (it was rewritten rather than appended to).
    pub fn read_new(&mut self) -> Result<Array2<f64>, FileError> {
        use std::io::{Read, Seek, SeekFrom};
        if let Some(p) = self.pending.take() {
            return Ok(p);
        }
        let per_sample = self.rows as u64 * self.itemsize;
        let at = self.data_start + self.samples as u64 * per_sample;
        let len = self
            .file
            .metadata()
            .map_err(|e| FileError::from_io(&self.path, "read", &e))?
            .len();
        if len < at {
            return Err(FileError::new(
                &self.path,
                format!(
                    "the file shrank to {len} bytes while being read ({} samples, {at} bytes, were in)",
                    self.samples
                ),
            )
            .with_hint("a growing recording must only be appended to, never rewritten (FORMATS.md)"));
        }
        let new = (((len - at) / per_sample) as usize).min(self.declared - self.samples);
        if new == 0 {
            return Ok(Array2::zeros((self.rows, 0)));
        }
        let mut payload = vec![0u8; new * per_sample as usize];
        self.file
            .seek(SeekFrom::Start(at))
            .and_then(|_| self.file.read_exact(&mut payload))
            .map_err(|e| FileError::from_io(&self.path, "read", &e))?;
        self.bytes_read += payload.len() as u64;
        self.reads += 1;
        let data = Npy {
            rows: self.rows,
            cols: new,
            fortran: true,
            big_endian: self.big_endian,
            itemsize: self.itemsize,
            data_start: at as usize,
            payload: &payload,
            declared_cols: self.declared,
        }
        .decode();
        if let Some((r, c)) = first_non_finite(&data) {
            let fs = self.header.sampling_frequency;
            let sample = self.samples + c;
            return Err(FileError::new(
                &self.path,
                format!(
                    "channel `{}` (row {r}) has the non-finite value {} at sample {sample} (t = {} s)",
                    self.header.channels[r],
                    data[(r, c)],
                    sample as f64 / fs
                ),
            )
            .at_byte(at + (c * self.rows + r) as u64 * self.itemsize)
            .with_hint(
                "remove or interpolate the bad samples (dropouts, saturation) before tracking",
            ));
        }
        self.samples += new;
        Ok(data)
    }
}

/// The element type of a written `.npy`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NpyDtype {
    /// `<f4`; samples are rounded to single precision.
    Float32,
    /// `<f8`.
    Float64,
}

/// The memory order of a written `.npy`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NpyOrder {
    /// Row-major (`fortran_order: False`), NumPy's default.
    C,
    /// Column-major (`fortran_order: True`).
    Fortran,
}

/// Writes `NAME.npy` (float64, C order) and its `NAME.json` sidecar; see [`write_recording_as`].
pub fn write_recording(npy: &Path, rec: &Recording) -> Result<(), FileError> {
    write_recording_as(npy, rec, NpyDtype::Float64, NpyOrder::C)
}

/// Writes `NAME.npy` with the given dtype and order, and its `NAME.json` sidecar, each atomically.
///
/// Refuses (writing nothing) a recording that would not read back: the checks of [`parse_recording`]
/// on the sidecar fields and the samples. Numbers in the sidecar are written with serde_json's shortest
/// round-trip form; they read back to within one unit in the last place.
pub fn write_recording_as(
    npy: &Path,
    rec: &Recording,
    dtype: NpyDtype,
    order: NpyOrder,
) -> Result<(), FileError> {
    Outputs::atomically(|tx| tx.stage_recording(npy, rec, dtype, order))
}

impl Outputs {
    /// Stages `NAME.npy` and its `NAME.json` sidecar (see [`write_recording_as`]) in this transaction.
    pub fn stage_recording(
        &mut self,
        npy: &Path,
        rec: &Recording,
        dtype: NpyDtype,
        order: NpyOrder,
    ) -> Result<(), FileError> {
        use ndarray_npy::WriteNpyExt;
        let json_path = sidecar_json(npy);
        if json_path == npy {
            return Err(FileError::new(
                npy,
                "cannot write: the array and its sidecar would have the same name",
            )
            .with_hint("name the array NAME.npy"));
        }
        check_writable(npy, &json_path, rec)?;
        let text = sidecar_text(rec, &json_path)?;

        let to_io = |e: ndarray_npy::WriteNpyError| std::io::Error::other(e.to_string());
        self.stage(npy, |w| match (dtype, order) {
            (NpyDtype::Float64, NpyOrder::C) => {
                rec.data.as_standard_layout().write_npy(w).map_err(to_io)
            }
            (NpyDtype::Float64, NpyOrder::Fortran) => {
                fortran(&rec.data).write_npy(w).map_err(to_io)
            }
            (NpyDtype::Float32, NpyOrder::C) => {
                rec.data.mapv(|x| x as f32).write_npy(w).map_err(to_io)
            }
            (NpyDtype::Float32, NpyOrder::Fortran) => fortran(&rec.data.mapv(|x| x as f32))
                .write_npy(w)
                .map_err(to_io),
        })?;
        self.stage(&json_path, |w| w.write_all(text.as_bytes()))
    }
}

/// Refuses (as `cannot write: …`) a recording that would not read back ([`parse_recording`]'s
/// checks): a sampling frequency not > 0, bad channel names or not one per data row, no samples,
/// bad drives ([`check_drives`]), a non-finite sample.
fn check_writable(npy: &Path, json_path: &Path, rec: &Recording) -> Result<(), FileError> {
    let refuse = |e: FileError| FileError {
        message: format!("cannot write: {}", e.message),
        ..e
    };
    let fs = rec.sampling_frequency;
    if !(fs.is_finite() && fs > 0.0) {
        return Err(refuse(
            FileError::new(json_path, format!("the sampling frequency {fs} is not > 0"))
                .at_json("sampling_frequency"),
        ));
    }
    check_names(
        &rec.channels.iter().map(String::as_str).collect::<Vec<_>>(),
        "channels",
        "channel",
        json_path,
    )
    .map_err(refuse)?;
    if rec.channels.len() != rec.data.nrows() {
        return Err(refuse(
            FileError::new(
                json_path,
                format!(
                    "{} channel name(s) for {} data row(s)",
                    rec.channels.len(),
                    rec.data.nrows()
                ),
            )
            .at_json("channels"),
        ));
    }
    if rec.data.ncols() == 0 {
        return Err(refuse(FileError::new(npy, "the recording has no samples")));
    }
    check_drives(&rec.excitations, fs, rec.data.ncols(), json_path).map_err(refuse)?;
    if let Some((r, c)) = first_non_finite(&rec.data) {
        return Err(refuse(FileError::new(
            npy,
            format!(
                "channel `{}` has the non-finite value {} at sample {c}",
                rec.channels[r],
                rec.data[(r, c)]
            ),
        )));
    }
    Ok(())
}

/// The sidecar's JSON text of `rec` (pretty, with a final newline).
fn sidecar_text(rec: &Recording, json_path: &Path) -> Result<String, FileError> {
    let fs = rec.sampling_frequency;
    let excitations: Vec<Value> = rec
        .excitations
        .iter()
        .map(|d| {
            serde_json::json!({
                "name": d.name, "start": d.start, "stop": d.stop, "frequency": d.frequency,
                "amplitude": d.amplitude, "phase": d.phase,
            })
        })
        .collect();
    let side = serde_json::json!({
        "sampling_frequency": fs,
        "channels": rec.channels,
        "excitations": excitations,
    });
    Ok(serde_json::to_string_pretty(&side)
        .map_err(|e| FileError::new(json_path, format!("cannot write: {e}")))?
        + "\n")
}

/// A copy of `a` in column-major (Fortran) memory order, same shape.
fn fortran<T: Clone>(a: &Array2<T>) -> Array2<T> {
    a.t().as_standard_layout().into_owned().reversed_axes()
}

// ---------------------------------------------------------------------------------------------------
// The .npy header and payload.

const MAGIC: &[u8] = b"\x93NUMPY";

struct Npy<'a> {
    rows: usize,
    cols: usize,
    fortran: bool,
    big_endian: bool,
    itemsize: u64,
    data_start: usize,
    payload: &'a [u8],
    /// The samples the header declares (`cols` unless the file is still being written).
    declared_cols: usize,
}

impl Npy<'_> {
    /// The header's fields without the payload.
    fn head(&self) -> NpyHead {
        NpyHead {
            rows: self.rows,
            cols: self.cols,
            fortran: self.fortran,
            big_endian: self.big_endian,
            itemsize: self.itemsize,
            data_start: self.data_start,
        }
    }

    /// The samples as f64 in standard layout. The payload length was checked against the shape.
    fn decode(&self) -> Array2<f64> {
        let mut vals = Vec::with_capacity(self.rows * self.cols);
        decode_into(&mut vals, self.payload, self.itemsize, self.big_endian);
        self.head().array(vals)
    }
}

/// What a `.npy` header says of its array (an [`Npy`] without its payload).
struct NpyHead {
    rows: usize,
    cols: usize,
    fortran: bool,
    big_endian: bool,
    itemsize: u64,
    data_start: usize,
}

impl NpyHead {
    /// The array of the decoded samples `vals` (in file order, rows · cols of them) in standard
    /// layout.
    fn array(&self, vals: Vec<f64>) -> Array2<f64> {
        let (rows, cols) = (self.rows, self.cols);
        let shape = ndarray::ShapeBuilder::set_f(ndarray::Ix2(rows, cols), self.fortran);
        match Array2::from_shape_vec(shape, vals) {
            Ok(a) if self.fortran => a.as_standard_layout().into_owned(),
            Ok(a) => a,
            // Unreachable: the payload's length was checked against the shape.
            Err(_) => Array2::zeros((rows, cols)),
        }
    }
}

/// Appends the samples of `bytes` (whole items of `itemsize` 4 or 8 bytes, in the given byte
/// order) to `vals` as f64.
fn decode_into(vals: &mut Vec<f64>, bytes: &[u8], itemsize: u64, big_endian: bool) {
    match (itemsize, big_endian) {
        (8, false) => vals.extend(
            bytes
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8]))),
        ),
        (8, true) => vals.extend(
            bytes
                .chunks_exact(8)
                .map(|c| f64::from_be_bytes(c.try_into().unwrap_or([0; 8]))),
        ),
        (_, false) => vals.extend(
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap_or([0; 4])) as f64),
        ),
        (_, true) => vals.extend(
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_be_bytes(c.try_into().unwrap_or([0; 4])) as f64),
        ),
    }
}

fn shape_text(shape: &[u64]) -> String {
    match shape {
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(u64::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

fn parse_npy<'a>(b: &'a [u8], path: &Path) -> Result<Npy<'a>, FileError> {
    parse_npy_as(b, path, false)
}

/// As [`parse_npy`]; with `growing`, a file whose payload is shorter than the header's shape is a
/// recording being written: it must be in Fortran order (sample after sample), and only its complete
/// samples are kept (`cols` is their number, possibly 0). The checks in order: the magic bytes
/// ([`check_magic`]), the header's version and length ([`header_span`]), its text and keys
/// ([`header_fields`]), the dtype and shape ([`header_layout`]), the payload's length
/// ([`npy_payload`]).
fn parse_npy_as<'a>(b: &'a [u8], path: &Path, growing: bool) -> Result<Npy<'a>, FileError> {
    let (hend, layout) = npy_header(b, path)?;
    let (hstart, _) = header_span(b, path)?;
    npy_payload(b, path, (hstart, hend), &layout, growing)
}

/// The checks of [`parse_npy_as`] up to the payload: where the header ends and the layout it gives.
fn npy_header(b: &[u8], path: &Path) -> Result<(usize, NpyLayout), FileError> {
    check_magic(b, path)?;
    let (hstart, hend) = header_span(b, path)?;
    let header = std::str::from_utf8(&b[hstart..hend]).map_err(|e| {
        FileError::new(path, "the .npy header is not text")
            .at_byte((hstart + e.valid_up_to()) as u64)
            .with_hint("the file is corrupt; save it again with `numpy.save`")
    })?;
    let (descr, fortran, shape) = header_fields(header, path, hstart)?;
    Ok((hend, header_layout(&descr, fortran, shape, path, hstart)?))
}

/// The .npy magic bytes `\x93NUMPY` at the start, else an error saying what the file looks like.
fn check_magic(b: &[u8], path: &Path) -> Result<(), FileError> {
    let err = |m: String| FileError::new(path, m);
    if b.len() < MAGIC.len() || &b[..MAGIC.len()] != MAGIC {
        let mut e = if b.is_empty() {
            err("the file is empty; expected a NumPy .npy array".into())
        } else {
            err(
                "not a NumPy .npy file: it does not start with the .npy magic bytes `\\x93NUMPY`"
                    .into(),
            )
        }
        .at_byte(0);
        e = if b.starts_with(b"PK") {
            e.with_hint(
                "this looks like a .npz (zip) archive; save the one array with `numpy.save`",
            )
        } else {
            e.with_hint(
                "save the array with `numpy.save(\"NAME.npy\", array)`, shape (channels, samples)",
            )
        };
        return Err(e);
    }
    Ok(())
}

/// Where the header's text lies, `(start, end)` bytes: its length is a little-endian u16 after
/// the version bytes for format 1.0, a u32 for 2.0 and 3.0; an error for another version or a
/// file that ends inside the header.
fn header_span(b: &[u8], path: &Path) -> Result<(usize, usize), FileError> {
    let err = |m: String| FileError::new(path, m);
    let truncated_header = || {
        err(format!(
            "the file is truncated: it ends inside the .npy header ({} bytes)",
            b.len()
        ))
        .at_byte(b.len() as u64)
        .with_hint("the file was probably cut short when written or copied; save it again")
    };
    let (major, minor) = match (b.get(6), b.get(7)) {
        (Some(&a), Some(&m)) => (a, m),
        _ => return Err(truncated_header()),
    };
    let (hlen, hstart) = match major {
        1 => match b.get(8..10) {
            Some(s) => (u16::from_le_bytes([s[0], s[1]]) as usize, 10usize),
            None => return Err(truncated_header()),
        },
        2 | 3 => match b.get(8..12) {
            Some(s) => (
                u32::from_le_bytes([s[0], s[1], s[2], s[3]]) as usize,
                12usize,
            ),
            None => return Err(truncated_header()),
        },
        _ => {
            return Err(err(format!(
                "unsupported .npy format version {major}.{minor}; expected 1.0, 2.0 or 3.0"
            ))
            .at_byte(6)
            .with_hint("save the array with a current NumPy (`numpy.save`)"))
        }
    };
    let hend = match hstart.checked_add(hlen) {
        Some(e) if e <= b.len() => e,
        _ => {
            return Err(err(format!(
                "the file is truncated: the .npy header says it is {hlen} bytes long, \
                 but the file has only {} bytes after byte {hstart}",
                b.len() - hstart
            ))
            .at_byte(b.len() as u64)
            .with_hint("the file was probably cut short when written or copied; save it again"))
        }
    };
    Ok((hstart, hend))
}

/// A malformed .npy header (at byte `hstart`).
fn bad_header(path: &Path, hstart: usize, m: String) -> FileError {
    FileError::new(path, format!("malformed .npy header: {m}"))
        .at_byte(hstart as u64)
        .with_hint("the file is corrupt or not written by NumPy; save it again with `numpy.save`")
}

/// The header dict's `descr` (dtype), `fortran_order` and `shape`; an error for a structured dtype,
/// a value of the wrong kind or a missing key (other keys are ignored).
fn header_fields(
    header: &str,
    path: &Path,
    hstart: usize,
) -> Result<(String, bool, Vec<u64>), FileError> {
    let bad_header = |m: String| bad_header(path, hstart, m);
    let dict = parse_header_dict(header).map_err(bad_header)?;
    let mut descr = None;
    let mut fortran = None;
    let mut shape = None;
    for (k, v) in dict {
        match (k.as_str(), v) {
            ("descr", HVal::Str(s)) => descr = Some(s),
            ("descr", HVal::Other(s)) => {
                return Err(FileError::new(path, format!(
                    "the array has a structured or compound dtype `{s}`; expected float32 or float64"
                ))
                .at_byte(hstart as u64)
                .with_hint(
                    "save a plain 2-D float array, shape (channels, samples): e.g. \
                     `numpy.save(path, numpy.vstack([rec[name] for name in rec.dtype.names]).astype(numpy.float64))`",
                ))
            }
            ("fortran_order", HVal::Bool(f)) => fortran = Some(f),
            ("shape", HVal::Tuple(s)) => shape = Some(s),
            ("descr" | "fortran_order" | "shape", v) => {
                return Err(bad_header(format!("`{k}` has an unexpected value {}", v.describe())))
            }
            _ => {} // Unknown keys: ignore, as NumPy's own reader would fail only on missing ones.
        }
    }
    let descr = descr.ok_or_else(|| bad_header("no `descr` (dtype)".into()))?;
    let fortran = fortran.ok_or_else(|| bad_header("no `fortran_order`".into()))?;
    let shape = shape.ok_or_else(|| bad_header("no `shape`".into()))?;
    Ok((descr, fortran, shape))
}

/// The array's layout as its header gives it ([`header_layout`]).
struct NpyLayout {
    big_endian: bool,
    itemsize: u64,
    fortran: bool,
    /// (channels, samples), both at least 1.
    shape: Vec<u64>,
}

/// The layout of a float32 or float64 array of 2 dimensions, neither empty; an error naming the
/// dtype or shape otherwise.
fn header_layout(
    descr: &str,
    fortran: bool,
    shape: Vec<u64>,
    path: &Path,
    hstart: usize,
) -> Result<NpyLayout, FileError> {
    let err = |m: String| FileError::new(path, m);
    let (big_endian, itemsize) = match dtype_of(descr) {
        Ok(x) => x,
        Err((name, hint)) => {
            return Err(err(format!(
                "the array has dtype {name} (`{descr}`); expected float32 or float64"
            ))
            .at_byte(hstart as u64)
            .with_hint(hint))
        }
    };
    if shape.len() != 2 {
        let hint = match shape.len() {
            0 => "save the samples as a 2-D array, shape (channels, samples)",
            1 => "for a single channel, save `array.reshape(1, -1)`, shape (1, samples)",
            _ => "save one recording per file as a 2-D array, shape (channels, samples)",
        };
        return Err(err(format!(
            "the array has {} dimension(s) (shape {}); expected 2: (channels, samples)",
            shape.len(),
            shape_text(&shape)
        ))
        .at_byte(hstart as u64)
        .with_hint(hint));
    }
    if shape[0] == 0 || shape[1] == 0 {
        return Err(err(format!(
            "the array is empty (shape {}); expected (channels, samples), both at least 1",
            shape_text(&shape)
        ))
        .at_byte(hstart as u64)
        .with_hint("check that the recording was saved after acquisition"));
    }
    Ok(NpyLayout {
        big_endian,
        itemsize,
        fortran,
        shape,
    })
}

/// The array's payload after the header (`hstart..hend`): exactly rows × cols × itemsize bytes;
/// with `growing` a shorter one in Fortran order holds the complete samples so far.
fn npy_payload<'a>(
    b: &'a [u8],
    path: &Path,
    (hstart, hend): (usize, usize),
    layout: &NpyLayout,
    growing: bool,
) -> Result<Npy<'a>, FileError> {
    let err = |m: String| FileError::new(path, m);
    let NpyLayout {
        big_endian,
        itemsize,
        fortran,
        ref shape,
    } = *layout;
    let (r64, c64) = (shape[0], shape[1]);
    let nbytes = r64
        .checked_mul(c64)
        .and_then(|n| n.checked_mul(itemsize))
        .filter(|&n| n <= isize::MAX as u64);
    let available = (b.len() - hend) as u64;
    let nbytes = match nbytes {
        Some(n) => n,
        None => {
            return Err(err(format!(
                "the header's shape {} is too large to be real",
                shape_text(shape)
            ))
            .at_byte(hstart as u64)
            .with_hint("the file is corrupt; save it again with `numpy.save`"))
        }
    };
    if growing && available < nbytes {
        if !fortran && r64 > 1 {
            return Err(err(format!(
                "the recording is being written in C order (shape {}): its channels are stored one \
                 after another, so a partly written file holds no complete sample",
                shape_text(shape)
            ))
            .at_byte(hstart as u64)
            .with_hint(
                "write a growing recording in Fortran order (`fortran_order: True`), sample after \
                 sample, with the header's shape the final (channels, samples) (FORMATS.md)",
            ));
        }
        let per_sample = r64 * itemsize;
        let cols = available / per_sample;
        let end = hend + (cols * per_sample) as usize;
        return Ok(Npy {
            rows: r64 as usize,
            cols: cols as usize,
            fortran: true,
            big_endian,
            itemsize,
            data_start: hend,
            payload: &b[hend..end],
            declared_cols: c64 as usize,
        });
    }
    if available < nbytes {
        return Err(err(format!(
            "the file is truncated: the header says shape {} of {} bytes per sample, {nbytes} bytes of \
             data, but the file has only {available} bytes after the header",
            shape_text(shape),
            itemsize
        ))
        .at_byte(b.len() as u64)
        .with_hint("the file was probably cut short when written or copied; save it again"));
    }
    if available > nbytes {
        return Err(err(format!(
            "the file has {} bytes after the end of the array data (shape {}); expected none",
            available - nbytes,
            shape_text(shape)
        ))
        .at_byte(hend as u64 + nbytes)
        .with_hint("the file may be corrupt or hold several appended arrays; save one array with `numpy.save`"));
    }
    Ok(Npy {
        rows: r64 as usize,
        cols: c64 as usize,
        fortran,
        big_endian,
        itemsize,
        data_start: hend,
        payload: &b[hend..],
        declared_cols: c64 as usize,
    })
}

/// `(big_endian, itemsize)` for float32/float64 descriptors, else the dtype's name and a hint.
fn dtype_of(descr: &str) -> Result<(bool, u64), (String, &'static str)> {
    let (order, rest) = match descr.chars().next() {
        Some(c @ ('<' | '>' | '=' | '|' | '!')) => (Some(c), &descr[1..]),
        _ => (None, descr),
    };
    let big = match order {
        Some('>' | '!') => true,
        Some('=') => cfg!(target_endian = "big"),
        _ => false,
    };
    let kind = rest.chars().next().unwrap_or(' ');
    // Widened before `· 8` (bits): a fuzzed `<f536870912` overflowed `u32` multiplication.
    let size: Option<u64> = rest
        .get(kind.len_utf8()..)
        .and_then(|s| s.parse::<u32>().ok())
        .map(u64::from);
    let float_hint = "convert it to float64 in Python: \
                      `numpy.save(path, array.astype(numpy.float64))` (in volts)";
    match (kind, size) {
        ('f', Some(8)) | ('d', None) => Ok((big, 8)),
        ('f', Some(4)) => Ok((big, 4)),
        ('f', Some(s)) => Err((format!("float{}", s * 8), float_hint)),
        ('i', Some(s)) => Err((
            format!("int{}", s * 8),
            "convert it to float64 (scaled to volts if these are ADC counts): \
             `numpy.save(path, (array * volts_per_count).astype(numpy.float64))`",
        )),
        ('u', Some(s)) => Err((
            format!("uint{}", s * 8),
            "convert it to float64 (scaled to volts if these are ADC counts): \
             `numpy.save(path, (array * volts_per_count).astype(numpy.float64))`",
        )),
        ('c', Some(s)) => Err((
            format!("complex{}", s * 8),
            "lock-in needs the real-valued raw signal; save `array.real.astype(numpy.float64)` \
             if the imaginary part is zero",
        )),
        ('b', Some(1)) | ('?', _) => Err(("bool".into(), float_hint)),
        ('U', _) | ('S', _) | ('a', _) => Err((
            "string".into(),
            "the array holds text; save the numeric samples as float64",
        )),
        ('O', _) => Err((
            "object".into(),
            "the array holds Python objects; save `numpy.asarray(data, dtype=numpy.float64)`",
        )),
        ('M', _) | ('m', _) => Err(("datetime".into(), float_hint)),
        _ => Err(("unknown".into(), float_hint)),
    }
}

/// A value in the `.npy` header dictionary.
enum HVal {
    Str(String),
    Bool(bool),
    Tuple(Vec<u64>),
    /// Anything else, as its source text (e.g. a list for a structured dtype).
    Other(String),
}

impl HVal {
    fn describe(&self) -> String {
        match self {
            HVal::Str(s) => format!("'{s}'"),
            HVal::Bool(b) => format!("{b}"),
            HVal::Tuple(t) => shape_text(t),
            HVal::Other(s) => s.clone(),
        }
    }
}

/// Parses the header's Python dict literal, e.g. `{'descr': '<f8', 'fortran_order': False, 'shape': (3, 4), }`.
/// No recursion: nested values other than a tuple of integers are skipped as text
/// ([`header_value`]).
fn parse_header_dict(h: &str) -> Result<Vec<(String, HVal)>, String> {
    let s = h.as_bytes();
    let mut i = 0;
    skip_ws(s, &mut i);
    if s.get(i) != Some(&b'{') {
        return Err("it is not a dictionary `{...}`".into());
    }
    i += 1;
    let mut out = Vec::new();
    loop {
        skip_ws(s, &mut i);
        match s.get(i) {
            Some(b'}') => break,
            Some(b'\'' | b'"') => {}
            Some(_) => {
                return Err(format!(
                    "unexpected text at character {i}; expected a quoted key"
                ))
            }
            None => return Err("it ends before the closing `}`".into()),
        }
        let key = quoted(s, &mut i)?;
        skip_ws(s, &mut i);
        if s.get(i) != Some(&b':') {
            return Err(format!("no `:` after the key '{key}'"));
        }
        i += 1;
        skip_ws(s, &mut i);
        let val = header_value(s, &mut i)?;
        out.push((key, val));
        skip_ws(s, &mut i);
        match s.get(i) {
            Some(b',') => i += 1,
            Some(b'}') => break,
            _ => {
                return Err(format!(
                    "expected `,` or `}}` after the value of '{}'",
                    out.last().map_or("", |(k, _)| k.as_str())
                ))
            }
        }
    }
    Ok(out)
}

/// Moves `i` past whitespace.
fn skip_ws(s: &[u8], i: &mut usize) {
    while *i < s.len() && s[*i].is_ascii_whitespace() {
        *i += 1;
    }
}

/// The quoted string at `i` (its quote `'` or `"`, backslash escapes skipped), `i` moved past its
/// closing quote.
fn quoted(s: &[u8], i: &mut usize) -> Result<String, String> {
    let q = s[*i];
    let start = *i + 1;
    let mut j = start;
    while j < s.len() && s[j] != q {
        if s[j] == b'\\' {
            j += 1;
        }
        j += 1;
    }
    if j >= s.len() {
        return Err("an unterminated string".into());
    }
    *i = j + 1;
    Ok(String::from_utf8_lossy(&s[start..j]).into_owned())
}

/// The value at `i`, `i` moved past it: a string, `True`, `False`, a tuple ([`header_tuple`]), or
/// any other value as its text ([`skip_balanced`]).
fn header_value(s: &[u8], i: &mut usize) -> Result<HVal, String> {
    Ok(match s.get(*i) {
        Some(b'\'' | b'"') => HVal::Str(quoted(s, i)?),
        Some(b'T') if s[*i..].starts_with(b"True") => {
            *i += 4;
            HVal::Bool(true)
        }
        Some(b'F') if s[*i..].starts_with(b"False") => {
            *i += 5;
            HVal::Bool(false)
        }
        Some(b'(') => header_tuple(s, i)?,
        Some(_) => {
            let start = *i;
            *i = skip_balanced(s, start)?;
            HVal::Other(String::from_utf8_lossy(&s[start..*i]).trim().to_string())
        }
        None => return Err("it ends after a key".into()),
    })
}

/// The tuple at `i` (at its `(`), `i` moved past it: of integers (an optional `L` suffix each, a
/// trailing comma allowed) as [`HVal::Tuple`], else its text as [`HVal::Other`].
fn header_tuple(s: &[u8], i: &mut usize) -> Result<HVal, String> {
    let start = *i;
    *i += 1;
    let mut dims = Vec::new();
    let mut ok = true;
    loop {
        skip_ws(s, i);
        match s.get(*i) {
            Some(b')') => {
                *i += 1;
                break;
            }
            Some(c) if c.is_ascii_digit() => {
                let mut n: u64 = 0;
                while let Some(c) = s.get(*i).filter(|c| c.is_ascii_digit()) {
                    n = match n
                        .checked_mul(10)
                        .and_then(|n| n.checked_add((c - b'0') as u64))
                    {
                        Some(n) => n,
                        None => return Err("a dimension in `shape` is too large".into()),
                    };
                    *i += 1;
                }
                if matches!(s.get(*i), Some(b'L' | b'l')) {
                    *i += 1;
                }
                dims.push(n);
                skip_ws(s, i);
                if s.get(*i) == Some(&b',') {
                    *i += 1;
                }
            }
            Some(_) => {
                ok = false;
                *i = skip_balanced(s, start)?;
                break;
            }
            None => return Err("it ends inside a tuple".into()),
        }
    }
    Ok(if ok {
        HVal::Tuple(dims)
    } else {
        HVal::Other(String::from_utf8_lossy(&s[start..*i]).into_owned())
    })
}

/// From `start`, skips one value: up to the `,` or `}` that ends it at bracket depth 0 (quotes respected).
/// Returns the index of that terminator.
fn skip_balanced(s: &[u8], start: usize) -> Result<usize, String> {
    let mut depth: usize = 0;
    let mut i = start;
    while i < s.len() {
        match s[i] {
            b'\'' | b'"' => {
                let q = s[i];
                i += 1;
                while i < s.len() && s[i] != q {
                    if s[i] == b'\\' {
                        i += 1;
                    }
                    i += 1;
                }
            }
            b'(' | b'[' | b'{' => depth += 1,
            b')' | b']' | b'}' if depth > 0 => {
                depth -= 1;
                if depth == 0 && (s[start] == b'(' || s[start] == b'[') {
                    return Ok(i + 1);
                }
            }
            b',' | b'}' if depth == 0 => return Ok(i),
            _ => {}
        }
        i += 1;
    }
    Err("it ends inside a value".into())
}

// ---------------------------------------------------------------------------------------------------
// The JSON sidecar.

struct Sidecar {
    sampling_frequency: f64,
    channels: Vec<String>,
    excitations: Vec<Drive>,
}

fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "true/false",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object",
    }
}

/// The JSON sidecar of a recording (FORMATS.md, "Raw recordings"): its sampling frequency (> 0,
/// Hz), channel names ([`check_names`]) and excitations ([`sidecar_drive`]), each error at its
/// JSON path.
fn parse_sidecar(text: &str, path: &Path) -> Result<Sidecar, FileError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    if text.trim().is_empty() {
        return Err(FileError::new(path, "the file is empty; expected the JSON sidecar of the recording")
            .with_hint("write {\"sampling_frequency\": ..., \"channels\": [...], \"excitations\": [...]} (FORMATS.md)"));
    }
    let root: Value = serde_json::from_str(text).map_err(|e| {
        super::json_syntax_error(
            path,
            &e,
            "the file was probably cut short; check the closing brackets",
        )
    })?;
    let obj = root.as_object().ok_or_else(|| {
        FileError::new(
            path,
            format!(
                "the top level is {}; expected an object {{...}}",
                kind_of(&root)
            ),
        )
        .with_hint(
            "write {\"sampling_frequency\": ..., \"channels\": [...], \"excitations\": [...]}",
        )
    })?;

    let fs_at = "sampling_frequency";
    let fs = json_number(&json_key(obj, fs_at, "", path)?, fs_at, path)?;
    if fs <= 0.0 {
        return Err(FileError::new(
            path,
            format!("the sampling frequency is {fs} Hz; expected > 0"),
        )
        .at_json(fs_at)
        .with_hint("give the sampling rate of the recording in Hz, e.g. 1000.0"));
    }
    let channels = sidecar_channels(obj, path)?;
    let ex_v = json_key(obj, "excitations", "", path)?;
    let ex_list = ex_v.as_array().ok_or_else(|| {
        FileError::new(
            path,
            format!("found {}; expected a list of excitations", kind_of(&ex_v)),
        )
        .at_json("excitations")
    })?;
    if ex_list.is_empty() {
        return Err(FileError::new(path, "the list of excitations is empty; there is nothing to lock in to")
            .at_json("excitations")
            .with_hint("add one entry per coil drive: {\"name\", \"start\", \"stop\", \"frequency\", \"amplitude\", \"phase\"}"));
    }
    let excitations = ex_list
        .iter()
        .enumerate()
        .map(|(i, v)| sidecar_drive(v, &format!("excitations[{i}]"), path))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Sidecar {
        sampling_frequency: fs,
        channels,
        excitations,
    })
}

/// The value of `key` in the object `o` (at the JSON path `at`, empty for the top level), or an
/// error naming the missing key.
fn json_key(
    o: &serde_json::Map<String, Value>,
    key: &str,
    at: &str,
    path: &Path,
) -> Result<Value, FileError> {
    o.get(key).cloned().ok_or_else(|| {
        let place = if at.is_empty() {
            key.to_string()
        } else {
            format!("{at}.{key}")
        };
        FileError::new(path, format!("the key `{key}` is missing"))
            .at_json(place)
            .with_hint("see FORMATS.md, \"Raw recordings\", for the keys a sidecar needs")
    })
}

/// A finite number (at the JSON path `at`), or an error saying what was found instead.
fn json_number(v: &Value, at: &str, path: &Path) -> Result<f64, FileError> {
    match v {
        Value::Number(n) => n.as_f64().filter(|x| x.is_finite()).ok_or_else(|| {
            FileError::new(path, format!("the number {n} is out of range")).at_json(at)
        }),
        Value::String(s) => Err(FileError::new(
            path,
            format!("found the string \"{s}\"; expected a number"),
        )
        .at_json(at)
        .with_hint("remove the quotes")),
        other => Err(
            FileError::new(path, format!("found {}; expected a number", kind_of(other)))
                .at_json(at),
        ),
    }
}

/// The sidecar's `channels`: a list of names ([`check_names`]).
fn sidecar_channels(
    obj: &serde_json::Map<String, Value>,
    path: &Path,
) -> Result<Vec<String>, FileError> {
    let ch_v = json_key(obj, "channels", "", path)?;
    let ch_list = ch_v.as_array().ok_or_else(|| {
        FileError::new(
            path,
            format!("found {}; expected a list of channel names", kind_of(&ch_v)),
        )
        .at_json("channels")
    })?;
    let mut channels = Vec::with_capacity(ch_list.len());
    for (i, v) in ch_list.iter().enumerate() {
        match v {
            Value::String(s) => channels.push(s.clone()),
            other => {
                return Err(FileError::new(
                    path,
                    format!(
                        "found {}; expected a channel name (a string)",
                        kind_of(other)
                    ),
                )
                .at_json(format!("channels[{i}]")))
            }
        }
    }
    check_names(
        &channels.iter().map(String::as_str).collect::<Vec<_>>(),
        "channels",
        "channel",
        path,
    )?;
    Ok(channels)
}

/// One excitation of the sidecar (at the JSON path `at`): an object with its name and the
/// numbers `start`, `stop`, `frequency`, `amplitude` and `phase`.
fn sidecar_drive(v: &Value, at: &str, path: &Path) -> Result<Drive, FileError> {
    let o = v.as_object().ok_or_else(|| {
        FileError::new(
            path,
            format!(
                "found {}; expected an object {{\"name\": ..., ...}}",
                kind_of(v)
            ),
        )
        .at_json(at)
    })?;
    let name = match json_key(o, "name", at, path)? {
        Value::String(s) => s,
        other => {
            return Err(FileError::new(
                path,
                format!(
                    "found {}; expected the excitation's name (a string)",
                    kind_of(&other)
                ),
            )
            .at_json(format!("{at}.name")))
        }
    };
    let num = |key: &str| -> Result<f64, FileError> {
        json_number(&json_key(o, key, at, path)?, &format!("{at}.{key}"), path)
    };
    Ok(Drive {
        name,
        start: num("start")?,
        stop: num("stop")?,
        frequency: num("frequency")?,
        amplitude: num("amplitude")?,
        phase: num("phase")?,
    })
}

/// Names must be unique, non-empty, free of tabs and line breaks, without surrounding spaces, and not
/// start with `#`: they become table cells (channels) or column headers (excitations) of `responses.tsv`.
fn check_names(names: &[&str], list: &str, what: &str, path: &Path) -> Result<(), FileError> {
    let mut seen = std::collections::HashMap::new();
    for (i, &n) in names.iter().enumerate() {
        let at = if list == "channels" {
            format!("channels[{i}]")
        } else {
            format!("excitations[{i}].name")
        };
        let bad = if n.trim().is_empty() {
            Some(format!("the {what} name is empty"))
        } else if n.contains(['\t', '\n', '\r']) {
            Some(format!(
                "the {what} name {n:?} contains a tab or line break"
            ))
        } else if n.trim() != n {
            Some(format!(
                "the {what} name {n:?} has leading or trailing spaces"
            ))
        } else if n.starts_with('#') {
            Some(format!("the {what} name `{n}` starts with `#`, which would make it a comment in responses.tsv"))
        } else if list == "excitations" && n == "channel" {
            Some("the excitation name `channel` would clash with the `channel` column of responses.tsv".into())
        } else {
            None
        };
        if let Some(m) = bad {
            return Err(FileError::new(path, m)
                .at_json(at)
                .with_hint(format!("give every {what} a plain, unique name")));
        }
        if let Some(j) = seen.insert(n, i) {
            return Err(FileError::new(
                path,
                format!("the {what} name `{n}` appears twice (also at index {j})"),
            )
            .at_json(at)
            .with_hint(format!("{what} names must be unique")));
        }
    }
    Ok(())
}

fn check_drives(drives: &[Drive], fs: f64, n: usize, path: &Path) -> Result<(), FileError> {
    check_names(
        &drives.iter().map(|d| d.name.as_str()).collect::<Vec<_>>(),
        "excitations",
        "excitation",
        path,
    )?;
    let duration = n as f64 / fs;
    let nyquist = fs / 2.0;
    for (i, d) in drives.iter().enumerate() {
        let at = |k: &str| format!("excitations[{i}].{k}");
        let e = |k: &str, m: String, h: &str| {
            Err(
                FileError::new(path, format!("excitation `{}`: {m}", d.name))
                    .at_json(at(k))
                    .with_hint(h),
            )
        };
        for (k, x) in [
            ("start", d.start),
            ("stop", d.stop),
            ("frequency", d.frequency),
            ("amplitude", d.amplitude),
            ("phase", d.phase),
        ] {
            if !x.is_finite() {
                return e(
                    k,
                    format!("`{k}` is {x}; expected a finite number"),
                    "give a finite number",
                );
            }
        }
        if d.start < 0.0 {
            return e(
                "start",
                format!("starts at {} s, before the first sample", d.start),
                "times are in seconds from the first sample; start must be ≥ 0",
            );
        }
        if d.stop <= d.start {
            return e(
                "stop",
                format!(
                    "stops at {} s, not after its start at {} s",
                    d.stop, d.start
                ),
                "check start and stop (s); stop must be later than start",
            );
        }
        if d.stop * fs > n as f64 + 1e-6 {
            return e(
                "stop",
                format!("stops at {} s, after the end of the recording at {duration} s ({n} samples at {fs} Hz)", d.stop),
                "check stop and sampling_frequency, and that the array is the whole recording",
            );
        }
        if window_of(d, fs, n).is_empty() {
            return e(
                "stop",
                format!(
                    "its window {}..{} s holds no sample at {fs} Hz",
                    d.start, d.stop
                ),
                "lengthen the window",
            );
        }
        if d.frequency <= 0.0 {
            return e(
                "frequency",
                format!("the frequency is {} Hz; expected > 0", d.frequency),
                "give the drive frequency in Hz",
            );
        }
        if d.frequency >= nyquist {
            return e(
                "frequency",
                format!("the frequency {} Hz is at or above the Nyquist frequency {nyquist} Hz (sampling at {fs} Hz)", d.frequency),
                "check frequency and sampling_frequency (both Hz); drive below half the sampling rate",
            );
        }
        if d.amplitude == 0.0 {
            return e(
                "amplitude",
                "the amplitude is 0 A; the response is divided by it".into(),
                "give the peak drive current in A",
            );
        }
    }
    Ok(())
}
