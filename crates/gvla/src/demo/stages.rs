//! Stage caching for the demo: each stage records a fingerprint of everything it depends
//! on (its own settings and the fingerprints of the stages before it) next to a small JSON
//! summary. A rerun whose fingerprint matches skips the stage and prints the stored summary,
//! so an interrupted demo resumes where it stopped.

use anyhow::{Context as _, Result};
use gvla_data::write_atomic;
use serde::{de::DeserializeOwned, Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Serialize, Deserialize)]
struct Record<T> {
    fingerprint: String,
    seconds: f64,
    summary: T,
}

/// The outcome of a stage: its summary and the fingerprint later stages chain on.
pub struct Done<T> {
    pub summary: T,
    pub fingerprint: String,
}

/// How long a stage took when it ran, and whether this run took it from the cache.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageLog {
    pub stage: String,
    pub seconds: f64,
    pub cached: bool,
}

pub struct Stages {
    dir: PathBuf,
    total: usize,
    index: usize,
    log: Vec<StageLog>,
}

/// FNV-1a (unseeded) over the JSON of a value: stable across runs and platforms.
pub fn fingerprint(parts: &impl Serialize) -> Result<String> {
    let bytes = serde_json::to_vec(parts)?;
    Ok(format!("{:016x}", gvla_core::fnv1a64(&bytes, 0)))
}

impl Stages {
    pub fn new(out: &Path, total: usize) -> Result<Self> {
        let dir = out.join("stages");
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok(Self {
            dir,
            total,
            index: 0,
            log: Vec::new(),
        })
    }

    /// Runs `f` unless a record with the same fingerprint exists. `deps` are the settings
    /// and upstream fingerprints the stage's result depends on.
    pub fn run<T, F>(&mut self, name: &str, deps: &impl Serialize, f: F) -> Result<Done<T>>
    where
        T: Serialize + DeserializeOwned,
        F: FnOnce() -> Result<T>,
    {
        self.run_with_outputs(name, deps, &[], f)
    }

    /// As [`Stages::run`]; where the stage last ran with other settings, `outputs` (files or
    /// directories) are removed first, so a training stage does not resume a checkpoint of
    /// another configuration. An interrupted first run keeps them, and resumes.
    pub fn run_with_outputs<T, F>(
        &mut self,
        name: &str,
        deps: &impl Serialize,
        outputs: &[PathBuf],
        f: F,
    ) -> Result<Done<T>>
    where
        T: Serialize + DeserializeOwned,
        F: FnOnce() -> Result<T>,
    {
        self.index += 1;
        let fp = fingerprint(&(name, deps))?;
        let path = self.dir.join(format!("{name}.json"));
        let stale = read_fingerprint(&path).is_some_and(|old| old != fp);
        if stale {
            std::fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
            for out in outputs {
                remove_path(out)?;
            }
        }
        if let Some(rec) = read_record::<T>(&path).filter(|r| r.fingerprint == fp) {
            eprintln!(
                "[{}/{}] {name}: cached ({:.1} s when it ran)",
                self.index, self.total, rec.seconds
            );
            self.log.push(StageLog {
                stage: name.into(),
                seconds: rec.seconds,
                cached: true,
            });
            return Ok(Done {
                summary: rec.summary,
                fingerprint: fp,
            });
        }
        eprintln!("[{}/{}] {name} …", self.index, self.total);
        let start = Instant::now();
        let summary = f().with_context(|| format!("demo stage `{name}`"))?;
        let seconds = start.elapsed().as_secs_f64();
        let rec = Record {
            fingerprint: fp.clone(),
            seconds,
            summary,
        };
        write_atomic(&path, &serde_json::to_vec_pretty(&rec)?)?;
        eprintln!(
            "[{}/{}] {name}: done in {seconds:.1} s",
            self.index, self.total
        );
        self.log.push(StageLog {
            stage: name.into(),
            seconds,
            cached: false,
        });
        Ok(Done {
            summary: rec.summary,
            fingerprint: fp,
        })
    }

    /// Every stage run so far, in order.
    pub fn log(&self) -> &[StageLog] {
        &self.log
    }
}

fn read_fingerprint(path: &Path) -> Option<String> {
    let bytes = std::fs::read(path).ok()?;
    let v: serde_json::Value = serde_json::from_slice(&bytes).ok()?;
    v.get("fingerprint")?.as_str().map(str::to_string)
}

fn remove_path(p: &Path) -> Result<()> {
    let res = if p.is_dir() {
        std::fs::remove_dir_all(p)
    } else if p.exists() {
        std::fs::remove_file(p)
    } else {
        Ok(())
    };
    res.with_context(|| format!("removing stale {}", p.display()))
}

fn read_record<T: DeserializeOwned>(path: &Path) -> Option<Record<T>> {
    let bytes = std::fs::read(path).ok()?;
    serde_json::from_slice(&bytes).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cached_stage_is_skipped_and_changed_settings_rerun() {
        let dir = tempfile::tempdir().unwrap();
        let mut calls = 0;
        let mut s = Stages::new(dir.path(), 3).unwrap();
        let a: Done<u32> = s
            .run("a", &1, || {
                calls += 1;
                Ok(7)
            })
            .unwrap();
        assert!(!s.log()[0].cached);
        let mut s = Stages::new(dir.path(), 3).unwrap();
        let b: Done<u32> = s
            .run("a", &1, || {
                calls += 1;
                Ok(8)
            })
            .unwrap();
        assert!(s.log()[0].cached);
        assert_eq!(b.summary, 7);
        assert_eq!(b.fingerprint, a.fingerprint);
        let c: Done<u32> = s
            .run("a", &2, || {
                calls += 1;
                Ok(9)
            })
            .unwrap();
        assert!(!s.log()[1].cached);
        assert_eq!(c.summary, 9);
        assert_eq!(calls, 2);
    }

    #[test]
    fn changed_settings_remove_stale_outputs_but_a_first_run_keeps_them() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("model");
        std::fs::create_dir_all(&out).unwrap();
        std::fs::write(out.join("checkpoint"), b"partial").unwrap();
        let mut s = Stages::new(dir.path(), 2).unwrap();
        // No record yet (an interrupted first run): the partial checkpoint stays for resume.
        let _: Done<u8> = s
            .run_with_outputs("t", &1, std::slice::from_ref(&out), || {
                assert!(out.join("checkpoint").exists());
                Ok(1)
            })
            .unwrap();
        // Other settings: the old model is gone before the stage runs again.
        let _: Done<u8> = s
            .run_with_outputs("t", &2, std::slice::from_ref(&out), || {
                assert!(!out.exists());
                Ok(2)
            })
            .unwrap();
    }
}
