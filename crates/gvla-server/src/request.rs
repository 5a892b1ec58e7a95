//! The `/v1/plan` request, parsed once at the boundary into typed values. Every error
//! names the field (JSON pointer style, e.g. `history[3][1]`) so a client can fix it.

use base64::Engine;
use gvla_core::{Context, Horizons, Waypoint, MAX_HISTORY_ABS};
use gvla_hybrid::RouteMode;
use serde_json::{Map, Value};
use std::time::Duration;

/// Fields `/v1/plan` accepts; anything else is refused, so typos do not pass silently.
pub const REQUEST_FIELDS: [&str; 4] = ["image", "history", "mode", "deadline_ms"];

/// Largest decoded image side, pixels (decompression bombs are refused before decoding).
pub const MAX_IMAGE_SIDE: u32 = 4096;

/// A 400 answer: which field is wrong and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct FieldError {
    pub field: String,
    pub message: String,
}

fn field_err(field: impl Into<String>, message: impl Into<String>) -> FieldError {
    FieldError {
        field: field.into(),
        message: message.into(),
    }
}

/// A request whose JSON is valid; the image is still encoded (decoding is CPU work and
/// runs on the blocking pool).
#[derive(Debug, Clone)]
pub struct PlanRequest {
    pub image_bytes: Vec<u8>,
    pub history: Vec<Waypoint>,
    pub mode: RouteMode,
    pub deadline: Option<Duration>,
}

/// Parses the body of `POST /v1/plan`.
pub fn parse_plan_request(body: &[u8], horizons: &Horizons) -> Result<PlanRequest, FieldError> {
    let value: Value = serde_json::from_slice(body)
        .map_err(|e| field_err("body", format!("not valid JSON: {e}")))?;
    let Value::Object(obj) = value else {
        return Err(field_err("body", "expected a JSON object"));
    };
    if let Some(unknown) = obj.keys().find(|k| !REQUEST_FIELDS.contains(&k.as_str())) {
        return Err(field_err(
            unknown.clone(),
            format!(
                "unknown field (expected one of {})",
                REQUEST_FIELDS.join(", ")
            ),
        ));
    }
    Ok(PlanRequest {
        image_bytes: parse_image_field(&obj)?,
        history: parse_history(&obj, horizons.past_steps())?,
        mode: parse_mode(&obj)?,
        deadline: parse_deadline(&obj)?,
    })
}

fn parse_image_field(obj: &Map<String, Value>) -> Result<Vec<u8>, FieldError> {
    let s = match obj.get("image") {
        None => return Err(field_err("image", "missing (base64 PNG or JPEG)")),
        Some(Value::String(s)) => s.as_str(),
        Some(_) => return Err(field_err("image", "expected a base64 string")),
    };
    // Accept a data URL as browsers produce it.
    let payload = match s.split_once(";base64,") {
        Some((prefix, rest)) if prefix.starts_with("data:") => rest,
        _ => s,
    };
    base64::engine::general_purpose::STANDARD
        .decode(payload.trim())
        .map_err(|e| field_err("image", format!("not valid base64: {e}")))
}

fn parse_history(obj: &Map<String, Value>, expected: usize) -> Result<Vec<Waypoint>, FieldError> {
    let rows = match obj.get("history") {
        None => return Err(field_err("history", "missing")),
        Some(Value::Array(rows)) => rows,
        Some(_) => {
            return Err(field_err(
                "history",
                "expected an array of [dx, dy, dtheta]",
            ))
        }
    };
    if rows.len() != expected {
        return Err(field_err(
            "history",
            format!("expected {expected} waypoints, got {}", rows.len()),
        ));
    }
    rows.iter()
        .enumerate()
        .map(|(i, row)| {
            let field = format!("history[{i}]");
            let Value::Array(xs) = row else {
                return Err(field_err(field, "expected [dx, dy, dtheta]"));
            };
            if xs.len() != 3 {
                return Err(field_err(
                    field,
                    format!("expected 3 numbers, got {}", xs.len()),
                ));
            }
            let mut v = [0.0f64; 3];
            for (j, x) in xs.iter().enumerate() {
                v[j] = x
                    .as_f64()
                    .filter(|f| f.is_finite() && f.abs() <= MAX_HISTORY_ABS)
                    .ok_or_else(|| {
                        field_err(
                            format!("history[{i}][{j}]"),
                            format!("expected a finite number within ±{MAX_HISTORY_ABS}"),
                        )
                    })?;
            }
            Ok(Waypoint::new(v[0], v[1], v[2]))
        })
        .collect()
}

fn parse_mode(obj: &Map<String, Value>) -> Result<RouteMode, FieldError> {
    match obj.get("mode") {
        None | Some(Value::Null) => Ok(RouteMode::Auto),
        Some(Value::String(s)) => RouteMode::parse(s).ok_or_else(|| {
            field_err(
                "mode",
                format!("unknown mode {s:?} (expected auto, fast, slow or latent)"),
            )
        }),
        Some(_) => Err(field_err(
            "mode",
            "expected \"auto\", \"fast\", \"slow\" or \"latent\"",
        )),
    }
}

fn parse_deadline(obj: &Map<String, Value>) -> Result<Option<Duration>, FieldError> {
    match obj.get("deadline_ms") {
        None | Some(Value::Null) => Ok(None),
        Some(v) => {
            let ms = v
                .as_f64()
                .filter(|ms| ms.is_finite() && *ms > 0.0 && *ms <= 3.6e6)
                .ok_or_else(|| {
                    field_err(
                        "deadline_ms",
                        "expected a number of milliseconds in (0, 3600000]",
                    )
                })?;
            Ok(Some(Duration::from_secs_f64(ms / 1e3)))
        }
    }
}

/// The client side of the wire format: a `/v1/plan` body for an encoded image (PNG or
/// JPEG bytes) and a history (used by the load test's request files and by clients).
pub fn plan_request_json(
    image: &[u8],
    history: &[Waypoint],
    mode: RouteMode,
    deadline_ms: Option<f64>,
) -> Value {
    let mut body = serde_json::json!({
        "image": base64::engine::general_purpose::STANDARD.encode(image),
        "history": history.iter().map(|w| [w.dx, w.dy, w.dtheta]).collect::<Vec<_>>(),
        "mode": mode.as_str(),
    });
    if let Some(ms) = deadline_ms {
        body["deadline_ms"] = serde_json::json!(ms);
    }
    body
}

/// Decodes the image (PNG or JPEG, sides <= [`MAX_IMAGE_SIDE`]) and builds the policy
/// context. Errors name `image` or `history`.
pub fn build_context(
    image_bytes: &[u8],
    history: Vec<Waypoint>,
    horizons: &Horizons,
) -> Result<Context, FieldError> {
    // The workspace's one decoder (the one the policy trains on), with the service's limit.
    let img =
        gvla_data::decode_image_within(image_bytes, Some(MAX_IMAGE_SIDE)).map_err(|e| match e {
            gvla_data::DataError::ImageBytes(m) => field_err("image", m),
            other => field_err("image", other.to_string()),
        })?;
    Context::new(img, history, horizons).map_err(|e| match e {
        gvla_core::CoreError::Image(m) => field_err("image", m),
        other => field_err("history", other.to_string()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png_b64() -> String {
        let img = image::RgbImage::from_pixel(4, 3, image::Rgb([10, 20, 30]));
        let mut bytes = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
        base64::engine::general_purpose::STANDARD.encode(bytes)
    }

    fn body(history: Value, extra: &[(&str, Value)]) -> Vec<u8> {
        let mut obj = serde_json::json!({"image": png_b64(), "history": history});
        for (k, v) in extra {
            obj[*k] = v.clone();
        }
        serde_json::to_vec(&obj).unwrap()
    }

    fn history9() -> Value {
        Value::Array(
            (0..9)
                .map(|k| serde_json::json!([-(k as f64), 0.0, 0.0]))
                .collect(),
        )
    }

    #[test]
    fn valid_request_parses_and_builds_a_context() {
        let h = Horizons::default();
        let req = parse_plan_request(
            &body(
                history9(),
                &[("mode", "slow".into()), ("deadline_ms", 50.into())],
            ),
            &h,
        )
        .unwrap();
        assert_eq!(req.mode, RouteMode::Slow);
        assert_eq!(req.deadline, Some(Duration::from_millis(50)));
        assert_eq!(req.history[3], Waypoint::new(-3.0, 0.0, 0.0));
        let ctx = build_context(&req.image_bytes, req.history, &h).unwrap();
        assert_eq!(ctx.image().dimensions(), (4, 3));
    }

    #[test]
    fn client_body_round_trips_through_the_parser() {
        let h = Horizons::default();
        let img = image::RgbImage::from_pixel(4, 3, image::Rgb([1, 2, 3]));
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let hist: Vec<Waypoint> = (0..9)
            .map(|k| Waypoint::new(-0.5 * k as f64, 0.01, -0.002))
            .collect();
        let body = plan_request_json(&png, &hist, RouteMode::Fast, Some(25.0));
        let req = parse_plan_request(&serde_json::to_vec(&body).unwrap(), &h).unwrap();
        assert_eq!(req.image_bytes, png);
        assert_eq!(req.history, hist);
        assert_eq!(req.mode, RouteMode::Fast);
        assert_eq!(req.deadline, Some(Duration::from_millis(25)));
    }

    #[test]
    fn errors_name_the_field() {
        let h = Horizons::default();
        let field = |b: Vec<u8>| parse_plan_request(&b, &h).unwrap_err().field;
        assert_eq!(field(b"{not json".to_vec()), "body");
        assert_eq!(field(b"[1,2]".to_vec()), "body");
        assert_eq!(field(body(serde_json::json!([[0, 0, 0]]), &[])), "history");
        let mut bad = history9();
        bad[4][2] = "x".into();
        assert_eq!(field(body(bad, &[])), "history[4][2]");
        let mut short = history9();
        short[7] = serde_json::json!([1.0, 2.0]);
        assert_eq!(field(body(short, &[])), "history[7]");
        assert_eq!(
            field(body(history9(), &[("mode", "medium".into())])),
            "mode"
        );
        assert_eq!(
            field(body(history9(), &[("deadline_ms", (-5).into())])),
            "deadline_ms"
        );
        assert_eq!(field(body(history9(), &[("colour", 1.into())])), "colour");
        assert_eq!(
            field(
                serde_json::to_vec(&serde_json::json!({"image": "%%%", "history": history9()}))
                    .unwrap()
            ),
            "image"
        );
        assert_eq!(
            field(serde_json::to_vec(&serde_json::json!({"history": history9()})).unwrap()),
            "image"
        );
    }

    #[test]
    fn undecodable_image_is_an_image_error() {
        let h = Horizons::default();
        let err =
            build_context(b"\x89PNG\r\n\x1a\nbroken", vec![Waypoint::ZERO; 9], &h).unwrap_err();
        assert_eq!(err.field, "image");
        let err = build_context(b"plain text", vec![Waypoint::ZERO; 9], &h).unwrap_err();
        assert_eq!(err.field, "image");
    }
}
