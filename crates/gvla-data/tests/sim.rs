//! The scenario generator: the expert never collides, scenes are deterministic and
//! order-independent, regions differ, facts agree with the event tags and the images.
#![allow(clippy::unwrap_used, clippy::expect_used)] // Test helpers: a panic is a test failure.

use gvla_core::{EventKind, LightState, NoProgress};
use gvla_data::{
    audit, dataset_stats, simulate_scene, simulate_scenes, DatasetMeta, Region, SimConfig,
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
