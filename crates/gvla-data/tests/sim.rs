//! The scenario generator: the expert never collides, scenes are deterministic and
//! order-independent, regions differ, facts agree with the event tags and the images.
#![allow(clippy::unwrap_used, clippy::expect_used)] // Test helpers: a panic is a test failure.

use gvla_core::{EventKind, LightState, NoProgress};
use gvla_data::{
    audit, dataset_stats, load_decisions, simulate_range_to_dir, simulate_scene,
    simulate_scene_range, simulate_scenes, simulate_to_dir, DatasetMeta, Region, SimConfig,
    SCHEMA_VERSION,
};

#[test]
fn expert_never_collides_over_120_scenes_per_region() {
    let cfg = SimConfig::default();
    for region in Region::ALL {
        let r = audit(&cfg, region, 120, 11, &NoProgress).unwrap();
        assert_eq!(r.collisions, 0, "{region}: {:?}", r.collision_scenes);
        assert_eq!(r.decisions, 120 * 13);
    }
}

#[test]
fn parallel_generation_equals_scene_by_scene() {
    let cfg = SimConfig::default();
    let all = simulate_scenes(&cfg, Region::De, 8, 3, &NoProgress).unwrap();
    for (i, s) in all.iter().enumerate() {
        let again = simulate_scene(&cfg, Region::De, i, 3).unwrap();
        assert_eq!(s.decisions, again.decisions, "scene {i}");
    }
    // Scenes of one seed differ from each other.
    assert_ne!(all[0].decisions[0].future, all[1].decisions[0].future);
}

#[test]
fn a_scene_range_continues_the_stream_without_repeating_an_id() {
    let cfg = SimConfig::default();
    let first = simulate_scenes(&cfg, Region::Us, 3, 9, &NoProgress).unwrap();
    let later = simulate_scene_range(&cfg, Region::Us, 2..5, 9, &NoProgress).unwrap();
    // Scene 2 is the same scene in either range, with the same id.
    assert_eq!(first[2].decisions, later[0].decisions);
    assert_eq!(later[2].decisions[0].scene_id, "us-000004");

    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    simulate_to_dir(&cfg, Region::Us, 3, 9, &a, &NoProgress).unwrap();
    let meta = simulate_range_to_dir(&cfg, Region::Us, 3..5, 9, &b, &NoProgress).unwrap();
    assert_eq!((meta.first_scene, meta.scenes), (3, 2));
    let ids = |p: &std::path::Path| -> std::collections::BTreeSet<String> {
        let ds = load_decisions(p).unwrap();
        ds.decisions.into_iter().map(|d| d.scene_id).collect()
    };
    assert!(ids(&a).is_disjoint(&ids(&b)));
    // A dataset from scene 0 writes no `first_scene`, as before the field existed.
    let text = std::fs::read_to_string(a.join("meta.json")).unwrap();
    assert!(!text.contains("first_scene"), "{text}");
    let text = std::fs::read_to_string(b.join("meta.json")).unwrap();
    assert!(text.contains("\"first_scene\": 3"), "{text}");
}

fn stats(region: Region, scenes: usize) -> (gvla_data::DatasetStats, Vec<gvla_data::Decision>) {
    let cfg = SimConfig::default();
    let decisions: Vec<_> = simulate_scenes(&cfg, region, scenes, 5, &NoProgress)
        .unwrap()
        .into_iter()
        .flat_map(|s| s.decisions)
        .collect();
    let meta = DatasetMeta {
        schema_version: SCHEMA_VERSION,
        source: "sim".into(),
        region: region.to_string(),
        horizons: cfg.horizons.clone(),
        image_width: 96,
        image_height: 96,
        seed: Some(5),
        scenes,
        first_scene: 0,
        decisions: decisions.len(),
        generator: Some(cfg),
        import: None,
    };
    (dataset_stats(&meta, &decisions), decisions)
}

#[test]
fn regions_differ_and_the_long_tail_is_rare_in_us() {
    let (us, _) = stats(Region::Us, 150);
    let (de, _) = stats(Region::De, 150);
    assert!(
        us.long_tail_fraction > 0.005 && us.long_tail_fraction < 0.10,
        "us long tail {}",
        us.long_tail_fraction
    );
    assert!(
        de.long_tail_fraction > 2.0 * us.long_tail_fraction,
        "de {} vs us {}",
        de.long_tail_fraction,
        us.long_tail_fraction
    );
    let frac = |s: &gvla_data::DatasetStats, k: &str| s.events[k].fraction;
    assert!(frac(&de, "lane_closure_merge") > 3.0 * frac(&us, "lane_closure_merge"));
    assert!(frac(&de, "pedestrian_crossing") > 3.0 * frac(&us, "pedestrian_crossing"));
    let (us_v, de_v) = (us.speed_mps.unwrap(), de.speed_mps.unwrap());
    assert!(
        de_v.max > us_v.max + 3.0,
        "de highways are faster: {} vs {}",
        de_v.max,
        us_v.max
    );
    assert!(
        de_v.p10 < us_v.p10,
        "de towns are slower: {} vs {}",
        de_v.p10,
        us_v.p10
    );
}

#[test]
fn facts_agree_with_event_tags_and_images() {
    let (_, decisions) = stats(Region::De, 80);
    let mut checked = 0;
    for d in &decisions {
        let f = &d.facts;
        match f.event {
            EventKind::StalledVehicle | EventKind::Debris | EventKind::LaneClosureMerge => {
                assert!(
                    !f.obstacles.is_empty(),
                    "{}: {:?} without an obstacle fact",
                    d.id,
                    f.event
                );
            }
            EventKind::PedestrianCrossing => assert!(!f.pedestrians.is_empty(), "{}", d.id),
            EventKind::LightAmberRed => assert!(f.light.is_some(), "{}", d.id),
            _ => {}
        }
        let img = d.image().unwrap();
        // The ego (white) sits at the bottom centre: ego centre is 8 m above the bottom edge.
        let row = (96.0 * 60.0 / 68.0) as u32;
        let p = img.get_pixel(48, row).0;
        assert!(p.iter().all(|&c| c > 200), "{}: ego pixel {p:?}", d.id);
        // A red light 10–55 m ahead is drawn as a red stop line.
        if let Some(l) = f
            .light
            .as_ref()
            .filter(|l| l.state == LightState::Red && l.distance_m > 10.0 && l.distance_m < 55.0)
        {
            let red = img
                .pixels()
                .filter(|p| p.0[0] > 200 && p.0[1] < 80 && p.0[2] < 80)
                .count();
            assert!(
                red >= 20,
                "{}: red light at {:.1} m, {red} red pixels",
                d.id,
                l.distance_m
            );
            checked += 1;
        }
    }
    assert!(checked > 0, "no red light in view to check");
}
