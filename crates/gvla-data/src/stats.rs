//! `gvla data stats`: what a dataset contains — counts, event and manoeuvre frequencies,
//! speed, curvature and motion distributions.

use crate::{DatasetMeta, Decision};
use gvla_core::{mean, percentile};
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};

/// Mean and quantiles of one quantity.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Summary {
    pub mean: f64,
    pub p10: f64,
    pub p50: f64,
    pub p90: f64,
    pub min: f64,
    pub max: f64,
}

impl Summary {
    pub fn of(xs: &[f64]) -> Option<Self> {
        Some(Self {
            mean: mean(xs)?,
            p10: percentile(xs, 10.0)?,
            p50: percentile(xs, 50.0)?,
            p90: percentile(xs, 90.0)?,
            min: percentile(xs, 0.0)?,
            max: percentile(xs, 100.0)?,
        })
    }
}

/// A count and its share of all decisions.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Share {
    pub count: usize,
    pub fraction: f64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct DatasetStats {
    pub region: String,
    pub source: String,
    pub scenes: usize,
    pub decisions: usize,
    /// Share of decisions tagged with a long-tail event (anything but `none`).
    pub long_tail_fraction: f64,
    pub events: BTreeMap<String, Share>,
    pub maneuvers: BTreeMap<String, Share>,
    pub urban_fraction: f64,
    pub lane_count: BTreeMap<u32, Share>,
    pub with_lead_fraction: f64,
    pub with_pedestrians_fraction: f64,
    /// Ego speed at t, m/s.
    pub speed_mps: Option<Summary>,
    /// Speed histogram: bin start (m/s, 2.5 m/s wide) → count.
    pub speed_histogram: BTreeMap<String, usize>,
    /// |curvature| of the road 20 m ahead, 1/m.
    pub abs_curvature: Option<Summary>,
    /// Distance covered over the future horizon (|u_{t+H|t}|), m.
    pub future_distance_m: Option<Summary>,
    /// |Δy| at the end of the future horizon, m.
    pub future_abs_lateral_m: Option<Summary>,
    /// |Δθ| at the end of the future horizon, degrees.
    pub future_abs_heading_deg: Option<Summary>,
}

fn shares<K: Ord>(counts: BTreeMap<K, usize>, n: usize) -> BTreeMap<K, Share> {
    counts
        .into_iter()
        .map(|(k, count)| {
            (
                k,
                Share {
                    count,
                    fraction: count as f64 / n.max(1) as f64,
                },
            )
        })
        .collect()
}

pub fn dataset_stats(meta: &DatasetMeta, decisions: &[Decision]) -> DatasetStats {
    let n = decisions.len();
    let mut events = BTreeMap::new();
    let mut maneuvers = BTreeMap::new();
    let mut lanes = BTreeMap::new();
    let mut hist = BTreeMap::new();
    for k in gvla_core::EventKind::ALL {
        events.insert(k.as_str().to_string(), 0);
    }
    for m in gvla_core::Maneuver::ALL {
        maneuvers.insert(m.as_str().to_string(), 0);
    }
    let (mut speed, mut curv, mut dist, mut lat, mut head) =
        (vec![], vec![], vec![], vec![], vec![]);
    let (mut urban, mut lead, mut peds) = (0, 0, 0);
    let scenes: BTreeSet<&str> = decisions.iter().map(|d| d.scene_id.as_str()).collect();
    for d in decisions {
        let f = &d.facts;
        *events.entry(f.event.as_str().to_string()).or_insert(0) += 1;
        *maneuvers
            .entry(f.maneuver.as_str().to_string())
            .or_insert(0) += 1;
        *lanes.entry(f.lane_count).or_insert(0) += 1;
        let bin = (f.ego_speed_mps / 2.5).floor() * 2.5;
        *hist.entry(format!("{bin:05.1}")).or_insert(0) += 1;
        speed.push(f.ego_speed_mps);
        curv.push(f.curvature.abs());
        urban += usize::from(f.urban);
        lead += usize::from(f.lead.is_some());
        peds += usize::from(!f.pedestrians.is_empty());
        if let Some(last) = d.future.last() {
            dist.push(last.dx.hypot(last.dy));
            lat.push(last.dy.abs());
            head.push(last.dtheta.abs().to_degrees());
        }
    }
    let frac = |k: usize| k as f64 / n.max(1) as f64;
    let none = events.get("none").copied().unwrap_or(0);
    DatasetStats {
        region: meta.region.clone(),
        source: meta.source.clone(),
        scenes: scenes.len(),
        decisions: n,
        long_tail_fraction: frac(n - none.min(n)),
        events: shares(events, n),
        maneuvers: shares(maneuvers, n),
        urban_fraction: frac(urban),
        lane_count: shares(lanes, n),
        with_lead_fraction: frac(lead),
        with_pedestrians_fraction: frac(peds),
        speed_mps: Summary::of(&speed),
        speed_histogram: hist,
        abs_curvature: Summary::of(&curv),
        future_distance_m: Summary::of(&dist),
        future_abs_lateral_m: Summary::of(&lat),
        future_abs_heading_deg: Summary::of(&head),
    }
}

impl DatasetStats {
    /// A human-readable report.
    pub fn to_text(&self) -> String {
        let mut s = format!(
            "{} ({}): {} scenes, {} decisions, long tail {:.1}%\n",
            self.region,
            self.source,
            self.scenes,
            self.decisions,
            100.0 * self.long_tail_fraction
        );
        s += &format!(
            "urban {:.0}%, with lead {:.0}%, with pedestrians {:.0}%\n",
            100.0 * self.urban_fraction,
            100.0 * self.with_lead_fraction,
            100.0 * self.with_pedestrians_fraction
        );
        s += "events:\n";
        for (k, v) in &self.events {
            s += &format!("  {k:<22} {:>6}  {:>6.2}%\n", v.count, 100.0 * v.fraction);
        }
        s += "manoeuvres:\n";
        for (k, v) in &self.maneuvers {
            s += &format!("  {k:<22} {:>6}  {:>6.2}%\n", v.count, 100.0 * v.fraction);
        }
        let line = |name: &str, x: &Option<Summary>| match x {
            Some(x) => format!(
                "{name:<26} mean {:>8.3}  p10 {:>8.3}  p50 {:>8.3}  p90 {:>8.3}  max {:>8.3}\n",
                x.mean, x.p10, x.p50, x.p90, x.max
            ),
            None => format!("{name:<26} (no data)\n"),
        };
        s += &line("speed (m/s)", &self.speed_mps);
        s += &line("|curvature| (1/m)", &self.abs_curvature);
        s += &line("distance in 6 s (m)", &self.future_distance_m);
        s += &line("|lateral| at 6 s (m)", &self.future_abs_lateral_m);
        s += &line("|heading| at 6 s (deg)", &self.future_abs_heading_deg);
        s
    }
}
