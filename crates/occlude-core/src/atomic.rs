//! Atomic file replacement, shared by map saves (`occlude-engine`) and mesh exports.
//!
//! [`write_atomic`] writes into a temp file with a name unique to this save
//! (`<file>.<pid>-<n>.tmp`, created exclusively), fsyncs it, renames it over the target
//! and fsyncs the folder: a reader sees the previous file or the new one, never a mix,
//! and a crash at any point leaves the previous file intact.
//!
//! One writer per target at a time: a save takes an advisory lock on `<file>.lock`
//! (`flock`; the kernel drops it when the process dies, so a crash never leaves a stale
//! lock) and a second writer, thread or process, gets [`std::io::ErrorKind::WouldBlock`]
//! with a message naming the file instead of racing the first. While it holds the lock a
//! save also removes temp files that killed saves left behind.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, ErrorKind};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

fn sibling(path: &Path, suffix: &str) -> std::io::Result<PathBuf> {
    let name = path.file_name().ok_or_else(|| {
        std::io::Error::new(ErrorKind::InvalidInput, format!("{} does not name a file", path.display()))
    })?;
    let mut s = name.to_owned();
    s.push(suffix);
    Ok(path.with_file_name(s))
}

/// True when `name` is `<target>.<digits>-<digits>.tmp`, a temp file of [`write_atomic`].
fn is_our_temp(name: &str, target: &str) -> bool {
    let Some(mid) = name.strip_prefix(target).and_then(|r| r.strip_prefix('.')).and_then(|r| r.strip_suffix(".tmp"))
    else {
        return false;
    };
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    mid.split_once('-').is_some_and(|(a, b)| digits(a) && digits(b))
}

/// The held lock on `<file>.lock`; removes the lock file and unlocks on drop.
struct WriteLock {
    file: File,
    path: PathBuf,
}

impl WriteLock {
    fn take(target: &Path) -> std::io::Result<WriteLock> {
        let path = sibling(target, ".lock")?;
        // A releasing writer unlinks the lock file; if we locked a file that is no longer
        // the one at `path`, someone else may lock the new one: try again.
        for _ in 0..100 {
            let file = OpenOptions::new().create(true).truncate(false).write(true).open(&path)?;
            match file.try_lock() {
                Ok(()) => {}
                Err(std::fs::TryLockError::WouldBlock) => {
                    return Err(std::io::Error::new(
                        ErrorKind::WouldBlock,
                        format!(
                            "another save to {} is in progress (lock {} is held); one writer per file at a time",
                            target.display(),
                            path.display()
                        ),
                    ))
                }
                Err(std::fs::TryLockError::Error(e)) => return Err(e),
            }
            if same_file(&file, &path) {
                return Ok(WriteLock { file, path });
            }
        }
        Err(std::io::Error::other(format!("could not lock {}: lock file keeps changing", path.display())))
    }
}

#[cfg(unix)]
fn same_file(file: &File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (file.metadata(), std::fs::metadata(path)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

#[cfg(not(unix))]
fn same_file(_: &File, _: &Path) -> bool {
    true
}

impl Drop for WriteLock {
    fn drop(&mut self) {
        // Unlink while still locked (see `take`); where identity cannot be checked the
        // lock file stays.
        if cfg!(unix) {
            let _ = std::fs::remove_file(&self.path);
        }
        let _ = self.file.unlock();
    }
}

/// Make a rename or file creation in `dir` durable.
fn sync_dir(path: &Path) {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    // Opening a folder fails on some platforms; the rename is still atomic there.
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Replace `path` atomically with what `write` produces (see the module docs). On any
/// error, including one returned by `write`, the previous file is untouched and the temp
/// file is removed.
pub fn write_atomic<F>(path: &Path, write: F) -> std::io::Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
{
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let lock = WriteLock::take(path)?;
    remove_stale_temps(path);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp = sibling(path, &format!(".{}-{n}.tmp", std::process::id()))?;
    let file = OpenOptions::new().write(true).create_new(true).open(&tmp)?;
    let result = (|| {
        let mut w = BufWriter::with_capacity(1 << 20, file);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        drop(file);
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result?;
    sync_dir(path);
    drop(lock);
    Ok(())
}

/// Remove temp files of earlier, killed saves to `path`. Only called with the lock held,
/// so no live save owns them.
fn remove_stale_temps(path: &Path) {
    let Some(target) = path.file_name().and_then(|n| n.to_str()) else { return };
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        if e.file_name().to_str().is_some_and(|n| is_our_temp(n, target)) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use std::io::Write;

    fn tempdir() -> PathBuf {
        static N: AtomicU64 = AtomicU64::new(0);
        let d = std::env::temp_dir().join(format!(
            "occlude-atomic-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> =
            std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        v.sort();
        v
    }

    #[test]
    fn failed_write_keeps_previous_file_and_leaves_nothing() {
        let dir = tempdir();
        let p = dir.join("a.bin");
        write_atomic(&p, |w| w.write_all(b"first")).unwrap();
        let err = write_atomic(&p, |w| {
            w.write_all(&[7u8; 3 << 20])?; // past the buffer: bytes reach the temp file
            Err(std::io::Error::other("disk full"))
        })
        .unwrap_err();
        assert!(err.to_string().contains("disk full"));
        assert_eq!(std::fs::read(&p).unwrap(), b"first");
        assert_eq!(names(&dir), ["a.bin"], "no temp or lock file left");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn second_writer_gets_a_clear_error_while_the_first_holds_the_lock() {
        let dir = tempdir();
        let p = dir.join("m.occl");
        let (started, go) = (std::sync::mpsc::channel(), std::sync::mpsc::channel::<()>());
        let (tx_started, rx_started) = started;
        let (tx_go, rx_go) = go;
        let p2 = p.clone();
        let first = std::thread::spawn(move || {
            write_atomic(&p2, |w| {
                w.write_all(b"one")?;
                tx_started.send(()).unwrap();
                rx_go.recv().unwrap();
                Ok(())
            })
        });
        rx_started.recv().unwrap();
        let err = write_atomic(&p, |w| w.write_all(b"two")).unwrap_err();
        assert_eq!(err.kind(), ErrorKind::WouldBlock);
        assert!(err.to_string().contains("m.occl") && err.to_string().contains("in progress"), "{err}");
        tx_go.send(()).unwrap();
        first.join().unwrap().unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"one");
        // Free again once the first is done.
        write_atomic(&p, |w| w.write_all(b"three")).unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"three");
        assert_eq!(names(&dir), ["m.occl"]);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn stale_temps_of_killed_saves_are_removed_and_others_kept() {
        let dir = tempdir();
        let p = dir.join("m.occl");
        for n in ["m.occl.123-0.tmp", "m.occl.9-17.tmp", "m.occl.tmp", "m.occl.x-1.tmp", "other.1-1.tmp"] {
            std::fs::write(dir.join(n), b"junk").unwrap();
        }
        write_atomic(&p, |w| w.write_all(b"ok")).unwrap();
        assert_eq!(names(&dir), ["m.occl", "m.occl.tmp", "m.occl.x-1.tmp", "other.1-1.tmp"]);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn replaces_by_rename_not_in_place() {
        // A reader holding the old file keeps reading the old bytes: the target is a new
        // file, never truncated and rewritten.
        let dir = tempdir();
        let p = dir.join("a.ply");
        write_atomic(&p, |w| w.write_all(b"old contents")).unwrap();
        let mut old = File::open(&p).unwrap();
        write_atomic(&p, |w| w.write_all(b"new")).unwrap();
        let mut s = String::new();
        std::io::Read::read_to_string(&mut old, &mut s).unwrap();
        assert_eq!(s, "old contents");
        assert_eq!(std::fs::read(&p).unwrap(), b"new");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
