//! A tiny software rasteriser: convex polygons and discs in metric body-frame coordinates,
//! supersampled and box-filtered down to the output size.

use image::{Rgb, RgbImage};

pub(crate) type Color = [u8; 3];

/// Maps the ego body frame (x forward, y left, metres) to supersampled pixels.
#[derive(Debug, Clone)]
pub(crate) struct Canvas {
    w: usize,
    h: usize,
    ss: usize,
    px: Vec<Color>,
    ahead: f64,
    behind: f64,
    half_width: f64,
}

impl Canvas {
    pub fn new(
        width: u32,
        height: u32,
        ss: u32,
        ahead: f64,
        behind: f64,
        half_width: f64,
        bg: Color,
    ) -> Self {
        let (w, h) = ((width * ss) as usize, (height * ss) as usize);
        Self {
            w,
            h,
            ss: ss as usize,
            px: vec![bg; w * h],
            ahead,
            behind,
            half_width,
        }
    }

    /// Body-frame point → continuous pixel coordinates (column, row).
    pub fn to_px(&self, bx: f64, by: f64) -> (f64, f64) {
        let col = (self.half_width - by) / (2.0 * self.half_width) * self.w as f64;
        let row = (self.ahead - bx) / (self.ahead + self.behind) * self.h as f64;
        (col, row)
    }

    /// Metres per supersampled pixel along x (forward) and y (lateral).
    pub fn metres_per_px(&self) -> (f64, f64) {
        (
            (self.ahead + self.behind) / self.h as f64,
            2.0 * self.half_width / self.w as f64,
        )
    }

    /// Fills a convex polygon given in body-frame metres (any winding).
    pub fn fill_convex(&mut self, pts: &[(f64, f64)], c: Color) {
        if pts.len() < 3 {
            return;
        }
        let p: Vec<(f64, f64)> = pts.iter().map(|&(x, y)| self.to_px(x, y)).collect();
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &(x, y) in &p {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        if x1 < 0.0 || y1 < 0.0 || x0 > self.w as f64 || y0 > self.h as f64 {
            return;
        }
        let area: f64 = (0..p.len())
            .map(|k| cross(p[k], p[(k + 1) % p.len()], (0.0, 0.0)))
            .sum();
        let sign = if area >= 0.0 { 1.0 } else { -1.0 };
        let cx0 = x0.floor().max(0.0) as usize;
        let cx1 = (x1.ceil() as usize).min(self.w);
        let cy0 = y0.floor().max(0.0) as usize;
        let cy1 = (y1.ceil() as usize).min(self.h);
        for row in cy0..cy1 {
            let py = row as f64 + 0.5;
            for col in cx0..cx1 {
                let q = (col as f64 + 0.5, py);
                let inside =
                    (0..p.len()).all(|k| sign * cross(p[k], p[(k + 1) % p.len()], q) >= 0.0);
                if inside {
                    self.px[row * self.w + col] = c;
                }
            }
        }
    }

    /// An oriented rectangle centred at (x, y) with heading `yaw` in the body frame.
    pub fn fill_box(&mut self, x: f64, y: f64, yaw: f64, length: f64, width: f64, c: Color) {
        let (s, co) = yaw.sin_cos();
        let pts = [(0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5)].map(|(a, b)| {
            (
                x + co * a * length - s * b * width,
                y + s * a * length + co * b * width,
            )
        });
        self.fill_convex(&pts, c);
    }

    /// A disc of radius r metres (drawn at least 2 supersampled pixels wide).
    pub fn fill_disc(&mut self, x: f64, y: f64, r: f64, c: Color) {
        let (cx, cy) = self.to_px(x, y);
        let (mx, my) = self.metres_per_px();
        let (rx, ry) = ((r / my).max(2.0), (r / mx).max(2.0));
        let c0 = (cx - rx).floor().max(0.0) as usize;
        let c1 = ((cx + rx).ceil().max(0.0) as usize).min(self.w);
        let r0 = (cy - ry).floor().max(0.0) as usize;
        let r1 = ((cy + ry).ceil().max(0.0) as usize).min(self.h);
        for row in r0..r1 {
            for col in c0..c1 {
                let (dx, dy) = ((col as f64 + 0.5 - cx) / rx, (row as f64 + 0.5 - cy) / ry);
                if dx * dx + dy * dy <= 1.0 {
                    self.px[row * self.w + col] = c;
                }
            }
        }
    }

    /// Box-filters the supersampled buffer down to the output image.
    pub fn finish(&self) -> RgbImage {
        let (ow, oh, ss) = (
            (self.w / self.ss) as u32,
            (self.h / self.ss) as u32,
            self.ss,
        );
        let n = (ss * ss) as u32;
        RgbImage::from_fn(ow, oh, |x, y| {
            let mut acc = [0u32; 3];
            for dy in 0..ss {
                for dx in 0..ss {
                    let p = self.px[(y as usize * ss + dy) * self.w + x as usize * ss + dx];
                    for k in 0..3 {
                        acc[k] += u32::from(p[k]);
                    }
                }
            }
            Rgb(acc.map(|a| ((a + n / 2) / n) as u8))
        })
    }
}

fn cross(a: (f64, f64), b: (f64, f64), q: (f64, f64)) -> f64 {
    (b.0 - a.0) * (q.1 - a.1) - (b.1 - a.1) * (q.0 - a.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boxes_land_where_the_body_frame_says() {
        // 96×96 over 60 m ahead, 8 m behind, ±12 m: a box 30 m ahead, 6 m left.
        let mut c = Canvas::new(96, 96, 1, 60.0, 8.0, 12.0, [0, 0, 0]);
        c.fill_box(30.0, 6.0, 0.0, 4.0, 2.0, [255, 0, 0]);
        let img = c.finish();
        let (col, row) = (
            ((12.0 - 6.0) / 24.0 * 96.0) as u32,
            ((60.0 - 30.0) / 68.0 * 96.0) as u32,
        );
        assert_eq!(img.get_pixel(col, row).0, [255, 0, 0]);
        assert_eq!(
            img.get_pixel(96 - col, row).0,
            [0, 0, 0],
            "mirrored side stays empty"
        );
        let red = img.pixels().filter(|p| p.0[0] == 255).count();
        // 4 m × 2 m at (68/96 m, 0.25 m) per pixel ≈ 5.6 × 8 = 45 pixels.
        assert!((35..=60).contains(&red), "{red}");
    }

    #[test]
    fn supersampling_averages() {
        let mut c = Canvas::new(4, 4, 2, 4.0, 0.0, 2.0, [0, 0, 0]);
        // Fill exactly the left half of the image (lateral 0..2 m left).
        c.fill_convex(
            &[(4.0, 2.0), (0.0, 2.0), (0.0, 0.0), (4.0, 0.0)],
            [200, 200, 200],
        );
        let img = c.finish();
        assert_eq!(img.get_pixel(0, 0).0, [200, 200, 200]);
        assert_eq!(img.get_pixel(3, 3).0, [0, 0, 0]);
    }
}
