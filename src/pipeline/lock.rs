//! The lock on an output folder: one portplan run per OUT ([`OutLock`], an advisory lock on `OUT/.portplan.lock`),
//! and, when it is taken, the removal of the temporary folders left by killed runs whose process is gone.
//!
//! It only locks and cleans up; what is written into OUT is [`super::cache`]'s and the stage wiring's job.

use std::collections::BTreeMap;
use std::fs;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// True unless process `pid` is known to be gone. On Linux `/proc/<pid>` tells; where there is no `/proc`, only
/// this process counts as alive (the lock on OUT keeps any other portplan out of the folder while it runs).
fn process_alive(pid: u32) -> bool {
    if pid == std::process::id() {
        return true;
    }
    let proc_ = Path::new("/proc");
    proc_.join("self").exists() && proc_.join(pid.to_string()).exists()
}

/// The writer's process of a temporary folder `.<stage>.tmp-<pid>` or `.<stage>.old-<pid>` (or of a batch
/// summary's `.<name>.tmp-<pid>` file), if `name` is one.
fn temporary_owner(name: &str) -> Option<u32> {
    if !name.starts_with('.') {
        return None;
    }
    let (_, pid) = name.rsplit_once(".tmp-").or_else(|| name.rsplit_once(".old-"))?;
    pid.parse().ok()
}

/// Remove the temporary folders (and files) left in OUT by runs that were killed: only those whose writing process
/// is gone, never a live run's. Called once per lock on OUT ([`OutLock::acquire`]).
fn clean_stale(out: &Path) {
    let Ok(entries) = fs::read_dir(out) else { return };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        match temporary_owner(&name) {
            Some(pid) if !process_alive(pid) => {
                let p = e.path();
                if p.is_dir() {
                    fs::remove_dir_all(&p).ok();
                } else {
                    fs::remove_file(&p).ok();
                }
            }
            _ => {}
        }
    }
}

/// The lock file in OUT (it stays there; removing a lock file would race with a run that is opening it).
pub const LOCK_FILE: &str = ".portplan.lock";

/// Errors taking the lock on an output folder.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error(
        "{out}: the output folder is in use by another portplan run (process {pid}); wait for it to finish, or \
         use another --out"
    )]
    Held { out: PathBuf, pid: String },
    #[error("{path}: cannot lock the output folder: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

/// Output folders this process holds locked, with their lock file and how many [`OutLock`]s share each.
static HELD: std::sync::Mutex<BTreeMap<PathBuf, (fs::File, usize)>> = std::sync::Mutex::new(BTreeMap::new());

/// An advisory lock on an output folder (`OUT/.portplan.lock`, `flock`-style through `std::fs::File::try_lock`),
/// held while a stage command runs. A second run on the same OUT does not wait: it fails at once with
/// [`LockError::Held`], naming the holder's PID (written into the lock file). The lock is re-entrant within one
/// process (`report` runs `fit`, which runs `segment`, ...), and the operating system releases it when the process
/// ends, however it ends. Taking it first removes stale temporary folders of killed runs ([`clean_stale`]).
#[derive(Debug)]
pub struct OutLock {
    key: PathBuf,
}

impl OutLock {
    /// Lock `out` (created if absent).
    pub fn acquire(out: &Path) -> Result<OutLock, LockError> {
        use std::io::Seek;
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| LockError::Io { path, source }
        };
        fs::create_dir_all(out).map_err(io(out))?;
        let key = fs::canonicalize(out).map_err(io(out))?;
        let mut held = HELD.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(entry) = held.get_mut(&key) {
            entry.1 += 1;
            return Ok(OutLock { key });
        }
        let path = key.join(LOCK_FILE);
        let mut file = fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io(&path))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(fs::TryLockError::WouldBlock) => {
                let mut pid = String::new();
                file.read_to_string(&mut pid).ok();
                let pid = pid.trim();
                let pid = if pid.is_empty() { "unknown".to_string() } else { pid.to_string() };
                return Err(LockError::Held { out: out.to_path_buf(), pid });
            }
            Err(fs::TryLockError::Error(e)) => return Err(io(&path)(e)),
        }
        file.set_len(0)
            .and_then(|_| file.rewind())
            .and_then(|_| writeln!(file, "{}", std::process::id()))
            .map_err(io(&path))?;
        clean_stale(&key);
        held.insert(key.clone(), (file, 1));
        Ok(OutLock { key })
    }
}

impl Drop for OutLock {
    fn drop(&mut self) {
        let mut held = HELD.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(entry) = held.get_mut(&self.key) {
            entry.1 -= 1;
            if entry.1 == 0 {
                // Closing the file releases the lock.
                held.remove(&self.key);
            }
        }
    }
}
