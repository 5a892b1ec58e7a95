//! The inference prefill on per-row caches: the prompt (image patches, history, the
//! instruction) of each row appended to a fresh [`RowKv`] by the row step, position after
//! position, in one call.
//!
//! Why not candle's batched prefill: its products and its composed attention take other
//! kernels at other batch shapes (the `T × T` score matmul above all), so a context
//! prefilled among others got other last bits than the same context alone, the governor
//! routes on those bits, and batched serving had to prefill request by request
//! (`vla::batch`). On rows every context's arithmetic is its own: the prompt of one row
//! gives the same states and keys alone or among any others, so requests that arrive
//! together prefill together. It is also the row decoder's own arithmetic (a prompt of
//! `n` positions gives the bits of `n` single steps), so a prefill followed by decoding is
//! one consistent computation, and it runs on the slices where the decode steps do.
//!
//! Training keeps candle's whole-sequence forward (`MicroVlaNet::forward`, with
//! gradients); the two agree up to float rounding (checked in the tests below).

use super::{MicroVlaNet, RowKv};
use candle_core::{Device, Result, Tensor};

impl MicroVlaNet {
    /// Prefill of prefix + `tokens [B, T]` (at `tok_pos [B, T]`) into one fresh [`RowKv`]
    /// per row; returns the rows and every position's final hidden state `[B, P + T, d]`.
    /// Each row's values do not depend on the other rows of the batch.
    pub fn prefill_rows(
        &self,
        patches: &Tensor,
        history: &Tensor,
        tokens: &Tensor,
        tok_pos: &Tensor,
    ) -> Result<(Vec<RowKv>, Tensor)> {
        let b = patches.dim(0)?;
        if b == 0 {
            candle_core::bail!("prefill_rows: no rows");
        }
        let x = self.prompt_rows(patches, history, tokens)?;
        let pos = self.full_positions(tok_pos)?;
        let mut rows: Vec<RowKv> = (0..b).map(|_| RowKv::default()).collect();
        let mut refs: Vec<&mut RowKv> = rows.iter_mut().collect();
        let hidden = self.extend_rows(&x, &pos, &mut refs)?;
        rows.iter_mut().for_each(RowKv::seal);
        Ok((rows, hidden))
    }

    /// The prompt's input embeddings `[B, P + T, d]`, row by row: on the step's slices
    /// where it runs, else each row through candle alone (a batch of one, so still
    /// independent of the other rows).
    fn prompt_rows(&self, patches: &Tensor, history: &Tensor, tokens: &Tensor) -> Result<Tensor> {
        let b = patches.dim(0)?;
        if let Some(w) = self.row_weights()? {
            let px: Vec<f32> = patches.flatten_all()?.to_vec1()?;
            let hs: Vec<f32> = history.flatten_all()?.to_vec1()?;
            let ts: Vec<u32> = tokens.flatten_all()?.to_vec1()?;
            let x = w.embed_prompt(&px, &hs, &ts, b)?;
            let t = x.len() / (b * self.cfg.d_model);
            return Tensor::from_vec(x, (b, t, self.cfg.d_model), &Device::Cpu);
        }
        let one = |i: usize| {
            self.embed_sequence(
                &patches.narrow(0, i, 1)?,
                &history.narrow(0, i, 1)?,
                &tokens.narrow(0, i, 1)?,
            )
        };
        let rows = (0..b).map(one).collect::<Result<Vec<_>>>()?;
        Tensor::cat(&rows, 0)
    }
}

#[cfg(test)]
mod tests {
    use crate::model::net::{KvCache, MicroVlaNet, ModelConfig};
    use crate::model::ops::tests::{bits, max_abs_diff};
    use crate::model::params::Params;
    use crate::train::config::TrainConfig;
    use candle_core::{Device, Tensor};

    fn inputs(cfg: &ModelConfig, b: usize, seed: u64) -> (Tensor, Tensor, Tensor, Tensor) {
        let dev = &Device::Cpu;
        let n = b * cfg.image_tokens() * cfg.patch_dim();
        let px: Vec<f32> = (0..n)
            .map(|i| ((i as u64 * 2654435761 + seed) % 255) as f32 / 255.0 - 0.5)
            .collect();
        let patches = Tensor::from_vec(px, (b, cfg.image_tokens(), cfg.patch_dim()), dev).unwrap();
        let history = Tensor::randn(
            0f32,
            1.0,
            (b, cfg.history_tokens, cfg.history_features),
            dev,
        )
        .unwrap();
        let tokens = Tensor::from_vec(vec![1u32; b], (b, 1), dev).unwrap();
        let pos = Tensor::from_vec(vec![cfg.prefix_len() as u32; b], (b, 1), dev).unwrap();
        (patches, history, tokens, pos)
    }

    /// The property batched serving relies on: a context prefilled among others gets every
    /// bit (states and keys/values) it gets alone, at the presets' shapes.
    #[test]
    fn a_row_prefilled_in_a_batch_equals_the_row_alone() {
        for cfg in [
            TrainConfig::preset("full").unwrap().model,
            TrainConfig::tiny().model,
        ] {
            let params = Params::init(&cfg.param_specs(), 3, &Device::Cpu).unwrap();
            let net = MicroVlaNet::new(&cfg, &params).unwrap();
            let b = 6;
            let (p, h, t, pos) = inputs(&cfg, b, 7);
            let (rows, all) = net.prefill_rows(&p, &h, &t, &pos).unwrap();
            for (i, row) in rows.iter().enumerate() {
                let one = |x: &Tensor| x.narrow(0, i, 1).unwrap();
                let (alone, hid) = net
                    .prefill_rows(&one(&p), &one(&h), &one(&t), &one(&pos))
                    .unwrap();
                assert_eq!(bits(&hid), bits(&one(&all)), "row {i}: states");
                assert_eq!(alone[0].len(), row.len());
                for li in 0..cfg.n_layers {
                    let d = cfg.d_model;
                    assert_eq!(
                        alone[0].layer(li, d),
                        row.layer(li, d),
                        "row {i} layer {li}"
                    );
                }
            }
        }
    }

    /// An empty batch is an error, not a panic.
    #[test]
    fn an_empty_prefill_is_an_error() {
        let cfg = TrainConfig::tiny().model;
        let params = Params::init(&cfg.param_specs(), 3, &Device::Cpu).unwrap();
        let net = MicroVlaNet::new(&cfg, &params).unwrap();
        let (p, h, t, pos) = inputs(&cfg, 1, 7);
        let none = |x: &Tensor| x.narrow(0, 0, 0).unwrap();
        let err = net
            .prefill_rows(&none(&p), &none(&h), &none(&t), &none(&pos))
            .unwrap_err();
        assert!(err.to_string().contains("no rows"), "{err}");
    }

    /// The row prefill computes what candle's whole-sequence prefill computes (the same
    /// network; the attention's summation order differs, so up to float rounding).
    #[test]
    fn the_row_prefill_matches_the_candle_prefill() {
        let cfg = TrainConfig::preset("full").unwrap().model;
        let params = Params::init(&cfg.param_specs(), 9, &Device::Cpu).unwrap();
        let net = MicroVlaNet::new(&cfg, &params).unwrap();
        let (p, h, t, pos) = inputs(&cfg, 3, 1);
        let (rows, hid) = net.prefill_rows(&p, &h, &t, &pos).unwrap();
        let mut cache = KvCache::default();
        let want = net.prefill(&p, &h, &t, &pos, &mut cache).unwrap();
        let diff = max_abs_diff(&hid, &want);
        assert!(diff < 1e-4, "states differ by {diff}");
        let from_cache = cache.rows().unwrap();
        for (a, b) in rows.iter().zip(&from_cache) {
            assert_eq!(a.len(), b.len());
            for li in 0..cfg.n_layers {
                let (ca, cb) = (a.layer(li, cfg.d_model), b.layer(li, cfg.d_model));
                assert_eq!((ca.t, ca.keys.len()), (cb.t, cb.keys.len()));
                let worst = ca
                    .keys
                    .iter()
                    .chain(ca.values)
                    .zip(cb.keys.iter().chain(cb.values))
                    .map(|(x, y)| (x - y).abs())
                    .fold(0f32, f32::max);
                assert!(worst < 1e-4, "layer {li}: keys/values differ by {worst}");
            }
        }
    }
}
