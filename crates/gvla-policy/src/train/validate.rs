//! Validation during training: ADE per validation decision in either mode, and the
//! reasoner's checkpoint-selection score over them.

use crate::api::{DecodeOptions, Mode, PolicyError};
use crate::inputs::Prepared;
use crate::train::checkpoint::BEST_WEIGHTS;
use crate::train::run::Job;
use crate::vla::micro_vla::MicroVla;
use gvla_core::Waypoint;
use std::path::Path;

/// Checkpoint selection of the reasoner on validation slow ADE: the kept epoch minimises
/// ½·(slow/base mean ADE on the validation long tail) + ½·(slow/base mean ADE on all
/// validation rows), an unparseable slow row counting at the base plan's ADE (the hybrid's
/// fallback). The first term is the gain where π_s is called for, the second the cost of
/// a false call, in equal parts.
pub(crate) struct Selection {
    /// The base policy's ADE on each validation item.
    pub base_ade: Vec<f64>,
    /// The long tail (ε_90 of the training decisions).
    pub long_tail: gvla_core::LongTail,
}

impl Selection {
    /// (score, slow ADE per row with the fallback applied, parse rate).
    fn score(&self, slow: &[Option<f64>]) -> (f64, Vec<f64>, f64) {
        let s: Vec<f64> = slow
            .iter()
            .zip(&self.base_ade)
            .map(|(s, &b)| gvla_core::slow_or_fallback(*s, b))
            .collect();
        let parsed = slow.iter().filter(|s| s.is_some()).count() as f64 / slow.len().max(1) as f64;
        let ratio = |keep: &dyn Fn(usize) -> bool| {
            let idx: Vec<usize> = (0..s.len()).filter(|&i| keep(i)).collect();
            let sum = |v: &[f64]| idx.iter().map(|&i| v[i]).sum::<f64>();
            if idx.is_empty() {
                1.0
            } else {
                sum(&s) / sum(&self.base_ade).max(1e-9)
            }
        };
        let tail = ratio(&|i| self.long_tail.contains(self.base_ade[i]));
        let all = ratio(&|_| true);
        (0.5 * tail + 0.5 * all, s, parsed)
    }
}

/// ADE of `vla` on each prepared validation item under `mode`; `None` where the output did
/// not parse. Decoded as the policy answers a caller — a slow decision as the consensus of
/// its samples (`vla::consensus`) — so checkpoint selection keeps the epoch whose deployed
/// slow mode is best: selected on one greedy chain, an early epoch whose sampled chains were
/// still poor could be kept (session 16: seed 2's kept epoch 1 was +9 % on its selection rows
/// as deployed against −0.5 % with one chain). 64 items at a time.
pub(crate) fn val_rows(
    vla: &MicroVla,
    items: &[Prepared],
    future: &[Vec<Waypoint>],
    mode: Mode,
) -> Result<Vec<Option<f64>>, PolicyError> {
    let opts = DecodeOptions::default();
    let mut out = Vec::with_capacity(items.len());
    for (chunk, fut) in items.chunks(64).zip(future.chunks(64)) {
        let plans = vla.plan_prepared(chunk, mode, &opts)?;
        out.extend(
            plans
                .into_iter()
                .zip(fut)
                .map(|(p, f)| p.ok().and_then(|p| gvla_core::ade(&p.plan.waypoints, f))),
        );
    }
    Ok(out)
}

/// Mean ADE of `vla` over the rows that parsed, and the number that did not.
pub(crate) fn val_ade(
    vla: &MicroVla,
    items: &[Prepared],
    future: &[Vec<Waypoint>],
    mode: Mode,
) -> Result<(f64, usize), PolicyError> {
    let rows = val_rows(vla, items, future, mode)?;
    let ok: Vec<f64> = rows.iter().flatten().copied().collect();
    Ok((
        gvla_core::mean(&ok).unwrap_or(f64::NAN),
        rows.len() - ok.len(),
    ))
}

/// An epoch's validation numbers (see [`EpochReport`]).
pub(crate) struct EpochVal {
    pub fast: f64,
    pub slow: Option<f64>,
    pub parse: Option<f64>,
    pub selection: Option<f64>,
}

/// Validates the current weights (fast, and slow where `slow_val`); under checkpoint
/// selection, keeps them in `ck_dir` when they score best so far.
pub(crate) fn validate_epoch(
    job: &mut Job<'_>,
    ck_dir: &Path,
    epoch: usize,
    slow_val: bool,
) -> Result<EpochVal, PolicyError> {
    let vla = MicroVla::from_parts(
        job.cfg.model.clone(),
        &job.params,
        job.tok.clone(),
        job.book.clone(),
        job.meta.clone(),
    )?;
    let (fast, _) = val_ade(&vla, job.val_items, job.val_future, Mode::Fast)?;
    let (mut slow, mut parse, mut selection) = (None, None, None);
    if slow_val {
        let rows = val_rows(&vla, job.val_items, job.val_future, Mode::Slow)?;
        if let Some(s) = &job.selection {
            let (score, fell_back, p) = s.score(&rows);
            slow = gvla_core::mean(&fell_back);
            (parse, selection) = (Some(p), Some(score));
        } else {
            slow = gvla_core::mean(&rows.iter().flatten().copied().collect::<Vec<_>>());
        }
    }
    if let Some(score) = selection {
        let best = job
            .report
            .epochs
            .iter()
            .filter_map(|e| e.selection_score)
            .fold(f64::INFINITY, f64::min);
        if score < best {
            job.params.save(&ck_dir.join(BEST_WEIGHTS))?;
            job.report.selected_epoch = Some(epoch + 1);
        }
    }
    Ok(EpochVal {
        fast,
        slow,
        parse,
        selection,
    })
}
