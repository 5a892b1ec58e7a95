//! The region-shift strength: a `de` profile part of the way from `us` to the written `de`,
//! so the size of the distribution shift the governor faces is one number in the generator's
//! config (`SimConfig::region_shift`).

use super::config::{EventMix, MarkingStyle, RegionProfile, RoadProfile};

fn lerp(a: f64, b: f64, s: f64) -> f64 {
    a + s * (b - a)
}

/// Counts move with the shift and round to the nearest integer; rounding is monotone, so
/// `lanes_min <= lanes_max` holds between two profiles where it holds in both.
fn lerp_count(a: u32, b: u32, s: f64) -> u32 {
    lerp(f64::from(a), f64::from(b), s).round() as u32
}

/// What has no middle (a switch, "no lights" against a spacing) takes the nearer end.
fn nearer<T: Copy>(a: T, b: T, s: f64) -> T {
    if s < 0.5 {
        a
    } else {
        b
    }
}

fn lerp_rgb(a: [u8; 3], b: [u8; 3], s: f64) -> [u8; 3] {
    std::array::from_fn(|i| lerp(f64::from(a[i]), f64::from(b[i]), s).round() as u8)
}

impl RoadProfile {
    fn between(a: &Self, b: &Self, s: f64) -> Self {
        let spacing = if a.light_spacing_m == 0.0 || b.light_spacing_m == 0.0 {
            nearer(a.light_spacing_m, b.light_spacing_m, s)
        } else {
            lerp(a.light_spacing_m, b.light_spacing_m, s)
        };
        Self {
            lanes_min: lerp_count(a.lanes_min, b.lanes_min, s),
            lanes_max: lerp_count(a.lanes_max, b.lanes_max, s),
            lane_width_m: lerp(a.lane_width_m, b.lane_width_m, s),
            speed_limit_mps: lerp(a.speed_limit_mps, b.speed_limit_mps, s),
            speed_factor_mean: lerp(a.speed_factor_mean, b.speed_factor_mean, s),
            speed_factor_std: lerp(a.speed_factor_std, b.speed_factor_std, s),
            density_per_km_lane: lerp(a.density_per_km_lane, b.density_per_km_lane, s),
            max_curvature: lerp(a.max_curvature, b.max_curvature, s),
            light_spacing_m: spacing,
            red_at_start: lerp(a.red_at_start, b.red_at_start, s),
        }
    }
}

impl MarkingStyle {
    fn between(a: &Self, b: &Self, s: f64) -> Self {
        Self {
            left_edge: lerp_rgb(a.left_edge, b.left_edge, s),
            lane_line: lerp_rgb(a.lane_line, b.lane_line, s),
            right_edge: lerp_rgb(a.right_edge, b.right_edge, s),
            works: lerp_rgb(a.works, b.works, s),
            dash_m: lerp(a.dash_m, b.dash_m, s),
            gap_m: lerp(a.gap_m, b.gap_m, s),
            double_left_edge: nearer(a.double_left_edge, b.double_left_edge, s),
        }
    }
}

impl EventMix {
    fn between(a: &Self, b: &Self, s: f64) -> Self {
        Self {
            lead_emergency_brake: lerp(a.lead_emergency_brake, b.lead_emergency_brake, s),
            cut_in: lerp(a.cut_in, b.cut_in, s),
            stalled_vehicle: lerp(a.stalled_vehicle, b.stalled_vehicle, s),
            debris: lerp(a.debris, b.debris, s),
            pedestrian_crossing: lerp(a.pedestrian_crossing, b.pedestrian_crossing, s),
            light_amber_red: lerp(a.light_amber_red, b.light_amber_red, s),
            lane_closure_merge: lerp(a.lane_closure_merge, b.lane_closure_merge, s),
            on_ramp_merge: lerp(a.on_ramp_merge, b.on_ramp_merge, s),
        }
    }
}

impl RegionProfile {
    /// The profile a fraction `s` of the way from `a` to `b` (0 = `a`, 1 = `b`), field by
    /// field: numbers linearly, counts and colours rounded, switches at the nearer end.
    pub fn between(a: &Self, b: &Self, s: f64) -> Self {
        Self {
            urban_fraction: lerp(a.urban_fraction, b.urban_fraction, s),
            highway: RoadProfile::between(&a.highway, &b.highway, s),
            urban: RoadProfile::between(&a.urban, &b.urban, s),
            markings: MarkingStyle::between(&a.markings, &b.markings, s),
            events: EventMix::between(&a.events, &b.events, s),
            truck_fraction: lerp(a.truck_fraction, b.truck_fraction, s),
            time_headway_s: lerp(a.time_headway_s, b.time_headway_s, s),
            politeness: lerp(a.politeness, b.politeness, s),
            keep_right_bias: lerp(a.keep_right_bias, b.keep_right_bias, s),
            lane_change_s: lerp(a.lane_change_s, b.lane_change_s, s),
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::{simulate_scene, Region, RegionProfile, SimConfig};

    #[test]
    fn the_ends_are_the_two_profiles_and_the_middle_lies_between() {
        let (us, de) = (RegionProfile::us(), RegionProfile::de());
        assert_eq!(RegionProfile::between(&us, &de, 0.0), us);
        assert_eq!(RegionProfile::between(&us, &de, 1.0), de);
        let mid = RegionProfile::between(&us, &de, 0.5);
        assert!((mid.events.cut_in - 0.5 * (us.events.cut_in + de.events.cut_in)).abs() < 1e-12);
        assert_eq!(mid.highway.lanes_max, 4); // 3.5 rounds up
        assert_eq!(mid.urban.light_spacing_m, 220.0);
        // No lights on either highway: none in between either.
        assert_eq!(mid.highway.light_spacing_m, 0.0);
        assert!(!mid.markings.double_left_edge);
        let quarter = RegionProfile::between(&us, &de, 0.25);
        assert!(quarter.markings.double_left_edge);
    }

    #[test]
    fn the_shift_moves_de_only_and_is_checked() {
        let full = SimConfig::default();
        assert_eq!(*full.profile(Region::De), full.de);
        let half = SimConfig {
            region_shift: 0.5,
            ..SimConfig::default()
        };
        assert_eq!(*half.profile(Region::Us), full.us);
        assert_eq!(
            *half.profile(Region::De),
            RegionProfile::between(&full.us, &full.de, 0.5)
        );
        // `us` scenes do not depend on the shift; `de` scenes do.
        let us_a = simulate_scene(&full, Region::Us, 3, 7).unwrap();
        let us_b = simulate_scene(&half, Region::Us, 3, 7).unwrap();
        assert_eq!(us_a.decisions, us_b.decisions);
        let de_a = simulate_scene(&full, Region::De, 3, 7).unwrap();
        let de_b = simulate_scene(&half, Region::De, 3, 7).unwrap();
        assert_ne!(de_a.decisions, de_b.decisions);
        assert_eq!(half.for_training_region(), full);
        for bad in [-0.1, 1.5, f64::NAN] {
            let cfg = SimConfig {
                region_shift: bad,
                ..SimConfig::default()
            };
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains("region_shift"), "{e}");
        }
    }

    #[test]
    fn a_full_shift_is_not_written_so_earlier_configs_hash_the_same() {
        let json = serde_json::to_value(SimConfig::default()).unwrap();
        assert!(json.get("region_shift").is_none());
        let half = SimConfig {
            region_shift: 0.5,
            ..SimConfig::default()
        };
        let json = serde_json::to_value(&half).unwrap();
        assert_eq!(json["region_shift"], 0.5);
        let back: SimConfig = serde_json::from_value(json).unwrap();
        assert_eq!(back, half);
    }
}
