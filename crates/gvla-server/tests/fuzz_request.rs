//! Fuzz target (property-based): the `/v1/plan` request decoder (JSON body, base64 image,
//! PNG/JPEG decoding, history). Damaged bodies and damaged images must give a request or
//! a `FieldError` naming a field, never a panic; valid bodies round-trip through the
//! client encoder (`plan_request_json`). Case counts: `gvla_fuzz` (crates/gvla-fuzz).
#![allow(clippy::unwrap_used, clippy::expect_used)] // Test code: a panic is a failure.

use gvla_fuzz as fuzz;

use gvla_core::{Horizons, Waypoint};
use gvla_hybrid::RouteMode;
use gvla_server::{build_context, parse_plan_request, plan_request_json, REQUEST_FIELDS};
use proptest::prelude::*;
use std::sync::LazyLock;

static PNG: LazyLock<Vec<u8>> = LazyLock::new(|| {
    let img = image::RgbImage::from_fn(12, 9, |x, y| image::Rgb([x as u8 * 20, y as u8 * 25, 7]));
    gvla_data::encode_png(&img).unwrap()
});

fn history() -> Vec<Waypoint> {
    (0..9)
        .map(|k| Waypoint::new(-0.5 * k as f64, 0.01 * k as f64, -0.002))
        .collect()
}

fn body(image: &[u8]) -> Vec<u8> {
    serde_json::to_vec(&plan_request_json(
        image,
        &history(),
        RouteMode::Auto,
        Some(40.0),
    ))
    .unwrap()
}

/// Parses and, when the JSON is accepted, builds the context: errors name a field.
fn decode(bytes: &[u8]) -> Result<(), TestCaseError> {
    let h = Horizons::default();
    match parse_plan_request(bytes, &h) {
        Err(e) => {
            // `body`, a request field, `history[i]`/`history[i][j]`, or the unknown key named.
            let named = e.field == "body"
                || e.field.starts_with("history")
                || REQUEST_FIELDS.contains(&e.field.as_str())
                || e.message.starts_with("unknown field");
            prop_assert!(named && !e.message.is_empty(), "{e:?}");
        }
        Ok(req) => {
            prop_assert_eq!(req.history.len(), h.past_steps());
            if let Err(e) = build_context(&req.image_bytes, req.history, &h) {
                prop_assert!(e.field == "image" || e.field == "history", "{e:?}");
            }
        }
    }
    Ok(())
}

fn mode() -> impl Strategy<Value = RouteMode> {
    prop_oneof![
        Just(RouteMode::Auto),
        Just(RouteMode::Fast),
        Just(RouteMode::Slow)
    ]
}

proptest! {
    #![proptest_config(fuzz::config(400))]

    #[test]
    fn damaged_json_bodies_are_ok_or_a_field_error(muts in fuzz::mutations(4)) {
        decode(&fuzz::apply(&body(&PNG), &muts))?;
    }

    #[test]
    fn damaged_images_are_ok_or_an_image_error(muts in fuzz::mutations(4)) {
        decode(&body(&fuzz::apply(&PNG, &muts)))?;
    }

    #[test]
    fn random_bytes_are_a_body_error(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        decode(&bytes)?;
    }

    #[test]
    fn valid_bodies_round_trip(
        xs in proptest::collection::vec((-1e3f64..1e3, -50f64..50.0, -3.1f64..3.1), 9),
        mode in mode(),
        deadline in proptest::option::of(1.0f64..10_000.0),
    ) {
        let hist: Vec<Waypoint> = xs.iter().map(|&(x, y, t)| Waypoint::new(x, y, t)).collect();
        let b = serde_json::to_vec(&plan_request_json(&PNG, &hist, mode, deadline)).unwrap();
        let req = parse_plan_request(&b, &Horizons::default()).unwrap();
        prop_assert_eq!(&req.image_bytes, &*PNG);
        prop_assert_eq!(&req.history, &hist);
        prop_assert_eq!(req.mode, mode);
        prop_assert_eq!(req.deadline.map(|d| d.as_secs_f64() * 1e3).is_some(), deadline.is_some());
        let ctx = build_context(&req.image_bytes, req.history, &Horizons::default()).unwrap();
        prop_assert_eq!(ctx.image().dimensions(), (12, 9));
    }
}
