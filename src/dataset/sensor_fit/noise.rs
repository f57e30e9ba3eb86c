//! Noise level against signal, from flat patches. Each frame's channels, in linear light,
//! are cut into 8×8 blocks; a block's noise variance is estimated from the Laplacian
//! response `[[1,−2,1],[−2,4,−2],[1,−2,1]]` (which cancels flat and linearly varying
//! content, and has variance 36 σ² on white noise) at the 36 pixels whose 3×3 support is
//! inside the block. Blocks are binned by their mean; texture only raises a block's
//! estimate, so each bin keeps a low band of blocks (10th–30th percentile of the
//! estimates; their mean level and mean estimate, so that level and variance come from
//! the same blocks), divided by that band's ratio to the mean for pure white noise
//! (simulated) and less the 8-bit quantisation variance
//! (step²/12) at that level; bins within 3 σ of black (where the clip at 0 hides
//! noise) are left out. The bins are fitted, as the sensor model adds noise, by
//! `var = shot · mean + read²` (weighted least squares on relative error, both terms ≥ 0).

use super::Frame;
use crate::dataset::rng::standard_normal;
use crate::scene::color::{linear_to_srgb, srgb_to_linear};
use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde::Serialize;

/// Block side (pixels).
pub const BLOCK: usize = 8;
/// Bins of block means (uniform in sRGB-encoded level).
pub const BINS: usize = 16;
/// Percentiles of the block variances kept per bin (the band between them).
pub const BAND: (f64, f64) = (0.1, 0.3);
/// Fewest blocks for a bin to count.
pub const MIN_BLOCKS: usize = 12;

/// One bin of the fit: the level, the noise variance estimated there, the blocks used.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct NoisePoint {
    /// Mean linear signal of the bin's blocks.
    pub mean: f32,
    /// Estimated noise variance (linear units²).
    pub variance: f32,
    /// Blocks in the bin.
    pub blocks: usize,
}

/// The fitted noise model.
#[derive(Debug, Clone, Serialize)]
pub struct NoiseFit {
    /// Variance per unit of linear signal.
    pub shot: f32,
    /// Standard deviation at zero signal (linear).
    pub read: f32,
    /// The bins fitted.
    pub points: Vec<NoisePoint>,
}

impl NoiseFit {
    /// Noise σ (linear) the fit predicts at linear signal `mean`.
    pub fn sigma_at(&self, mean: f32) -> f32 {
        (self.shot * mean + self.read * self.read).max(0.0).sqrt()
    }
}

/// The noise variance estimate (mean squared Laplacian / 36) and the mean of every
/// block of `plane` (`w`×`h`) that lies wholly inside `mask`.
fn blocks(plane: &[f32], w: usize, h: usize, mask: &[bool], out: &mut Vec<(f32, f32)>) {
    for by in 0..h / BLOCK {
        for bx in 0..w / BLOCK {
            let (x0, y0) = (bx * BLOCK, by * BLOCK);
            let inside = (y0..y0 + BLOCK).all(|y| (x0..x0 + BLOCK).all(|x| mask[y * w + x]));
            if !inside {
                continue;
            }
            let at = |x: usize, y: usize| plane[y * w + x];
            let (mut sum, mut sq) = (0.0f64, 0.0f64);
            for y in y0..y0 + BLOCK {
                for x in x0..x0 + BLOCK {
                    sum += at(x, y) as f64;
                    if x > x0 && y > y0 && x < x0 + BLOCK - 1 && y < y0 + BLOCK - 1 {
                        let l = at(x - 1, y - 1) + at(x + 1, y - 1) + at(x - 1, y + 1) + at(x + 1, y + 1) - 2.0 * (at(x, y - 1) + at(x - 1, y) + at(x + 1, y) + at(x, y + 1)) + 4.0 * at(x, y);
                        sq += (l as f64).powi(2);
                    }
                }
            }
            let inner = ((BLOCK - 2) * (BLOCK - 2)) as f64;
            out.push(((sum / (BLOCK * BLOCK) as f64) as f32, (sq / inner / 36.0) as f32));
        }
    }
}

/// The band of blocks kept per bin: ranked by variance estimate, those from the 10th to
/// the 30th percentile. Returns their mean level and mean variance estimate.
fn low_band(blocks: &mut [(f32, f32)]) -> (f32, f32) {
    blocks.sort_by(|a, b| a.1.total_cmp(&b.1));
    let at = |q: f64| ((blocks.len() - 1) as f64 * q).round() as usize;
    let band = &blocks[at(BAND.0)..=at(BAND.1)];
    let n = band.len() as f32;
    (band.iter().map(|b| b.0).sum::<f32>() / n, band.iter().map(|b| b.1).sum::<f32>() / n)
}

/// The [`low_band`] estimate over the mean, for unit white noise (simulated with a
/// fixed seed).
fn white_noise_ratio() -> f32 {
    let mut rng = Pcg64::seed_from_u64(0);
    let (w, h) = (BLOCK * 40, BLOCK * 40);
    let plane: Vec<f32> = (0..w * h).map(|_| standard_normal(&mut rng)).collect();
    let mut out = Vec::new();
    blocks(&plane, w, h, &vec![true; w * h], &mut out);
    low_band(&mut out).1
}

/// Variance of 8-bit sRGB quantisation at linear level `mean` (step²/12).
pub fn quantisation_variance(mean: f32) -> f32 {
    let code = (linear_to_srgb(mean.clamp(0.0, 1.0)) * 255.0).round();
    let step = srgb_to_linear(((code + 0.5) / 255.0).min(1.0)) - srgb_to_linear(((code - 0.5) / 255.0).max(0.0));
    step * step / 12.0
}

/// Fits the noise model to `frames` over the pixels where `mask` is true.
pub fn fit_frames(frames: &[Frame], mask: &[bool]) -> NoiseFit {
    let mut all = Vec::new();
    for f in frames {
        let lin = f.linear();
        for c in 0..3 {
            let plane: Vec<f32> = lin.iter().map(|p| p[c]).collect();
            blocks(&plane, f.width, f.height, mask, &mut all);
        }
    }
    let mut bins: Vec<Vec<(f32, f32)>> = vec![Vec::new(); BINS];
    for b in all {
        let level = linear_to_srgb(b.0.clamp(0.0, 1.0));
        // Leave out near-black and near-white blocks: clipping removes their noise.
        if level > 0.02 && level < 0.97 {
            bins[((level * BINS as f32) as usize).min(BINS - 1)].push(b);
        }
    }
    let ratio = white_noise_ratio();
    let points: Vec<NoisePoint> = bins
        .into_iter()
        .filter(|b| b.len() >= MIN_BLOCKS)
        .map(|mut b| {
            let (mean, v) = low_band(&mut b);
            NoisePoint { mean, variance: (v / ratio - quantisation_variance(mean)).max(0.0), blocks: b.len() }
        })
        // Noise within 3 σ of black is clipped at 0 and looks smaller than it is.
        .filter(|p| p.mean > 3.0 * p.variance.sqrt())
        .collect();
    let (shot, read2) = fit_affine(&points);
    NoiseFit { shot, read: read2.sqrt(), points }
}

/// Weighted least squares `variance = shot · mean + read²` with both terms ≥ 0; weights
/// are the block counts over the squared variance (floored at 5 % of the largest), so
/// the fit is on relative error. Returns (shot, read²); (0, 0) with no points.
pub fn fit_affine(points: &[NoisePoint]) -> (f32, f32) {
    let floor = 0.05 * points.iter().map(|p| p.variance).fold(0.0f32, f32::max) as f64;
    let pts: Vec<(f64, f64, f64)> = points.iter().map(|p| (p.mean as f64, p.variance as f64, p.blocks as f64 / (p.variance as f64 + floor).max(1e-20).powi(2))).collect();
    let s = |f: &dyn Fn(f64, f64) -> f64| pts.iter().map(|(x, y, w)| w * f(*x, *y)).sum::<f64>();
    let (sw, sx, sy, sxx, sxy) = (s(&|_, _| 1.0), s(&|x, _| x), s(&|_, y| y), s(&|x, _| x * x), s(&|x, y| x * y));
    if pts.is_empty() || sw == 0.0 {
        return (0.0, 0.0);
    }
    let det = sw * sxx - sx * sx;
    let (slope, intercept) = if det.abs() > 1e-30 { ((sw * sxy - sx * sy) / det, (sxx * sy - sx * sxy) / det) } else { (0.0, sy / sw) };
    if slope < 0.0 {
        return (0.0, (sy / sw).max(0.0) as f32);
    }
    if intercept < 0.0 {
        return (if sxx > 0.0 { (sxy / sxx).max(0.0) as f32 } else { 0.0 }, 0.0);
    }
    (slope as f32, intercept as f32)
}

#[cfg(test)]
mod tests {
    use super::super::testing;
    use super::*;
    use crate::dataset::sensor::{apply, SensorParams};

    fn point(mean: f32, variance: f32) -> NoisePoint {
        NoisePoint { mean, variance, blocks: 10 }
    }

    #[test]
    fn affine_fit_by_hand() {
        // var = 0.01·mean + 0.01²: at 0.1 → 0.0011, at 0.5 → 0.0051.
        let (shot, read2) = fit_affine(&[point(0.1, 0.0011), point(0.5, 0.0051)]);
        assert!((shot - 0.01).abs() < 1e-6 && (read2.sqrt() - 0.01).abs() < 1e-5, "{shot} {read2}");
        // Falling variance: no shot noise; read² is the weighted mean (equal weights
        // after the floor are not equal here, so check the bounds only).
        let (shot, read2) = fit_affine(&[point(0.1, 0.002), point(0.5, 0.001)]);
        assert!(shot == 0.0 && read2 > 0.001 && read2 < 0.002, "{shot} {read2}");
        // A line through the origin's left: intercept clamped to zero, slope through it.
        let (shot, read2) = fit_affine(&[point(0.2, 0.001), point(0.4, 0.003)]);
        assert!(read2 == 0.0 && shot > 0.005 && shot < 0.0075, "{shot} {read2}");
        assert_eq!(fit_affine(&[]), (0.0, 0.0));
    }

    #[test]
    fn a_flat_noisy_frame_gives_its_sigma() {
        let (w, h) = (128, 96);
        let mut rgb = vec![128u8; w * h * 3];
        apply(&SensorParams { read_noise: 0.02, noise_seed: 5, ..SensorParams::identity() }, w as u32, h as u32, &mut rgb).unwrap();
        let fit = fit_frames(&[Frame { path: "flat".into(), width: w, height: h, rgb, jpeg: None }], &vec![true; w * h]);
        let sigma = fit.sigma_at(0.2158);
        assert!((sigma - 0.02).abs() < 0.003, "σ {sigma}: {fit:?}");
    }

    #[test]
    fn shot_and_read_noise_are_recovered() {
        let (w, h) = (128, 96);
        // Read noise is identifiable where read² is not much below shot × the lowest level
        // with flat blocks (≈ 0.05 here).
        for (shot, read) in [(0.002f32, 0.01f32), (0.001, 0.008), (0.0005, 0.015)] {
            let frames = testing::frames(16, w, h, |i, rgb| apply(&SensorParams { shot_noise: shot, read_noise: read, noise_seed: i as u64, ..SensorParams::identity() }, w as u32, h as u32, rgb).unwrap());
            let fit = fit_frames(&frames, &vec![true; w * h]);
            assert!((fit.shot - shot).abs() < 0.3 * shot, "shot {} vs {shot}: {fit:?}", fit.shot);
            assert!((fit.read - read).abs() < 0.3 * read, "read {} vs {read}: {fit:?}", fit.read);
        }
    }
}
