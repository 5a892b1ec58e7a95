//! Server metrics, rendered in the Prometheus text exposition format (v0.0.4) by hand:
//! a handful of counters and histograms do not justify a metrics framework.

use gvla_hybrid::{mode_str, HybridOutput};
use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;

/// Upper bounds of the latency buckets, seconds.
const BUCKETS_S: [f64; 14] = [
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
];

/// The stages that get a latency histogram.
pub const STAGES: [&str; 6] = [
    "queue",
    "prefill",
    "governor",
    "decode_fast",
    "decode_slow",
    "total",
];

#[derive(Debug, Clone, Default)]
struct Histogram {
    counts: [u64; BUCKETS_S.len()],
    sum: f64,
    count: u64,
}

impl Histogram {
    fn observe(&mut self, seconds: f64) {
        for (bound, c) in BUCKETS_S.iter().zip(self.counts.iter_mut()) {
            if seconds <= *bound {
                *c += 1;
            }
        }
        self.sum += seconds;
        self.count += 1;
    }
}

/// Upper bounds of the batch-size buckets.
const BATCH_BUCKETS: [usize; 8] = [1, 2, 4, 8, 16, 32, 64, 128];

/// Cumulative counts of batch sizes (a histogram over sizes, not seconds).
#[derive(Debug, Clone, Default)]
struct SizeHistogram {
    counts: [u64; BATCH_BUCKETS.len()],
    sum: u64,
    count: u64,
}

impl SizeHistogram {
    fn observe(&mut self, n: usize) {
        for (bound, c) in BATCH_BUCKETS.iter().zip(self.counts.iter_mut()) {
            if n <= *bound {
                *c += 1;
            }
        }
        self.sum += n as u64;
        self.count += 1;
    }
}

/// The batch kinds that get a size histogram: decisions prefilled together, decodes
/// stepped together.
pub const BATCH_KINDS: [&str; 2] = ["prefill", "decode"];

#[derive(Debug, Default)]
struct State {
    batches: BTreeMap<&'static str, SizeHistogram>,
    /// (endpoint, requested mode or "-", HTTP status) -> count.
    requests: BTreeMap<(&'static str, &'static str, u16), u64>,
    /// (requested mode, route, mode used) -> count, successful decisions only.
    decisions: BTreeMap<(&'static str, &'static str, &'static str), u64>,
    fallbacks: BTreeMap<&'static str, u64>,
    rejections: BTreeMap<&'static str, u64>,
    stages: BTreeMap<&'static str, Histogram>,
    auto_decisions: u64,
    auto_routed_slow: u64,
}

/// Thread-safe metric registry of one server.
#[derive(Debug, Default)]
pub struct Metrics {
    state: Mutex<State>,
}

impl Metrics {
    fn with<R>(&self, f: impl FnOnce(&mut State) -> R) -> R {
        // A poisoned lock only means another thread panicked while counting: keep counting.
        let mut guard = self
            .state
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        f(&mut guard)
    }

    pub fn request(&self, endpoint: &'static str, mode: &'static str, status: u16) {
        self.with(|s| *s.requests.entry((endpoint, mode, status)).or_default() += 1);
    }

    /// Records one batch of `n` (`kind`: one of [`BATCH_KINDS`]).
    pub fn batch(&self, kind: &'static str, n: usize) {
        self.with(|s| s.batches.entry(kind).or_default().observe(n));
    }

    pub fn rejection(&self, reason: &'static str) {
        self.with(|s| *s.rejections.entry(reason).or_default() += 1);
    }

    /// Records a completed decision: route, fallback and every stage that ran.
    pub fn decision(&self, out: &HybridOutput, queue_ms: f64) {
        self.with(|s| {
            let key = (
                out.mode_requested.as_str(),
                mode_str(out.route),
                mode_str(out.mode_used),
            );
            *s.decisions.entry(key).or_default() += 1;
            if out.mode_requested == gvla_hybrid::RouteMode::Auto {
                s.auto_decisions += 1;
                if out.route == gvla_policy::Mode::Slow {
                    s.auto_routed_slow += 1;
                }
            }
            if let Some(f) = &out.fallback {
                *s.fallbacks.entry(f.reason.as_str()).or_default() += 1;
            }
            let t = &out.timings;
            let stages = [
                ("queue", Some(queue_ms)),
                ("prefill", Some(t.prefill_ms)),
                ("governor", Some(t.governor_ms)),
                ("decode_fast", t.decode_fast_ms),
                ("decode_slow", t.decode_slow_ms),
                ("total", Some(t.total_ms + queue_ms)),
            ];
            for (stage, v) in stages {
                if let Some(v) = v {
                    s.stages.entry(stage).or_default().observe(v / 1e3);
                }
            }
        });
    }

    /// The Prometheus text format; `in_flight` and `queued` are sampled by the caller.
    pub fn render(&self, in_flight: usize, queued: usize) -> String {
        self.with(|s| render_state(s, in_flight, queued))
    }
}

fn header(out: &mut String, name: &str, kind: &str, help: &str) {
    let _ = writeln!(out, "# HELP {name} {help}");
    let _ = writeln!(out, "# TYPE {name} {kind}");
}

fn render_state(s: &State, in_flight: usize, queued: usize) -> String {
    let mut o = String::new();
    render_traffic(&mut o, s);
    render_routing(&mut o, s);
    render_refusals(&mut o, s);
    render_load(&mut o, in_flight, queued);
    render_stages(&mut o, s);
    render_batches(&mut o, s);
    o
}

/// Batch sizes of the batched path (empty where batching is off).
fn render_batches(o: &mut String, s: &State) {
    header(
        o,
        "gvla_batch_size",
        "histogram",
        "Batch sizes: decisions prefilled together (prefill) and decodes run as one step (decode).",
    );
    let empty = SizeHistogram::default();
    for kind in BATCH_KINDS {
        let h = s.batches.get(kind).unwrap_or(&empty);
        for (bound, c) in BATCH_BUCKETS.iter().zip(h.counts.iter()) {
            let _ = writeln!(
                o,
                "gvla_batch_size_bucket{{kind=\"{kind}\",le=\"{bound}\"}} {c}"
            );
        }
        let _ = writeln!(
            o,
            "gvla_batch_size_bucket{{kind=\"{kind}\",le=\"+Inf\"}} {}",
            h.count
        );
        let _ = writeln!(o, "gvla_batch_size_sum{{kind=\"{kind}\"}} {}", h.sum);
        let _ = writeln!(o, "gvla_batch_size_count{{kind=\"{kind}\"}} {}", h.count);
    }
}

/// Requests by endpoint and decisions by route.
fn render_traffic(o: &mut String, s: &State) {
    header(
        o,
        "gvla_requests_total",
        "counter",
        "HTTP requests by endpoint, requested mode and status.",
    );
    for ((endpoint, mode, status), n) in &s.requests {
        let _ = writeln!(o, "gvla_requests_total{{endpoint=\"{endpoint}\",mode=\"{mode}\",status=\"{status}\"}} {n}");
    }
    header(
        o,
        "gvla_decisions_total",
        "counter",
        "Completed decisions by requested mode, route and the mode whose plan was returned.",
    );
    for ((requested, route, used), n) in &s.decisions {
        let _ = writeln!(o, "gvla_decisions_total{{mode_requested=\"{requested}\",route=\"{route}\",mode_used=\"{used}\"}} {n}");
    }
}

/// What the governor decided on mode-auto decisions.
fn render_routing(o: &mut String, s: &State) {
    header(
        o,
        "gvla_auto_decisions_total",
        "counter",
        "Decisions routed by the governor (mode auto).",
    );
    let _ = writeln!(o, "gvla_auto_decisions_total {}", s.auto_decisions);
    header(
        o,
        "gvla_auto_routed_slow_total",
        "counter",
        "Auto decisions the governor sent to the slow path.",
    );
    let _ = writeln!(o, "gvla_auto_routed_slow_total {}", s.auto_routed_slow);
    header(
        o,
        "gvla_routed_fraction",
        "gauge",
        "Fraction of auto decisions routed to the slow path since start.",
    );
    let frac = if s.auto_decisions == 0 {
        0.0
    } else {
        s.auto_routed_slow as f64 / s.auto_decisions as f64
    };
    let _ = writeln!(o, "gvla_routed_fraction {frac}");
}

/// Fallbacks to the fast plan and requests refused before planning, every reason listed.
fn render_refusals(o: &mut String, s: &State) {
    header(
        o,
        "gvla_fallbacks_total",
        "counter",
        "Slow decisions answered with the fast plan, by reason.",
    );
    for reason in gvla_hybrid::FallbackReason::ALL {
        let n = s.fallbacks.get(reason.as_str()).copied().unwrap_or(0);
        let _ = writeln!(
            o,
            "gvla_fallbacks_total{{reason=\"{}\"}} {n}",
            reason.as_str()
        );
    }
    header(
        o,
        "gvla_rejections_total",
        "counter",
        "Requests refused before planning, by reason.",
    );
    for reason in [
        "overload",
        "body_too_large",
        "timeout",
        "body_timeout",
        "body_too_slow",
        "unauthorized",
    ] {
        let n = s.rejections.get(reason).copied().unwrap_or(0);
        let _ = writeln!(o, "gvla_rejections_total{{reason=\"{reason}\"}} {n}");
    }
}

/// Decisions running and requests waiting, as sampled by the caller.
fn render_load(o: &mut String, in_flight: usize, queued: usize) {
    header(
        o,
        "gvla_in_flight",
        "gauge",
        "Decisions running on the blocking pool.",
    );
    let _ = writeln!(o, "gvla_in_flight {in_flight}");
    header(
        o,
        "gvla_queued",
        "gauge",
        "Admitted requests waiting for a worker.",
    );
    let _ = writeln!(o, "gvla_queued {queued}");
}

/// One latency histogram per stage, empty stages included.
fn render_stages(o: &mut String, s: &State) {
    header(
        o,
        "gvla_stage_latency_seconds",
        "histogram",
        "Wall time per stage of a decision (queue = wait for a worker; total includes the queue).",
    );
    let empty = Histogram::default();
    for stage in STAGES {
        let h = s.stages.get(stage).unwrap_or(&empty);
        for (bound, c) in BUCKETS_S.iter().zip(h.counts.iter()) {
            let _ = writeln!(
                o,
                "gvla_stage_latency_seconds_bucket{{stage=\"{stage}\",le=\"{bound}\"}} {c}"
            );
        }
        let _ = writeln!(
            o,
            "gvla_stage_latency_seconds_bucket{{stage=\"{stage}\",le=\"+Inf\"}} {}",
            h.count
        );
        let _ = writeln!(
            o,
            "gvla_stage_latency_seconds_sum{{stage=\"{stage}\"}} {}",
            h.sum
        );
        let _ = writeln!(
            o,
            "gvla_stage_latency_seconds_count{{stage=\"{stage}\"}} {}",
            h.count
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative() {
        let mut h = Histogram::default();
        h.observe(0.003);
        h.observe(0.2);
        h.observe(100.0);
        assert_eq!(h.counts[0], 0); // <= 1 ms
        assert_eq!(h.counts[2], 1); // <= 5 ms
        assert_eq!(h.counts[7], 2); // <= 250 ms
        assert_eq!(h.counts[BUCKETS_S.len() - 1], 2); // <= 30 s; 100 s only in +Inf
        assert_eq!(h.count, 3);
        assert!((h.sum - 100.203).abs() < 1e-9);
    }

    #[test]
    fn render_lists_every_stage_and_counter() {
        let m = Metrics::default();
        m.request("plan", "auto", 200);
        m.request("plan", "fast", 503);
        m.rejection("overload");
        m.batch("decode", 3);
        m.batch("decode", 20);
        let text = m.render(1, 2);
        assert!(text.contains("gvla_batch_size_bucket{kind=\"decode\",le=\"4\"} 1"));
        assert!(text.contains("gvla_batch_size_bucket{kind=\"decode\",le=\"32\"} 2"));
        assert!(text.contains("gvla_batch_size_sum{kind=\"decode\"} 23"));
        assert!(text.contains("gvla_batch_size_count{kind=\"prefill\"} 0"));
        assert!(
            text.contains("gvla_requests_total{endpoint=\"plan\",mode=\"auto\",status=\"200\"} 1")
        );
        assert!(text.contains("gvla_rejections_total{reason=\"overload\"} 1"));
        assert!(text.contains("gvla_in_flight 1"));
        assert!(text.contains("gvla_queued 2"));
        for stage in STAGES {
            assert!(text.contains(&format!(
                "gvla_stage_latency_seconds_count{{stage=\"{stage}\"}} 0"
            )));
        }
        // Every sample line is `name{labels} value` or `name value` with a numeric value.
        for line in text.lines().filter(|l| !l.starts_with('#')) {
            let value = line.rsplit(' ').next().unwrap_or("");
            assert!(value.parse::<f64>().is_ok(), "bad sample line {line:?}");
        }
    }
}
