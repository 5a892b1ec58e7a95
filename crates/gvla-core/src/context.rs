//! The policy input I_t: an image and a checked ego history.

use crate::{CoreError, Horizons, Waypoint};
use image::RgbImage;

/// Largest magnitude of a history value (metres for dx, dy; radians for dθ). A 2 s ego
/// history spans at most a few hundred metres; finite but absurd values (1e40) would
/// overflow the model's f32 features into inf/NaN, so they are refused at the boundary.
pub const MAX_HISTORY_ABS: f64 = 1.0e4;

/// The policy input I_t (eq. 3): the front-view image o_t and the ego history
/// `(u_{t-k|t})_{k=0..H_past-1}` (index k is `u_{t-k|t}`; index 0 is the identity).
#[derive(Debug, Clone)]
pub struct Context {
    image: RgbImage,
    history: Vec<Waypoint>,
}

impl Context {
    /// Checks the history length against the horizons and that every value is finite and
    /// within ±[`MAX_HISTORY_ABS`].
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
        if let Some(index) = history.iter().position(|w| {
            [w.dx, w.dy, w.dtheta]
                .iter()
                .any(|v| v.abs() > MAX_HISTORY_ABS)
        }) {
            return Err(CoreError::OutOfRange {
                field: "history",
                index,
                bound: MAX_HISTORY_ABS,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finite_but_absurd_history_values_are_refused_naming_the_index() {
        let h = Horizons::default();
        let img = RgbImage::new(4, 4);
        let mut history = vec![Waypoint::ZERO; h.past_steps()];
        assert!(Context::new(img.clone(), history.clone(), &h).is_ok());
        history[3].dy = 1e40;
        match Context::new(img.clone(), history.clone(), &h) {
            Err(CoreError::OutOfRange { field, index, .. }) => {
                assert_eq!((field, index), ("history", 3));
            }
            other => panic!("expected OutOfRange, got {other:?}"),
        }
        history[3].dy = -MAX_HISTORY_ABS;
        assert!(Context::new(img, history, &h).is_ok());
    }
}
