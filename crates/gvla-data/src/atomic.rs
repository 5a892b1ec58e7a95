//! Atomic file output, the one home for it in the workspace: a temp file in the destination
//! directory is written, fsynced, given mode 0644 (unix) and renamed over the target, then
//! the directory is fsynced (best effort). A crash or error never leaves a half-written file
//! under the final name, and the rename survives a power loss where the filesystem allows.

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
    let mut tmp = tempfile::Builder::new()
        .prefix(".tmp-")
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
}
