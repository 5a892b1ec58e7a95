//! One decision sample, its image codec (the one PNG/JPEG decoder of the workspace: the
//! policy, the server and the tools all decode through [`decode_image_within`]) and its
//! conversion to the policy input [`Context`].

use crate::DataError;
use gvla_core::{Context, CoreError, Horizons, SceneFacts, Waypoint};
use image::{ImageFormat, ImageReader, RgbImage};
use serde::{Deserialize, Serialize};

/// One decision sample (GovernorVLA §III): what the policy sees at time t and what the
/// expert did next. Stored one per row of `decisions.parquet`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    /// Unique within a dataset, e.g. `us-000042-03`.
    pub id: String,
    pub scene_id: String,
    /// `us`, `de`, or whatever an imported log declares.
    pub region: String,
    /// Decision time within its scene, seconds.
    pub t_s: f64,
    /// H_past waypoints; index k is u_{t-k|t} (index 0 is the identity).
    pub history: Vec<Waypoint>,
    /// H waypoints; index k-1 is u_{t+k|t}.
    pub future: Vec<Waypoint>,
    /// The front-view image o_t, PNG-encoded.
    pub image_png: Vec<u8>,
    /// Privileged facts at t (simulated scenes; imported logs carry defaults).
    pub facts: SceneFacts,
}

impl Decision {
    /// Decodes [`Decision::image_png`].
    pub fn image(&self) -> Result<RgbImage, DataError> {
        decode_image(&self.image_png)
    }

    /// The policy input I_t of this decision under `horizons` (those of its dataset's
    /// `meta.json`): the decoded image and the checked history. Errors name the decision
    /// and the field (`image` or `history`).
    pub fn context(&self, horizons: &Horizons) -> Result<Context, DataError> {
        let err = |field: &'static str, message: String| DataError::Decision {
            id: self.id.clone(),
            field,
            message,
        };
        let img = self.image().map_err(|e| match e {
            DataError::ImageBytes(m) => err("image", m),
            other => err("image", other.to_string()),
        })?;
        Context::new(img, self.history.clone(), horizons).map_err(|e| match e {
            CoreError::Image(m) => err("image", m),
            other => err("history", other.to_string()),
        })
    }
}

/// Decodes PNG or JPEG bytes into an RGB image (no limit on the image size beyond the
/// decoder's default memory limit).
pub fn decode_image(bytes: &[u8]) -> Result<RgbImage, DataError> {
    decode_image_within(bytes, None)
}

/// Decodes PNG or JPEG bytes into an RGB image, refusing (before decoding) any image with a
/// side over `max_side` pixels, so a service is safe from decompression bombs. The format
/// is sniffed from the bytes; the message of [`DataError::ImageBytes`] says what is wrong.
pub fn decode_image_within(bytes: &[u8], max_side: Option<u32>) -> Result<RgbImage, DataError> {
    let mut reader = ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DataError::ImageBytes(format!("cannot read: {e}")))?;
    match reader.format() {
        Some(ImageFormat::Png | ImageFormat::Jpeg) => {}
        Some(other) => {
            return Err(DataError::ImageBytes(format!(
                "{other:?} is not supported (PNG or JPEG)"
            )))
        }
        None => return Err(DataError::ImageBytes("not a PNG or JPEG image".into())),
    }
    if let Some(side) = max_side {
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(side);
        limits.max_image_height = Some(side);
        reader.limits(limits);
    }
    reader
        .decode()
        .map(|img| img.to_rgb8())
        .map_err(|e| DataError::ImageBytes(format!("cannot decode: {e}")))
}

/// Encodes an RGB image as PNG (deterministic: same pixels, same bytes).
pub fn encode_png(img: &RgbImage) -> Result<Vec<u8>, DataError> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, ImageFormat::Png)
        .map_err(|e| DataError::ImageBytes(e.to_string()))?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decision(image_png: Vec<u8>, history: usize) -> Decision {
        Decision {
            id: "us-000001-02".into(),
            scene_id: "us-000001".into(),
            region: "us".into(),
            t_s: 2.0,
            history: vec![Waypoint::ZERO; history],
            future: vec![Waypoint::ZERO; 24],
            image_png,
            facts: SceneFacts::default(),
        }
    }

    fn pixels() -> RgbImage {
        RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8 * 40, y as u8 * 60, 7]))
    }

    #[test]
    fn png_and_jpeg_decode_and_png_keeps_every_pixel() {
        let img = pixels();
        assert_eq!(decode_image(&encode_png(&img).unwrap()).unwrap(), img);
        let mut jpeg = std::io::Cursor::new(Vec::new());
        img.write_to(&mut jpeg, ImageFormat::Jpeg).unwrap();
        let back = decode_image(jpeg.get_ref()).unwrap();
        assert_eq!(back.dimensions(), (5, 3));
    }

    #[test]
    fn bad_bytes_and_oversized_images_are_named() {
        let e = decode_image(b"plain text").unwrap_err().to_string();
        assert!(e.contains("not a PNG or JPEG"), "{e}");
        let e = decode_image(b"\x89PNG\r\n\x1a\nbroken")
            .unwrap_err()
            .to_string();
        assert!(e.contains("cannot decode"), "{e}");
        let png = encode_png(&pixels()).unwrap();
        assert!(decode_image_within(&png, Some(5)).is_ok());
        assert!(decode_image_within(&png, Some(4)).is_err());
    }

    #[test]
    fn context_checks_the_history_against_the_horizons_and_names_the_field() {
        let h = Horizons::default();
        let png = encode_png(&pixels()).unwrap();
        let ctx = decision(png.clone(), 9).context(&h).unwrap();
        assert_eq!(ctx.image(), &pixels());
        assert_eq!(ctx.history().len(), 9);
        let e = decision(png, 8).context(&h).unwrap_err().to_string();
        assert!(e.contains("us-000001-02") && e.contains("history"), "{e}");
        let e = decision(b"x".to_vec(), 9)
            .context(&h)
            .unwrap_err()
            .to_string();
        assert!(e.contains("us-000001-02: image"), "{e}");
    }
}
