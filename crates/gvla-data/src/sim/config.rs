//! Generator configuration. Everything a region is made of lives in [`RegionProfile`], so
//! `us` and `de` differ only in data; the whole config is saved in every dataset's `meta.json`.
//! Every struct refuses unknown fields, so a typo in a config file is an error, not a default.

use crate::{DataError, Region};
use gvla_core::Horizons;
use serde::{Deserialize, Serialize};
use std::borrow::Cow;

/// The front-view raster: ego at the bottom centre, heading up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RasterConfig {
    pub width: u32,
    pub height: u32,
    /// Visible distance ahead of the ego reference point, metres.
    pub ahead_m: f64,
    /// Visible distance behind it, metres.
    pub behind_m: f64,
    /// Visible half-width left and right, metres.
    pub half_width_m: f64,
    /// Render at this many times the size, then box-filter down (anti-aliasing).
    pub supersample: u32,
}

impl Default for RasterConfig {
    fn default() -> Self {
        Self {
            width: 96,
            height: 96,
            ahead_m: 60.0,
            behind_m: 8.0,
            half_width_m: 12.0,
            supersample: 2,
        }
    }
}

/// One road type (highway or urban) in one region.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoadProfile {
    pub lanes_min: u32,
    pub lanes_max: u32,
    pub lane_width_m: f64,
    pub speed_limit_mps: f64,
    /// Desired speed of traffic = limit × N(mean, std), per vehicle.
    pub speed_factor_mean: f64,
    pub speed_factor_std: f64,
    /// Vehicles per km per lane at the start.
    pub density_per_km_lane: f64,
    /// Largest |curvature| of a bend, 1/m.
    pub max_curvature: f64,
    /// Mean spacing of signalised intersections (0 = none).
    pub light_spacing_m: f64,
    /// Probability that a signalised intersection starts red.
    pub red_at_start: f64,
}

/// Marking colours (RGB) and dash pattern of a region.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MarkingStyle {
    pub left_edge: [u8; 3],
    pub lane_line: [u8; 3],
    pub right_edge: [u8; 3],
    /// Temporary markings around lane closures.
    pub works: [u8; 3],
    pub dash_m: f64,
    pub gap_m: f64,
    /// Left edge drawn as a double line (US centre-line style).
    pub double_left_edge: bool,
}

/// Probability per scene of each long-tail event (infeasible ones, e.g. a pedestrian crossing on
/// a highway, fall back to no event).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EventMix {
    pub lead_emergency_brake: f64,
    pub cut_in: f64,
    pub stalled_vehicle: f64,
    pub debris: f64,
    pub pedestrian_crossing: f64,
    pub light_amber_red: f64,
    pub lane_closure_merge: f64,
    pub on_ramp_merge: f64,
}

/// Everything a region is made of: road types, markings, event mix and driver behaviour.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegionProfile {
    pub urban_fraction: f64,
    pub highway: RoadProfile,
    pub urban: RoadProfile,
    pub markings: MarkingStyle,
    pub events: EventMix,
    pub truck_fraction: f64,
    /// Mean IDM time headway of traffic, s.
    pub time_headway_s: f64,
    /// MOBIL politeness factor of traffic.
    pub politeness: f64,
    /// MOBIL bias towards the right lane, m/s² (keep-right rule).
    pub keep_right_bias: f64,
    /// Lane-change duration, s.
    pub lane_change_s: f64,
}

/// The full generator configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    pub horizons: Horizons,
    /// Scene length, s (paper: T_f = 20 s).
    pub scene_s: f64,
    /// Logging and integration rate, Hz (paper: 30 Hz).
    pub log_hz: f64,
    pub raster: RasterConfig,
    pub us: RegionProfile,
    pub de: RegionProfile,
    /// How far the withheld region moves from the training region: `de` scenes are generated
    /// from `us + region_shift · (de − us)`, field by field ([`RegionProfile::between`]).
    /// 1 (the default) = the `de` profile as written; 0 = `de` drawn like `us` (its own scene
    /// seeds). Written only when it is not 1, so the fingerprints of earlier runs hold.
    #[serde(skip_serializing_if = "is_full_shift")]
    pub region_shift: f64,
}

fn is_full_shift(s: &f64) -> bool {
    *s == 1.0
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            horizons: Horizons::default(),
            scene_s: 20.0,
            log_hz: 30.0,
            raster: RasterConfig::default(),
            us: RegionProfile::us(),
            de: RegionProfile::de(),
            region_shift: 1.0,
        }
    }
}

impl SimConfig {
    /// The profile scenes of `region` are drawn from (`de` moved by `region_shift`).
    pub fn profile(&self, region: Region) -> Cow<'_, RegionProfile> {
        match region {
            Region::Us => Cow::Borrowed(&self.us),
            Region::De if self.region_shift == 1.0 => Cow::Borrowed(&self.de),
            Region::De => Cow::Owned(RegionProfile::between(
                &self.us,
                &self.de,
                self.region_shift,
            )),
        }
    }

    /// The settings `us` scenes depend on: everything but `region_shift` (reset to 1), so a
    /// run that only moves `de` keeps its `us` scenes and everything trained on them.
    pub fn for_training_region(&self) -> Self {
        Self {
            region_shift: 1.0,
            ..self.clone()
        }
    }

    /// Checks the invariants once, before any scene is generated.
    pub fn validate(&self) -> Result<(), DataError> {
        self.horizons.validate()?;
        let need = self.horizons.history_s + self.horizons.future_s();
        if !(self.scene_s.is_finite() && self.scene_s >= need) {
            return Err(DataError::Config(format!(
                "scene_s = {} is shorter than history + future = {need} s",
                self.scene_s
            )));
        }
        if !(self.log_hz.is_finite() && self.log_hz >= 4.0 && self.log_hz <= 1000.0) {
            return Err(DataError::Config(format!(
                "log_hz = {} is outside [4, 1000]",
                self.log_hz
            )));
        }
        if !(0.0..=1.0).contains(&self.region_shift) {
            return Err(DataError::Config(format!(
                "region_shift = {} is outside [0, 1]",
                self.region_shift
            )));
        }
        let r = &self.raster;
        if r.width < 8
            || r.height < 8
            || r.width > 1024
            || r.height > 1024
            || r.supersample == 0
            || r.supersample > 4
        {
            return Err(DataError::Config(
                "raster: width/height must be in 8..=1024 and supersample in 1..=4".into(),
            ));
        }
        if !(r.ahead_m > 0.0 && r.behind_m >= 0.0 && r.half_width_m > 0.0) {
            return Err(DataError::Config(
                "raster: ahead_m, half_width_m must be > 0".into(),
            ));
        }
        for (name, p) in [("us", &self.us), ("de", &self.de)] {
            for (road, rp) in [("highway", &p.highway), ("urban", &p.urban)] {
                if rp.lanes_min < 2 || rp.lanes_max < rp.lanes_min || rp.lanes_max > 5 {
                    return Err(DataError::Config(format!(
                        "{name}.{road}: lanes must satisfy 2 <= lanes_min <= lanes_max <= 5"
                    )));
                }
                if !(rp.lane_width_m >= 2.5 && rp.speed_limit_mps > 1.0) {
                    return Err(DataError::Config(format!(
                        "{name}.{road}: lane_width_m >= 2.5 and speed_limit_mps > 1 required"
                    )));
                }
            }
            if !(p.lane_change_s >= 1.0 && p.time_headway_s > 0.3) {
                return Err(DataError::Config(format!(
                    "{name}: lane_change_s >= 1 and time_headway_s > 0.3 required"
                )));
            }
        }
        Ok(())
    }
}

impl RegionProfile {
    /// Training region: wide lanes, moderate speeds, yellow left edge, rare events.
    pub fn us() -> Self {
        Self {
            urban_fraction: 0.35,
            highway: RoadProfile {
                lanes_min: 2,
                lanes_max: 4,
                lane_width_m: 3.7,
                speed_limit_mps: 29.0,
                speed_factor_mean: 1.02,
                speed_factor_std: 0.06,
                density_per_km_lane: 16.0,
                max_curvature: 1.0 / 600.0,
                light_spacing_m: 0.0,
                red_at_start: 0.0,
            },
            urban: RoadProfile {
                lanes_min: 2,
                lanes_max: 3,
                lane_width_m: 3.5,
                speed_limit_mps: 15.6,
                speed_factor_mean: 1.0,
                speed_factor_std: 0.06,
                density_per_km_lane: 20.0,
                max_curvature: 1.0 / 250.0,
                light_spacing_m: 260.0,
                red_at_start: 0.25,
            },
            markings: MarkingStyle {
                left_edge: [250, 200, 20],
                lane_line: [235, 235, 235],
                right_edge: [235, 235, 235],
                works: [255, 140, 0],
                dash_m: 3.0,
                gap_m: 9.0,
                double_left_edge: true,
            },
            events: EventMix {
                lead_emergency_brake: 0.025,
                cut_in: 0.025,
                stalled_vehicle: 0.01,
                debris: 0.01,
                pedestrian_crossing: 0.015,
                light_amber_red: 0.02,
                lane_closure_merge: 0.005,
                on_ramp_merge: 0.015,
            },
            truck_fraction: 0.12,
            time_headway_s: 1.6,
            politeness: 0.3,
            keep_right_bias: 0.0,
            lane_change_s: 4.0,
        }
    }

    /// Withheld region: narrower lanes, faster highways, slower towns, white markings, denser
    /// traffic, keep-right, and far more cut-ins, pedestrians, works and stalled vehicles.
    pub fn de() -> Self {
        Self {
            urban_fraction: 0.5,
            highway: RoadProfile {
                lanes_min: 2,
                lanes_max: 3,
                lane_width_m: 3.25,
                speed_limit_mps: 36.0,
                speed_factor_mean: 0.97,
                speed_factor_std: 0.14,
                density_per_km_lane: 22.0,
                max_curvature: 1.0 / 900.0,
                light_spacing_m: 0.0,
                red_at_start: 0.0,
            },
            urban: RoadProfile {
                lanes_min: 2,
                lanes_max: 2,
                lane_width_m: 3.0,
                speed_limit_mps: 13.9,
                speed_factor_mean: 0.98,
                speed_factor_std: 0.08,
                density_per_km_lane: 28.0,
                max_curvature: 1.0 / 150.0,
                light_spacing_m: 180.0,
                red_at_start: 0.35,
            },
            markings: MarkingStyle {
                left_edge: [240, 240, 240],
                lane_line: [240, 240, 240],
                right_edge: [240, 240, 240],
                works: [250, 210, 0],
                dash_m: 6.0,
                gap_m: 12.0,
                double_left_edge: false,
            },
            events: EventMix {
                lead_emergency_brake: 0.04,
                cut_in: 0.09,
                stalled_vehicle: 0.04,
                debris: 0.02,
                pedestrian_crossing: 0.2,
                light_amber_red: 0.06,
                lane_closure_merge: 0.1,
                on_ramp_merge: 0.05,
            },
            truck_fraction: 0.2,
            time_headway_s: 1.2,
            politeness: 0.2,
            keep_right_bias: 0.4,
            lane_change_s: 3.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn saved_configs_load_and_unknown_fields_are_refused() {
        let cfg = SimConfig::default();
        let json = serde_json::to_value(&cfg).unwrap();
        let back: SimConfig = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(back, cfg);
        // A partial config takes the defaults for the rest.
        let partial: SimConfig = serde_json::from_str(r#"{"scene_s": 30.0}"#).unwrap();
        assert_eq!(partial.scene_s, 30.0);
        assert_eq!(partial.us, cfg.us);
        for (pointer, key) in [
            ("", "scene_len"),
            ("/raster", "widht"),
            ("/us", "urban_share"),
            ("/de/highway", "lanes"),
            ("/us/markings", "colour"),
            ("/de/events", "meteor"),
            ("/horizons", "dt"),
        ] {
            let mut v = json.clone();
            v.pointer_mut(pointer)
                .and_then(|o| o.as_object_mut())
                .unwrap()
                .insert(key.into(), 1.into());
            let e = serde_json::from_value::<SimConfig>(v).unwrap_err();
            assert!(e.to_string().contains(key), "{pointer}: {e}");
        }
    }
}
