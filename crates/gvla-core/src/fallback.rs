//! THE slow-fallback rule (GovernorVLA §III, the anytime property): where the slow policy's
//! output does not parse, the decision takes the fast plan, after paying for the attempt.
//! Offline reports (scoring, the reasoner's checkpoint selection and its long-tail report)
//! apply it to ADEs through [`slow_or_fallback`]; the online runtime (`gvla-hybrid`'s
//! `run_slow`) applies it to plans, with the deadline and model errors as further reasons.
//! Under it lies the fast-fallback rule (`gvla_policy::fast_fallback`): a fast output that
//! does not parse takes the constant-velocity plan of the history, so every decision has a
//! plan.

/// The outcome of a slow call under the fallback rule: `slow` where it parsed (`Some`),
/// else the fast plan's `fast`.
pub fn slow_or_fallback<T>(slow: Option<T>, fast: T) -> T {
    slow.unwrap_or(fast)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unparsed_slow_output_takes_the_fast_outcome() {
        assert_eq!(slow_or_fallback(Some(1.5), 3.0), 1.5);
        assert_eq!(slow_or_fallback(None, 3.0), 3.0);
    }
}
