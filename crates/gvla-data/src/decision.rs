use crate::DataError;
use gvla_core::{SceneFacts, Waypoint};
use image::RgbImage;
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
}

/// Decodes PNG (or JPEG) bytes into an RGB image.
pub fn decode_image(png: &[u8]) -> Result<RgbImage, DataError> {
    image::load_from_memory(png)
        .map(|img| img.to_rgb8())
        .map_err(|e| DataError::ImageBytes(e.to_string()))
}

/// Encodes an RGB image as PNG (deterministic: same pixels, same bytes).
pub fn encode_png(img: &RgbImage) -> Result<Vec<u8>, DataError> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| DataError::ImageBytes(e.to_string()))?;
    Ok(out.into_inner())
}
