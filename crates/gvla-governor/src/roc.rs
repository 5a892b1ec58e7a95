//! ROC curve, AUROC and AUPRC (average precision), defined exactly as scikit-learn's
//! `roc_curve(drop_intermediate=False)`, `roc_auc_score` and `average_precision_score`
//! (checked against committed scikit-learn fixtures), plus their sample-weighted variants
//! for bootstrap resamples ([`RankedScores`]).

use serde::{Deserialize, Serialize};

use crate::GovernorError;

/// ROC curve: one point per distinct score, from the strictest threshold (+inf, nothing
/// flagged) down to the lowest score (everything flagged). A decision is flagged when its
/// score is `>=` the threshold (scikit-learn's convention for the curve).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Roc {
    pub fpr: Vec<f64>,
    pub tpr: Vec<f64>,
    pub thresholds: Vec<f64>,
}

impl Roc {
    /// Area under the curve by the trapezoidal rule (= `sklearn.metrics.roc_auc_score`).
    pub fn auc(&self) -> f64 {
        self.fpr
            .windows(2)
            .zip(self.tpr.windows(2))
            .map(|(f, t)| (f[1] - f[0]) * (t[1] + t[0]) / 2.0)
            .sum()
    }

    /// At most `n` points spread evenly along the curve (always keeping both ends), for plots
    /// and reports of large test sets.
    pub fn thinned(&self, n: usize) -> Roc {
        let len = self.fpr.len();
        if len <= n || n < 2 {
            return self.clone();
        }
        let idx: Vec<usize> = (0..n).map(|i| i * (len - 1) / (n - 1)).collect();
        Roc {
            fpr: idx.iter().map(|&i| self.fpr[i]).collect(),
            tpr: idx.iter().map(|&i| self.tpr[i]).collect(),
            thresholds: idx.iter().map(|&i| self.thresholds[i]).collect(),
        }
    }
}

/// Every score finite.
pub(crate) fn check_finite(scores: &[f64]) -> Result<(), GovernorError> {
    match scores.iter().position(|s| !s.is_finite()) {
        Some(index) => Err(GovernorError::NonFinite {
            index,
            value: scores[index],
        }),
        None => Ok(()),
    }
}

/// One label per score, every score finite.
pub(crate) fn check_pairs(scores: &[f64], labels: &[bool]) -> Result<(), GovernorError> {
    if scores.len() != labels.len() {
        return Err(GovernorError::Length {
            scores: scores.len(),
            labels: labels.len(),
        });
    }
    check_finite(scores)
}

/// Checks lengths, finiteness and that both classes are present.
pub(crate) fn check_scores(
    scores: &[f64],
    labels: &[bool],
    what: &str,
) -> Result<(), GovernorError> {
    check_pairs(scores, labels)?;
    let positives = labels.iter().filter(|&&y| y).count();
    let negatives = labels.len() - positives;
    if positives == 0 || negatives == 0 {
        return Err(GovernorError::OneClass {
            what: what.to_string(),
            positives,
            negatives,
        });
    }
    Ok(())
}

/// The ROC curve of `scores` (higher = more likely positive) against `labels`.
pub fn roc_curve(scores: &[f64], labels: &[bool]) -> Result<Roc, GovernorError> {
    check_scores(scores, labels, "ROC curve")?;
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let (mut tps, mut fps) = (0.0_f64, 0.0_f64);
    let (mut fpr, mut tpr, mut thr) = (vec![0.0], vec![0.0], vec![f64::INFINITY]);
    for (pos, &i) in order.iter().enumerate() {
        if labels[i] {
            tps += 1.0;
        } else {
            fps += 1.0;
        }
        // A point at the last occurrence of each distinct score (ties move together).
        let last = order.get(pos + 1).is_none_or(|&j| scores[j] != scores[i]);
        if last {
            fpr.push(fps);
            tpr.push(tps);
            thr.push(scores[i]);
        }
    }
    let (nf, nt) = (fps, tps);
    Ok(Roc {
        fpr: fpr.into_iter().map(|x| x / nf).collect(),
        tpr: tpr.into_iter().map(|x| x / nt).collect(),
        thresholds: thr,
    })
}

/// AUROC of `scores` against `labels`.
pub fn auroc(scores: &[f64], labels: &[bool]) -> Result<f64, GovernorError> {
    Ok(roc_curve(scores, labels)?.auc())
}

/// AUPRC as average precision, `sklearn.metrics.average_precision_score`:
/// AP = Σ_k (R_k − R_{k−1}) · P_k over the distinct scores taken as thresholds from the
/// highest down (flagged: score ≥ threshold), with R_0 = 0. A random ranking scores about
/// the positive share, a perfect one 1.
pub fn average_precision(scores: &[f64], labels: &[bool]) -> Result<f64, GovernorError> {
    check_scores(scores, labels, "average precision")?;
    Ok(RankedScores::new(scores, labels)?.auroc_ap(None).1)
}

/// Scores sorted once (highest first, ties grouped), for AUROC and average precision under
/// many weightings: a scene bootstrap resample is the table with each row repeated as often
/// as its scene was drawn, i.e. integer weights (0 = left out).
#[derive(Debug, Clone)]
pub struct RankedScores {
    /// Row indices, highest score first.
    order: Vec<usize>,
    /// `true` at the last position of each group of tied scores.
    group_end: Vec<bool>,
    labels: Vec<bool>,
}

impl RankedScores {
    /// Checks lengths and finiteness (not that both classes are present: a resample may
    /// lack one, which [`RankedScores::auroc_ap`] reports as NaN).
    pub fn new(scores: &[f64], labels: &[bool]) -> Result<Self, GovernorError> {
        check_pairs(scores, labels)?;
        let mut order: Vec<usize> = (0..scores.len()).collect();
        order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
        let group_end = (0..order.len())
            .map(|p| {
                order
                    .get(p + 1)
                    .is_none_or(|&j| scores[j] != scores[order[p]])
            })
            .collect();
        Ok(Self {
            order,
            group_end,
            labels: labels.to_vec(),
        })
    }

    /// (AUROC, average precision) with per-row `weights` (`None`: all 1), as scikit-learn's
    /// `roc_auc_score` / `average_precision_score` with `sample_weight`. NaN where the
    /// weighted positives or negatives sum to 0.
    pub fn auroc_ap(&self, weights: Option<&[f64]>) -> (f64, f64) {
        let w = |i: usize| weights.map_or(1.0, |w| w.get(i).copied().unwrap_or(0.0));
        let (mut tp, mut fp) = (0.0_f64, 0.0_f64);
        let (mut tp_prev, mut fp_prev) = (0.0_f64, 0.0_f64);
        let (mut area, mut ap) = (0.0_f64, 0.0_f64);
        for (p, &i) in self.order.iter().enumerate() {
            if self.labels[i] {
                tp += w(i);
            } else {
                fp += w(i);
            }
            if !self.group_end[p] {
                continue;
            }
            area += (fp - fp_prev) * (tp + tp_prev) / 2.0;
            if tp + fp > 0.0 {
                ap += (tp - tp_prev) * tp / (tp + fp);
            }
            (tp_prev, fp_prev) = (tp, fp);
        }
        if tp <= 0.0 || fp <= 0.0 {
            return (f64::NAN, f64::NAN);
        }
        (area / (tp * fp), ap / tp)
    }
}

/// What routing by `score > threshold` (eq. 8) does on a labelled set.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rates {
    pub tpr: f64,
    pub fpr: f64,
    /// Fraction of all decisions routed to the slow policy.
    pub activation: f64,
    pub positives: usize,
    pub negatives: usize,
}

/// TPR, FPR and activation rate of the rule `score > threshold`. With one class absent its
/// rate is reported as NaN (undefined), never as 0.
pub fn rates_at(scores: &[f64], labels: &[bool], threshold: f64) -> Result<Rates, GovernorError> {
    if scores.len() != labels.len() {
        return Err(GovernorError::Length {
            scores: scores.len(),
            labels: labels.len(),
        });
    }
    let (mut tp, mut fp, mut p) = (0usize, 0usize, 0usize);
    for (&s, &y) in scores.iter().zip(labels) {
        let routed = s > threshold;
        p += usize::from(y);
        tp += usize::from(routed && y);
        fp += usize::from(routed && !y);
    }
    let n = labels.len() - p;
    let div = |a: usize, b: usize| {
        if b == 0 {
            f64::NAN
        } else {
            a as f64 / b as f64
        }
    };
    Ok(Rates {
        tpr: div(tp, p),
        fpr: div(fp, n),
        activation: div(tp + fp, labels.len()),
        positives: p,
        negatives: n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_random_and_tied_scores() {
        let y = [false, false, true, true];
        assert!((auroc(&[0.1, 0.2, 0.8, 0.9], &y).unwrap() - 1.0).abs() < 1e-12);
        assert!((auroc(&[0.9, 0.8, 0.2, 0.1], &y).unwrap()).abs() < 1e-12);
        // All tied: the curve is the diagonal.
        let r = roc_curve(&[0.5; 4], &y).unwrap();
        assert_eq!(r.fpr, vec![0.0, 1.0]);
        assert!((r.auc() - 0.5).abs() < 1e-12);
        assert!(auroc(&[0.1, 0.2], &[true, true]).is_err());
    }

    #[test]
    fn average_precision_by_hand() {
        // Ranked + − + −: AP = ½·1 + ½·⅔ = ⅚; AUROC = 3 of 4 pairs ordered = 0.75.
        let (s, y) = ([0.9, 0.8, 0.7, 0.6], [true, false, true, false]);
        assert!((average_precision(&s, &y).unwrap() - 5.0 / 6.0).abs() < 1e-12);
        let r = RankedScores::new(&s, &y).unwrap();
        let (auc, ap) = r.auroc_ap(None);
        assert!((auc - 0.75).abs() < 1e-12 && (ap - 5.0 / 6.0).abs() < 1e-12);
        // Weight 2 on the first row = that row twice.
        let (auc2, ap2) = r.auroc_ap(Some(&[2.0, 1.0, 1.0, 1.0]));
        let dup = RankedScores::new(
            &[0.9, 0.9, 0.8, 0.7, 0.6],
            &[true, true, false, true, false],
        )
        .unwrap()
        .auroc_ap(None);
        assert!((auc2 - dup.0).abs() < 1e-12 && (ap2 - dup.1).abs() < 1e-12);
        // All tied: AP is the positive share, AUROC ½; one class left: NaN.
        assert!((average_precision(&[0.5; 4], &y).unwrap() - 0.5).abs() < 1e-12);
        assert!(r.auroc_ap(Some(&[1.0, 0.0, 1.0, 0.0])).0.is_nan());
        assert!(average_precision(&[0.1, 0.2], &[true, true]).is_err());
    }

    #[test]
    fn rates_use_strict_inequality() {
        let y = [false, true, false, true];
        let r = rates_at(&[0.5, 0.5, 0.2, 0.9], &y, 0.5).unwrap();
        assert_eq!((r.tpr, r.fpr, r.activation), (0.5, 0.0, 0.25));
    }
}
