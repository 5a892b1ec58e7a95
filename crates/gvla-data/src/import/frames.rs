//! Frames of an imported scene, contained in the scene folder. A `frames.csv` path is
//! relative to its scene folder and must stay inside it: absolute paths, `..` components
//! and symbolic links are refused (a link is detected before anything behind it is
//! touched, so nothing outside the input tree is ever opened or stat'ed), only regular
//! files of at most [`MAX_FRAME_BYTES`] are read, and errors name the path exactly as
//! `frames.csv` wrote it — never a resolved path, never whether something outside exists.
//!
//! The scene's own files (`poses.csv`, `frames.csv`, `meta.json`) follow the same rules
//! ([`read_scene_file`]): regular files only, no symbolic link, at most [`MAX_TABLE_BYTES`].
//!
//! Every listed frame is checked when `frames.csv` is read, whether or not a decision
//! uses it: a log that lists a missing or foreign frame is broken as a whole.

use crate::DataError;
use std::io::Read;
use std::path::{Component, Path, PathBuf};

/// Largest frame file read (a camera frame is well below; a device or an endless file is
/// refused instead of read into memory).
pub const MAX_FRAME_BYTES: u64 = 64 << 20;

/// Largest `poses.csv`, `frames.csv` or `meta.json` read (an hour of 30 Hz poses is ~5 MB).
pub const MAX_TABLE_BYTES: u64 = 256 << 20;

/// `path` (reached without following a link) must be a regular file of at most `cap`
/// bytes; messages start with `label`.
fn regular_file(path: &Path, label: &str, cap: u64) -> Result<(), String> {
    let meta = std::fs::symlink_metadata(path)
        .map_err(|e| format!("{label}: cannot be read ({})", e.kind()))?;
    if meta.file_type().is_symlink() {
        return Err(format!(
            "{label}: symbolic links are not followed (copy the file into the scene folder)"
        ));
    }
    if !meta.is_file() {
        return Err(format!("{label}: not a regular file"));
    }
    if meta.len() > cap {
        return Err(format!(
            "{label}: {} bytes, more than the {cap}-byte limit",
            meta.len()
        ));
    }
    Ok(())
}

/// Reads at most `cap` bytes of an opened, checked file (it may have grown since).
fn read_capped(path: &Path, cap: u64) -> Result<Vec<u8>, String> {
    let file = std::fs::File::open(path).map_err(|e| format!("cannot be read ({})", e.kind()))?;
    let mut bytes = Vec::new();
    file.take(cap + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| format!("cannot be read ({})", e.kind()))?;
    if bytes.len() as u64 > cap {
        return Err(format!("more than the {cap}-byte limit"));
    }
    Ok(bytes)
}

/// A scene's own file `name` (`poses.csv`, `frames.csv`, `meta.json`) as text, under the
/// frames' rules; `None` if it does not exist.
pub(super) fn read_scene_file(scene_dir: &Path, name: &str) -> Result<Option<String>, DataError> {
    let path = scene_dir.join(name);
    let err = |m: String| DataError::schema(&path, m);
    match std::fs::symlink_metadata(&path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        _ => regular_file(&path, name, MAX_TABLE_BYTES).map_err(err)?,
    }
    let bytes = read_capped(&path, MAX_TABLE_BYTES).map_err(|m| err(format!("{name}: {m}")))?;
    String::from_utf8(bytes)
        .map(Some)
        .map_err(|_| err(format!("{name}: not valid UTF-8 text")))
}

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
    regular_file(&path, &format!("frame `{rel}`"), MAX_FRAME_BYTES)?;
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
    read_capped(&f.path, MAX_FRAME_BYTES)
        .map_err(|m| csv_err(csv, f.line, format!("frame `{}`: {m}", f.rel)))
}
