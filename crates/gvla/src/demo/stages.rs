//! Stage caching for the demo: each stage records a fingerprint of everything it depends
//! on (its own settings and the fingerprints of the stages before it) next to a small JSON
//! summary. A rerun whose fingerprint matches skips the stage and prints the stored summary,
//! so an interrupted demo resumes where it stopped. The fingerprint covers settings, not
//! code, so each record also names the build that wrote it ([`Build`]): a record of another
//! build is rerun unless the caller asks to reuse it (`gvla demo --reuse-other-builds`), and
//! the report says which stages came from another build.

use anyhow::{Context as _, Result};
use gvla_data::write_atomic;
use serde::{de::DeserializeOwned, Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Serialize, Deserialize)]
struct Record<T> {
    fingerprint: String,
    seconds: f64,
    /// [`Build::id`] of the binary that ran the stage (`None`: written before builds were
    /// recorded).
    #[serde(default)]
    build: Option<String>,
    summary: T,
}

/// The running binary, and whether records that another build wrote may be reused.
#[derive(Debug, Clone)]
pub struct Build {
    /// Package version and a hash of the executable's bytes: any code change moves it.
    pub id: String,
    /// Reuse a record of another build when its settings match (the caller vouches that the
    /// code change does not touch that stage).
    pub reuse_other: bool,
}

impl Build {
    /// The running executable's identity.
    pub fn current(reuse_other: bool) -> Result<Self> {
        let exe = std::env::current_exe().context("locating the running executable")?;
        let bytes =
            std::fs::read(&exe).with_context(|| format!("reading {} to hash it", exe.display()))?;
        let id = format!(
            "{} {:016x}",
            env!("CARGO_PKG_VERSION"),
            gvla_core::fnv1a64(&bytes, 0)
        );
        Ok(Self { id, reuse_other })
    }
}

/// The outcome of a stage: its summary and the fingerprint later stages chain on.
pub struct Done<T> {
    pub summary: T,
    pub fingerprint: String,
}

/// How long a stage took when it ran, whether this run took it from the cache, and whether
/// another build wrote that record.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageLog {
    pub stage: String,
    pub seconds: f64,
    pub cached: bool,
    #[serde(default)]
    pub other_build: bool,
}

pub struct Stages {
    dir: PathBuf,
    total: usize,
    index: usize,
    build: Build,
    log: Vec<StageLog>,
}

/// FNV-1a (unseeded) over the JSON of a value: stable across runs and platforms.
pub fn fingerprint(parts: &impl Serialize) -> Result<String> {
    let bytes = serde_json::to_vec(parts)?;
    Ok(format!("{:016x}", gvla_core::fnv1a64(&bytes, 0)))
}

impl Stages {
    pub fn new(out: &Path, total: usize, build: Build) -> Result<Self> {
        let dir = out.join("stages");
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok(Self {
            dir,
            total,
            index: 0,
            build,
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
        let (found, other_build) = self.reusable(name, &path, &fp, outputs)?;
        let cached = found
            .and_then(|v| serde_json::from_value::<Record<T>>(v).ok())
            .filter(|r| r.fingerprint == fp);
        if let Some(rec) = cached {
            let from = if other_build { ", another build" } else { "" };
            eprintln!(
                "[{}/{}] {name}: cached ({:.1} s when it ran{from})",
                self.index, self.total, rec.seconds
            );
            self.log.push(StageLog {
                stage: name.into(),
                seconds: rec.seconds,
                cached: true,
                other_build,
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
            build: Some(self.build.id.clone()),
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
            other_build: false,
        });
        Ok(Done {
            summary: rec.summary,
            fingerprint: fp,
        })
    }

    /// The record at `path` (one read: its settings, the build that wrote it, its summary)
    /// where it may be reused, and whether another build wrote it. A record of other
    /// settings — or of another build, unless reuse was asked — is removed with `outputs`.
    fn reusable(
        &self,
        name: &str,
        path: &Path,
        fp: &str,
        outputs: &[PathBuf],
    ) -> Result<(Option<serde_json::Value>, bool)> {
        let found = read_json(path);
        let field = |k: &str| found.as_ref()?.get(k)?.as_str().map(str::to_string);
        let (recorded_fp, recorded_build) = (field("fingerprint"), field("build"));
        let other_settings = recorded_fp.as_deref().is_some_and(|f| f != fp);
        let other_build = recorded_fp.as_deref() == Some(fp)
            && recorded_build.as_deref() != Some(self.build.id.as_str());
        let rerun_build = other_build && !self.build.reuse_other;
        if rerun_build {
            eprintln!(
                "[{}/{}] {name}: recorded by another build; rerunning (--reuse-other-builds keeps it)",
                self.index, self.total
            );
        }
        if !(other_settings || rerun_build) {
            return Ok((found, other_build));
        }
        std::fs::remove_file(path).with_context(|| format!("removing {}", path.display()))?;
        for out in outputs {
            remove_path(out)?;
        }
        Ok((None, other_build))
    }

    /// Every stage run so far, in order.
    pub fn log(&self) -> &[StageLog] {
        &self.log
    }
}

fn read_json(path: &Path) -> Option<serde_json::Value> {
    serde_json::from_slice(&std::fs::read(path).ok()?).ok()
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

#[cfg(test)]
mod tests {
    use super::*;

    fn build(id: &str, reuse_other: bool) -> Build {
        Build {
            id: id.into(),
            reuse_other,
        }
    }

    #[test]
    fn a_record_of_another_build_reruns_unless_reuse_is_asked() {
        let dir = tempfile::tempdir().unwrap();
        let run = |b: Build, value: u32| -> (u32, StageLog) {
            let mut s = Stages::new(dir.path(), 1, b).unwrap();
            let d: Done<u32> = s.run("a", &1, || Ok(value)).unwrap();
            (d.summary, s.log()[0].clone())
        };
        let (v, log) = run(build("a", false), 1);
        assert_eq!((v, log.cached), (1, false));
        // Same build: cached.
        let (v, log) = run(build("a", false), 2);
        assert_eq!((v, log.cached, log.other_build), (1, true, false));
        // Another build, reuse asked: cached, and the log says whose record it is.
        let (v, log) = run(build("b", true), 3);
        assert_eq!((v, log.cached, log.other_build), (1, true, true));
        // Another build by default: rerun, and the new record is this build's.
        let (v, log) = run(build("b", false), 4);
        assert_eq!((v, log.cached), (4, false));
        let (v, log) = run(build("b", false), 5);
        assert_eq!((v, log.cached, log.other_build), (4, true, false));
        // A record written before builds were recorded counts as another build's.
        let path = dir.path().join("stages").join("a.json");
        let mut rec: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        rec.as_object_mut().unwrap().remove("build");
        std::fs::write(&path, serde_json::to_vec(&rec).unwrap()).unwrap();
        let (v, log) = run(build("b", false), 6);
        assert_eq!((v, log.cached), (6, false));
    }

    #[test]
    fn cached_stage_is_skipped_and_changed_settings_rerun() {
        let dir = tempfile::tempdir().unwrap();
        let mut calls = 0;
        let mut s = Stages::new(dir.path(), 3, build("a", false)).unwrap();
        let a: Done<u32> = s
            .run("a", &1, || {
                calls += 1;
                Ok(7)
            })
            .unwrap();
        assert!(!s.log()[0].cached);
        let mut s = Stages::new(dir.path(), 3, build("a", false)).unwrap();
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
        let mut s = Stages::new(dir.path(), 2, build("a", false)).unwrap();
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
