//! A tiny synthetic decision set for tests, examples and benchmarks of the layers above: the
//! ego drives straight at constant speed, or brakes hard behind a lead, and which of the two
//! happens is visible only in the image (a red block), so a policy must read the image to
//! beat constant velocity. One home for it: the policy crate's unit tests and the shared
//! test fixture (`gvla-testkit`) both draw from here.

use crate::{encode_png, DataError, Decision};
use gvla_core::{EventKind, LeadFact, Maneuver, SceneFacts, Waypoint};
use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The front view: grey, with a block that is red where the lead brakes hard.
fn front_view(side: u32, brake: bool) -> RgbImage {
    let mut img = RgbImage::from_pixel(side, side, Rgb([90, 90, 90]));
    let c = if brake {
        Rgb([250, 20, 20])
    } else {
        Rgb([20, 20, 120])
    };
    for y in side / 4..side / 2 {
        for x in side / 4..3 * side / 4 {
            img.put_pixel(x, y, c);
        }
    }
    img
}

/// Scene facts of a lead at 20 m, braking hard or not.
fn facts(v0: f64, brake: bool) -> SceneFacts {
    SceneFacts {
        ego_speed_mps: v0,
        speed_limit_mps: 20.0,
        lane_count: 2,
        lead: Some(LeadFact {
            gap_m: 20.0,
            speed_mps: v0,
            braking: brake,
            emergency: brake,
        }),
        event: if brake {
            EventKind::LeadEmergencyBrake
        } else {
            EventKind::None
        },
        maneuver: if brake {
            Maneuver::SlowDown
        } else {
            Maneuver::KeepLane
        },
        ..SceneFacts::default()
    }
}

/// `n` decisions, 10 per scene, with `side`×`side` images (t_s = 0.25 s, 9 past and 24
/// future waypoints): speed uniform in 6–16 m/s, hard braking (−3 m/s²) with probability 0.4.
pub fn synthetic_decisions(n: usize, seed: u64, side: u32) -> Result<Vec<Decision>, DataError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let dt = 0.25;
    (0..n)
        .map(|i| {
            let v0: f64 = rng.random_range(6.0..16.0);
            let brake = rng.random_bool(0.4);
            let a = if brake { -3.0 } else { 0.0 };
            let history = (0..9)
                .map(|k| Waypoint::new(-v0 * dt * k as f64, 0.0, 0.0))
                .collect();
            let tstop = if a < 0.0 { v0 / -a } else { f64::INFINITY };
            let future = (1..=24)
                .map(|k| {
                    let te = (k as f64 * dt).min(tstop);
                    Waypoint::new(v0 * te + 0.5 * a * te * te, 0.0, 0.0)
                })
                .collect();
            Ok(Decision {
                id: format!("syn-{i:05}"),
                scene_id: format!("syn-{:04}", i / 10),
                region: "us".into(),
                t_s: (i % 10) as f64,
                history,
                future,
                image_png: encode_png(&front_view(side, brake))?,
                facts: facts(v0, brake),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_and_braking_shows_in_the_image() {
        let a = synthetic_decisions(20, 3, 16).unwrap();
        let b = synthetic_decisions(20, 3, 16).unwrap();
        assert_eq!(a.len(), 20);
        assert!(a.iter().zip(&b).all(|(x, y)| x.image_png == y.image_png));
        for d in &a {
            let img = d.image().unwrap();
            let red = img.get_pixel(8, 6)[0] > 200;
            assert_eq!(red, d.facts.event == EventKind::LeadEmergencyBrake);
        }
    }
}
