//! Position ids of the token part of a sequence (after the image + history prefix).
//!
//! **Why not simply 0, 1, 2, …**: with learned absolute positions, the waypoint tokens of a
//! slow sequence (after a chain of thought of ~40 words) would sit at positions that the
//! fast mode never uses, so π_s would decode its plan through position embeddings that only
//! the (few) slow examples ever trained. With [`ModelConfig::action_positions`] = H > 0,
//! the layout is instead:
//!
//! | token | position |
//! |---|---|
//! | prefix (image, history) | 0 .. P |
//! | instruction `FAST` / `SLOW`, and `ACT` | P |
//! | k-th waypoint token (k = 0..H) | P + 1 + k |
//! | j-th reasoning word | P + 1 + H + j |
//!
//! so the k-th waypoint token has the same position in both modes, and `ACT` — the token
//! from which the first waypoint is predicted under l_s — has the position of `FAST`, from
//! which it is predicted under l_b. Causality is carried by the attention mask (sequence
//! order), not by the position ids. `action_positions = 0` is the legacy sequential layout
//! (checkpoints saved before this field existed).

use crate::model::net::ModelConfig;
use crate::model::params::Params;
use crate::tokens::tokenizer::Tokenizer;
use candle_core::Tensor;

/// Tracks the position of each next token of one row (one rule for training and decoding).
#[derive(Debug, Clone)]
pub struct PositionTracker {
    prefix: u32,
    action_slots: u32,
    actions_range: std::ops::Range<u32>,
    fed: u32,
    words: u32,
    actions: u32,
}

impl PositionTracker {
    /// A tracker for a row whose prefix (image + history) is already in place.
    pub fn new(cfg: &ModelConfig, tok: &Tokenizer) -> Self {
        Self {
            prefix: cfg.prefix_len() as u32,
            action_slots: cfg.action_positions as u32,
            actions_range: tok.action_range(),
            fed: 0,
            words: 0,
            actions: 0,
        }
    }

    /// The position of `token`, fed next; advances the tracker.
    pub fn next(&mut self, token: u32) -> u32 {
        let p = self.prefix;
        let pos = if self.action_slots == 0 {
            p + self.fed
        } else if token < crate::tokens::tokenizer::N_SPECIAL
            && token != crate::tokens::tokenizer::UNK
        {
            // Instructions, ACT and PAD (a finished row's filler, never read).
            p
        } else if self.actions_range.contains(&token) {
            self.actions += 1;
            p + self.actions
        } else {
            self.words += 1;
            p + self.action_slots + self.words
        };
        self.fed += 1;
        pos
    }
}

/// Positions of a whole token sequence fed after the prefix.
pub fn token_positions(tokens: &[u32], cfg: &ModelConfig, tok: &Tokenizer) -> Vec<u32> {
    let mut t = PositionTracker::new(cfg, tok);
    tokens.iter().map(|&x| t.next(x)).collect()
}

/// Gives the reasoning-word positions (`P + 1 + H ..`) sinusoidal codes (Vaswani et al.),
/// scaled to the mean norm of the positions the base trained, before π_s is post-trained.
///
/// **Why**: a base trained under l_b only never used these positions, so their embeddings
/// are still the 0.02-std noise of initialisation — far smaller than the trained ones, and
/// barely distinguishable from each other; a small reasoner then cannot tell where in its
/// chain of thought it is and degenerates into repeating one word. Distinct, smooth codes
/// of the right size let it learn the template in far fewer steps; training refines them.
pub fn init_word_positions(params: &Params, cfg: &ModelConfig) -> candle_core::Result<()> {
    if cfg.action_positions == 0 {
        return Ok(());
    }
    let Some(var) = params.vars().get("pos_embed") else {
        candle_core::bail!("missing parameter pos_embed");
    };
    let start = cfg.prefix_len() + 1 + cfg.action_positions;
    let (rows, d) = var.as_tensor().dims2()?;
    if start >= rows {
        return Ok(());
    }
    let trained = var.as_tensor().narrow(0, 0, start)?;
    let norm = trained
        .sqr()?
        .sum_keepdim(1)?
        .sqrt()?
        .mean_all()?
        .to_scalar::<f32>()?;
    // A sinusoid of d/2 sin/cos pairs has norm sqrt(d/2).
    let scale = norm / (d as f32 / 2.0).sqrt();
    let n = rows - start;
    let codes: Vec<f32> = (0..n)
        .flat_map(|j| {
            (0..d).map(move |i| {
                let freq = 1.0 / 10_000f32.powf((2 * (i / 2)) as f32 / d as f32);
                let a = j as f32 * freq;
                scale * if i % 2 == 0 { a.sin() } else { a.cos() }
            })
        })
        .collect();
    let codes = Tensor::from_vec(codes, (n, d), var.as_tensor().device())?;
    var.set(&Tensor::cat(&[&trained, &codes], 0)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tokens::tokenizer::{ACT, FAST, SLOW};

    #[test]
    fn waypoints_share_positions_across_modes() {
        let tok = Tokenizer::fit(5, ["lead brakes ."].iter().copied());
        let cfg = ModelConfig {
            action_positions: 3,
            ..ModelConfig::default()
        };
        let p = cfg.prefix_len() as u32;
        let a = |c| tok.action_token(c);
        let words = tok.encode_text("lead brakes .");
        let fast = token_positions(&[FAST, a(0), a(1)], &cfg, &tok);
        assert_eq!(fast, vec![p, p + 1, p + 2]);
        let mut slow = vec![SLOW];
        slow.extend(&words);
        slow.extend([ACT, a(0), a(1)]);
        let pos = token_positions(&slow, &cfg, &tok);
        assert_eq!(pos, vec![p, p + 4, p + 5, p + 6, p, p + 1, p + 2]);
        let legacy = ModelConfig {
            action_positions: 0,
            ..cfg
        };
        assert_eq!(
            token_positions(&slow, &legacy, &tok),
            (p..p + 7).collect::<Vec<_>>()
        );
    }
}
