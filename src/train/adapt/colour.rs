//! Colour-statistics transfer (Reinhard, Ashikhmin, Gooch & Shirley, "Color transfer
//! between images", IEEE CG&A 2001): in the decorrelated, perceptual lαβ space (log LMS
//! cone responses, rotated), each channel of the image is shifted and scaled so that its
//! mean and standard deviation equal the target frame's; then back to RGB.

use super::ImageAdapter;
use image::RgbImage;

/// RGB → LMS (Reinhard et al., eq. 4).
const RGB_LMS: [[f32; 3]; 3] = [[0.3811, 0.5783, 0.0402], [0.1967, 0.7244, 0.0782], [0.0241, 0.1288, 0.8444]];
/// LMS → RGB: the exact inverse of [`RGB_LMS`] (the paper's eq. 9 rounds it to four
/// digits, which would not round-trip).
const LMS_RGB: [[f32; 3]; 3] = [[4.46867, -3.588676, 0.119604], [-1.219717, 2.383088, -0.16263], [0.058508, -0.261078, 1.205666]];
/// Smallest cone response taken the log of (black pixels).
const FLOOR: f32 = 1.0 / 255.0;

fn mul(m: &[[f32; 3]; 3], v: [f32; 3]) -> [f32; 3] {
    [0, 1, 2].map(|r| m[r][0] * v[0] + m[r][1] * v[1] + m[r][2] * v[2])
}

/// An RGB pixel (0–1) in lαβ.
pub fn to_lab(rgb: [f32; 3]) -> [f32; 3] {
    let [l, m, s] = mul(&RGB_LMS, rgb).map(|c| c.max(FLOOR).log10());
    let (r3, r6, r2) = (3f32.sqrt(), 6f32.sqrt(), 2f32.sqrt());
    [(l + m + s) / r3, (l + m - 2.0 * s) / r6, (l - m) / r2]
}

/// An lαβ value back to RGB (0–1, unclipped).
pub fn from_lab(lab: [f32; 3]) -> [f32; 3] {
    let [a, b, c] = [lab[0] / 3f32.sqrt(), lab[1] / 6f32.sqrt(), lab[2] / 2f32.sqrt()];
    let log = [a + b + c, a + b - c, a - 2.0 * b];
    mul(&LMS_RGB, log.map(|v| 10f32.powf(v)))
}

/// Per-channel (mean, standard deviation) of an image in lαβ.
pub fn lab_moments(img: &RgbImage) -> [(f32, f32); 3] {
    let labs: Vec<[f32; 3]> = img.pixels().map(|p| to_lab(p.0.map(|v| v as f32 / 255.0))).collect();
    let n = labs.len().max(1) as f32;
    [0, 1, 2].map(|c| {
        let mean = labs.iter().map(|l| l[c]).sum::<f32>() / n;
        let var = labs.iter().map(|l| (l[c] - mean).powi(2)).sum::<f32>() / n;
        (mean, var.sqrt())
    })
}

/// Colour transfer towards the lαβ moments of each target frame.
pub struct ColourTransfer {
    targets: Vec<[(f32, f32); 3]>,
}

impl ColourTransfer {
    /// Measures the target frames' moments.
    pub fn new(frames: &[RgbImage]) -> Self {
        ColourTransfer { targets: frames.iter().map(lab_moments).collect() }
    }
}

impl ImageAdapter for ColourTransfer {
    fn targets(&self) -> usize {
        self.targets.len()
    }

    fn apply(&self, img: &mut RgbImage, target: usize) {
        let source = lab_moments(img);
        let t = &self.targets[target];
        for p in img.pixels_mut() {
            let lab = to_lab(p.0.map(|v| v as f32 / 255.0));
            let moved = [0, 1, 2].map(|c| (lab[c] - source[c].0) * t[c].1 / source[c].1.max(1e-6) + t[c].0);
            p.0 = from_lab(moved).map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth image of mid-range colours (no clipping after a moderate transfer).
    fn image(seed: u32, tint: [f32; 3]) -> RgbImage {
        RgbImage::from_fn(32, 24, |x, y| {
            let t = ((x * 7 + y * 13 + seed * 5) % 97) as f32 / 97.0;
            image::Rgb([0, 1, 2].map(|c| ((0.3 + 0.35 * t) * tint[c] * 255.0) as u8))
        })
    }

    #[test]
    fn lab_round_trips() {
        for rgb in [[0.2, 0.5, 0.7], [0.9, 0.9, 0.9], [0.05, 0.3, 0.1]] {
            let back = from_lab(to_lab(rgb));
            assert!((0..3).all(|c| (back[c] - rgb[c]).abs() < 2e-3), "{rgb:?} → {back:?}");
        }
    }

    #[test]
    fn transfer_moves_the_moments_to_the_targets() {
        let target = image(3, [0.9, 0.75, 0.6]);
        let mut img = image(1, [0.6, 0.8, 1.0]);
        let before = lab_moments(&img);
        let want = lab_moments(&target);
        ColourTransfer::new(&[target]).apply(&mut img, 0);
        let after = lab_moments(&img);
        for c in 0..3 {
            // 8-bit rounding leaves a little.
            assert!((after[c].0 - want[c].0).abs() < 0.01 && (after[c].1 - want[c].1).abs() < 0.01 + 0.05 * want[c].1, "channel {c}: {before:?} → {after:?}, want {want:?}");
        }
        assert!((before[1].0 - want[1].0).abs() > 0.02 || (before[2].0 - want[2].0).abs() > 0.02, "the test images must differ in colour");
    }
}
