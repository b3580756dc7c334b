//! How coilcal writes files: never a partial file, never a damaged one, all of a command's outputs or none.
//!
//! An [`Outputs`] is a transaction over the files one command writes. Each output is *staged* first:
//! written to a temporary file `.NAME.tmp-PID-N` in the destination's folder and flushed. Only when
//! every output is staged does [`Outputs::commit`] fsync the temporaries (all at once, one thread each,
//! so that the file system commits them together rather than one after another) and then rename them
//! over their destinations;
//! dropping an uncommitted `Outputs` (an error, a panic) removes its temporaries and leaves every
//! destination as it was. [`write_atomic`] is the one-file case.
//!
//! Destinations that are not regular files are respected:
//!
//! - A symbolic link is kept: its final target is replaced (the temporary lives in the target's folder).
//! - A FIFO or a character device (`/dev/null`, `/dev/full`, a terminal) is never renamed over: the staged
//!   bytes are written through to it at commit, before any regular file is replaced, so that a failing
//!   device (`/dev/full`: "no space left on device") leaves the other outputs untouched.
//! - A folder is refused.
//!
//! Live temporaries are registered process-wide; [`remove_temporaries`] (called by the command-line
//! tool's SIGINT/SIGTERM handler) deletes them and blocks any new one, so an interrupted run leaves no
//! `.tmp-` file behind. Commit renames under the same lock, so a signal either precedes the renames (and
//! nothing is replaced) or waits until they are all done.
//!
//! [`same_file`] compares files by identity (device and inode, through symbolic and hard links), so that
//! commands can refuse an output that is one of their inputs however it is spelled.

use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};

use super::FileError;

/// The temporaries alive in this process, and whether new ones are still allowed.
struct Live {
    paths: Vec<PathBuf>,
    closed: bool,
    counter: u64,
}

static LIVE: Mutex<Live> = Mutex::new(Live {
    paths: Vec::new(),
    closed: false,
    counter: 0,
});

fn live() -> MutexGuard<'static, Live> {
    LIVE.lock().unwrap_or_else(|e| e.into_inner())
}

/// Stops this process's writing for good: removes every temporary file that an unfinished
/// [`Outputs`] (or [`write_atomic`]) has staged, and makes every later staging or commit fail, so
/// that no destination is replaced after it. Returns how many temporaries were removed.
///
/// This is the one piece of process-wide state the library keeps, and this function its only
/// public handle: it is for a program's SIGINT/SIGTERM handler, which calls it and then exits (the
/// library itself never installs a handler, nor exits). A commit holds the same lock while it
/// renames, so the handler either comes before the renames (nothing is replaced) or waits until
/// they are all done. It cannot be undone: call it only when the process is about to end.
///
/// # Examples
/// A signal handler's call, here made directly while an [`Outputs`] is staged:
/// ```
/// use coilcal::io::{remove_temporaries, Outputs};
/// use std::io::Write;
///
/// let dir = tempfile::tempdir()?;
/// let mut tx = Outputs::new();
/// tx.stage(&dir.path().join("a.tsv"), |w| w.write_all(b"a"))?;
/// assert_eq!(remove_temporaries(), 1); // the staged temporary is gone
/// assert_eq!(std::fs::read_dir(dir.path())?.count(), 0);
/// assert!(tx.commit().is_err()); // and nothing is written after it
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn remove_temporaries() -> usize {
    let mut l = live();
    l.closed = true;
    let n = l.paths.len();
    for p in l.paths.drain(..) {
        let _ = fs::remove_file(p);
    }
    n
}

/// The paths of this process's live temporary files.
#[cfg(test)]
fn live_temporaries() -> Vec<PathBuf> {
    live().paths.clone()
}

/// Creates a fresh temporary `.NAME.tmp-PID-N` in `dir` and registers it, in one step under the lock.
fn create_temporary(dir: &Path, name: &str) -> io::Result<(PathBuf, File)> {
    let mut l = live();
    if l.closed {
        return Err(io::Error::new(
            io::ErrorKind::Interrupted,
            "interrupted: the program is stopping",
        ));
    }
    for _ in 0..100 {
        let n = l.counter;
        l.counter += 1;
        let tmp = dir.join(format!(".{name}.tmp-{}-{n}", std::process::id()));
        match OpenOptions::new().write(true).create_new(true).open(&tmp) {
            Ok(file) => {
                l.paths.push(tmp.clone());
                return Ok((tmp, file));
            }
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
    Err(io::Error::other("cannot find a free temporary file name"))
}

/// Removes the temporary `tmp` and forgets it.
fn discard_temporary(tmp: &Path) {
    let mut l = live();
    if let Some(i) = l.paths.iter().position(|p| p == tmp) {
        l.paths.swap_remove(i);
        let _ = fs::remove_file(tmp);
    }
}

/// Where the bytes for an output path really go.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Destination {
    /// A regular file (existing or not), after following any symbolic links: replaced by rename.
    Regular(PathBuf),
    /// A FIFO, character or block device, socket: written through.
    Special(PathBuf),
}

impl Destination {
    fn path(&self) -> &Path {
        match self {
            Destination::Regular(p) | Destination::Special(p) => p,
        }
    }
}

/// Follows the symbolic links of `path` to its final target (which may not exist yet) and classifies it.
fn resolve(path: &Path) -> Result<Destination, FileError> {
    let mut p = path.to_path_buf();
    for _ in 0..40 {
        if p.file_name().is_none() {
            return Err(FileError::new(
                path,
                "cannot write: the path names a folder, not a file",
            ));
        }
        match fs::symlink_metadata(&p) {
            Ok(m) if m.file_type().is_symlink() => {
                // What the link reaches, as the kernel resolves it (this also handles links such as
                // /dev/stdout -> /proc/self/fd/1 -> `pipe:[N]`, whose text is not a path).
                match fs::metadata(&p) {
                    Ok(t) if t.is_file() => {
                        let target = fs::canonicalize(&p)
                            .map_err(|e| FileError::from_io(path, "write", &e))?;
                        return Ok(Destination::Regular(target));
                    }
                    Ok(t) if !t.is_dir() => return Ok(Destination::Special(p)),
                    // A folder is refused below; a dangling link is followed by hand.
                    _ => {}
                }
                let target =
                    fs::read_link(&p).map_err(|e| FileError::from_io(path, "write", &e))?;
                p = match p.parent() {
                    Some(dir) if target.is_relative() => dir.join(target),
                    _ => target,
                };
            }
            Ok(m) if m.is_dir() => {
                return Err(FileError::new(
                    path,
                    "cannot write: the path names a folder, not a file",
                )
                .with_hint("give a file name inside the folder"))
            }
            Ok(m) if m.is_file() => return Ok(Destination::Regular(p)),
            Ok(_) => return Ok(Destination::Special(p)),
            Err(e) if e.kind() == io::ErrorKind::NotFound => {
                let dir = folder_of(&p);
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
                return Ok(Destination::Regular(p));
            }
            Err(e) => return Err(FileError::from_io(path, "write", &e)),
        }
    }
    Err(FileError::new(
        path,
        "cannot write: too many levels of symbolic links",
    ))
}

fn folder_of(p: &Path) -> PathBuf {
    match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// The identity of a file, for telling whether two paths name the same file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FileId {
    /// An existing file: its device and inode (through symbolic and hard links).
    Inode {
        /// Device number.
        dev: u64,
        /// Inode number.
        ino: u64,
    },
    /// A file that does not exist (yet): its absolute path, links followed, folder canonicalized.
    Path(PathBuf),
}

/// The identity of `path` (see [`FileId`]); `None` if it cannot be worked out (e.g. its folder is missing).
pub fn file_id(path: &Path) -> Option<FileId> {
    if let Ok(m) = fs::metadata(path) {
        #[cfg(unix)]
        {
            use std::os::unix::fs::MetadataExt;
            return Some(FileId::Inode {
                dev: m.dev(),
                ino: m.ino(),
            });
        }
        #[cfg(not(unix))]
        {
            let _ = m;
            return fs::canonicalize(path).ok().map(FileId::Path);
        }
    }
    let target = match resolve(path) {
        Ok(d) => d.path().to_path_buf(),
        Err(_) => path.to_path_buf(),
    };
    let abs = std::path::absolute(&target).ok()?;
    let folder = folder_of(&abs).canonicalize().ok()?;
    Some(FileId::Path(folder.join(abs.file_name()?)))
}

/// Whether `a` and `b` name the same file: same device and inode, or (for files not yet written) the same
/// normalized path. `x`, `./x`, `dir/../x`, a symbolic link to `x` and a hard link of `x` are all `x`.
pub fn same_file(a: &Path, b: &Path) -> bool {
    a == b || matches!((file_id(a), file_id(b)), (Some(x), Some(y)) if x == y)
}

/// One staged output.
#[derive(Debug)]
enum Staged {
    /// A temporary beside a regular destination (flushed, kept open until it is fsynced), fsynced
    /// and renamed over it at commit.
    File {
        tmp: PathBuf,
        dest: PathBuf,
        file: Option<File>,
    },
    /// Bytes for a FIFO or device, written through at commit.
    Stream { bytes: Vec<u8>, dest: PathBuf },
    /// A stale file to remove at commit (e.g. an old sidecar that would be read as the new one's).
    Remove { dest: PathBuf },
}

/// A transaction over the files a command writes: [`stage`](Outputs::stage) each, then
/// [`commit`](Outputs::commit) them all; dropped without commit, it removes its temporaries and leaves
/// every destination as it was. See the module documentation.
#[derive(Debug, Default)]
pub struct Outputs {
    /// Staged outputs, each with the path as the caller gave it (for messages).
    staged: Vec<(PathBuf, Destination, Staged)>,
    /// Folders this transaction created, outermost first: removed again (if empty) on roll-back.
    created: Vec<PathBuf>,
    /// Outputs opened ([`Outputs::open`]) and not yet closed.
    opened: Vec<(PathBuf, Destination)>,
}

/// An output being written piece by piece ([`Outputs::open`]): into its staged temporary (for a
/// FIFO or device, into memory until the commit writes it through). Dropped without
/// [`Outputs::close`], its temporary is removed.
#[derive(Debug)]
pub struct Staging {
    path: PathBuf,
    dest: Destination,
    sink: Sink,
}

#[derive(Debug)]
enum Sink {
    File {
        tmp: PathBuf,
        w: BufWriter<File>,
    },
    Memory(Vec<u8>),
    /// Closed: its temporary belongs to the transaction.
    Done,
}

impl Write for Staging {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        match &mut self.sink {
            Sink::File { w, .. } => w.write(buf),
            Sink::Memory(v) => v.write(buf),
            Sink::Done => Err(io::Error::other("the output is closed")),
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        match &mut self.sink {
            Sink::File { w, .. } => w.flush(),
            _ => Ok(()),
        }
    }
}

impl Staging {
    /// The output path, as given.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if let Sink::File { tmp, .. } = &self.sink {
            discard_temporary(tmp);
        }
    }
}

impl Outputs {
    /// An empty transaction.
    pub fn new() -> Self {
        Outputs::default()
    }

    /// Runs `f` on a new transaction and commits it if `f` succeeds (else writes nothing).
    pub fn atomically<T>(
        f: impl FnOnce(&mut Outputs) -> Result<T, FileError>,
    ) -> Result<T, FileError> {
        let mut tx = Outputs::new();
        let value = f(&mut tx)?;
        tx.commit()?;
        Ok(value)
    }

    /// The output paths staged so far, as given.
    pub fn paths(&self) -> impl Iterator<Item = &Path> {
        self.staged.iter().map(|(p, _, _)| p.as_path())
    }

    /// Creates the folder `dir` and any missing parents now, so outputs can be staged in it; a roll-back
    /// removes the folders it created again (those left empty).
    pub fn create_folder(&mut self, dir: &Path) -> Result<(), FileError> {
        let mut missing = Vec::new();
        let mut d = dir;
        while !d.as_os_str().is_empty() && !d.exists() {
            missing.push(d.to_path_buf());
            match d.parent() {
                Some(p) => d = p,
                None => break,
            }
        }
        fs::create_dir_all(dir).map_err(|e| FileError::from_io(dir, "create the folder", &e))?;
        self.created.extend(missing.into_iter().rev());
        if !dir.is_dir() {
            return Err(FileError::new(
                dir,
                "cannot write into it: it is a file, not a folder",
            ));
        }
        Ok(())
    }

    /// Refuses a destination already in the transaction (two outputs of one command naming one file).
    fn check_new(&self, path: &Path, dest: &Destination) -> Result<(), FileError> {
        if let Some(other) = self
            .staged
            .iter()
            .map(|(p, d, _)| (p, d))
            .chain(self.opened.iter().map(|(p, d)| (p, d)))
            .find(|(p, d)| *d == dest || same_file(p, path))
            .map(|(p, _)| p)
        {
            return Err(FileError::new(
                path,
                format!(
                    "cannot write: this is the same file as the output `{}` of the same command",
                    other.display()
                ),
            )
            .with_hint("give the outputs different names"));
        }
        Ok(())
    }

    /// Stages `path` with the bytes `f` writes. Nothing is visible at `path` until [`commit`](Self::commit).
    pub fn stage(
        &mut self,
        path: &Path,
        f: impl FnOnce(&mut dyn Write) -> io::Result<()>,
    ) -> Result<(), FileError> {
        let mut staging = self.open(path)?;
        if let Err(e) = f(&mut staging) {
            self.opened.retain(|(p, _)| p != path);
            return Err(FileError::from_io(path, "write", &e));
        }
        self.close(staging)
    }

    /// Opens `path` to be written piece by piece (a long output that should not be held in memory):
    /// the bytes go to its staged temporary as they are written, and [`close`](Self::close) makes
    /// it part of the transaction. Nothing is visible at `path` until [`commit`](Self::commit).
    pub fn open(&mut self, path: &Path) -> Result<Staging, FileError> {
        let dest = resolve(path)?;
        self.check_new(path, &dest)?;
        let sink = match &dest {
            Destination::Special(_) => Sink::Memory(Vec::new()),
            Destination::Regular(p) => {
                let name = p
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default();
                let (tmp, file) = create_temporary(&folder_of(p), &name)
                    .map_err(|e| FileError::from_io(path, "write", &e))?;
                // A replaced file keeps its permissions.
                if let Ok(m) = fs::metadata(p) {
                    let _ = fs::set_permissions(&tmp, m.permissions());
                }
                Sink::File {
                    tmp,
                    w: BufWriter::new(file),
                }
            }
        };
        self.opened.push((path.to_path_buf(), dest.clone()));
        Ok(Staging {
            path: path.to_path_buf(),
            dest,
            sink,
        })
    }

    /// Finishes an output [`open`](Self::open)ed in this transaction: flushed, it is staged (and
    /// fsynced at [`commit`](Self::commit)); on an error its temporary is removed.
    pub fn close(&mut self, mut staging: Staging) -> Result<(), FileError> {
        let path = staging.path.clone();
        self.opened.retain(|(p, _)| *p != path);
        let staged = match std::mem::replace(&mut staging.sink, Sink::Done) {
            Sink::Memory(bytes) => Staged::Stream {
                bytes,
                dest: staging.dest.path().to_path_buf(),
            },
            Sink::File { tmp, w } => match w.into_inner() {
                Ok(file) => Staged::File {
                    tmp,
                    dest: staging.dest.path().to_path_buf(),
                    file: Some(file),
                },
                Err(e) => {
                    discard_temporary(&tmp);
                    return Err(FileError::from_io(&path, "write", e.error()));
                }
            },
            Sink::Done => return Err(FileError::new(&path, "cannot write: already closed")),
        };
        self.staged.push((path, staging.dest.clone(), staged));
        Ok(())
    }

    /// Stages the removal of `path` if it is a regular file (a stale companion file); nothing if it does
    /// not exist.
    pub fn stage_removal(&mut self, path: &Path) -> Result<(), FileError> {
        match fs::symlink_metadata(path) {
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(FileError::from_io(path, "remove", &e)),
            Ok(m) if m.is_file() => {
                let dest = Destination::Regular(path.to_path_buf());
                self.check_new(path, &dest)?;
                self.staged.push((
                    path.to_path_buf(),
                    dest,
                    Staged::Remove {
                        dest: path.to_path_buf(),
                    },
                ));
                Ok(())
            }
            Ok(_) => Ok(()),
        }
    }

    /// fsyncs and closes every staged temporary, each on a thread of its own when there are several
    /// (the file system then commits them together); the first failure as the error of its output.
    fn sync_staged(&mut self) -> Result<(), FileError> {
        let files: Vec<(PathBuf, File)> = self
            .staged
            .iter_mut()
            .filter_map(|(shown, _, s)| match s {
                Staged::File { file, .. } => file.take().map(|f| (shown.clone(), f)),
                _ => None,
            })
            .collect();
        let results: Vec<io::Result<()>> = match files.as_slice() {
            [] => Vec::new(),
            [(_, f)] => vec![f.sync_all()],
            _ => std::thread::scope(|s| {
                let handles: Vec<_> = files
                    .iter()
                    .map(|(_, f)| s.spawn(move || f.sync_all()))
                    .collect();
                handles
                    .into_iter()
                    .map(|h| {
                        h.join()
                            .unwrap_or_else(|_| Err(io::Error::other("fsync panicked")))
                    })
                    .collect()
            }),
        };
        for ((shown, _), r) in files.iter().zip(results) {
            if let Err(e) = r {
                return Err(FileError::from_io(shown, "write", &e));
            }
        }
        Ok(())
    }

    /// Makes every staged output visible: first fsyncs every temporary and writes through to FIFOs
    /// and devices (a failure there replaces nothing), then renames every temporary over its
    /// destination and removes stale files.
    pub fn commit(mut self) -> Result<(), FileError> {
        self.sync_staged()?;
        for (shown, _, s) in &self.staged {
            if let Staged::Stream { bytes, dest } = s {
                let result = OpenOptions::new()
                    .write(true)
                    .open(dest)
                    .and_then(|mut f| f.write_all(bytes).and_then(|()| f.flush()));
                if let Err(e) = result {
                    return Err(FileError::from_io(shown, "write", &e)
                        .with_hint("nothing else was written"));
                }
            }
        }
        let mut folders: Vec<PathBuf> = Vec::new();
        // Two commits into one folder rename one after the other, so that each leaves all its
        // outputs (not one run's track.tsv beside another's head.tsv).
        let _locks = FolderLocks::new(self.staged.iter().filter_map(|(_, _, s)| match s {
            Staged::File { dest, .. } => Some(folder_of(dest)),
            _ => None,
        }));
        {
            let mut l = live();
            if l.closed {
                return Err(FileError::new(
                    self.staged
                        .first()
                        .map_or_else(PathBuf::new, |(p, _, _)| p.clone()),
                    "not written: the program was interrupted",
                ));
            }
            let staged = std::mem::take(&mut self.staged);
            let mut failure = None;
            for (shown, _, s) in &staged {
                let result = match s {
                    Staged::File { tmp, dest, .. } if failure.is_none() => {
                        let r = fs::rename(tmp, dest);
                        if r.is_ok() {
                            l.paths.retain(|p| p != tmp);
                            folders.push(folder_of(dest));
                        }
                        r
                    }
                    Staged::Remove { dest } if failure.is_none() => match fs::remove_file(dest) {
                        Err(e) if e.kind() != io::ErrorKind::NotFound => Err(e),
                        _ => Ok(()),
                    },
                    _ => Ok(()),
                };
                if let Err(e) = result {
                    failure = Some(FileError::from_io(shown, "write", &e));
                }
            }
            // Whatever was not renamed (after a failure) is removed.
            for (_, _, s) in &staged {
                if let Staged::File { tmp, .. } = s {
                    if let Some(i) = l.paths.iter().position(|p| p == tmp) {
                        l.paths.swap_remove(i);
                        let _ = fs::remove_file(tmp);
                    }
                }
            }
            if let Some(e) = failure {
                return Err(e);
            }
        }
        self.created.clear();
        // Make the renames durable; not all platforms allow opening a folder, so best effort.
        folders.sort();
        folders.dedup();
        for d in folders {
            if let Ok(f) = File::open(&d) {
                let _ = f.sync_all();
            }
        }
        Ok(())
    }
}

/// Exclusive advisory locks (`flock`) on folders, taken in path order (so that two commits over the
/// same folders cannot deadlock) and released when dropped. Only where a commit renames more than one
/// file: a single rename is atomic by itself. Best effort: a folder that cannot be locked is renamed
/// into unlocked.
struct FolderLocks(#[allow(dead_code)] Vec<File>);

impl FolderLocks {
    fn new(folders: impl Iterator<Item = PathBuf>) -> Self {
        let mut folders: Vec<PathBuf> = folders.collect();
        if folders.len() < 2 {
            return FolderLocks(Vec::new());
        }
        folders.sort();
        folders.dedup();
        FolderLocks(folders.iter().filter_map(|d| lock_folder(d)).collect())
    }
}

#[cfg(unix)]
fn lock_folder(dir: &Path) -> Option<File> {
    use std::os::unix::io::AsRawFd;
    let f = File::open(dir).ok()?;
    // SAFETY: flock on a descriptor this function owns; the lock ends when the file is closed.
    let r = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX) };
    (r == 0).then_some(f)
}

#[cfg(not(unix))]
fn lock_folder(_dir: &Path) -> Option<File> {
    None
}

impl Drop for Outputs {
    fn drop(&mut self) {
        for (_, _, s) in &self.staged {
            if let Staged::File { tmp, .. } = s {
                discard_temporary(tmp);
            }
        }
        for d in self.created.iter().rev() {
            let _ = fs::remove_dir(d);
        }
    }
}

/// Writes `path` atomically with the bytes `f` produces: a one-output [`Outputs`] transaction. If `f` or
/// any step fails, `path` is left as it was and no temporary remains.
pub fn write_atomic(
    path: &Path,
    f: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> Result<(), FileError> {
    Outputs::atomically(|tx| tx.stage(path, f))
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

    #[test]
    fn transaction_commits_all_outputs_together() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a.tsv"), dir.path().join("b.tsv"));
        fs::write(&a, b"old a").unwrap();
        let mut tx = Outputs::new();
        tx.stage(&a, |w| w.write_all(b"new a")).unwrap();
        tx.stage(&b, |w| w.write_all(b"new b")).unwrap();
        // Staged, not yet visible.
        assert_eq!(fs::read(&a).unwrap(), b"old a");
        assert!(!b.exists());
        tx.commit().unwrap();
        assert_eq!(fs::read(&a).unwrap(), b"new a");
        assert_eq!(fs::read(&b).unwrap(), b"new b");
        assert_eq!(entries(dir.path()), vec!["a.tsv", "b.tsv"]);
    }

    #[test]
    fn dropped_transaction_rolls_back_every_output() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a.tsv"), dir.path().join("b.tsv"));
        fs::write(&a, b"old a").unwrap();
        let result = Outputs::atomically(|tx| {
            tx.stage(&a, |w| w.write_all(b"new a"))?;
            tx.stage(&b, |_| Err(io::Error::other("full disk")))
        });
        assert!(result.is_err());
        assert_eq!(fs::read(&a).unwrap(), b"old a");
        assert_eq!(entries(dir.path()), vec!["a.tsv"]);
        // A second output in a missing folder also rolls back the first.
        let missing = dir.path().join("nope").join("c.tsv");
        let result = Outputs::atomically(|tx| {
            tx.stage(&a, |w| w.write_all(b"new a"))?;
            tx.stage(&missing, |w| w.write_all(b"c"))
        });
        assert!(result.is_err());
        assert_eq!(fs::read(&a).unwrap(), b"old a");
        assert_eq!(entries(dir.path()), vec!["a.tsv"]);
    }

    #[test]
    fn same_file_twice_in_one_transaction_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.tsv");
        let dotted = dir.path().join(".").join("a.tsv");
        let mut tx = Outputs::new();
        tx.stage(&a, |w| w.write_all(b"1")).unwrap();
        let err = tx.stage(&dotted, |w| w.write_all(b"2")).unwrap_err();
        assert!(err.message.contains("same file"), "{err}");
        drop(tx);
        assert_eq!(entries(dir.path()), Vec::<String>::new());
    }

    #[cfg(unix)]
    #[test]
    fn symlink_output_keeps_the_link_and_replaces_its_target() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("real");
        fs::create_dir(&sub).unwrap();
        let target = sub.join("data.tsv");
        fs::write(&target, b"old").unwrap();
        let link = dir.path().join("link.tsv");
        std::os::unix::fs::symlink("real/data.tsv", &link).unwrap();
        write_atomic(&link, |w| w.write_all(b"new")).unwrap();
        assert!(fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink());
        assert_eq!(fs::read(&target).unwrap(), b"new");
        assert_eq!(entries(&sub), vec!["data.tsv"]);
        assert_eq!(entries(dir.path()), vec!["link.tsv", "real"]);
        // A dangling link: the target is created where the link points.
        let dangling = dir.path().join("dangling.tsv");
        std::os::unix::fs::symlink("real/new.tsv", &dangling).unwrap();
        write_atomic(&dangling, |w| w.write_all(b"x")).unwrap();
        assert!(fs::symlink_metadata(&dangling)
            .unwrap()
            .file_type()
            .is_symlink());
        assert_eq!(fs::read(sub.join("new.tsv")).unwrap(), b"x");
    }

    #[cfg(unix)]
    #[test]
    fn full_device_reports_the_error_and_replaces_nothing() {
        let full = Path::new("/dev/full");
        if !full.exists() {
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.tsv");
        fs::write(&a, b"old").unwrap();
        let err = Outputs::atomically(|tx| {
            tx.stage(&a, |w| w.write_all(b"new"))?;
            tx.stage(full, |w| w.write_all(b"data"))
        })
        .unwrap_err();
        assert_eq!(err.path, full);
        assert!(err.message.contains("cannot write"), "{err}");
        assert_eq!(fs::read(&a).unwrap(), b"old");
        assert_eq!(entries(dir.path()), vec!["a.tsv"]);
        use std::os::unix::fs::FileTypeExt;
        assert!(fs::metadata(full).unwrap().file_type().is_char_device());
    }

    #[cfg(unix)]
    #[test]
    fn fifo_output_is_written_through_not_replaced() {
        use std::os::unix::fs::FileTypeExt;
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("pipe");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        if !made.is_ok_and(|s| s.success()) {
            return;
        }
        let reader = {
            let fifo = fifo.clone();
            std::thread::spawn(move || fs::read(fifo).unwrap())
        };
        write_atomic(&fifo, |w| w.write_all(b"through the pipe")).unwrap();
        assert_eq!(reader.join().unwrap(), b"through the pipe");
        assert!(fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo());
        assert_eq!(entries(dir.path()), vec!["pipe"]);
    }

    #[test]
    fn folder_output_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let err = write_atomic(dir.path(), |w| w.write_all(b"x")).unwrap_err();
        assert!(err.message.contains("folder"), "{err}");
    }

    #[cfg(unix)]
    #[test]
    fn same_file_sees_through_links_and_spellings() {
        let dir = tempfile::tempdir().unwrap();
        let x = dir.path().join("x.tsv");
        fs::write(&x, b"x").unwrap();
        let sym = dir.path().join("sym.tsv");
        std::os::unix::fs::symlink(&x, &sym).unwrap();
        let hard = dir.path().join("hard.tsv");
        fs::hard_link(&x, &hard).unwrap();
        let dotted = dir.path().join(".").join("x.tsv");
        assert!(same_file(&x, &sym));
        assert!(same_file(&x, &hard));
        assert!(same_file(&x, &dotted));
        let other = dir.path().join("other.tsv");
        fs::write(&other, b"x").unwrap();
        assert!(!same_file(&x, &other));
        // Not yet existing: by normalized path, links followed.
        let new = dir.path().join("new.tsv");
        let via = dir.path().join("sub").join("..").join("new.tsv");
        fs::create_dir(dir.path().join("sub")).unwrap();
        assert!(same_file(&new, &via));
        let dangling = dir.path().join("dangling.tsv");
        std::os::unix::fs::symlink("new.tsv", &dangling).unwrap();
        assert!(same_file(&new, &dangling));
        assert!(!same_file(&new, &x));
    }

    #[test]
    fn created_folders_are_removed_on_roll_back() {
        let dir = tempfile::tempdir().unwrap();
        let deep = dir.path().join("a").join("b");
        let result = Outputs::atomically(|tx| {
            tx.create_folder(&deep)?;
            tx.stage(&deep.join("x.tsv"), |_| Err(io::Error::other("fails")))
        });
        assert!(result.is_err());
        assert_eq!(entries(dir.path()), Vec::<String>::new());
        Outputs::atomically(|tx| {
            tx.create_folder(&deep)?;
            tx.stage(&deep.join("x.tsv"), |w| w.write_all(b"x"))
        })
        .unwrap();
        assert_eq!(fs::read(deep.join("x.tsv")).unwrap(), b"x");
    }

    #[test]
    fn stale_file_removal_is_part_of_the_commit() {
        let dir = tempfile::tempdir().unwrap();
        let (a, stale) = (dir.path().join("a.tsv"), dir.path().join("a_sd.tsv"));
        fs::write(&stale, b"old sd").unwrap();
        let result = Outputs::atomically(|tx| {
            tx.stage_removal(&stale)?;
            tx.stage(&a, |_| Err(io::Error::other("fails")))
        });
        assert!(result.is_err());
        assert!(stale.exists(), "a failed transaction removes nothing");
        Outputs::atomically(|tx| {
            tx.stage_removal(&stale)?;
            tx.stage(&a, |w| w.write_all(b"a"))
        })
        .unwrap();
        assert!(!stale.exists());
        assert_eq!(entries(dir.path()), vec!["a.tsv"]);
    }

    #[test]
    fn temporaries_are_registered_while_staged() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.tsv");
        let mut tx = Outputs::new();
        tx.stage(&a, |w| w.write_all(b"a")).unwrap();
        let live = live_temporaries();
        let mine: Vec<&PathBuf> = live.iter().filter(|p| p.starts_with(dir.path())).collect();
        assert_eq!(mine.len(), 1);
        assert!(mine[0].exists());
        let tmp = mine[0].clone();
        drop(tx);
        assert!(!tmp.exists());
        assert!(!live_temporaries().contains(&tmp));
    }
}
