//! Edge sharpness as an equivalent Gaussian σ, by re-blurring: each frame is blurred
//! again with the sensor model's own Gaussian ([`crate::dataset::sensor::apply`], σ_r =
//! [`REBLUR_PX`]) and the gradient energy (sum of squared neighbour differences of linear
//! luminance) compared. For a step edge blurred by σ the energy is ∝ 1/σ, so the ratio
//! R = E(reblurred)/E(frame) = σ/√(σ² + σ_r²) gives σ = σ_r·R/√(1 − R²). Sharp images are
//! not 0: pixel sampling alone gives about [`super::SHARP_EDGE_SIGMA_PX`], which is why the
//! fit subtracts a reference's σ in quadrature. Noise adds gradient energy and makes
//! frames look sharper than they are.

use super::{mean_std, Frame};
use crate::dataset::sensor::{apply, SensorParams};
use serde::Serialize;

/// σ of the re-blur (pixels).
pub const REBLUR_PX: f32 = 1.5;

/// Edge σ of a set of frames.
#[derive(Debug, Clone, Serialize)]
pub struct Sharpness {
    /// Mean over frames of the per-frame edge σ (pixels).
    pub sigma_px: f32,
    /// Standard deviation over frames.
    pub spread_px: f32,
    /// Frames with edges enough to measure.
    pub frames: usize,
}

/// Gradient energy of `y` (`w` wide) over neighbour pairs both inside `mask`.
fn gradient_energy(y: &[f32], w: usize, mask: &[bool]) -> f64 {
    let mut e = 0.0f64;
    for i in 0..y.len() {
        if !mask[i] {
            continue;
        }
        for j in [i + 1, i + w] {
            if j < y.len() && mask[j] && (j != i + 1 || (i + 1) % w != 0) {
                e += ((y[j] - y[i]) as f64).powi(2);
            }
        }
    }
    e
}

/// Edge σ of one frame; `None` when it has no edges (gradient energy near zero).
pub fn frame_sigma(frame: &Frame, mask: &[bool]) -> Result<Option<f32>, String> {
    let e0 = gradient_energy(&frame.luminance(), frame.width, mask);
    if e0 < 1e-6 * mask.iter().filter(|m| **m).count() as f64 {
        return Ok(None);
    }
    let mut rgb = frame.rgb.clone();
    apply(&SensorParams { defocus_px: REBLUR_PX, ..SensorParams::identity() }, frame.width as u32, frame.height as u32, &mut rgb)?;
    let blurred = Frame { rgb, ..frame.clone() };
    let ratio = (gradient_energy(&blurred.luminance(), frame.width, mask) / e0).clamp(1e-3, 0.999) as f32;
    Ok(Some(REBLUR_PX * ratio / (1.0 - ratio * ratio).sqrt()))
}

impl Sharpness {
    /// Measures `frames` over the pixels where `mask` is true.
    pub fn measure(frames: &[Frame], mask: &[bool]) -> Result<Self, String> {
        let mut sigmas = Vec::new();
        for f in frames {
            sigmas.extend(frame_sigma(f, mask)?);
        }
        let (sigma_px, spread_px) = mean_std(&sigmas);
        Ok(Sharpness { sigma_px, spread_px, frames: sigmas.len() })
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing;
    use super::*;

    #[test]
    fn defocus_is_recovered_in_quadrature_over_the_sharp_frames() {
        let (w, h) = (96, 72);
        let mask = vec![true; w * h];
        let sharp = Sharpness::measure(&testing::frames(8, w, h, |_, _| {}), &mask).unwrap();
        assert!((sharp.sigma_px - crate::dataset::sensor_fit::SHARP_EDGE_SIGMA_PX).abs() < 0.05, "sharp frames: {sharp:?}");
        for sigma in [0.8f32, 1.5, 2.5] {
            let blurred = testing::frames(8, w, h, |_, rgb| apply(&SensorParams { defocus_px: sigma, ..SensorParams::identity() }, w as u32, h as u32, rgb).unwrap());
            let s = Sharpness::measure(&blurred, &mask).unwrap();
            let fitted = (s.sigma_px.powi(2) - sharp.sigma_px.powi(2)).max(0.0).sqrt();
            assert!((fitted - sigma).abs() < 0.25 * sigma, "σ {sigma}: fitted {fitted} ({s:?})");
        }
    }
}
