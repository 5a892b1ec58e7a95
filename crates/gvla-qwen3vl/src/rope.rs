//! Rotary positions: the multimodal (M-RoPE) position ids of a prompt (transformers'
//! `get_rope_index`), the text decoder's interleaved t/h/w frequencies, and the vision tower's
//! axial 2-D rotary.

use crate::config::TextRope;
use candle_core::{Device, Tensor};

/// Position ids `[3][T]` (t, h, w) of a prompt and the delta that continues them: a token at
/// cache position `p` after the prompt gets `p + delta` on all three axes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Positions {
    pub ids: [Vec<i64>; 3],
    pub delta: i64,
}

/// Text tokens count up on all three axes; an image's run of `t·h·w / merge²` tokens gets
/// (start, start + row, start + col) on its merged grid, and the text after it resumes at
/// `start + max(h, w) / merge`. `images` are the grids `(t, h, w)` in patches, in order.
pub fn rope_index(
    is_image: &[bool],
    images: &[[usize; 3]],
    merge: usize,
) -> candle_core::Result<Positions> {
    let mut ids: [Vec<i64>; 3] = Default::default();
    let mut pos: i64 = 0;
    let mut grids = images.iter();
    let mut i = 0;
    while i < is_image.len() {
        if !is_image[i] {
            for axis in &mut ids {
                axis.push(pos);
            }
            pos += 1;
            i += 1;
            continue;
        }
        let g = grids
            .next()
            .ok_or_else(|| candle_core::Error::Msg("more image runs than images".into()))?;
        let (t, h, w) = (g[0], g[1] / merge, g[2] / merge);
        let n = t * h * w;
        if i + n > is_image.len() || is_image[i..i + n].iter().any(|&b| !b) {
            candle_core::bail!("image run at {i} is not {n} image tokens long");
        }
        for tt in 0..t {
            for r in 0..h {
                for c in 0..w {
                    ids[0].push(pos + tt as i64);
                    ids[1].push(pos + r as i64);
                    ids[2].push(pos + c as i64);
                }
            }
        }
        pos += h.max(w) as i64;
        i += n;
    }
    if grids.next().is_some() {
        candle_core::bail!("more images than image runs in the prompt");
    }
    let max = ids.iter().flatten().copied().max().unwrap_or(-1);
    Ok(Positions {
        delta: max + 1 - is_image.len() as i64,
        ids,
    })
}

/// cos and sin `(T, head_dim)` of the text decoder for position ids `[3][T]`: frequency `j`
/// takes the h position where `j % 3 == 1 && j < 3·section[1]`, the w position where
/// `j % 3 == 2 && j < 3·section[2]`, the t position otherwise; the halves repeat.
pub fn text_cos_sin(
    ids: &[Vec<i64>; 3],
    rope: &TextRope,
    head_dim: usize,
    dev: &Device,
) -> candle_core::Result<(Tensor, Tensor)> {
    let half = head_dim / 2;
    let inv: Vec<f32> = (0..half)
        .map(|j| 1.0 / (rope.theta as f32).powf((2 * j) as f32 / head_dim as f32))
        .collect();
    let axis = |j: usize| -> usize {
        if j % 3 == 1 && j < 3 * rope.section[1] {
            1
        } else if j % 3 == 2 && j < 3 * rope.section[2] {
            2
        } else {
            0
        }
    };
    let t = ids[0].len();
    let (mut cos, mut sin) = (
        Vec::with_capacity(t * head_dim),
        Vec::with_capacity(t * head_dim),
    );
    for ((&pt, &ph), &pw) in ids[0].iter().zip(&ids[1]).zip(&ids[2]) {
        let pos = [pt, ph, pw];
        let f: Vec<f32> = (0..half).map(|j| pos[axis(j)] as f32 * inv[j]).collect();
        for _ in 0..2 {
            cos.extend(f.iter().map(|v| v.cos()));
            sin.extend(f.iter().map(|v| v.sin()));
        }
    }
    Ok((
        Tensor::from_vec(cos, (t, head_dim), dev)?,
        Tensor::from_vec(sin, (t, head_dim), dev)?,
    ))
}

/// (row, col) of each patch of a `(t, h, w)` grid in merge-block order (the order of the
/// preprocessed pixels), frames repeated.
pub fn patch_coords(grid: [usize; 3], merge: usize) -> Vec<(usize, usize)> {
    let (t, h, w) = (grid[0], grid[1], grid[2]);
    let mut out = Vec::with_capacity(t * h * w);
    for _ in 0..t {
        for br in 0..h / merge {
            for bc in 0..w / merge {
                for ir in 0..merge {
                    for ic in 0..merge {
                        out.push((br * merge + ir, bc * merge + ic));
                    }
                }
            }
        }
    }
    out
}

/// cos and sin `(N, head_dim)` of the vision tower: `head_dim / 4` frequencies for the row,
/// the same for the column, concatenated, the halves repeated.
pub fn vision_cos_sin(
    coords: &[(usize, usize)],
    theta: f64,
    head_dim: usize,
    dev: &Device,
) -> candle_core::Result<(Tensor, Tensor)> {
    let spatial = head_dim / 2;
    let inv: Vec<f32> = (0..spatial / 2)
        .map(|j| 1.0 / (theta as f32).powf((2 * j) as f32 / spatial as f32))
        .collect();
    let n = coords.len();
    let (mut cos, mut sin) = (
        Vec::with_capacity(n * head_dim),
        Vec::with_capacity(n * head_dim),
    );
    for &(r, c) in coords {
        let f: Vec<f32> = inv
            .iter()
            .map(|&i| r as f32 * i)
            .chain(inv.iter().map(|&i| c as f32 * i))
            .collect();
        for _ in 0..2 {
            cos.extend(f.iter().map(|v| v.cos()));
            sin.extend(f.iter().map(|v| v.sin()));
        }
    }
    Ok((
        Tensor::from_vec(cos, (n, head_dim), dev)?,
        Tensor::from_vec(sin, (n, head_dim), dev)?,
    ))
}

/// `x · cos + rotate_half(x) · sin`, with cos/sin broadcast over the leading dimensions of `x`
/// (`(…, T, head_dim)` against `(T, head_dim)`).
pub fn apply(x: &Tensor, cos: &Tensor, sin: &Tensor) -> candle_core::Result<Tensor> {
    let d = x.dim(candle_core::D::Minus1)?;
    let x1 = x.narrow(candle_core::D::Minus1, 0, d / 2)?;
    let x2 = x.narrow(candle_core::D::Minus1, d / 2, d / 2)?;
    let rot = Tensor::cat(&[&x2.neg()?, &x1], candle_core::D::Minus1)?;
    x.broadcast_mul(cos)?.add(&rot.broadcast_mul(sin)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_after_an_image_resumes_after_its_largest_side() {
        // 2 text, a 2x3 merged image (grid 4x6 patches, merge 2), 2 text.
        let mut is_image = vec![false, false];
        is_image.extend([true; 6]);
        is_image.extend([false, false]);
        let p = rope_index(&is_image, &[[1, 4, 6]], 2).unwrap();
        assert_eq!(p.ids[0], vec![0, 1, 2, 2, 2, 2, 2, 2, 5, 6]);
        assert_eq!(p.ids[1], vec![0, 1, 2, 2, 2, 3, 3, 3, 5, 6]);
        assert_eq!(p.ids[2], vec![0, 1, 2, 3, 4, 2, 3, 4, 5, 6]);
        assert_eq!(p.delta, 7 - 10);
        assert!(rope_index(&is_image, &[], 2).is_err());
        assert!(rope_index(&is_image, &[[1, 4, 4]], 2).is_err());
    }
}
