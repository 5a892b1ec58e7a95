//! Synthetic decisions for unit tests: whether the lead brakes is visible only in the
//! image (a bright red block), so a policy must read the image to beat constant velocity.

use gvla_core::{EventKind, LeadFact, Maneuver, SceneFacts, Waypoint};
use gvla_data::Decision;
use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn png(img: &RgbImage) -> Vec<u8> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png).unwrap();
    buf.into_inner()
}

pub fn synthetic(n: usize, seed: u64, side: u32) -> Vec<Decision> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let dt = 0.25;
    (0..n)
        .map(|i| {
            let v0: f64 = rng.random_range(6.0..16.0);
            let brake = rng.random_bool(0.4);
            let a = if brake { -3.0 } else { 0.0 };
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
            let history = (0..9)
                .map(|k| Waypoint::new(-v0 * dt * k as f64, 0.0, 0.0))
                .collect();
            let future = (1..=24)
                .map(|k| {
                    let t = k as f64 * dt;
                    let tstop = if a < 0.0 { v0 / -a } else { f64::INFINITY };
                    let te = t.min(tstop);
                    Waypoint::new(v0 * te + 0.5 * a * te * te, 0.0, 0.0)
                })
                .collect();
            Decision {
                id: format!("syn-{i:05}"),
                scene_id: format!("syn-{:04}", i / 10),
                region: "us".into(),
                t_s: (i % 10) as f64,
                history,
                future,
                image_png: png(&img),
                facts: SceneFacts {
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
                },
            }
        })
        .collect()
}
