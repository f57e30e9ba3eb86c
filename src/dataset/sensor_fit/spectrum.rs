//! Distributions for comparing two sets of frames (real photos against renders): the
//! histogram of sRGB-encoded luminance and of each channel's codes, and the radially
//! averaged power spectrum of luminance (a centred square crop, mean removed, Hann
//! window, 2-D DFT; power averaged in rings of spatial frequency, then over frames).

use super::{luminance, Frame};
use crate::scene::color::linear_to_srgb;
use serde::Serialize;

/// Histogram bins (over the 256 codes).
pub const HIST_BINS: usize = 32;
/// Rings of spatial frequency between 0 and 0.5 cycles/pixel.
pub const RINGS: usize = 16;
/// Largest crop side for the spectrum (pixels).
pub const MAX_CROP: usize = 128;
/// Most frames the spectrum is averaged over (evenly spaced).
pub const SPECTRUM_FRAMES: usize = 64;

/// Histograms and the power spectrum of a set of frames.
#[derive(Debug, Clone, Serialize)]
pub struct Distribution {
    /// Fraction of pixels per bin of encoded luminance.
    pub luminance: Vec<f32>,
    /// Fraction of pixels per bin of the red, green and blue codes.
    pub channels: [Vec<f32>; 3],
    /// (cycles/pixel at the ring's centre, log10 of the mean power).
    pub spectrum: Vec<(f32, f32)>,
}

/// Radially averaged power of the luminance `y` (`w`×`h`): a centred `n`×`n` crop.
fn radial_power(y: &[f32], w: usize, h: usize, n: usize) -> Vec<f64> {
    let (x0, y0) = ((w - n) / 2, (h - n) / 2);
    let hann: Vec<f64> = (0..n).map(|i| 0.5 - 0.5 * (std::f64::consts::TAU * (i as f64 + 0.5) / n as f64).cos()).collect();
    let crop: Vec<f64> = (0..n * n).map(|i| y[(y0 + i / n) * w + x0 + i % n] as f64).collect();
    let mean = crop.iter().sum::<f64>() / (n * n) as f64;
    let twiddle: Vec<(f64, f64)> = (0..n).map(|k| (std::f64::consts::TAU * k as f64 / n as f64).sin_cos()).map(|(s, c)| (c, -s)).collect();
    let dft = |input: &[(f64, f64)]| -> Vec<(f64, f64)> {
        (0..n).map(|k| input.iter().enumerate().fold((0.0, 0.0), |(re, im), (j, v)| {
            let (c, s) = twiddle[(k * j) % n];
            (re + v.0 * c - v.1 * s, im + v.0 * s + v.1 * c)
        })).collect()
    };
    let mut rows: Vec<(f64, f64)> = Vec::with_capacity(n * n);
    for r in 0..n {
        let line: Vec<(f64, f64)> = (0..n).map(|c| ((crop[r * n + c] - mean) * hann[r] * hann[c], 0.0)).collect();
        rows.extend(dft(&line));
    }
    let (mut power, mut count) = (vec![0.0f64; RINGS], vec![0usize; RINGS]);
    for c in 0..n {
        let col: Vec<(f64, f64)> = (0..n).map(|r| rows[r * n + c]).collect();
        for (r, v) in dft(&col).iter().enumerate() {
            let f = |k: usize| if k <= n / 2 { k as f64 } else { k as f64 - n as f64 };
            let radius = (f(r).powi(2) + f(c).powi(2)).sqrt() / n as f64;
            if radius > 0.0 && radius <= 0.5 {
                let ring = ((radius * 2.0 * RINGS as f64) as usize).min(RINGS - 1);
                power[ring] += (v.0 * v.0 + v.1 * v.1) / (n * n) as f64;
                count[ring] += 1;
            }
        }
    }
    power.iter().zip(&count).map(|(p, c)| p / (*c).max(1) as f64).collect()
}

impl Distribution {
    /// Measures `frames` (all one size); histograms over the pixels where `mask` is true.
    pub fn measure(frames: &[Frame], mask: &[bool]) -> Self {
        let (mut lum, mut ch) = (vec![0u64; HIST_BINS], [vec![0u64; HIST_BINS], vec![0u64; HIST_BINS], vec![0u64; HIST_BINS]]);
        let bin = |code: usize| code * HIST_BINS / 256;
        for f in frames {
            for (lin, px) in f.linear().iter().zip(f.rgb.chunks_exact(3)).enumerate().filter(|(i, _)| mask[*i]).map(|(_, v)| v) {
                lum[bin((linear_to_srgb(luminance(*lin).clamp(0.0, 1.0)) * 255.0).round() as usize)] += 1;
                for c in 0..3 {
                    ch[c][bin(px[c] as usize)] += 1;
                }
            }
        }
        let norm = |h: &[u64]| {
            let t = h.iter().sum::<u64>().max(1) as f32;
            h.iter().map(|v| *v as f32 / t).collect::<Vec<f32>>()
        };
        let (w, h) = (frames[0].width, frames[0].height);
        let n = w.min(h).min(MAX_CROP) & !1;
        let step = frames.len().div_ceil(SPECTRUM_FRAMES);
        let mut power = [0.0f64; RINGS];
        let used = frames.iter().step_by(step).count();
        for f in frames.iter().step_by(step) {
            for (p, v) in power.iter_mut().zip(radial_power(&f.luminance(), w, h, n)) {
                *p += v / used as f64;
            }
        }
        let spectrum = power.iter().enumerate().map(|(k, p)| ((k as f32 + 0.5) / (2 * RINGS) as f32, p.max(1e-30).log10() as f32)).collect();
        Distribution { luminance: norm(&lum), channels: [norm(&ch[0]), norm(&ch[1]), norm(&ch[2])], spectrum }
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing;
    use super::*;
    use crate::dataset::sensor::{apply, SensorParams};

    #[test]
    fn a_sine_grating_peaks_at_its_frequency() {
        let n = 64;
        // 0.25 cycles/pixel along x: ring 8 of 16 (0.25–0.28125).
        let y: Vec<f32> = (0..n * n).map(|i| 0.5 + 0.4 * (std::f32::consts::TAU * 0.25 * (i % n) as f32).sin()).collect();
        let p = radial_power(&y, n, n, n);
        let peak = p.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap().0;
        assert_eq!(peak, 8, "{p:?}");
    }

    #[test]
    fn blur_lowers_high_frequencies_and_histograms_sum_to_one() {
        let (w, h) = (64, 48);
        let mask = vec![true; w * h];
        let sharp = Distribution::measure(&testing::frames(4, w, h, |_, _| {}), &mask);
        let soft = Distribution::measure(&testing::frames(4, w, h, |_, rgb| apply(&SensorParams { defocus_px: 2.0, ..SensorParams::identity() }, w as u32, h as u32, rgb).unwrap()), &mask);
        assert!(soft.spectrum[RINGS - 1].1 < sharp.spectrum[RINGS - 1].1 - 1.0, "{:?} vs {:?}", soft.spectrum, sharp.spectrum);
        for hist in [&sharp.luminance, &sharp.channels[0], &soft.channels[2]] {
            assert!((hist.iter().sum::<f32>() - 1.0).abs() < 1e-4);
        }
    }
}
