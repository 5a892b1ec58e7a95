//! The policy input I_t: an image and a checked ego history.

use crate::{CoreError, Horizons, Waypoint};
use image::RgbImage;

/// The policy input I_t (eq. 3): the front-view image o_t and the ego history
/// `(u_{t-k|t})_{k=0..H_past-1}` (index k is `u_{t-k|t}`; index 0 is the identity).
#[derive(Debug, Clone)]
pub struct Context {
    image: RgbImage,
    history: Vec<Waypoint>,
}

impl Context {
    /// Checks the history length against the horizons and that every value is finite.
    pub fn new(
        image: RgbImage,
        history: Vec<Waypoint>,
        horizons: &Horizons,
    ) -> Result<Self, CoreError> {
        let expected = horizons.past_steps();
        if history.len() != expected {
            return Err(CoreError::WrongLength {
                field: "history",
                expected,
                got: history.len(),
            });
        }
        if let Some(index) = history.iter().position(|w| !w.is_finite()) {
            return Err(CoreError::NonFinite {
                field: "history",
                index,
            });
        }
        if image.width() == 0 || image.height() == 0 {
            return Err(CoreError::Image("empty image".into()));
        }
        Ok(Self { image, history })
    }

    pub fn image(&self) -> &RgbImage {
        &self.image
    }

    pub fn history(&self) -> &[Waypoint] {
        &self.history
    }
}
