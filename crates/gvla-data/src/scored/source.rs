//! Where a scored table's rows are: one Parquet file, a folder of part files (every
//! `*.parquet` directly inside it, in name order; hidden files, temp files and
//! sub-folders such as a scoring run's `.parts/` are skipped), or a glob whose last path
//! component holds `*` (any run of characters) or `?` (one character), e.g.
//! `scored/part-*.parquet`, also in name order.

use crate::DataError;
use std::path::{Path, PathBuf};

/// The part files of the table at `source`, in read order; an empty match is an error.
pub fn table_files(source: &Path) -> Result<Vec<PathBuf>, DataError> {
    let name = source.file_name().and_then(|n| n.to_str()).unwrap_or("");
    let files = if name.contains(['*', '?']) {
        let dir = match source.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        list(dir, |f| glob_match(name, f))?
    } else if source.is_dir() {
        list(source, |f| f.ends_with(".parquet"))?
    } else {
        return Ok(vec![source.to_path_buf()]);
    };
    if files.is_empty() {
        return Err(DataError::schema(
            source,
            "no Parquet part file here (a scored table is a file, a folder of `*.parquet` \
             parts, or a glob such as `dir/part-*.parquet`)",
        ));
    }
    Ok(files)
}

/// The regular, non-hidden files of `dir` whose names `keep` accepts, sorted by name.
fn list(dir: &Path, keep: impl Fn(&str) -> bool) -> Result<Vec<PathBuf>, DataError> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        let is_file = entry
            .file_type()
            .map_err(|e| DataError::io(dir, e))?
            .is_file();
        if is_file && !name.starts_with('.') && keep(name) {
            out.push(entry.path());
        }
    }
    out.sort();
    Ok(out)
}

/// Whether `name` matches `pattern`, where `*` is any run of characters and `?` one.
fn glob_match(pattern: &str, name: &str) -> bool {
    let (p, n): (Vec<char>, Vec<char>) = (pattern.chars().collect(), name.chars().collect());
    // Classic two-pointer wildcard match with backtracking to the last `*`.
    let (mut i, mut j, mut star, mut mark) = (0, 0, None, 0);
    while j < n.len() {
        if i < p.len() && (p[i] == '?' || p[i] == n[j]) {
            i += 1;
            j += 1;
        } else if i < p.len() && p[i] == '*' {
            star = Some(i);
            mark = j;
            i += 1;
        } else if let Some(s) = star {
            i = s + 1;
            mark += 1;
            j = mark;
        } else {
            return false;
        }
    }
    p[i..].iter().all(|&c| c == '*')
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn glob_matches_stars_and_question_marks() {
        assert!(glob_match("part-*.parquet", "part-00001-of-00004.parquet"));
        assert!(glob_match("*", "x"));
        assert!(glob_match("a?c*", "abc"));
        assert!(!glob_match("part-*.parquet", "part-1.parquet.tmp"));
        assert!(!glob_match("a?c", "ac"));
        assert!(glob_match("*-of-*", "p-of-q"));
    }

    #[test]
    fn a_folder_lists_its_parquet_files_in_order_and_skips_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        for f in ["b.parquet", "a.parquet", ".tmp-1.parquet", "x.summary.json"] {
            std::fs::write(dir.path().join(f), b"").unwrap();
        }
        std::fs::create_dir(dir.path().join("c.parquet.parts")).unwrap();
        let names = |v: Vec<PathBuf>| -> Vec<String> {
            v.iter()
                .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
                .collect()
        };
        let got = names(table_files(dir.path()).unwrap());
        assert_eq!(got, ["a.parquet", "b.parquet"]);
        let got = names(table_files(&dir.path().join("b*")).unwrap());
        assert_eq!(got, ["b.parquet"]);
        let e = table_files(&dir.path().join("z*")).unwrap_err().to_string();
        assert!(e.contains("no Parquet part file"), "{e}");
    }
}
