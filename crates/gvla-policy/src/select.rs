//! Policy specs for the command line. (Scene splits live in `gvla_data::split_by_scene`, so
//! the governor and evaluation crates use the same rule.)

use crate::api::{Policy, PolicyError};
use crate::baselines::{ConstantVelocity, MeanTrajectory};
use crate::vla::MicroVla;
use gvla_core::Horizons;
use std::path::Path;

/// Opens a policy by spec: `constant-velocity` (or `cv`), a mean-trajectory `.json`
/// file, or a micro VLA checkpoint directory (the latent student π_z where it holds
/// `latent.json`). `horizons` are those of the data the policy will plan on (a dataset's
/// `meta.json`); only the constant-velocity baseline needs them, the others carry their own.
pub fn load_policy(spec: &str, horizons: &Horizons) -> Result<Box<dyn Policy>, PolicyError> {
    match spec {
        "constant-velocity" | "cv" => Ok(Box::new(ConstantVelocity::new(horizons.clone()))),
        _ => {
            let p = Path::new(spec);
            if p.is_dir() && p.join(crate::latent::config::LATENT_FILE).is_file() {
                Ok(Box::new(crate::latent::policy::LatentVla::load(p)?))
            } else if p.is_dir() {
                Ok(Box::new(MicroVla::load(p)?))
            } else if p.extension().is_some_and(|e| e == "json") && p.is_file() {
                Ok(Box::new(MeanTrajectory::load(p)?))
            } else {
                Err(PolicyError::Input(format!(
                    "policy {spec:?}: expected `constant-velocity`, a mean-trajectory .json file or a checkpoint directory"
                )))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::{DecodeOptions, Mode};
    use gvla_core::{Context, Waypoint};

    #[test]
    fn constant_velocity_plans_on_the_given_horizons_and_bad_specs_are_refused() {
        let h = Horizons {
            future_steps: 12,
            ..Horizons::default()
        };
        let cv = load_policy("cv", &h).unwrap();
        let history = vec![Waypoint::ZERO; h.past_steps()];
        let ctx = Context::new(image::RgbImage::new(8, 8), history, &h).unwrap();
        let out = cv
            .plan(&ctx, Mode::Fast, &DecodeOptions::default())
            .unwrap();
        assert_eq!(out.waypoints.len(), 12);
        assert!(load_policy("constant-velocity", &h).is_ok());
        assert!(load_policy("/nonexistent", &h).is_err());
    }
}
