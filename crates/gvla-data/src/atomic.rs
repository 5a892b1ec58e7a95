//! Atomic file output, the one home for it in the workspace: a temp file in the destination
//! directory is written, fsynced, given mode 0644 (unix) and renamed over the target, then
//! the directory is fsynced (best effort). A crash or error never leaves a half-written file
//! under the final name, and the rename survives a power loss where the filesystem allows.
//!
//! A process killed mid-write leaves its temp file (`.tmp-<pid>-…`); the commands that
//! write into a directory call [`remove_stale_temps`] on their next run, which removes the
//! temp files of processes that are gone (never those of a live writer beside it).

use crate::DataError;
use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically (see the module docs).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DataError> {
    write_atomic_with(path, |w| {
        w.write_all(bytes).map_err(|e| DataError::io(path, e))
    })
}

/// Like [`write_atomic`], streaming through `fill`; on any error the temp file is removed
/// and `path` is untouched.
pub fn write_atomic_with<F>(path: &Path, fill: F) -> Result<(), DataError>
where
    F: FnOnce(&mut std::fs::File) -> Result<(), DataError>,
{
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    let prefix = format!("{TEMP_PREFIX}{}-", std::process::id());
    let mut tmp = tempfile::Builder::new()
        .prefix(&prefix)
        .tempfile_in(dir)
        .map_err(|e| DataError::io(dir, e))?;
    fill(tmp.as_file_mut())?;
    // tempfile creates 0600 files; the output is an ordinary readable file. Set explicitly
    // (not at creation) so the process umask cannot change it.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))
            .map_err(|e| DataError::io(path, e))?;
    }
    tmp.as_file()
        .sync_all()
        .map_err(|e| DataError::io(path, e))?;
    tmp.persist(path)
        .map_err(|e| DataError::io(path, e.error))?;
    sync_dir(dir);
    Ok(())
}

/// Makes the rename durable. Best effort: some platforms and filesystems cannot open or
/// fsync a directory, and the file itself is already complete and synced.
fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Name prefix of [`write_atomic`]'s temp files (then the writer's pid and a dash).
const TEMP_PREFIX: &str = ".tmp-";

/// Temp files without a readable pid (or where liveness cannot be checked) count as stale
/// after this long: no atomic write takes a day.
const STALE_AFTER: std::time::Duration = std::time::Duration::from_secs(24 * 3600);

/// Removes the temp files that killed [`write_atomic`] calls left in `dir` (not its
/// subdirectories); returns how many. A temp file whose writer is still running (its pid
/// is alive, checked through `/proc` where there is one) is kept. A missing `dir` has none.
pub fn remove_stale_temps(dir: &Path) -> Result<usize, DataError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(DataError::io(dir, e)),
    };
    let mut removed = 0;
    for entry in entries {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        let name = entry.file_name();
        let Some(rest) = name.to_str().and_then(|n| n.strip_prefix(TEMP_PREFIX)) else {
            continue;
        };
        let meta = entry
            .metadata()
            .map_err(|e| DataError::io(entry.path(), e))?;
        if !meta.is_file() || !is_stale(rest, &meta) {
            continue;
        }
        match std::fs::remove_file(entry.path()) {
            Ok(()) => removed += 1,
            // Its writer finished (renamed it) between the listing and now.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(DataError::io(entry.path(), e)),
        }
    }
    Ok(removed)
}

/// [`remove_stale_temps`] in `dir` and every directory below it (symlinks not followed):
/// for commands such as `gvla demo` that write a whole tree of artifacts.
pub fn remove_stale_temps_below(dir: &Path) -> Result<usize, DataError> {
    let mut removed = remove_stale_temps(dir)?;
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(removed),
        Err(e) => return Err(DataError::io(dir, e)),
    };
    for entry in entries {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        let kind = entry
            .file_type()
            .map_err(|e| DataError::io(entry.path(), e))?;
        if kind.is_dir() {
            removed += remove_stale_temps_below(&entry.path())?;
        }
    }
    Ok(removed)
}

/// Whether the temp file named `.tmp-<rest>` belongs to no running writer.
fn is_stale(rest: &str, meta: &std::fs::Metadata) -> bool {
    let pid = rest.split('-').next().and_then(|p| p.parse::<u32>().ok());
    let proc_fs = Path::new("/proc/self").exists();
    match pid {
        Some(pid) if pid == std::process::id() => false,
        Some(pid) if proc_fs => !Path::new(&format!("/proc/{pid}")).exists(),
        _ => meta
            .modified()
            .ok()
            .and_then(|m| m.elapsed().ok())
            .is_some_and(|age| age > STALE_AFTER),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_replace_atomically_with_mode_0644_and_leave_no_temp_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/out.json");
        write_atomic(&path, b"one").unwrap();
        write_atomic(&path, b"two").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&path).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o644);
        }
        let failed = write_atomic_with(&path, |f| {
            f.write_all(b"partial").unwrap();
            Err(DataError::Config("refused".into()))
        });
        assert!(failed.is_err());
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
        let names: Vec<_> = std::fs::read_dir(path.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn stale_temps_of_dead_writers_are_removed_live_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        // Above any pid_max Linux allows: this writer is gone.
        let dead = dir.path().join(".tmp-4294967294-abc");
        std::fs::write(&dead, b"half").unwrap();
        let mine = dir.path().join(format!(".tmp-{}-xyz", std::process::id()));
        std::fs::write(&mine, b"writing").unwrap();
        let other = dir.path().join("keep.parquet");
        std::fs::write(&other, b"data").unwrap();
        assert_eq!(remove_stale_temps(dir.path()).unwrap(), 1);
        assert!(!dead.exists() && mine.exists() && other.exists());
        assert_eq!(remove_stale_temps(&dir.path().join("absent")).unwrap(), 0);
        let deep = dir.path().join("a/b");
        std::fs::create_dir_all(&deep).unwrap();
        std::fs::write(deep.join(".tmp-4294967294-def"), b"x").unwrap();
        assert_eq!(remove_stale_temps_below(dir.path()).unwrap(), 1);
        assert!(mine.exists());
    }
}
