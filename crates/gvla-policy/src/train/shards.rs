//! Data-parallel gradients within one optimiser step: the batch is split into a fixed
//! number of contiguous shards, each shard's forward and backward runs on its own
//! single-thread rayon pool, and the shards' parameter gradients are summed in shard order.
//!
//! **Why**: the micro VLA's ops are small (width 96, sequence 48), so spreading *each op*
//! over two threads — what candle does inside a matmul or an elementwise map — costs
//! nearly as much in hand-offs and waiting as it saves (BENCHMARKS.md: two threads gave
//! 1.3–1.5× one thread, PyTorch's 1.5–1.7×). Two independent halves of the batch keep both
//! cores busy with no hand-off inside the step.
//!
//! The shard count is a setting ([`crate::TrainConfig::grad_shards`]), not the machine's
//! thread count, so a run computes the same arithmetic on any machine: with fewer threads
//! than shards the shards run one after another, and each shard's ops always run on one
//! thread. Shard losses are scaled by the *whole* batch's normaliser ([`shard_scale`]), so
//! their sum is the batch loss and the summed gradient is the batch gradient.
//!
//! candle runs elementwise ops of ≥ 64 Ki elements on its own process-wide pool of
//! spin-waiting threads, which two shards contend for (BENCHMARKS.md, session 10: 106–127
//! against 245 samples/s); a program that shards sets `CANDLE_NUM_THREADS=1` before candle's
//! first op, as `gvla`'s `main` does — a library cannot, candle reads it once.

use crate::model::params::Params;
use candle_core::{backprop::GradStore, Result, Tensor};

/// The worker pools for a step's shards: one single-thread pool per concurrently running
/// shard.
pub struct Shards {
    n: usize,
    pools: Vec<rayon::ThreadPool>,
}

impl Shards {
    /// `n` shards (0 is taken as 1), run on up to as many threads as rayon's global pool
    /// has.
    pub fn new(n: usize) -> Result<Self> {
        let n = n.max(1);
        let threads = n.min(rayon::current_num_threads());
        let pools = if threads <= 1 {
            // One thread: the shards run in turn on the caller's thread, whose pool already
            // has one thread (RAYON_NUM_THREADS=1) or is the only core there is.
            Vec::new()
        } else {
            (0..threads)
                .map(|_| {
                    rayon::ThreadPoolBuilder::new()
                        .num_threads(1)
                        .build()
                        .map_err(|e| candle_core::Error::Msg(format!("shard pool: {e}")))
                })
                .collect::<Result<_>>()?
        };
        Ok(Self { n, pools })
    }

    /// The number of shards a batch is split into.
    pub fn count(&self) -> usize {
        self.n
    }

    /// Contiguous, non-empty parts of `items`, at most [`Self::count`] of them, sizes
    /// differing by at most one (the first parts take the remainder).
    pub fn split<'a, T>(&self, items: &'a [T]) -> Vec<&'a [T]> {
        let parts = self.n.min(items.len()).max(1);
        let (base, extra) = (items.len() / parts, items.len() % parts);
        let mut out = Vec::with_capacity(parts);
        let mut at = 0;
        for i in 0..parts {
            let len = base + usize::from(i < extra);
            out.push(&items[at..at + len]);
            at += len;
        }
        out
    }

    /// Runs `loss_of(i)` (forward) and its backward for every part `i < parts`, and returns
    /// the gradients of `params` summed in part order, with the parts' loss values summed
    /// (f64). Each part's loss must already carry its share of the batch normaliser.
    pub fn grads<F>(&self, params: &Params, parts: usize, loss_of: F) -> Result<(GradStore, f64)>
    where
        F: Fn(usize) -> Result<Tensor> + Sync,
    {
        let one = |i: usize| -> Result<(GradStore, f64)> {
            let loss = loss_of(i)?;
            let value = f64::from(loss.to_scalar::<f32>()?);
            Ok((loss.backward()?, value))
        };
        let results: Vec<Result<(GradStore, f64)>> = if self.pools.is_empty() || parts <= 1 {
            (0..parts).map(one).collect()
        } else {
            self.run_parallel(parts, &one)
        };
        let mut results = results.into_iter();
        let Some(first) = results.next() else {
            candle_core::bail!("a step with no shards");
        };
        let (mut store, mut loss) = first?;
        let rest: Vec<(GradStore, f64)> = results.collect::<Result<_>>()?;
        for var in params.vars().values() {
            let t = var.as_tensor();
            let Some(mut sum) = store.get(t).cloned() else {
                // AdamW names the parameter that has no gradient.
                continue;
            };
            for (g, _) in &rest {
                if let Some(x) = g.get(t) {
                    sum = (sum + x)?;
                }
            }
            store.insert(t, sum);
        }
        loss += rest.iter().map(|(_, l)| l).sum::<f64>();
        Ok((store, loss))
    }

    /// Part `i` on pool `i mod threads`; each pool takes its parts in order.
    fn run_parallel<R: Send>(&self, parts: usize, one: &(dyn Fn(usize) -> R + Sync)) -> Vec<R> {
        let threads = self.pools.len();
        let mut slots: Vec<Option<R>> = (0..parts).map(|_| None).collect();
        std::thread::scope(|s| {
            let handles: Vec<_> = (self.pools.iter().enumerate())
                .map(|(k, pool)| {
                    s.spawn(move || {
                        let mine = (k..parts).step_by(threads);
                        pool.install(|| mine.map(|i| (i, one(i))).collect::<Vec<_>>())
                    })
                })
                .collect();
            for h in handles {
                match h.join() {
                    Ok(done) => done.into_iter().for_each(|(i, r)| slots[i] = Some(r)),
                    // A shard's panic is a bug in an op; re-raise it on the caller's thread.
                    Err(p) => std::panic::resume_unwind(p),
                }
            }
        });
        slots.into_iter().flatten().collect()
    }
}

/// The factor that turns a part's summed weighted loss into its share of the batch's
/// weighted mean: 1 / (the whole batch's weight total).
pub fn shard_scale(total_weight: f64) -> f64 {
    if total_weight > 0.0 {
        1.0 / total_weight
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::SyntheticBatch;
    use crate::model::net::MicroVlaNet;
    use crate::TrainConfig;
    use candle_core::Device;

    /// The summed gradients of 1, 2 and 3 shards (run in parallel or in turn) are the
    /// whole batch's gradient, and the summed shard losses its loss, to float rounding.
    #[test]
    fn sharded_gradients_equal_the_whole_batch_gradient() {
        let cfg = TrainConfig::tiny().model;
        let params = Params::init(&cfg.param_specs(), 3, &Device::Cpu).unwrap();
        let net = MicroVlaNet::new(&cfg, &params).unwrap();
        let (b, t) = (5usize, 7usize);
        // Uneven weights, some rows masked: the normaliser must be the whole batch's.
        let ws: Vec<f32> = (0..b * t).map(|i| [0.0, 1.0, 2.5][i % 3]).collect();
        let total: f64 = ws.iter().map(|&w| f64::from(w)).sum();
        let data = SyntheticBatch::new(&cfg, b, t, Some(ws)).unwrap();
        let rows: Vec<usize> = (0..b).collect();
        let run = |n: usize| {
            let s = Shards::new(n).unwrap();
            let parts = s.split(&rows);
            s.grads(&params, parts.len(), |i| {
                data.rows_loss(&net, parts[i], shard_scale(total))
            })
            .unwrap()
        };
        let (whole, whole_loss) = run(1);
        for n in [2, 3] {
            let (g, loss) = run(n);
            assert!(
                (loss - whole_loss).abs() < 1e-5 * whole_loss,
                "{n}: {loss} vs {whole_loss}"
            );
            for (name, var) in params.vars() {
                let (a, b) = (g.get(var).unwrap(), whole.get(var).unwrap());
                let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap();
                let scale = b
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                let diff = diff.to_scalar::<f32>().unwrap();
                assert!(scale > 0.0, "{name}: zero gradient");
                assert!(
                    diff <= 1e-5 * scale,
                    "{n} shards, {name}: {diff} vs max {scale}"
                );
            }
        }
    }

    #[test]
    fn split_covers_every_item_once_in_order() {
        let s = Shards::new(3).unwrap();
        let v: Vec<usize> = (0..10).collect();
        let parts = s.split(&v);
        assert_eq!(parts.iter().map(|p| p.len()).collect::<Vec<_>>(), [4, 3, 3]);
        assert_eq!(parts.concat(), v);
        assert_eq!(s.split(&v[..2]).len(), 2);
        assert_eq!(s.split::<usize>(&[]).len(), 1);
    }
}
