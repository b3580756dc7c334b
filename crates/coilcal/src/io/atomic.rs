//! Atomic file writes: a temporary file in the destination folder, flushed and fsynced, then renamed over
//! the destination, so readers see either the old file or the complete new one, never a partial file.

use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use super::FileError;

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// Writes `path` atomically with the bytes `f` produces: into a temporary file in the same folder,
/// flushed and fsynced, then renamed over `path`. If `f` or any step fails, the temporary file is removed
/// and `path` is left as it was.
pub fn write_atomic(
    path: &Path,
    f: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> Result<(), FileError> {
    let file_name = match path.file_name() {
        Some(n) => n.to_string_lossy().into_owned(),
        None => {
            return Err(FileError::new(
                path,
                "cannot write: the path names a folder, not a file",
            ))
        }
    };
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if !dir.is_dir() {
        return Err(FileError::new(
            path,
            format!(
                "cannot write: the folder `{}` does not exist",
                dir.display()
            ),
        )
        .with_hint("create the folder first, or choose another output path"));
    }

    // Find a fresh temporary name (create_new never clobbers anything).
    let mut attempt = 0;
    let (tmp_path, file) = loop {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let tmp = dir.join(format!(".{file_name}.tmp-{}-{n}", std::process::id()));
        match OpenOptions::new().write(true).create_new(true).open(&tmp) {
            Ok(file) => break (tmp, file),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists && attempt < 100 => attempt += 1,
            Err(e) => return Err(FileError::from_io(path, "write", &e)),
        }
    };

    let result = (|| -> io::Result<()> {
        let mut w = BufWriter::new(file);
        f(&mut w)?;
        w.flush()?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        drop(file);
        fs::rename(&tmp_path, path)?;
        Ok(())
    })();

    match result {
        Ok(()) => {
            // Make the rename itself durable; not all platforms allow opening a folder, so best effort.
            if let Ok(d) = File::open(&dir) {
                let _ = d.sync_all();
            }
            Ok(())
        }
        Err(e) => {
            let _ = fs::remove_file(&tmp_path);
            Err(FileError::from_io(path, "write", &e))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entries(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn writes_and_replaces() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.tsv");
        write_atomic(&p, |w| w.write_all(b"one")).unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"one");
        write_atomic(&p, |w| w.write_all(b"two")).unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"two");
        assert_eq!(entries(dir.path()), vec!["out.tsv".to_string()]);
    }

    #[test]
    fn failure_leaves_old_file_and_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.tsv");
        fs::write(&p, b"old").unwrap();
        let err = write_atomic(&p, |w| {
            w.write_all(b"partial")?;
            Err(io::Error::other("disk on fire"))
        })
        .unwrap_err();
        assert!(err.message.contains("disk on fire"), "{err}");
        assert_eq!(fs::read(&p).unwrap(), b"old");
        assert_eq!(entries(dir.path()), vec!["out.tsv".to_string()]);
    }

    #[test]
    fn missing_folder_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("nope").join("out.tsv");
        let err = write_atomic(&p, |w| w.write_all(b"x")).unwrap_err();
        assert!(err.message.contains("does not exist"), "{err}");
        assert!(err.message.contains("nope"), "{err}");
        assert_eq!(err.path, p);
    }
}
