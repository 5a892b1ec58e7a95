//! Trajectory metrics (ADE, FDE) and the summary statistics every report uses (mean,
//! median, numpy-linear percentile).

use crate::Waypoint;

/// Average displacement error over the xy part of the waypoints (eq. 9). Heading is excluded.
/// Returns `None` when the lengths differ or are zero.
pub fn ade(pred: &[Waypoint], truth: &[Waypoint]) -> Option<f64> {
    if pred.len() != truth.len() || pred.is_empty() {
        return None;
    }
    let sum: f64 = pred.iter().zip(truth).map(|(p, t)| p.xy_dist(t)).sum();
    Some(sum / pred.len() as f64)
}

/// Final displacement error: xy distance at the last waypoint.
pub fn fde(pred: &[Waypoint], truth: &[Waypoint]) -> Option<f64> {
    if pred.len() != truth.len() || pred.is_empty() {
        return None;
    }
    let (p, t) = (pred.last()?, truth.last()?);
    Some(p.xy_dist(t))
}

pub fn mean(xs: &[f64]) -> Option<f64> {
    if xs.is_empty() {
        None
    } else {
        Some(xs.iter().sum::<f64>() / xs.len() as f64)
    }
}

pub fn median(xs: &[f64]) -> Option<f64> {
    percentile(xs, 50.0)
}

/// The q-th percentile (0..=100) with linear interpolation between order statistics,
/// identical to `numpy.percentile(xs, q)` (its default "linear" method).
/// Returns `None` for an empty slice, a NaN in the data or q outside [0, 100].
pub fn percentile(xs: &[f64], q: f64) -> Option<f64> {
    if xs.is_empty() || !(0.0..=100.0).contains(&q) || xs.iter().any(|x| x.is_nan()) {
        return None;
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let pos = q / 100.0 * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    let frac = pos - lo as f64;
    Some(v[lo] + (v[hi] - v[lo]) * frac)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ade_fde_by_hand() {
        let truth = [
            Waypoint::new(1.0, 0.0, 0.0),
            Waypoint::new(2.0, 0.0, 0.0),
            Waypoint::new(3.0, 0.0, 0.0),
        ];
        // Errors: 0 (exact), 3-4-5 triangle = 5, heading-only difference = 0.
        let pred = [
            Waypoint::new(1.0, 0.0, 0.3),
            Waypoint::new(5.0, 4.0, 0.0),
            Waypoint::new(3.0, 0.0, 1.0),
        ];
        assert!((ade(&pred, &truth).unwrap() - 5.0 / 3.0).abs() < 1e-12);
        assert!(fde(&pred, &truth).unwrap().abs() < 1e-12);
        assert!(ade(&pred[..2], &truth).is_none());
    }

    #[test]
    fn percentile_matches_numpy_linear() {
        // numpy.percentile([3, 1, 4, 1, 5, 9, 2, 6], [0, 10, 50, 90, 100])
        //   -> [1.0, 1.0, 3.5, 6.9, 9.0]
        let xs = [3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0];
        let want = [
            (0.0, 1.0),
            (10.0, 1.0),
            (50.0, 3.5),
            (90.0, 6.9),
            (100.0, 9.0),
        ];
        for (q, w) in want {
            assert!((percentile(&xs, q).unwrap() - w).abs() < 1e-12, "q={q}");
        }
        assert!(percentile(&[], 50.0).is_none());
        assert!(percentile(&[1.0, f64::NAN], 50.0).is_none());
    }
}
