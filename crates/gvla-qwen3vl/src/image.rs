//! Image preprocessing as transformers' Qwen2-VL image processor does it (PIL backend): smart
//! resize to the patch × merge grid, PIL's 8-bit bicubic resample, rescale and normalise, and
//! the patchify into merge-block order with the single frame repeated `temporal_patch_size`
//! times.

use crate::config::ImageConfig;
use gvla_policy::PolicyError;
use image::RgbImage;

/// Preprocessed pixels: `rows` patches of `C · T · p · p` values each, and the grid `(t, h, w)`
/// in patches.
#[derive(Debug, Clone, PartialEq)]
pub struct Pixels {
    pub values: Vec<f32>,
    pub patch_dim: usize,
    pub grid_thw: [usize; 3],
}

impl Pixels {
    pub fn rows(&self) -> usize {
        self.grid_thw.iter().product()
    }
}

/// transformers' `smart_resize`: both sides multiples of `factor`, pixel count within bounds,
/// aspect ratio kept as well as may be. Python's `round` is round-half-to-even.
pub fn smart_resize(
    height: usize,
    width: usize,
    factor: usize,
    min_pixels: usize,
    max_pixels: usize,
) -> Result<(usize, usize), PolicyError> {
    let (h, w, f) = (height as f64, width as f64, factor as f64);
    if height == 0 || width == 0 || h.max(w) / h.min(w) > 200.0 {
        return Err(PolicyError::Input(format!(
            "image {width}x{height}: empty or aspect ratio above 200"
        )));
    }
    let mut hb = (h / f).round_ties_even() * f;
    let mut wb = (w / f).round_ties_even() * f;
    if hb * wb > max_pixels as f64 {
        let beta = (h * w / max_pixels as f64).sqrt();
        hb = f.max((h / beta / f).floor() * f);
        wb = f.max((w / beta / f).floor() * f);
    } else if hb * wb < min_pixels as f64 {
        let beta = (min_pixels as f64 / (h * w)).sqrt();
        hb = (h * beta / f).ceil() * f;
        wb = (w * beta / f).ceil() * f;
    }
    Ok((hb as usize, wb as usize))
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn bicubic(x: f64) -> f64 {
    let a = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * a
    } else {
        0.0
    }
}

/// PIL's `precompute_coeffs` + `normalize_coeffs_8bpc`: per output index, the first input index
/// and the fixed-point weights.
fn coeffs(in_size: usize, out_size: usize) -> Vec<(usize, Vec<i32>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let w: Vec<f64> = (xmin..xmax)
                .map(|x| bicubic((x as f64 - center + 0.5) / filterscale))
                .collect();
            let ww: f64 = w.iter().sum();
            let k = w
                .iter()
                .map(|&v| {
                    let v = if ww != 0.0 { v / ww } else { v };
                    let s = v * f64::from(1u32 << PRECISION_BITS);
                    if v < 0.0 {
                        (s - 0.5) as i32
                    } else {
                        (s + 0.5) as i32
                    }
                })
                .collect();
            (xmin, k)
        })
        .collect()
}

fn clip8(v: i64) -> u8 {
    if v >= (1i64 << PRECISION_BITS << 8) {
        255
    } else if v <= 0 {
        0
    } else {
        (v >> PRECISION_BITS) as u8
    }
}

/// One separable pass over `src` (`w × h × 3`, row-major), along x when `horizontal`.
fn pass(src: &[u8], w: usize, h: usize, out_len: usize, horizontal: bool) -> Vec<u8> {
    let k = coeffs(if horizontal { w } else { h }, out_len);
    let (ow, oh) = if horizontal {
        (out_len, h)
    } else {
        (w, out_len)
    };
    let mut out = vec![0u8; ow * oh * 3];
    for y in 0..oh {
        for x in 0..ow {
            let (start, ref kk) = k[if horizontal { x } else { y }];
            for c in 0..3 {
                let mut ss: i64 = 1 << (PRECISION_BITS - 1);
                for (i, &kv) in kk.iter().enumerate() {
                    let (sx, sy) = if horizontal {
                        (start + i, y)
                    } else {
                        (x, start + i)
                    };
                    ss += i64::from(src[(sy * w + sx) * 3 + c]) * i64::from(kv);
                }
                out[(y * ow + x) * 3 + c] = clip8(ss);
            }
        }
    }
    out
}

/// PIL's `Image.resize(..., BICUBIC)` of an RGB image: horizontal pass first, each pass
/// rounded to 8 bits, a pass skipped where its side is unchanged.
pub fn resize_bicubic(img: &RgbImage, width: usize, height: usize) -> RgbImage {
    let (w0, h0) = (img.width() as usize, img.height() as usize);
    let mut buf = img.as_raw().clone();
    let mut w = w0;
    if width != w0 {
        buf = pass(&buf, w0, h0, width, true);
        w = width;
    }
    if height != h0 {
        buf = pass(&buf, w, h0, height, false);
    }
    // Sizes come from the passes above, so the buffer always matches.
    RgbImage::from_raw(width as u32, height as u32, buf)
        .unwrap_or_else(|| RgbImage::new(width as u32, height as u32))
}

/// The whole preprocessing of one image.
pub fn preprocess(img: &RgbImage, cfg: &ImageConfig) -> Result<Pixels, PolicyError> {
    let (p, m, tp) = (cfg.patch_size, cfg.merge_size, cfg.temporal_patch_size);
    let (lo, hi) = cfg.pixel_bounds();
    let (h, w) = smart_resize(img.height() as usize, img.width() as usize, p * m, lo, hi)?;
    let resized = if (w, h) == (img.width() as usize, img.height() as usize) {
        img.clone()
    } else {
        resize_bicubic(img, w, h)
    };
    let raw = resized.as_raw();
    let norm = |v: u8, c: usize| -> f32 {
        let r = (f64::from(v) * cfg.rescale_factor) as f32;
        (r - cfg.image_mean[c] as f32) / cfg.image_std[c] as f32
    };
    let (gh, gw) = (h / p, w / p);
    let patch_dim = 3 * tp * p * p;
    let mut values = Vec::with_capacity(gh * gw * patch_dim);
    // Merge-block order: (block row, block col, row in block, col in block), then (c, t, y, x).
    for br in 0..gh / m {
        for bc in 0..gw / m {
            for ir in 0..m {
                for ic in 0..m {
                    let (py, px) = ((br * m + ir) * p, (bc * m + ic) * p);
                    for c in 0..3 {
                        for _ in 0..tp {
                            for y in 0..p {
                                for x in 0..p {
                                    values.push(norm(raw[((py + y) * w + px + x) * 3 + c], c));
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    Ok(Pixels {
        values,
        patch_dim,
        grid_thw: [1, gh, gw],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smart_resize_matches_the_reference_rules() {
        // Already on the grid: unchanged; rounding half to even; both bounds.
        assert_eq!(smart_resize(96, 128, 32, 4096, 65536).unwrap(), (96, 128));
        assert_eq!(smart_resize(50, 70, 32, 4096, 65536).unwrap(), (64, 64));
        assert_eq!(smart_resize(48, 48, 32, 4096, 65536).unwrap(), (64, 64));
        assert_eq!(
            smart_resize(1000, 1000, 32, 4096, 65536).unwrap(),
            (256, 256)
        );
        assert!(smart_resize(1, 400, 32, 4096, 65536).is_err());
    }

    #[test]
    fn resize_keeps_a_flat_image_flat() {
        let img = RgbImage::from_pixel(37, 23, image::Rgb([10, 200, 99]));
        let r = resize_bicubic(&img, 64, 32);
        assert!(r.pixels().all(|p| p.0 == [10, 200, 99]));
    }
}
