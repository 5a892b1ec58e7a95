//! The consensus slow mode on a trained tiny reasoner: every path — a single call, the
//! prefilled (hybrid) call, scoring's batched call and the continuous batch — gives the
//! combination of the samples' own single calls, bit for bit.

use crate::api::{DecodeOptions, Mode, PlanOutput, Policy, PolicyError};
use crate::tokens::cot::TemplateLabeller;
use crate::train::base::train_base;
use crate::train::config::TrainConfig;
use crate::train::examples::decision_context;
use crate::train::reasoner::{train_reasoner, ReasonerConfig};
use crate::vla::consensus::{Combine, Consensus};
use crate::vla::micro_vla::MicroVla;
use gvla_core::{Context, Horizons, NoProgress, Waypoint};
use std::sync::OnceLock;

/// A tiny reasoner trained once per test binary, and contexts to plan.
fn trained() -> &'static (tempfile::TempDir, Vec<Context>) {
    static T: OnceLock<(tempfile::TempDir, Vec<Context>)> = OnceLock::new();
    T.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let data = crate::testutil::synthetic(240, 7, 16);
        let (train, val) = data.split_at(200);
        let (b, r) = (dir.path().join("base"), dir.path().join("reasoner"));
        let h = Horizons::default();
        train_base(&TrainConfig::tiny(), &h, train, val, &b, &NoProgress).unwrap();
        let cfg = ReasonerConfig {
            consensus: Consensus::default(),
            ..ReasonerConfig::tiny()
        };
        train_reasoner(
            &cfg,
            &b,
            train,
            None,
            val,
            &TemplateLabeller,
            &r,
            &NoProgress,
        )
        .unwrap();
        let ctxs = val[..8]
            .iter()
            .map(|d| decision_context(d, &h).unwrap())
            .collect();
        (dir, ctxs)
    })
}

/// The reasoner with `samples` chains per slow call, combined by `combine`.
fn reasoner(samples: usize, combine: Combine) -> MicroVla {
    let mut v = MicroVla::load(&trained().0.path().join("reasoner")).unwrap();
    v.meta.consensus = Consensus {
        samples,
        combine,
        ..Consensus::default()
    };
    v
}

fn same(a: &Result<PlanOutput, PolicyError>, b: &Result<PlanOutput, PolicyError>, what: &str) {
    match (a, b) {
        (Ok(a), Ok(b)) => {
            assert_eq!(a.waypoints, b.waypoints, "{what}: waypoints");
            assert_eq!(a.reasoning, b.reasoning, "{what}: reasoning");
            assert_eq!(a.tokens, b.tokens, "{what}: tokens");
        }
        (Err(x), Err(y)) => assert_eq!(x.to_string(), y.to_string(), "{what}"),
        (a, b) => panic!("{what}: {a:?} vs {b:?}"),
    }
}

#[test]
fn a_consensus_call_combines_the_samples_own_single_calls() {
    let opts = DecodeOptions::default();
    let one = reasoner(1, Combine::Mean);
    let mut parsed_some = false;
    for combine in [Combine::Mean, Combine::Medoid] {
        let k = reasoner(4, combine);
        let options = k.meta.consensus.sample_options(Mode::Slow, &opts);
        assert_eq!(options.len(), 4);
        for ctx in &trained().1 {
            let got = k.plan(ctx, Mode::Slow, &opts);
            let samples: Vec<PlanOutput> = options
                .iter()
                .filter_map(|o| one.plan(ctx, Mode::Slow, o).ok())
                .collect();
            let Ok(got) = got else {
                assert!(samples.is_empty(), "a sample parsed, the consensus did not");
                continue;
            };
            parsed_some = true;
            let n = samples.len() as f64;
            let want: Vec<Waypoint> = match combine {
                Combine::Mean => (0..got.waypoints.len())
                    .map(|t| {
                        let m = |f: fn(&Waypoint) -> f64| {
                            samples.iter().map(|p| f(&p.waypoints[t])).sum::<f64>() / n
                        };
                        Waypoint {
                            dx: m(|w| w.dx),
                            dy: m(|w| w.dy),
                            dtheta: m(|w| w.dtheta),
                        }
                    })
                    .collect(),
                Combine::Medoid => {
                    let cost = |p: &PlanOutput| {
                        samples
                            .iter()
                            .map(|q| gvla_core::ade(&p.waypoints, &q.waypoints).unwrap())
                            .sum::<f64>()
                    };
                    let best = samples
                        .iter()
                        .min_by(|a, b| cost(a).total_cmp(&cost(b)))
                        .unwrap();
                    best.waypoints.clone()
                }
            };
            assert_eq!(got.waypoints, want, "{combine:?}");
            // The reasoning shown is one of the samples' chains, and every token is counted.
            assert!(samples.iter().any(|p| p.reasoning == got.reasoning));
            let reasoning: usize = samples.iter().map(|p| p.tokens.reasoning).sum();
            assert!(got.tokens.reasoning >= reasoning);
        }
    }
    assert!(
        parsed_some,
        "no consensus call parsed: the check above proved nothing"
    );
}

#[test]
fn every_path_gives_the_single_calls_consensus() {
    let k = reasoner(3, Combine::Mean);
    let opts = DecodeOptions::default();
    let ctxs = &trained().1;
    let single: Vec<_> = ctxs.iter().map(|c| k.plan(c, Mode::Slow, &opts)).collect();
    // The hybrid's path: prefill under l_b, then the slow decode from the same cache.
    for (c, s) in ctxs.iter().zip(&single) {
        let mut p = k.prefill(c).unwrap();
        same(s, &p.decode_slow(&opts), "prefilled");
    }
    // Scoring's batched path.
    let many = k.plan_many(ctxs, Mode::Slow, &opts, 3).unwrap();
    for (s, m) in single.iter().zip(many) {
        same(s, &m.map(|b| b.plan), "plan_many");
    }
    // The continuous batch, fast decodes beside the slow ones.
    let mut batch = k.decode_batch().unwrap();
    let refs: Vec<&Context> = ctxs.iter().collect();
    let parked = batch.prefill(&refs).unwrap();
    let mut ids = Vec::new();
    for p in &parked {
        ids.push(batch.start(p.id, Mode::Slow, &opts).unwrap());
        batch.start(p.id, Mode::Fast, &opts).unwrap();
    }
    assert_eq!(
        batch.running(),
        4 * ctxs.len(),
        "3 sample rows and 1 fast row each"
    );
    let mut got = std::collections::HashMap::new();
    while batch.running() > 0 {
        got.extend(batch.step().unwrap());
    }
    for (id, s) in ids.iter().zip(&single) {
        same(s, &got[id], "continuous batch");
    }
}

/// The rows checkpoint selection scores are the deployed call's, bit for bit. (This tiny
/// reasoner's plans do not differ between one chain and three, so one chain would pass too
/// here; the full demo's seed 2 is where the two differ: docs/policy.md.)
#[test]
fn checkpoint_selection_decodes_the_slow_mode_as_deployed() {
    let h = Horizons::default();
    let ctxs = &trained().1;
    let future = vec![Waypoint::default(); h.future_steps];
    let futures = vec![future.clone(); ctxs.len()];
    let k = reasoner(3, Combine::Mean);
    let items: Vec<_> = ctxs.iter().map(|c| k.prepare(c)).collect();
    let opts = DecodeOptions::default();
    let deployed: Vec<Option<f64>> = ctxs
        .iter()
        .map(|c| {
            k.plan(c, Mode::Slow, &opts)
                .ok()
                .and_then(|p| gvla_core::ade(&p.waypoints, &future))
        })
        .collect();
    let got = crate::train::validate::val_rows(&k, &items, &futures, Mode::Slow).unwrap();
    assert_eq!(got, deployed);
    assert!(
        got.iter().any(Option::is_some),
        "nothing parsed: proves nothing"
    );
}
