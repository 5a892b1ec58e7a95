//! Batched serving: `max_concurrency` lanes (threads), each running one continuous batch
//! of the hybrid policy ([`gvla_hybrid::HybridBatch`]). An idle lane takes the first
//! waiting request and whatever else arrives within `batch.window_ms` (up to
//! `batch.max_batch`), prefills them and starts their decodes; a busy lane admits the
//! requests waiting at each step boundary into the running batch, and answers each
//! decision as soon as it completes (continuous batching). Answers equal unbatched ones.
//! A lane parses the bodies it admits itself: a parse on the blocking pool, then a wake-up
//! of the lane, cost two thread hops per request on cores the lanes already occupy.

use crate::decide::{answer, one_thread_pool, parse, Outcome};
use crate::metrics::Metrics;
use crate::ServerConfig;
use gvla_core::Horizons;
use gvla_hybrid::{BatchRequest, HybridBatch, HybridPolicy, RouteMode};
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use tokio::sync::{oneshot, OwnedSemaphorePermit};

/// Batched serving settings (`ServerConfig::batch`).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BatchConfig {
    /// Batch decisions across requests (where the hybrid can: shared weights, no latent
    /// tier); off, every decision runs alone on a worker.
    pub enabled: bool,
    /// An idle lane waits this long after the first request for others to prefill with it.
    /// 0 by default: requests that arrive while a lane runs join its batch at the next step
    /// boundary anyway (their prefill batched with the others that arrived), so waiting
    /// only delays the first one (measured: BENCHMARKS.md, "Batched serving with the
    /// prefill on rows").
    pub window_ms: f64,
    /// Decisions one lane holds at once (prefilled and decoding).
    pub max_batch: usize,
    /// A lane's row budget: it admits new decisions only as far as their decode rows,
    /// counted at the most one can take, stay within it (`HybridBatch::room`): a slow
    /// consensus decision decodes several rows, and a step over many long rows outgrows the
    /// CPU's caches (measured: BENCHMARKS.md, "Session 25: the batching benchmark").
    pub max_rows: usize,
}

impl Default for BatchConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            window_ms: 0.0,
            max_batch: 16,
            max_rows: 24,
        }
    }
}

impl BatchConfig {
    pub(crate) fn check(&self) -> Result<(), String> {
        if !(0.0..=1000.0).contains(&self.window_ms) {
            return Err(format!(
                "batch.window_ms {} must be in 0..=1000",
                self.window_ms
            ));
        }
        if self.max_batch == 0 {
            return Err("batch.max_batch must be >= 1".into());
        }
        if self.max_rows == 0 {
            return Err("batch.max_rows must be >= 1".into());
        }
        Ok(())
    }
}

/// A request's body waiting for a lane.
pub(crate) struct Job {
    pub body: axum::body::Bytes,
    pub arrived: Instant,
    pub reply: oneshot::Sender<Outcome>,
    /// The admission slot, held until the decision is answered.
    pub slot: OwnedSemaphorePermit,
}

#[derive(Default)]
struct Shared {
    queue: Mutex<VecDeque<(Instant, Job)>>,
    ready: Condvar,
    closed: AtomicBool,
    /// Decisions inside lanes (admitted into a batch, not yet answered).
    in_lanes: AtomicUsize,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, VecDeque<(Instant, Job)>> {
        self.queue
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Blocks for the first job, then collects arrivals for `window` after it (at most
    /// `room`); `None` once closed with nothing left.
    fn wait_first(&self, window: Duration, room: usize) -> Option<Vec<Job>> {
        let mut q = self.lock();
        while q.is_empty() {
            if self.closed.load(Ordering::Acquire) {
                return None;
            }
            q = self
                .ready
                .wait_timeout(q, Duration::from_millis(100))
                .map(|(g, _)| g)
                .unwrap_or_else(|e| e.into_inner().0);
        }
        let until = q.front().map_or_else(Instant::now, |(t, _)| *t + window);
        while q.len() < room {
            let now = Instant::now();
            if now >= until || self.closed.load(Ordering::Acquire) {
                break;
            }
            q = self
                .ready
                .wait_timeout(q, until - now)
                .map(|(g, _)| g)
                .unwrap_or_else(|e| e.into_inner().0);
        }
        Some(Self::take(&mut q, room))
    }

    fn take(q: &mut VecDeque<(Instant, Job)>, room: usize) -> Vec<Job> {
        let n = room.min(q.len());
        q.drain(..n).map(|(_, j)| j).collect()
    }
}

/// The lanes of one server; dropping it lets them finish their batches and stop.
pub(crate) struct Batcher {
    shared: Arc<Shared>,
}

impl Batcher {
    /// Starts `max_concurrency` lanes, or `None` where batching is off or the hybrid
    /// cannot batch.
    pub fn start(
        hybrid: &Arc<HybridPolicy>,
        config: &ServerConfig,
        metrics: &Arc<Metrics>,
    ) -> Option<Self> {
        if !config.batch.enabled || hybrid.batch().is_none() {
            return None;
        }
        let shared = Arc::new(Shared::default());
        for i in 0..config.max_concurrency {
            let lane = Lane {
                shared: Arc::clone(&shared),
                hybrid: Arc::clone(hybrid),
                cfg: config.batch.clone(),
                horizons: config.horizons.clone(),
                metrics: Arc::clone(metrics),
            };
            let spawned = std::thread::Builder::new()
                .name(format!("gvla-lane-{i}"))
                .spawn(move || lane.run());
            if let Err(e) = spawned {
                tracing::warn!(error = %e, "cannot start a batch lane");
            }
        }
        Some(Self { shared })
    }

    pub fn submit(&self, job: Job) {
        self.shared.lock().push_back((Instant::now(), job));
        self.shared.ready.notify_one();
    }

    /// Decisions inside lanes, and requests waiting for one.
    pub fn load(&self) -> (usize, usize) {
        let queued = self.shared.lock().len();
        (self.shared.in_lanes.load(Ordering::Relaxed), queued)
    }
}

impl Drop for Batcher {
    fn drop(&mut self) {
        self.shared.closed.store(true, Ordering::Release);
        self.shared.ready.notify_all();
    }
}

/// A decision inside a lane: where its answer goes, and what the answer reports.
struct Waiting {
    reply: oneshot::Sender<Outcome>,
    mode: RouteMode,
    queue_ms: f64,
    decode_image_ms: f64,
    _slot: OwnedSemaphorePermit,
}

struct Lane {
    shared: Arc<Shared>,
    hybrid: Arc<HybridPolicy>,
    cfg: BatchConfig,
    horizons: Horizons,
    metrics: Arc<Metrics>,
}

impl Lane {
    /// Runs the lane inside a rayon pool of one thread (`decide::one_thread_pool`): the
    /// lanes already take one core each.
    fn run(self) {
        match one_thread_pool("gvla-lane-pool") {
            Ok(pool) => pool.install(|| self.serve()),
            Err(e) => {
                tracing::warn!(error = %e, "no one-thread pool for a lane; it uses the global one");
                self.serve();
            }
        }
    }

    fn serve(self) {
        let Some(mut batch) = self.hybrid.batch() else {
            return;
        };
        let window = Duration::from_secs_f64(self.cfg.window_ms / 1e3);
        let mut waiting: HashMap<u64, Waiting> = HashMap::new();
        let mut next = 0u64;
        loop {
            let room = batch.room(self.cfg.max_batch, self.cfg.max_rows);
            let jobs = if batch.pending() == 0 {
                match self.shared.wait_first(window, room) {
                    Some(j) => j,
                    None => return,
                }
            } else if room > 0 {
                Shared::take(&mut self.shared.lock(), room)
            } else {
                Vec::new()
            };
            if !jobs.is_empty() {
                self.admit(&mut batch, jobs, &mut waiting, &mut next);
            }
            if batch.running() > 0 {
                self.metrics.batch("decode", batch.running());
                match batch.step() {
                    Ok(answers) => self.answer(answers, &mut waiting),
                    Err(e) => {
                        // The batch is broken: every decision in it gets the error.
                        tracing::warn!(error = %e, "batch step failed");
                        let msg = e.to_string();
                        for (_, w) in waiting.drain() {
                            let e = gvla_policy::PolicyError::Model(msg.clone());
                            let e = gvla_hybrid::HybridError::Base(e);
                            self.reply(w, Err(e));
                        }
                        self.shared.in_lanes.store(0, Ordering::Relaxed);
                        match self.hybrid.batch() {
                            Some(b) => batch = b,
                            None => return,
                        }
                    }
                }
            }
        }
    }

    /// Parses `jobs` (a body that does not parse is answered at once), then prefills,
    /// scores and routes the rest as one group.
    fn admit(
        &self,
        batch: &mut HybridBatch<'_>,
        jobs: Vec<Job>,
        waiting: &mut HashMap<u64, Waiting>,
        next: &mut u64,
    ) {
        let mut ctxs = Vec::with_capacity(jobs.len());
        for job in jobs {
            let p = match parse(&self.horizons, &job.body, job.arrived) {
                Ok(p) => p,
                Err((mode, e)) => {
                    let _ = job.reply.send((mode, Err(e)));
                    continue;
                }
            };
            *next += 1;
            let w = Waiting {
                reply: job.reply,
                mode: p.mode,
                queue_ms: job.arrived.elapsed().as_secs_f64() * 1e3,
                decode_image_ms: p.decode_image_ms,
                _slot: job.slot,
            };
            waiting.insert(*next, w);
            ctxs.push((*next, p));
        }
        if ctxs.is_empty() {
            return;
        }
        self.metrics.batch("prefill", ctxs.len());
        self.shared
            .in_lanes
            .fetch_add(ctxs.len(), Ordering::Relaxed);
        let reqs: Vec<BatchRequest<'_>> = ctxs
            .iter()
            .map(|(key, p)| BatchRequest {
                key: *key,
                ctx: &p.ctx,
                mode: p.mode,
                deadline: p.deadline,
            })
            .collect();
        let answers = batch.admit(&reqs);
        self.answer(answers, waiting);
    }

    /// Answers a decision (counted in the metrics).
    fn reply(&self, w: Waiting, a: Result<gvla_hybrid::HybridOutput, gvla_hybrid::HybridError>) {
        let outcome = answer(
            &self.metrics,
            w.mode.as_str(),
            a,
            w.queue_ms,
            w.decode_image_ms,
        );
        // The client may have gone (timeout): nobody to answer.
        let _ = w.reply.send(outcome);
    }

    fn answer(&self, answers: gvla_hybrid::Answers, waiting: &mut HashMap<u64, Waiting>) {
        for (key, a) in answers {
            if let Some(w) = waiting.remove(&key) {
                self.shared.in_lanes.fetch_sub(1, Ordering::Relaxed);
                self.reply(w, a);
            }
        }
    }
}
