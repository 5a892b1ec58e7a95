//! Atomic file output: write a temp file in the destination directory, then rename it over
//! the target, so a crash or error never leaves a half-written file under the final name.

use crate::DataError;
use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically (temp file in the same directory + rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DataError> {
    write_atomic_with(path, |w| {
        w.write_all(bytes).map_err(|e| DataError::io(path, e))
    })
}

/// Like [`write_atomic`], streaming through `fill`; on any error the temp file is removed.
pub fn write_atomic_with<F>(path: &Path, fill: F) -> Result<(), DataError>
where
    F: FnOnce(&mut std::fs::File) -> Result<(), DataError>,
{
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    let mut builder = tempfile::Builder::new();
    builder.prefix(".tmp-");
    // Temp files are private by default; the finished file is an ordinary readable output.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o644));
    }
    let mut tmp = builder
        .tempfile_in(dir)
        .map_err(|e| DataError::io(dir, e))?;
    fill(tmp.as_file_mut())?;
    tmp.as_file_mut()
        .sync_all()
        .map_err(|e| DataError::io(path, e))?;
    tmp.persist(path)
        .map_err(|e| DataError::io(path, e.error))?;
    Ok(())
}
