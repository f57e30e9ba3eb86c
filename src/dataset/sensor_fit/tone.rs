//! Tone and colour: exposure (mean luminance in linear light, per frame), the tone curve
//! (percentiles and the CDF of sRGB-encoded luminance at fixed codes), clipping (blown
//! highlights) and gray-world white balance on unclipped pixels.

use super::{mean_std, Frame};
use crate::dataset::sensor::tone_curve;
use crate::scene::color::{linear_to_srgb, srgb_to_linear};
use serde::Serialize;

/// A channel code at or above this counts as clipped.
pub const CLIP_CODE: u8 = 250;
/// Pixels with every channel at or below this code are too dark for white balance.
pub const DARK_CODE: u8 = 10;
/// Percentiles reported.
pub const PERCENTILES: [f32; 7] = [1.0, 5.0, 25.0, 50.0, 75.0, 95.0, 99.0];
/// Percentiles of the pooled channel codes, for fitting the tone curve.
pub const CODE_PERCENTILES: [f32; 11] = [1.0, 5.0, 10.0, 25.0, 40.0, 50.0, 60.0, 75.0, 90.0, 95.0, 99.0];
/// sRGB codes at which the tone curve's CDF is sampled.
pub const CDF_CODES: [u8; 9] = [16, 32, 64, 96, 128, 160, 192, 224, 250];

/// Exposure and tone-curve statistics of a set of frames (pixels in the mask).
#[derive(Debug, Clone, Serialize)]
pub struct Tone {
    /// Mean linear luminance over all pixels.
    pub mean_luminance: f32,
    /// Geometric mean over frames of each frame's mean linear luminance: the exposure level.
    pub geometric_mean_luminance: f32,
    /// Standard deviation (EV) over frames of log2 of each frame's mean luminance.
    pub ev_spread: f32,
    /// (percentile, sRGB-encoded luminance in [0, 1]) at [`PERCENTILES`].
    pub percentiles: Vec<(f32, f32)>,
    /// (percentile, code in [0, 1]) of the R, G and B codes pooled, at [`CODE_PERCENTILES`]:
    /// what a per-channel tone curve maps exactly.
    pub code_percentiles: Vec<(f32, f32)>,
    /// (code, fraction of pixels whose encoded luminance ≤ code) at [`CDF_CODES`].
    pub cdf: Vec<(u8, f32)>,
    /// Fraction of pixels with a channel at or above [`CLIP_CODE`].
    pub clipped: f32,
}

impl Tone {
    /// Measures `frames` over the pixels where `mask` is true.
    pub fn measure(frames: &[Frame], mask: &[bool]) -> Self {
        let mut hist = [0u64; 256];
        let mut codes = [0u64; 256];
        let (mut sum, mut clipped, mut n) = (0.0f64, 0u64, 0u64);
        let mut log_means = Vec::new();
        for f in frames {
            let y = f.luminance();
            let (mut fs, mut fn_) = (0.0f64, 0u64);
            for (i, (l, px)) in y.iter().zip(f.rgb.chunks_exact(3)).enumerate() {
                if !mask[i] {
                    continue;
                }
                hist[(linear_to_srgb(l.clamp(0.0, 1.0)) * 255.0).round() as usize] += 1;
                fs += *l as f64;
                fn_ += 1;
                clipped += u64::from(px.iter().any(|c| *c >= CLIP_CODE));
                for c in px {
                    codes[*c as usize] += 1;
                }
            }
            sum += fs;
            n += fn_;
            log_means.push(((fs / fn_.max(1) as f64).max(1e-6) as f32).log2());
        }
        let (log_mean, ev_spread) = mean_std(&log_means);
        let total = n.max(1) as f64;
        let cum = cumulative(&hist, total);
        let code_cum = cumulative(&codes, codes.iter().sum::<u64>().max(1) as f64);
        Tone {
            mean_luminance: (sum / total) as f32,
            geometric_mean_luminance: log_mean.exp2(),
            ev_spread,
            percentiles: PERCENTILES.iter().map(|p| (*p, percentile(&cum, *p))).collect(),
            code_percentiles: CODE_PERCENTILES.iter().map(|p| (*p, percentile(&code_cum, *p))).collect(),
            cdf: CDF_CODES.iter().map(|c| (*c, cum[*c as usize] as f32)).collect(),
            clipped: (clipped as f64 / total) as f32,
        }
    }
}

/// The cumulative fractions of a 256-bin histogram of `total` values.
fn cumulative(hist: &[u64; 256], total: f64) -> Vec<f64> {
    hist.iter().scan(0u64, |acc, h| { *acc += h; Some(*acc as f64 / total) }).collect()
}

/// The code (as a fraction of 255) at which `cum` reaches percentile `p`.
fn percentile(cum: &[f64], p: f32) -> f32 {
    cum.iter().position(|c| *c * 100.0 >= p as f64).unwrap_or(255) as f32 / 255.0
}

/// Gray-world white balance: the red and blue channel sums over the green one, in linear
/// light, over pixels neither clipped nor dark.
#[derive(Debug, Clone, Serialize)]
pub struct WhiteBalance {
    /// Red/green and blue/green over all frames' pixels.
    pub gains: [f32; 2],
    /// Standard deviation of the per-frame gains.
    pub spread: [f32; 2],
    /// Pixels used.
    pub pixels: u64,
}

impl WhiteBalance {
    /// Measures `frames` over the pixels where `mask` is true.
    pub fn measure(frames: &[Frame], mask: &[bool]) -> Self {
        let mut total = [0.0f64; 3];
        let (mut per_frame, mut pixels) = ([Vec::new(), Vec::new()], 0u64);
        for f in frames {
            let mut s = [0.0f64; 3];
            for (i, (lin, px)) in f.linear().iter().zip(f.rgb.chunks_exact(3)).enumerate() {
                if mask[i] && px.iter().all(|c| *c < CLIP_CODE) && px.iter().any(|c| *c > DARK_CODE) {
                    for c in 0..3 {
                        s[c] += lin[c] as f64;
                    }
                    pixels += 1;
                }
            }
            if s[1] > 0.0 {
                per_frame[0].push((s[0] / s[1]) as f32);
                per_frame[1].push((s[2] / s[1]) as f32);
            }
            for c in 0..3 {
                total[c] += s[c];
            }
        }
        let g = total[1].max(1e-12);
        WhiteBalance { gains: [(total[0] / g) as f32, (total[2] / g) as f32], spread: [mean_std(&per_frame[0]).1, mean_std(&per_frame[1]).1], pixels }
    }
}

/// Estimated exposure shift of `luminance` against `reference` (EV).
pub fn ev_shift(luminance: f32, reference: f32) -> f32 {
    (luminance / reference.max(1e-6)).log2()
}

/// A fitted tone curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CurveFit {
    /// Gamma of [`tone_curve`].
    pub gamma: f32,
    /// Contrast of [`tone_curve`].
    pub contrast: f32,
    /// Mean absolute difference of the code percentiles left (0–1 scale).
    pub residual: f32,
}

/// The tone curve ([`tone_curve`]: gamma, contrast) that, after an exposure shift of `ev`
/// (the one [`ev_shift`] reads from the mean luminance), carries the `reference` frames'
/// channel-code percentiles closest (least absolute difference) to the `real` ones: a grid
/// search over gamma in [0.5, 2] and contrast in [−0.5, 2] in steps of 0.01. The curve is
/// applied per channel, so the pooled channel codes, not the luminance, are what it maps
/// exactly. Exposure and gamma trade off (both move the mid-tones), so what is fitted is a
/// pair that reproduces the real distribution, not a unique decomposition. Both sets must
/// have been measured with [`Tone::measure`].
pub fn fit_curve(real: &Tone, reference: &Tone, ev: f32) -> CurveFit {
    let gain = 2f32.powf(ev);
    let shifted: Vec<f32> = reference.code_percentiles.iter().map(|(_, y)| linear_to_srgb((srgb_to_linear(*y) * gain).clamp(0.0, 1.0))).collect();
    let target: Vec<f32> = real.code_percentiles.iter().map(|(_, y)| *y).collect();
    let mut best = (f32::INFINITY, CurveFit { gamma: 1.0, contrast: 0.0, residual: f32::INFINITY });
    for g in 0..=150 {
        let gamma = 0.5 + g as f32 * 0.01;
        for c in 0..=250 {
            let contrast = -0.5 + c as f32 * 0.01;
            let err: f32 = shifted.iter().zip(&target).map(|(y, t)| (tone_curve(*y, gamma, contrast) - t).abs()).sum();
            // Near-ties go to the curve nearest the identity.
            let score = err + 1e-4 * ((gamma - 1.0).abs() + contrast.abs());
            if score < best.0 {
                best = (score, CurveFit { gamma, contrast, residual: err / target.len().max(1) as f32 });
            }
        }
    }
    best.1
}

#[cfg(test)]
mod tests {
    use super::super::testing;
    use super::*;
    use crate::dataset::sensor::{apply, SensorParams};

    #[test]
    fn white_balance_and_exposure_are_recovered() {
        let all = vec![true; 80 * 60];
        let clean = testing::frames(10, 80, 60, |_, _| {});
        // Darker, so that no channel clips: clipping would bias the gray world.
        let params = SensorParams { exposure_ev: -0.7, white_balance: [1.35, 0.75], ..SensorParams::identity() };
        let shifted = testing::frames(10, 80, 60, |_, rgb| apply(&params, 80, 60, rgb).unwrap());
        let (a, b) = (WhiteBalance::measure(&clean, &all), WhiteBalance::measure(&shifted, &all));
        let (r, bl) = (b.gains[0] / a.gains[0], b.gains[1] / a.gains[1]);
        assert!((r - 1.35).abs() < 0.04 && (bl - 0.75).abs() < 0.03, "gains {r} {bl}");
        let (ta, tb) = (Tone::measure(&clean, &all), Tone::measure(&shifted, &all));
        let ev = ev_shift(tb.geometric_mean_luminance, ta.geometric_mean_luminance);
        // The gains move luminance too (red and blue weigh 0.21 and 0.07).
        let wb_ev = ev_shift(0.2126 * 1.35 + 0.7152 + 0.0722 * 0.75, 1.0);
        assert!((ev - (-0.7 + wb_ev)).abs() < 0.1, "EV {ev}");
        assert!(tb.percentiles[3].1 < ta.percentiles[3].1 && tb.cdf[4].1 > ta.cdf[4].1);
    }

    #[test]
    fn tone_curve_is_recovered() {
        let all = vec![true; 80 * 60];
        let clean = testing::frames(10, 80, 60, |_, _| {});
        for (gamma, contrast) in [(1.3, 0.35), (0.8, 0.0), (1.0, 0.6)] {
            let params = SensorParams { tone_gamma: gamma, tone_contrast: contrast, ..SensorParams::identity() };
            let toned = testing::frames(10, 80, 60, |_, rgb| apply(&params, 80, 60, rgb).unwrap());
            let (a, b) = (Tone::measure(&clean, &all), Tone::measure(&toned, &all));
            // With the exposure shift known (none), the curve itself comes back.
            let fit = fit_curve(&b, &a, 0.0);
            assert!((fit.gamma - gamma).abs() <= 0.05 && (fit.contrast - contrast).abs() <= 0.05 && fit.residual < 0.004, "({gamma}, {contrast}): {fit:?}");
            // With the shift the mean luminance reads (as `Fitted::new` fits), a curve that
            // reproduces the real codes within about two codes (0.008), though exposure and
            // gamma trade off (seen: (1.3, 0.35) read as (1.07, 0.60) after EV −0.33).
            let ev = ev_shift(b.geometric_mean_luminance, a.geometric_mean_luminance);
            let fit = fit_curve(&b, &a, ev);
            assert!(fit.residual < 0.01, "({gamma}, {contrast}) after EV {ev}: {fit:?}");
            let identity: f32 = a.code_percentiles.iter().zip(&b.code_percentiles).map(|((_, y), (_, t))| (linear_to_srgb((srgb_to_linear(*y) * 2f32.powf(ev)).min(1.0)) - t).abs()).sum::<f32>() / a.code_percentiles.len() as f32;
            assert!(fit.residual < identity / 2.0, "the fit must beat no curve: {} vs {identity}", fit.residual);
        }
    }

    #[test]
    fn tone_of_a_flat_frame() {
        let f = Frame { path: "flat".into(), width: 4, height: 4, rgb: vec![128; 48], jpeg: None };
        let t = Tone::measure(&[f], &[true; 16]);
        assert!((t.percentiles[0].1 - 128.0 / 255.0).abs() < 0.005 && (t.percentiles[6].1 - t.percentiles[0].1).abs() < 1e-6);
        assert_eq!(t.cdf.iter().map(|c| c.1).collect::<Vec<_>>(), vec![0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0]);
        assert_eq!((t.clipped, t.ev_spread), (0.0, 0.0));
    }
}
