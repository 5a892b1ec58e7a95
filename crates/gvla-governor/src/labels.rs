//! Labels of eq. 10: ε_90 is the 90th percentile of the base ADE over the training region;
//! a decision is long-tail (y = 1) where its base ADE is ≥ ε_90.

use gvla_core::LongTail;
use gvla_data::ScoredDecision;

use crate::GovernorError;

/// ε_90 of `train` ([`gvla_core::LongTail::fit`], the one long-tail definition).
pub fn epsilon_90(train: &[ScoredDecision]) -> Result<f64, GovernorError> {
    let ades: Vec<f64> = train.iter().map(|r| r.base_ade).collect();
    LongTail::fit(&ades)
        .map(|t| t.epsilon_90)
        .ok_or_else(|| GovernorError::Empty {
            what: "training region (no finite base_ade to take ε_90 of)".into(),
        })
}

/// y = 1 where the decision is long-tail ([`gvla_core::LongTail::contains`], eq. 10).
pub fn labels(rows: &[ScoredDecision], epsilon_90: f64) -> Vec<bool> {
    let tail = LongTail::new(epsilon_90);
    rows.iter().map(|r| tail.contains(r.base_ade)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eps90_and_labels_by_hand() {
        let rows: Vec<ScoredDecision> = (1..=10)
            .map(|i| ScoredDecision {
                base_ade: f64::from(i),
                ..Default::default()
            })
            .collect();
        // numpy.percentile(1..=10, 90) = 9.1
        let e = epsilon_90(&rows).unwrap();
        assert!((e - 9.1).abs() < 1e-12);
        let y = labels(&rows, e);
        assert_eq!(y.iter().filter(|&&b| b).count(), 1);
        assert!(y[9]);
        assert!(epsilon_90(&[]).is_err());
    }
}
