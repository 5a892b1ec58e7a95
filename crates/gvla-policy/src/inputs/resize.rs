//! The image crate's triangle-filter resize (`image::imageops::resize` with
//! `FilterType::Triangle`, image 0.25) for RGB bytes, bit for bit, without its per-pixel
//! generic access.
//!
//! Why: a served decision resizes its camera image (the recipe's 96² to the model's 48²),
//! and the crate's resize — four channels through `get_pixel` per tap, a boxed kernel, a
//! libm `roundf` per output channel — was 5 % of a batched server's CPU (`perf`,
//! BENCHMARKS.md, session 23). Here each pass runs over contiguous rows, so its loops
//! vectorise, and the rounding is exact arithmetic.
//!
//! **The crate's arithmetic, kept**: the taps and weights of each output index come from
//! the same f32 formulas (centre `(o + 0.5)·ratio`, support `ratio` when shrinking, the
//! triangle kernel, weights divided by their in-order sum); the vertical pass runs first
//! into f32, the horizontal one second; every output is `0 + v₀w₀ + v₁w₁ + …` over the taps
//! in order, clamped to [0, 255] and rounded half away from zero. A test compares every
//! byte with the crate's resize, shrinking and enlarging.

use crate::model::ops::lanes::{self, Lanes, LanesFn};
use crate::model::ops::ROUND_SHIFT;
use image::RgbImage;

/// One axis's taps: per output index, its first input index and normalised weights.
struct Taps {
    first: Vec<usize>,
    weights: Vec<Vec<f32>>,
}

impl Taps {
    /// The crate's taps for `src` inputs to `dst` outputs (`src`, `dst` ≥ 1).
    fn new(src: u32, dst: u32) -> Self {
        let ratio = src as f32 / dst as f32;
        let sratio = if ratio < 1.0 { 1.0 } else { ratio };
        // The triangle filter's support is 1 input pixel, scaled when shrinking.
        let support = sratio;
        let (mut first, mut weights) = (Vec::new(), Vec::new());
        for o in 0..dst {
            let centre = (o as f32 + 0.5) * ratio;
            let left = ((centre - support).floor() as i64).clamp(0, i64::from(src) - 1);
            let right = ((centre + support).ceil() as i64).clamp(left + 1, i64::from(src));
            let centre = centre - 0.5;
            let mut ws: Vec<f32> = (left..right)
                .map(|i| triangle((i as f32 - centre) / sratio))
                .collect();
            let mut sum = 0.0f32;
            for w in &ws {
                sum += w;
            }
            for w in &mut ws {
                *w /= sum;
            }
            first.push(left as usize);
            weights.push(ws);
        }
        Self { first, weights }
    }
}

/// The triangle kernel.
fn triangle(x: f32) -> f32 {
    if x.abs() < 1.0 {
        1.0 - x.abs()
    } else {
        0.0
    }
}

/// `f32::round` (half away from zero) of `0 ≤ x < 2²²` (here at most 255), without libm or
/// a float-to-integer cast and with selects for its conditions, so a column's roundings
/// vectorise: the shift gives the nearest integer, one less where that rounded up is the
/// truncation, and `x − trunc x` is exact. (`f32::trunc` is a call to libm's `truncf` on
/// the baseline x86-64 target, 0.4 % of a batched server's time, session 23; the truncation
/// as `x as u32 as f32`, a saturating cast, kept the loop scalar, session 27;
/// BENCHMARKS.md.)
#[inline(always)]
fn round_non_negative(x: f32) -> f32 {
    let n = (x + ROUND_SHIFT) - ROUND_SHIFT;
    let t = if n > x { n - 1.0 } else { n };
    t + if x - t >= 0.5 { 1.0 } else { 0.0 }
}

/// The byte of an integer `r` in [0, 255] held as a float: the low bits of `r` plus the
/// shift (`ops::ROUND_SHIFT`; `r as u8` is a saturating cast, scalar code per element).
#[inline(always)]
fn byte_of(r: f32) -> u8 {
    (r + ROUND_SHIFT).to_bits().to_le_bytes()[0]
}

/// `acc = 0 + l₀w₀ + l₁w₁ + …`, element by element, over the lines `l_i` of `src` (each
/// `acc.len()` long) from line `first` on, one per weight `w_i`, in order: one pass's sums.
#[inline(always)]
fn tap_sum<T: Copy>(acc: &mut [f32], src: &[T], first: usize, ws: &[f32])
where
    f32: From<T>,
{
    let n = acc.len();
    acc.fill(0.0);
    for (line, &wt) in src[first * n..].chunks_exact(n).zip(ws) {
        for (a, &p) in acc.iter_mut().zip(line) {
            *a += f32::from(p) * wt;
        }
    }
}

/// `img` resized to `w × h` as the image crate's triangle-filter resize does it (module
/// doc); the image itself (a copy) when the size is already `w × h`.
pub(crate) fn resize_triangle(img: &RgbImage, w: u32, h: u32) -> RgbImage {
    let (sw, sh) = img.dimensions();
    if (sw, sh) == (w, h) || sw == 0 || sh == 0 || w == 0 || h == 0 {
        return image::imageops::resize(img, w, h, image::imageops::FilterType::Triangle);
    }
    let out = lanes::dispatch(pulp::Arch::new(), Resize { img, w, h });
    RgbImage::from_raw(w, h, out).unwrap_or_else(|| {
        image::imageops::resize(img, w, h, image::imageops::FilterType::Triangle)
    })
}

/// The two passes as one vector kernel: inside `pulp`'s dispatch the loops compile for the
/// CPU's widest unit (AVX-512 here) instead of the baseline's SSE2, where the byte
/// conversions ran four floats wide; with the rounding free of casts, the resize takes half
/// the samples it took (`perf`, BENCHMARKS.md, session 27). The `Lanes` argument is unused:
/// only the compilation context matters, and the arithmetic is the same scalar code at any
/// width.
struct Resize<'a> {
    img: &'a RgbImage,
    w: u32,
    h: u32,
}

impl LanesFn for Resize<'_> {
    type Output = Vec<u8>;

    #[inline(always)]
    fn run<L: Lanes>(self, _: L) -> Vec<u8> {
        let Resize { img, w, h } = self;
        let (sw, sh) = img.dimensions();
        let cols = vertical(img.as_raw(), sw, sh, h);
        horizontal(&cols, sw, w, h as usize)
    }
}

/// The vertical pass: `h` rows of `sw` pixels, f32, transposed to column-major as it is
/// written (`cols[x][y][c]`), so the horizontal pass also runs over contiguous runs.
#[inline(always)]
fn vertical(src: &[u8], sw: u32, sh: u32, h: u32) -> Vec<f32> {
    let row = 3 * sw as usize;
    let v = Taps::new(sh, h);
    let hh = h as usize;
    let mut acc = vec![0f32; row];
    let mut cols = vec![0f32; row * hh];
    for (y, (&first, ws)) in v.first.iter().zip(&v.weights).enumerate() {
        tap_sum(&mut acc, src, first, ws);
        for (px, col) in acc.chunks_exact(3).zip(cols.chunks_exact_mut(3 * hh)) {
            col[3 * y..3 * y + 3].copy_from_slice(px);
        }
    }
    cols
}

/// The horizontal pass: each output column from `cols` (`sw` columns of `hh` pixels),
/// rounded to bytes in one run, then put in place (`[hh, w]` pixels, row-major).
#[inline(always)]
fn horizontal(cols: &[f32], sw: u32, w: u32, hh: usize) -> Vec<u8> {
    let t = Taps::new(sw, w);
    let col = 3 * hh;
    let mut out = vec![0u8; 3 * w as usize * hh];
    let mut acc = vec![0f32; col];
    let mut bytes = vec![0u8; col];
    for (x, (&first, ws)) in t.first.iter().zip(&t.weights).enumerate() {
        tap_sum(&mut acc, cols, first, ws);
        for (b, &c) in bytes.iter_mut().zip(&acc) {
            *b = byte_of(round_non_negative(c.clamp(0.0, 255.0)));
        }
        for (px, o) in bytes
            .chunks_exact(3)
            .zip(out.chunks_exact_mut(3 * w as usize))
        {
            o[3 * x..3 * x + 3].copy_from_slice(px);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::imageops::{resize, FilterType};

    /// A deterministic image with every byte value and sharp edges.
    fn image(w: u32, h: u32, seed: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let v = |k: u32| {
                let h =
                    (x.wrapping_mul(73) ^ y.wrapping_mul(151) ^ (k + seed).wrapping_mul(0x9E37))
                        .wrapping_mul(0x2C1B_3C6D);
                (h >> 24) as u8
            };
            image::Rgb([v(1), v(2), v(3)])
        })
    }

    /// Every byte equals the image crate's resize: the recipe's 96² → 48², other shrink
    /// ratios (whole and not), enlarging, one axis only, and one-pixel edges.
    #[test]
    fn every_byte_equals_the_image_crates_resize() {
        let sizes = [
            ((96, 96), (48, 48)),
            ((160, 90), (48, 48)),
            ((97, 61), (48, 32)),
            ((48, 48), (96, 72)),
            ((33, 17), (33, 40)),
            ((64, 64), (64, 21)),
            ((1, 5), (3, 2)),
            ((7, 1), (2, 9)),
            ((300, 200), (48, 48)),
        ];
        for (seed, ((sw, sh), (w, h))) in sizes.into_iter().enumerate() {
            let img = image(sw, sh, seed as u32);
            let want = resize(&img, w, h, FilterType::Triangle);
            let got = resize_triangle(&img, w, h);
            assert_eq!(got.dimensions(), (w, h));
            assert_eq!(got.as_raw(), want.as_raw(), "{sw}×{sh} → {w}×{h}");
        }
    }

    /// The rounding equals `f32::round` on the range it sees, halves and their neighbours
    /// included, and every byte it gives is the integer's.
    #[test]
    fn rounding_equals_f32_round() {
        for u in (0..=255f32.to_bits()).step_by(101) {
            let x = f32::from_bits(u);
            assert_eq!(round_non_negative(x), x.round(), "{x}");
        }
        for k in 0..=255u8 {
            assert_eq!(byte_of(f32::from(k)), k);
        }
        for k in 0..=255 {
            let half = k as f32 + 0.5;
            let next = f32::from_bits(half.to_bits() + 1);
            for x in [half, f32::from_bits(half.to_bits() - 1), next, k as f32] {
                assert_eq!(round_non_negative(x), x.round(), "{x}");
            }
        }
    }
}
