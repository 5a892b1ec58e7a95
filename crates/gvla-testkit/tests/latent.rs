//! The latent tier (issue 11) on the fixture's tiny reasoner: a student distilled in
//! seconds, its decoding deterministic, its readout one parallel forward, its checkpoint
//! and the scored table's latent columns round-tripping, and older tables still loading.
#![allow(clippy::unwrap_used)] // Test helpers: a panic is a test failure.

use gvla_core::{Horizons, NoProgress};
use gvla_policy::{
    load_policy, score_latent, train_latent, DecodeOptions, LatentConfig, LatentTrainConfig,
    LatentVla, Mode, Policy, PolicyError, ScoreOptions, TemplateLabeller,
};
use gvla_testkit::fixture;
use std::path::Path;
use std::sync::OnceLock;

fn cfg(latents: usize) -> LatentTrainConfig {
    LatentTrainConfig {
        latents,
        ..LatentTrainConfig::tiny()
    }
}

fn train_into(dir: &Path, latents: usize) -> gvla_policy::LatentTrainReport {
    gvla_testkit::train_student(&cfg(latents), dir).unwrap()
}

/// A copy of the shared student with a forward counter of its own: the tests of this
/// binary run in parallel, and the shared one's counter also counts the others' calls.
fn own_student() -> LatentVla {
    LatentVla::load(&student().0.path().join("z")).unwrap()
}

/// One student for the tests of this binary (M = 3).
fn student() -> &'static (tempfile::TempDir, LatentVla) {
    static S: OnceLock<(tempfile::TempDir, LatentVla)> = OnceLock::new();
    S.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let rep = train_into(&dir.path().join("z"), 3);
        assert_eq!(rep.epochs.len(), cfg(3).train.epochs);
        assert!(rep
            .epochs
            .iter()
            .all(|e| e.loss_ans.is_finite() && e.val_ade.is_finite()));
        assert!(rep.teacher.decisions == 200 && rep.teacher.rollouts == 2);
        let s = LatentVla::load(&dir.path().join("z")).unwrap();
        (dir, s)
    })
}

#[test]
fn latent_decoding_is_deterministic_and_the_readout_is_one_forward() {
    let s = &own_student();
    let ctxs = &fixture().contexts[200..206];
    let m = s.latent_config().latents;
    let a = s
        .plan(&ctxs[0], Mode::Slow, &DecodeOptions::default())
        .unwrap();
    assert_eq!(a.waypoints.len(), 24);
    assert_eq!((a.tokens.reasoning, a.tokens.action), (m, 24));
    // No token is sampled: another seed and a temperature change nothing.
    let other = DecodeOptions {
        seed: 99,
        temperature: 1.0,
        ..DecodeOptions::default()
    };
    let before = s.forward_calls();
    let b = s.plan(&ctxs[0], Mode::Slow, &other).unwrap();
    assert_eq!(a.waypoints, b.waypoints);
    // Prefill of prefix + SLOW, M latent steps, ONE readout of all 24 waypoints.
    assert_eq!(s.forward_calls() - before, m + 2);
    // The readout does not depend on the batch it is decoded in.
    let batch = s
        .plan_batch(ctxs, Mode::Slow, &DecodeOptions::default())
        .unwrap();
    for (c, p) in ctxs.iter().zip(batch) {
        let alone = s.plan(c, Mode::Slow, &DecodeOptions::default()).unwrap();
        for (x, y) in p.unwrap().plan.waypoints.iter().zip(&alone.waypoints) {
            assert!((x.dx - y.dx).abs() < 1e-3 && (x.dy - y.dy).abs() < 1e-3);
        }
    }
}

#[test]
fn the_shared_prefill_keeps_the_governor_embedding_and_decodes_the_same_plan() {
    let s = &own_student();
    let ctx = &fixture().contexts[210];
    let direct = s.plan(ctx, Mode::Slow, &DecodeOptions::default()).unwrap();
    let before = s.forward_calls();
    let mut pre = s.prefill(ctx).unwrap();
    // The governor embedding is the l_b prefill's final state of the last input token.
    let fast = s
        .backbone()
        .plan(ctx, Mode::Fast, &DecodeOptions::default())
        .unwrap();
    assert_eq!(pre.embedding(), fast.embedding.as_slice());
    let z = pre.decode_slow(&DecodeOptions::default()).unwrap();
    assert_eq!(s.forward_calls() - before, s.latent_config().latents + 2);
    for (x, y) in z.waypoints.iter().zip(&direct.waypoints) {
        assert!((x.dx - y.dx).abs() < 1e-3 && (x.dy - y.dy).abs() < 1e-3);
    }
    assert_eq!(z.embedding, fast.embedding);
    assert_eq!(
        pre.decode_fast(&DecodeOptions::default())
            .unwrap()
            .waypoints,
        fast.waypoints
    );
}

#[test]
fn the_verbalizer_writes_text_that_parses() {
    let (_, s) = student();
    let tok = s.backbone().tokenizer();
    let mut parsed = 0;
    for c in &fixture().contexts[200..212] {
        match s.explain(c) {
            Ok(text) => {
                parsed += 1;
                let ids = tok.encode_text(&text);
                assert!(!ids.is_empty(), "empty explanation");
                assert!(ids.iter().all(|i| tok.word_range().contains(i)), "{text}");
            }
            // Not ending within the cap is an error the caller handles, never a panic.
            Err(PolicyError::Unparseable { .. }) => {}
            Err(e) => panic!("{e}"),
        }
    }
    assert!(parsed >= 9, "only {parsed} of 12 explanations parsed");
}

#[test]
fn training_is_seeded_and_the_checkpoint_round_trips() {
    let (dir, s) = student();
    let again = tempfile::tempdir().unwrap();
    train_into(&again.path().join("z"), 3);
    let t = LatentVla::load(&again.path().join("z")).unwrap();
    let ctx = &fixture().contexts[220];
    let opts = DecodeOptions::default();
    assert_eq!(
        s.plan(ctx, Mode::Slow, &opts).unwrap().waypoints,
        t.plan(ctx, Mode::Slow, &opts).unwrap().waypoints
    );
    // The command-line loader opens a student directory as the latent policy.
    let p = load_policy(dir.path().join("z").to_str().unwrap(), &Horizons::default()).unwrap();
    assert!(p.info().name.ends_with("latent"), "{}", p.info().name);
    let text = std::fs::read_to_string(dir.path().join("z/latent.json")).unwrap();
    let back: LatentConfig = serde_json::from_str(&text).unwrap();
    assert_eq!(&back, s.latent_config());
    assert!(serde_json::from_str::<LatentConfig>(r#"{"latent": 6}"#).is_err());
    // The teacher must be a reasoner.
    let f = fixture();
    let e = train_latent(
        &cfg(2),
        &f.base_dir,
        &f.decisions[..20],
        &f.decisions[200..210],
        &TemplateLabeller,
        &again.path().join("bad"),
        &NoProgress,
    );
    assert!(e.is_err());
}

#[test]
fn scored_table_with_latent_columns_round_trips_and_an_old_table_loads() {
    let (_, s) = student();
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    let decisions = &f.decisions[200..216];
    let opts = DecodeOptions::default();
    let mut rows: Vec<gvla_data::ScoredDecision> = decisions
        .iter()
        .zip(&f.contexts[200..216])
        .map(|(d, c)| {
            let p = f.base.plan(c, Mode::Fast, &opts).unwrap();
            gvla_data::ScoredDecision {
                decision_id: d.id.clone(),
                scene_id: d.scene_id.clone(),
                region: d.region.clone(),
                base_ade: gvla_core::ade(&p.waypoints, &d.future).unwrap(),
                base_latency_ms: p.timings.total_ms,
                embedding: p.embedding,
                base_waypoints: Some(p.waypoints),
                ..Default::default()
            }
        })
        .collect();
    let old = dir.path().join("old.parquet");
    gvla_data::write_scored(&old, &rows).unwrap();
    let so = ScoreOptions {
        batch: 4,
        calibration_calls: 2,
        ..ScoreOptions::default()
    };
    let sum = score_latent(
        s,
        &mut rows,
        decisions,
        &Horizons::default(),
        &so,
        None,
        &NoProgress,
    )
    .unwrap();
    assert_eq!((sum.rows, sum.unparseable, sum.verbalized), (16, 0, 16));
    assert!(sum.latent_latency.prefill_ms > 0.0 && sum.latent_ade_mean.is_some());
    for (r, d) in rows.iter().zip(decisions) {
        assert!(
            r.latent_reasoning.is_some(),
            "the verbalizer fills latent_reasoning"
        );
        let w = r.latent_waypoints.as_ref().unwrap();
        assert!((gvla_core::ade(w, &d.future).unwrap() - r.latent_ade.unwrap()).abs() < 1e-12);
        assert!(r.latent_latency_ms.unwrap() > 0.0 && r.latent_parsed == Some(true));
    }
    let new = dir.path().join("latent.parquet");
    gvla_data::write_scored(&new, &rows).unwrap();
    assert_eq!(gvla_data::read_scored(&new).unwrap(), rows);
    // The table written without latent columns still loads; they read as absent.
    let back = gvla_data::read_scored(&old).unwrap();
    assert!(back
        .iter()
        .all(|r| r.latent_ade.is_none() && r.latent_waypoints.is_none()));
    // A decision without a row to merge into is an error, not a panic.
    let mut none: Vec<gvla_data::ScoredDecision> = Vec::new();
    assert!(score_latent(
        s,
        &mut none,
        decisions,
        &Horizons::default(),
        &so,
        None,
        &NoProgress
    )
    .is_err());
    // A cap verbalises the first decisions only, across batch boundaries (batch 4, cap 5);
    // the plans are the uncapped run's.
    let mut capped = gvla_data::read_scored(&old).unwrap();
    let sum = score_latent(
        s,
        &mut capped,
        decisions,
        &Horizons::default(),
        &so,
        Some(5),
        &NoProgress,
    )
    .unwrap();
    assert_eq!(sum.verbalized, 5);
    for (i, (c, r)) in capped.iter().zip(&rows).enumerate() {
        assert_eq!(c.latent_reasoning.is_some(), i < 5, "row {i}");
        assert_eq!(c.latent_waypoints, r.latent_waypoints, "row {i}");
    }
}

/// Table 6's budget-forced teacher (`bench_tiers`' capped row): answer-only writes no word,
/// the capped teacher at most its cap, then `ACT` and the H waypoints; every call parses,
/// and a cap of 0 is answer-only (one mechanism).
#[test]
fn the_capped_teacher_stops_reasoning_at_its_budget() {
    let f = fixture();
    let teacher = gvla_policy::MicroVla::load(&f.reasoner_dir).unwrap();
    let h = teacher.meta().horizons.future_steps as f64;
    let (_, s) = student();
    let opts = DecodeOptions::default();
    let ctxs = &f.contexts[..3];
    let zero = gvla_policy::bench_tiers(&teacher, s, ctxs, &opts, 0).unwrap();
    assert_eq!(zero.teacher_answer_only.generated_tokens, 1.0 + h);
    assert_eq!(zero.teacher_capped.generated_tokens, 1.0 + h);
    let two = gvla_policy::bench_tiers(&teacher, s, ctxs, &opts, 2).unwrap();
    assert_eq!(two.capped_tokens, 2);
    let n = two.teacher_capped.generated_tokens;
    assert!(n > 1.0 + h && n <= 3.0 + h, "{n}");
    assert!(two.teacher_textual.generated_tokens > n);
    assert_eq!(two.teacher_capped.unparseable, 0);
}
