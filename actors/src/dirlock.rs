//! One writer per directory: an exclusive lock on `<dir>/LOCK` (std's `File::try_lock`), held
//! as long as the returned file lives. A replacement (a restarted actor) waits, bounded, for the
//! owner it replaces to let go; the OS releases the lock of a killed process.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use thiserror::Error;

#[derive(Debug, Error)]
pub enum DirLockError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{} is in use by another owner (its LOCK is held)", dir.display())]
    Held { dir: PathBuf },
}

/// Takes `dir/LOCK`, waiting up to `wait` for another owner to release it.
pub fn lock_dir(dir: &Path, wait: Duration) -> Result<std::fs::File, DirLockError> {
    let path = dir.join("LOCK");
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DirLockError::Io { path, source }
    };
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(io(&path))?;
    let deadline = Instant::now() + wait;
    loop {
        match file.try_lock() {
            Ok(()) => return Ok(file),
            Err(std::fs::TryLockError::WouldBlock) if Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(std::fs::TryLockError::WouldBlock) => {
                return Err(DirLockError::Held {
                    dir: dir.to_path_buf(),
                })
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(&path)(e)),
        }
    }
}
