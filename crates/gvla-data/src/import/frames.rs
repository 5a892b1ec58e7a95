//! Frames of an imported scene, contained in the scene folder. A `frames.csv` path is
//! relative to its scene folder and must stay inside it: absolute paths, `..` components
//! and symbolic links are refused (a link is detected before anything behind it is
//! touched, so nothing outside the input tree is ever opened or stat'ed), only regular
//! files of at most [`MAX_FRAME_BYTES`] are read, and errors name the path exactly as
//! `frames.csv` wrote it — never a resolved path, never whether something outside exists.
//!
//! Every listed frame is checked when `frames.csv` is read, whether or not a decision
//! uses it: a log that lists a missing or foreign frame is broken as a whole.

use crate::DataError;
use std::io::Read;
use std::path::{Component, Path, PathBuf};

/// Largest frame file read (a camera frame is well below; a device or an endless file is
/// refused instead of read into memory).
pub const MAX_FRAME_BYTES: u64 = 64 << 20;

/// One `frames.csv` row, its file checked to be a contained regular file.
pub(super) struct Frame {
    pub t: f64,
    pub line: usize,
    /// As written in `frames.csv` (for messages).
    pub rel: String,
    pub path: PathBuf,
}

pub(super) fn csv_err(path: &Path, line: usize, message: impl Into<String>) -> DataError {
    DataError::Csv {
        path: path.into(),
        line,
        message: message.into(),
    }
}

/// Resolves `rel` inside `scene_dir`, refusing anything that could leave it; the error is
/// the message for `frames.csv` (naming `rel` only).
pub(super) fn resolve(scene_dir: &Path, rel: &str) -> Result<PathBuf, String> {
    let p = Path::new(rel);
    let outside = || format!("frame `{rel}`: path must stay inside the scene folder");
    if p.is_absolute() || rel.starts_with('/') || rel.starts_with('\\') {
        return Err(outside());
    }
    let mut path = scene_dir.to_path_buf();
    for c in p.components() {
        match c {
            Component::CurDir => continue,
            Component::Normal(name) => path.push(name),
            Component::ParentDir | Component::RootDir | Component::Prefix(_) => {
                return Err(outside())
            }
        }
        // Each prefix is inside the tree (no `..` so far, no link followed yet).
        let meta = std::fs::symlink_metadata(&path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => format!("frame `{rel}`: not found in the scene folder"),
            _ => format!("frame `{rel}`: cannot be read ({})", e.kind()),
        })?;
        if meta.file_type().is_symlink() {
            return Err(format!(
                "frame `{rel}`: symbolic links are not followed (copy the file into the scene folder)"
            ));
        }
    }
    let meta = std::fs::symlink_metadata(&path)
        .map_err(|e| format!("frame `{rel}`: cannot be read ({})", e.kind()))?;
    if !meta.is_file() {
        return Err(format!("frame `{rel}`: not a regular file"));
    }
    if meta.len() > MAX_FRAME_BYTES {
        return Err(format!(
            "frame `{rel}`: {} bytes, more than the {MAX_FRAME_BYTES}-byte limit",
            meta.len()
        ));
    }
    Ok(path)
}

/// Reads and checks every row of `frames.csv` (rows from `read_csv`).
pub(super) fn frames(
    csv: &Path,
    scene_dir: &Path,
    rows: Vec<(usize, Vec<String>)>,
    number: impl Fn(usize, &str) -> Result<f64, DataError>,
) -> Result<Vec<Frame>, DataError> {
    let mut out: Vec<Frame> = Vec::with_capacity(rows.len());
    for (line, f) in rows {
        let t = number(line, &f[0])?;
        if out.last().is_some_and(|p| t <= p.t) {
            return Err(csv_err(
                csv,
                line,
                format!("t = {t} is not after the previous row"),
            ));
        }
        if f[1].is_empty() {
            return Err(csv_err(csv, line, "empty `path`"));
        }
        let path = resolve(scene_dir, &f[1]).map_err(|m| csv_err(csv, line, m))?;
        out.push(Frame {
            t,
            line,
            rel: f[1].clone(),
            path,
        });
    }
    if out.is_empty() {
        return Err(csv_err(csv, 2, "no frames"));
    }
    Ok(out)
}

/// The bytes of a checked frame, read with the size cap (the file may have grown since).
pub(super) fn read(csv: &Path, f: &Frame) -> Result<Vec<u8>, DataError> {
    let err = |m: String| csv_err(csv, f.line, format!("frame `{}`: {m}", f.rel));
    let file =
        std::fs::File::open(&f.path).map_err(|e| err(format!("cannot be read ({})", e.kind())))?;
    let mut bytes = Vec::new();
    file.take(MAX_FRAME_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| err(format!("cannot be read ({})", e.kind())))?;
    if bytes.len() as u64 > MAX_FRAME_BYTES {
        return Err(err(format!("more than the {MAX_FRAME_BYTES}-byte limit")));
    }
    Ok(bytes)
}
