//! The lens: the fisheye image circle and vignetting.
//!
//! Circle: the per-pixel median over frames (at most [`MEDIAN_FRAMES`], evenly spaced)
//! of the sRGB-encoded luminance — robust to reflections that light the ring now and then
//! — is split into dark and lit by Otsu's threshold; the midpoints between lit pixels and
//! their dark 4-neighbours are the circle's edge, fitted by least squares (Kåsa:
//! x² + y² + Dx + Ey + F = 0), refitted without points more than 6, then 3 px off. It counts as a
//! circle only when the dark side is much darker (lit mean > 2 × dark mean + 8 codes),
//! covers 1–70 % of the frame, and the circle separates the two sides (≥ 90 % of each on
//! its side). The ring level is the median frame's median outside the circle.
//!
//! Vignetting: each frame is divided by its mean luminance (inside the circle), the
//! frames are averaged, and `a · (1 − k ρ²)` is fitted by least squares, with ρ the
//! distance from the image centre over the half-diagonal — the sensor model's own falloff,
//! so `k` is its corner loss (extrapolated to the corner when a circle hides it).

use super::Frame;
use crate::scene::color::linear_to_srgb;
use serde::Serialize;

/// Most frames the median frame is taken over.
pub const MEDIAN_FRAMES: usize = 64;

/// Pixels this far inside the fitted circle's edge are left out of every statistic.
pub const EDGE_MARGIN_PX: f32 = 2.0;

/// A fisheye image circle in pixel coordinates (pixel (i, j) covers [i, i+1) × [j, j+1)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Circle {
    /// Centre (x, y) in pixels.
    pub centre: [f32; 2],
    /// Radius in pixels.
    pub radius: f32,
    /// Median sRGB-encoded luminance of the median frame outside the circle (0–1).
    pub ring_level: f32,
    /// Edge points fitted.
    pub edge_points: usize,
}

impl Circle {
    fn distance(&self, x: usize, y: usize) -> f32 {
        ((x as f32 + 0.5 - self.centre[0]).powi(2) + (y as f32 + 0.5 - self.centre[1]).powi(2)).sqrt()
    }
}

/// Otsu's threshold of a 256-bin histogram: the code that maximises the between-class
/// variance (pixels below it are the dark class).
fn otsu(hist: &[u64; 256]) -> usize {
    let total: u64 = hist.iter().sum();
    let sum: f64 = hist.iter().enumerate().map(|(i, h)| i as f64 * *h as f64).sum();
    let (mut best, mut best_t, mut w0, mut s0) = (0.0, 0usize, 0u64, 0.0f64);
    for t in 1..256 {
        w0 += hist[t - 1];
        s0 += (t - 1) as f64 * hist[t - 1] as f64;
        let w1 = total - w0;
        if w0 == 0 || w1 == 0 {
            continue;
        }
        let (m0, m1) = (s0 / w0 as f64, (sum - s0) / w1 as f64);
        let between = w0 as f64 * w1 as f64 * (m0 - m1).powi(2);
        if between > best {
            (best, best_t) = (between, t);
        }
    }
    best_t
}

/// Least-squares circle through `points` (Kåsa): (centre, radius).
fn kasa(points: &[[f64; 2]]) -> Option<([f64; 2], f64)> {
    // Normal equations of [x y 1]·[D E F]ᵀ = −(x² + y²).
    let mut a = [[0.0f64; 3]; 3];
    let mut b = [0.0f64; 3];
    for p in points {
        let row = [p[0], p[1], 1.0];
        let rhs = -(p[0] * p[0] + p[1] * p[1]);
        for i in 0..3 {
            for j in 0..3 {
                a[i][j] += row[i] * row[j];
            }
            b[i] += row[i] * rhs;
        }
    }
    let det = |m: &[[f64; 3]; 3]| m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0]) + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    let d = det(&a);
    if d.abs() < 1e-12 {
        return None;
    }
    // Cramer's rule.
    let solve = |k: usize| {
        let mut m = a;
        for i in 0..3 {
            m[i][k] = b[i];
        }
        det(&m) / d
    };
    let (dd, ee, ff) = (solve(0), solve(1), solve(2));
    let c = [-dd / 2.0, -ee / 2.0];
    let r2 = c[0] * c[0] + c[1] * c[1] - ff;
    (r2 > 0.0).then(|| (c, r2.sqrt()))
}

/// Finds the fisheye image circle of `frames` (all one size), if they have one.
pub fn find_circle(frames: &[Frame]) -> Option<Circle> {
    let (w, h) = (frames.first()?.width, frames[0].height);
    let step = frames.len().div_ceil(MEDIAN_FRAMES);
    let codes: Vec<Vec<u8>> = frames.iter().step_by(step).map(|f| f.luminance().iter().map(|l| (linear_to_srgb(l.clamp(0.0, 1.0)) * 255.0).round() as u8).collect()).collect();
    let median: Vec<u8> = (0..w * h)
        .map(|i| {
            let mut v: Vec<u8> = codes.iter().map(|c| c[i]).collect();
            v.sort_unstable();
            v[v.len() / 2]
        })
        .collect();
    let mut hist = [0u64; 256];
    for m in &median {
        hist[*m as usize] += 1;
    }
    let t = otsu(&hist) as u8;
    let dark: Vec<bool> = median.iter().map(|m| *m < t).collect();
    let n_dark = dark.iter().filter(|d| **d).count();
    let class_mean = |want: bool| median.iter().zip(&dark).filter(|(_, d)| **d == want).map(|(m, _)| *m as f64).sum::<f64>() / dark.iter().filter(|d| **d == want).count().max(1) as f64;
    let frac = n_dark as f64 / (w * h) as f64;
    if !(0.01..=0.7).contains(&frac) || class_mean(false) < 2.0 * class_mean(true) + 8.0 {
        return None;
    }
    let mut points = Vec::new();
    for y in 0..h {
        for x in 0..w {
            if dark[y * w + x] {
                continue;
            }
            for (nx, ny) in [(x + 1, y), (x, y + 1), (x.wrapping_sub(1), y), (x, y.wrapping_sub(1))] {
                if nx < w && ny < h && dark[ny * w + nx] {
                    points.push([(x + nx) as f64 / 2.0 + 0.5, (y + ny) as f64 / 2.0 + 0.5]);
                }
            }
        }
    }
    let (mut c, mut r) = kasa(&points)?;
    for tolerance in [6.0, 3.0] {
        points.retain(|p| (((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2)).sqrt() - r).abs() <= tolerance);
        (c, r) = kasa(&points)?;
    }
    let circle = Circle { centre: [c[0] as f32, c[1] as f32], radius: r as f32, ring_level: 0.0, edge_points: points.len() };
    let (mut agree, mut outside) = ([0usize; 2], Vec::new());
    for y in 0..h {
        for x in 0..w {
            let out = circle.distance(x, y) > circle.radius;
            agree[usize::from(dark[y * w + x])] += usize::from(out == dark[y * w + x]);
            if circle.distance(x, y) > circle.radius + EDGE_MARGIN_PX {
                outside.push(median[y * w + x] as f32 / 255.0);
            }
        }
    }
    if points.len() < 20 || (agree[1] as f64) < 0.9 * n_dark as f64 || (agree[0] as f64) < 0.9 * (w * h - n_dark) as f64 || outside.is_empty() {
        return None;
    }
    outside.sort_by(f32::total_cmp);
    Some(Circle { ring_level: outside[outside.len() / 2], ..circle })
}

/// The pixels statistics are taken over: those more than [`EDGE_MARGIN_PX`] inside the
/// circle, or every pixel without one.
pub fn mask(w: usize, h: usize, circle: Option<&Circle>) -> Vec<bool> {
    (0..w * h).map(|i| circle.is_none_or(|c| c.distance(i % w, i / w) < c.radius - EDGE_MARGIN_PX)).collect()
}

/// Radial falloff of mean brightness.
#[derive(Debug, Clone, Serialize)]
pub struct Vignetting {
    /// Fitted corner loss `k` (negative: brighter towards the edge).
    pub corner_loss: f32,
    /// (ρ, mean relative brightness) in 10 rings, for the report.
    pub profile: Vec<(f32, f32)>,
}

impl Vignetting {
    /// Measures `frames` (all one size) over the pixels where `mask` is true.
    pub fn measure(frames: &[Frame], mask: &[bool]) -> Self {
        let (w, h) = (frames[0].width, frames[0].height);
        let mut avg = vec![0.0f64; w * h];
        for f in frames {
            let y = f.luminance();
            let m = y.iter().zip(mask).filter(|(_, k)| **k).map(|(v, _)| *v as f64).sum::<f64>() / mask.iter().filter(|k| **k).count().max(1) as f64;
            for (a, v) in avg.iter_mut().zip(&y) {
                *a += *v as f64 / m.max(1e-9) / frames.len() as f64;
            }
        }
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let corner = (cx * cx + cy * cy).sqrt();
        let rho2 = |i: usize| (((i % w) as f64 + 0.5 - cx).powi(2) + ((i / w) as f64 + 0.5 - cy).powi(2)) / (corner * corner);
        let (mut n, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
        let mut rings = [(0.0f64, 0usize); 10];
        for i in (0..w * h).filter(|i| mask[*i]) {
            let (x, y) = (rho2(i), avg[i]);
            (n, sx, sy, sxx, sxy) = (n + 1.0, sx + x, sy + y, sxx + x * x, sxy + x * y);
            let ring = &mut rings[((x.sqrt() * 10.0) as usize).min(9)];
            (ring.0, ring.1) = (ring.0 + y, ring.1 + 1);
        }
        let det = n * sxx - sx * sx;
        let corner_loss = if det.abs() > 1e-12 {
            let b = (n * sxy - sx * sy) / det;
            let a = (sy - b * sx) / n;
            (-b / a) as f32
        } else {
            0.0
        };
        let profile = rings.iter().enumerate().filter(|(_, r)| r.1 > 0).map(|(k, r)| ((k as f32 + 0.5) / 10.0, (r.0 / r.1 as f64) as f32)).collect();
        Vignetting { corner_loss, profile }
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing;
    use super::*;
    use crate::dataset::sensor::{apply, SensorParams};

    #[test]
    fn kasa_fits_an_exact_circle() {
        let pts: Vec<[f64; 2]> = (0..12).map(|k| (k as f64 * 0.5).sin_cos()).map(|(s, c)| [10.0 + 4.0 * c, -3.0 + 4.0 * s]).collect();
        let (c, r) = kasa(&pts).unwrap();
        assert!((c[0] - 10.0).abs() < 1e-9 && (c[1] + 3.0).abs() < 1e-9 && (r - 4.0).abs() < 1e-9);
    }

    #[test]
    fn fisheye_circle_is_found_and_absent_without_one() {
        let (w, h) = (160, 120);
        let (cx, cy, r) = (81.3f32, 58.6f32, 68.0f32);
        let frames = testing::frames(20, w, h, |i, rgb| {
            apply(&SensorParams { read_noise: 0.003, noise_seed: i as u64, ..SensorParams::identity() }, w as u32, h as u32, rgb).unwrap();
            for (k, p) in rgb.chunks_exact_mut(3).enumerate() {
                let (x, y) = ((k % w) as f32 + 0.5, (k / w) as f32 + 0.5);
                if ((x - cx).powi(2) + (y - cy).powi(2)).sqrt() > r {
                    p.copy_from_slice(&[30 + (k % 3) as u8, 24, 18]);
                }
            }
        });
        let c = find_circle(&frames).expect("a circle");
        assert!((c.centre[0] - cx).abs() < 1.0 && (c.centre[1] - cy).abs() < 1.0 && (c.radius - r).abs() < 1.0, "{c:?}");
        assert!((c.ring_level - 0.1).abs() < 0.03, "ring {}", c.ring_level);
        let m = mask(w, h, Some(&c));
        assert!(!m[0] && m[60 * w + 80]);
        assert_eq!(find_circle(&testing::frames(20, w, h, |_, _| {})), None);
    }

    #[test]
    fn vignetting_is_recovered_against_clean_frames() {
        let (w, h) = (96, 72);
        let mask = vec![true; w * h];
        let clean = Vignetting::measure(&testing::frames(30, w, h, |_, _| {}), &mask);
        for k in [0.2f32, 0.5] {
            let v = Vignetting::measure(&testing::frames(30, w, h, |_, rgb| apply(&SensorParams { vignetting: k, ..SensorParams::identity() }, w as u32, h as u32, rgb).unwrap()), &mask);
            let fitted = 1.0 - (1.0 - v.corner_loss) / (1.0 - clean.corner_loss);
            assert!((fitted - k).abs() < 0.05, "k {k}: fitted {fitted} (raw {}, clean {})", v.corner_loss, clean.corner_loss);
        }
    }
}
