//! Sharded scoring: part `k/n` of a dataset (the scenes [`gvla_data::ScenePart`] deals
//! it) scored into one part file of a scored table's folder, so many machines or engines
//! score one dataset and the folder reads as the whole table (`gvla_data::read_scored`).
//! A part file carries its run's provenance in its metadata (the same digests as a
//! resumable run's manifest, `provenance.rs`): a rerun of a finished part with the same
//! inputs keeps it, one with other inputs is refused naming what changed, and an
//! unfinished part resumes from its own shards (`<part>.parts/`).

use crate::api::{Policy, PolicyError};
use crate::io::data_err;
use crate::score::provenance::{check, provenance, Provenance};
use crate::score::rows::contexts;
use crate::score::run::{score_decisions, ScoreOptions};
use crate::score::summary::ScoreSummary;
use gvla_core::{Horizons, Progress};
use gvla_data::{Decision, ScenePart, ScoredDecision, ScoredMeta};
use std::path::{Path, PathBuf};

impl Provenance {
    /// The table metadata that records this provenance (and the part, where sharded).
    pub fn table_meta(&self, part: Option<ScenePart>) -> ScoredMeta {
        ScoredMeta {
            dataset: Some(self.data.clone()),
            policy: Some(self.policy.clone()),
            slow_policy: self.slow_policy.clone(),
            options: Some(self.options.to_string()),
            part,
        }
    }

    /// The provenance a table's metadata records; `None` where a digest is missing.
    fn from_meta(m: &ScoredMeta) -> Option<Self> {
        Some(Self {
            data: m.dataset.clone()?,
            policy: m.policy.clone()?,
            slow_policy: m.slow_policy.clone(),
            options: serde_json::from_str(m.options.as_deref()?).ok()?,
        })
    }
}

/// The provenance of scoring `decisions` (non-empty) with these policies and options.
pub fn run_provenance(
    policy: &dyn Policy,
    slow: Option<&dyn Policy>,
    decisions: &[Decision],
    horizons: &Horizons,
    opts: &ScoreOptions,
) -> Result<Provenance, PolicyError> {
    let probe = contexts(&decisions[..decisions.len().min(1)], horizons)?;
    let probe = probe
        .first()
        .ok_or_else(|| PolicyError::Input("no decisions to score".into()))?;
    provenance(policy, slow, decisions, horizons, opts, probe)
}

/// The decisions of `part`, in dataset order.
pub fn part_decisions(decisions: &[Decision], part: ScenePart) -> Vec<Decision> {
    decisions
        .iter()
        .filter(|d| part.contains(&d.scene_id))
        .cloned()
        .collect()
}

/// What scoring one part did.
#[derive(Debug)]
// Returned once per run; boxing the rows' summary would buy nothing.
#[allow(clippy::large_enum_variant)]
pub enum PartOutcome {
    /// The part file already held this run's rows (same provenance); nothing was scored.
    Kept { path: PathBuf },
    /// The part's rows, to be written at `path` with `meta` (after any merge).
    Scored {
        path: PathBuf,
        meta: ScoredMeta,
        rows: Vec<ScoredDecision>,
        summary: ScoreSummary,
    },
}

/// Scores part `part` of `decisions` (the whole dataset) for the table folder `table`:
/// its part file is `table/<part.file_name()>`, its resumable shards beside it in
/// `<file>.parts/`. A finished part file with this run's provenance is kept; one with
/// another is refused (delete it, or `--fresh`). A part with no scene scores no rows.
#[allow(clippy::too_many_arguments)]
pub fn score_part(
    policy: &dyn Policy,
    slow: Option<&dyn Policy>,
    decisions: &[Decision],
    horizons: &Horizons,
    opts: &ScoreOptions,
    part: ScenePart,
    table: &Path,
    progress: &dyn Progress,
) -> Result<PartOutcome, PolicyError> {
    let path = table.join(part.file_name());
    let mine = part_decisions(decisions, part);
    if mine.is_empty() {
        let meta = ScoredMeta {
            part: Some(part),
            ..ScoredMeta::default()
        };
        let summary = ScoreSummary::default();
        let rows = Vec::new();
        return Ok(PartOutcome::Scored {
            path,
            meta,
            rows,
            summary,
        });
    }
    let now = run_provenance(policy, slow, &mine, horizons, opts)?;
    if path.exists() {
        let stored = gvla_data::read_scored_meta(&path).map_err(|e| data_err(&path, e))?;
        let stored = Provenance::from_meta(&stored).ok_or_else(|| {
            PolicyError::Input(format!(
                "{}: not a part written by `gvla score --shard` (no provenance in its \
                 metadata); delete it to score the part again",
                path.display()
            ))
        })?;
        check(&path, &stored, &now)?;
        return Ok(PartOutcome::Kept { path });
    }
    let shards = PathBuf::from(format!("{}.parts", path.display()));
    let (rows, summary) =
        score_decisions(policy, slow, &mine, horizons, opts, Some(&shards), progress)?;
    Ok(PartOutcome::Scored {
        path,
        meta: now.table_meta(Some(part)),
        rows,
        summary,
    })
}
