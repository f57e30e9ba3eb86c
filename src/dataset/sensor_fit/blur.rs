//! Edge sharpness as an equivalent Gaussian σ, by re-blurring: each frame is blurred
//! again with the sensor model's own Gaussian ([`crate::dataset::sensor::apply`], σ_r =
//! [`REBLUR_PX`]) and the gradient energy (sum of squared neighbour differences of linear
//! luminance) compared. For a step edge blurred by σ the energy is ∝ 1/σ, so the ratio
//! R = E(reblurred)/E(frame) = σ/√(σ² + σ_r²) gives σ = σ_r·R/√(1 − R²); the set's value
//! is the median over frames (one frame with almost no edges can give any σ). Sharp images are
//! not 0: pixel sampling alone gives about [`super::SHARP_EDGE_SIGMA_PX`], which is why the
//! fit subtracts a reference's σ in quadrature. Noise adds gradient energy and would make
//! frames look sharper than they are, so the energy the fitted noise model predicts is
//! taken out first.

use super::noise::{quantisation_variance, NoiseFit};
use super::Frame;
use crate::dataset::sensor::{apply, SensorParams};
use serde::Serialize;

/// σ of the re-blur (pixels).
pub const REBLUR_PX: f32 = 1.5;

/// Edge σ of a set of frames.
#[derive(Debug, Clone, Serialize)]
pub struct Sharpness {
    /// Median over frames of the per-frame edge σ (pixels).
    pub sigma_px: f32,
    /// Half the interquartile range over frames.
    pub spread_px: f32,
    /// Frames with edges enough to measure.
    pub frames: usize,
}

/// Gradient energy of `y` (`w` wide) over neighbour pairs both inside `mask`, and the
/// sums over the same pairs of `var[i] + var[j]` for each of `vars`.
fn gradient_energy<const N: usize>(y: &[f32], w: usize, mask: &[bool], vars: [&[f32]; N]) -> (f64, [f64; N]) {
    let (mut e, mut v) = (0.0f64, [0.0f64; N]);
    for i in 0..y.len() {
        if !mask[i] {
            continue;
        }
        for j in [i + 1, i + w] {
            if j < y.len() && mask[j] && (j != i + 1 || (i + 1) % w != 0) {
                e += ((y[j] - y[i]) as f64).powi(2);
                for (sum, var) in v.iter_mut().zip(vars) {
                    *sum += (var[i] + var[j]) as f64;
                }
            }
        }
    }
    (e, v)
}

/// Fraction of a white-noise neighbour difference's variance left after the sensor
/// model's Gaussian of σ `sigma` (the same discrete kernel): Σ(g_k − g_{k−1})² · Σg² / 2.
fn difference_gain(sigma: f32) -> f64 {
    let r = (3.0 * sigma).ceil() as i64;
    let g: Vec<f64> = (-r..=r).map(|i| (-(i * i) as f64 / (2.0 * (sigma * sigma) as f64)).exp()).collect();
    let sum: f64 = g.iter().sum();
    let g: Vec<f64> = g.iter().map(|v| v / sum).collect();
    let sq: f64 = g.iter().map(|v| v * v).sum();
    let diff: f64 = (0..=g.len()).map(|k| (g.get(k).copied().unwrap_or(0.0) - if k > 0 { g[k - 1] } else { 0.0 }).powi(2)).sum();
    diff * sq / 2.0
}

/// Squares of the Rec. 709 luminance weights: what luminance sees of independent noise
/// in each channel.
const LUMA_NOISE: [f32; 3] = [0.2126 * 0.2126, 0.7152 * 0.7152, 0.0722 * 0.0722];

/// Edge σ of one frame; `None` when it has no edges (gradient energy near zero). The
/// noise `noise` predicts (and the 8-bit quantisation) is taken out of both energies:
/// all of it from the frame's, the part a blur of σ_r keeps, plus fresh quantisation,
/// from the re-blurred one's.
pub fn frame_sigma(frame: &Frame, mask: &[bool], noise: &NoiseFit) -> Result<Option<f32>, String> {
    let lin = frame.linear();
    let y: Vec<f32> = lin.iter().map(|p| super::luminance(*p)).collect();
    let per_pixel = |f: &dyn Fn(f32) -> f32| lin.iter().map(|p| (0..3).map(|c| LUMA_NOISE[c] * f(p[c])).sum()).collect::<Vec<f32>>();
    let quant = per_pixel(&quantisation_variance);
    let total = per_pixel(&|v| noise.sigma_at(v).powi(2) + quantisation_variance(v));
    let (e0, [n0, q0]) = gradient_energy(&y, frame.width, mask, [&total, &quant]);
    let signal0 = e0 - n0;
    if signal0 < 1e-6 * mask.iter().filter(|m| **m).count() as f64 {
        return Ok(None);
    }
    let mut rgb = frame.rgb.clone();
    apply(&SensorParams { defocus_px: REBLUR_PX, ..SensorParams::identity() }, frame.width as u32, frame.height as u32, &mut rgb)?;
    let blurred = Frame { rgb, ..frame.clone() };
    let (er, _) = gradient_energy(&blurred.luminance(), frame.width, mask, []);
    let signal_r = er - difference_gain(REBLUR_PX) * n0 - q0;
    let ratio = (signal_r / signal0).clamp(1e-3, 0.999) as f32;
    Ok(Some(REBLUR_PX * ratio / (1.0 - ratio * ratio).sqrt()))
}

impl Sharpness {
    /// Measures `frames` over the pixels where `mask` is true, given their noise.
    pub fn measure(frames: &[Frame], mask: &[bool], noise: &NoiseFit) -> Result<Self, String> {
        let mut sigmas = Vec::new();
        for f in frames {
            sigmas.extend(frame_sigma(f, mask, noise)?);
        }
        sigmas.sort_by(f32::total_cmp);
        let at = |q: f32| sigmas.get(((sigmas.len().max(1) - 1) as f32 * q).round() as usize).copied().unwrap_or(0.0);
        Ok(Sharpness { sigma_px: at(0.5), spread_px: (at(0.75) - at(0.25)) / 2.0, frames: sigmas.len() })
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing;
    use super::*;

    #[test]
    fn a_blur_keeps_part_of_the_noise_difference() {
        assert!((difference_gain(0.01) - 1.0).abs() < 1e-9, "no blur keeps it all");
        let g = difference_gain(REBLUR_PX);
        assert!(g > 0.0 && g < 0.1, "{g}");
    }

    #[test]
    fn defocus_is_recovered_in_quadrature_over_the_sharp_frames() {
        let (w, h) = (96, 72);
        let mask = vec![true; w * h];
        let quiet = NoiseFit { shot: 0.0, read: 0.0, points: Vec::new() };
        let sharp = Sharpness::measure(&testing::frames(8, w, h, |_, _| {}), &mask, &quiet).unwrap();
        assert!((sharp.sigma_px - crate::dataset::sensor_fit::SHARP_EDGE_SIGMA_PX).abs() < 0.05, "sharp frames: {sharp:?}");
        for sigma in [0.8f32, 1.5, 2.5] {
            let blurred = testing::frames(8, w, h, |_, rgb| apply(&SensorParams { defocus_px: sigma, ..SensorParams::identity() }, w as u32, h as u32, rgb).unwrap());
            let s = Sharpness::measure(&blurred, &mask, &quiet).unwrap();
            let fitted = (s.sigma_px.powi(2) - sharp.sigma_px.powi(2)).max(0.0).sqrt();
            assert!((fitted - sigma).abs() < 0.25 * sigma, "σ {sigma}: fitted {fitted} ({s:?})");
        }
    }
}
