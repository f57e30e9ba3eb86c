//! Fourier domain adaptation (Yang & Soatto, "FDA: Fourier Domain Adaptation for Semantic
//! Segmentation", CVPR 2020): per channel, the 2-D spectrum of the image keeps its phase
//! (the scene's structure) while the amplitude of the lowest frequencies — a square of
//! half-width `b = ⌊β · min(h, w)⌋` around the zero frequency — is replaced by the target
//! frame's (its overall colour, contrast and illumination); the inverse transform, clipped
//! to 8 bits, is the adapted image.

use super::ImageAdapter;
use image::RgbImage;
use rustfft::num_complex::Complex32;
use rustfft::FftPlanner;

/// A 2-D FFT of an h × w row-major grid (rows, then columns), forward or inverse
/// (unnormalised, as rustfft).
fn fft2(data: &mut [Complex32], w: usize, h: usize, inverse: bool) {
    let mut planner = FftPlanner::<f32>::new();
    let (row, col) = if inverse { (planner.plan_fft_inverse(w), planner.plan_fft_inverse(h)) } else { (planner.plan_fft_forward(w), planner.plan_fft_forward(h)) };
    for r in data.chunks_exact_mut(w) {
        row.process(r);
    }
    let mut column = vec![Complex32::default(); h];
    for x in 0..w {
        for y in 0..h {
            column[y] = data[y * w + x];
        }
        col.process(&mut column);
        for y in 0..h {
            data[y * w + x] = column[y];
        }
    }
}

/// Whether frequency (u, v) of a w × h spectrum lies in the low band of half-width `b`
/// (frequencies wrap: index k is frequency min(k, n − k)).
fn in_band(u: usize, v: usize, w: usize, h: usize, b: usize) -> bool {
    u.min(w - u) <= b && v.min(h - v) <= b
}

/// The band half-width for an image of w × h at `beta`.
pub fn band(w: usize, h: usize, beta: f32) -> usize {
    (beta * w.min(h) as f32).floor() as usize
}

/// The amplitude spectrum of one channel (w × h values).
pub fn amplitude(channel: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut f: Vec<Complex32> = channel.iter().map(|v| Complex32::new(*v, 0.0)).collect();
    fft2(&mut f, w, h, false);
    f.iter().map(|c| c.norm()).collect()
}

/// One channel with its low band's amplitude replaced by `target_amp` (the phase kept),
/// transformed back; unclipped.
pub fn swap_band(channel: &[f32], target_amp: &[f32], w: usize, h: usize, b: usize) -> Vec<f32> {
    let mut f: Vec<Complex32> = channel.iter().map(|v| Complex32::new(*v, 0.0)).collect();
    fft2(&mut f, w, h, false);
    for v in 0..h {
        for u in 0..w {
            if in_band(u, v, w, h, b) {
                let i = v * w + u;
                let phase = f[i].arg();
                f[i] = Complex32::from_polar(target_amp[i], phase);
            }
        }
    }
    fft2(&mut f, w, h, true);
    let n = (w * h) as f32;
    f.iter().map(|c| c.re / n).collect()
}

fn channel(img: &RgbImage, c: usize) -> Vec<f32> {
    img.pixels().map(|p| p.0[c] as f32).collect()
}

/// FDA towards each target frame's low-frequency amplitude.
pub struct Fda {
    /// Per target frame, per channel, the amplitude spectrum.
    targets: Vec<[Vec<f32>; 3]>,
    /// Band half-width (frequencies).
    band: usize,
    size: (usize, usize),
}

impl Fda {
    /// Transforms the target frames (all of one size, the training images' size).
    pub fn new(frames: &[RgbImage], beta: f32) -> Self {
        let (w, h) = frames.first().map_or((0, 0), |f| (f.width() as usize, f.height() as usize));
        Fda { targets: frames.iter().map(|f| [0, 1, 2].map(|c| amplitude(&channel(f, c), w, h))).collect(), band: band(w, h, beta), size: (w, h) }
    }
}

impl ImageAdapter for Fda {
    fn targets(&self) -> usize {
        self.targets.len()
    }

    fn apply(&self, img: &mut RgbImage, target: usize) {
        let (w, h) = self.size;
        assert_eq!((img.width() as usize, img.height() as usize), (w, h), "FDA was built for {w}×{h} images");
        let out: Vec<Vec<f32>> = (0..3).map(|c| swap_band(&channel(img, c), &self.targets[target][c], w, h, self.band)).collect();
        for (i, p) in img.pixels_mut().enumerate() {
            p.0 = [0, 1, 2].map(|c| out[c][i].round().clamp(0.0, 255.0) as u8);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spectrum(channel: &[f32], w: usize, h: usize) -> Vec<Complex32> {
        let mut f: Vec<Complex32> = channel.iter().map(|v| Complex32::new(*v, 0.0)).collect();
        fft2(&mut f, w, h, false);
        f
    }

    /// A pseudo-random grid of values 0–255.
    fn grid(seed: u64, w: usize, h: usize) -> Vec<f32> {
        let mut s = seed;
        (0..w * h)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (s >> 56) as f32
            })
            .collect()
    }

    #[test]
    fn the_phase_is_kept_and_the_low_band_amplitude_swapped() {
        let (w, h) = (20, 12);
        let (src, tgt) = (grid(1, w, h), grid(2, w, h));
        let b = band(w, h, 0.2); // ⌊0.2 · 12⌋ = 2
        assert_eq!(b, 2);
        let out = swap_band(&src, &amplitude(&tgt, w, h), w, h, b);
        let (fs, ft, fo) = (spectrum(&src, w, h), spectrum(&tgt, w, h), spectrum(&out, w, h));
        let (mut inside, mut outside) = (0, 0);
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                let want = if in_band(u, v, w, h, b) { ft[i].norm() } else { fs[i].norm() };
                assert!((fo[i].norm() - want).abs() < 1e-2 * want.max(1.0), "amplitude at ({u}, {v}): {} vs {want}", fo[i].norm());
                if fs[i].norm() > 1.0 {
                    // Phases equal (compare as unit vectors, which wraps the angle).
                    let d = (fo[i] / fo[i].norm() - fs[i] / fs[i].norm()).norm();
                    assert!(d < 1e-3, "phase at ({u}, {v}) moved by {d}");
                }
                if in_band(u, v, w, h, b) { inside += 1 } else { outside += 1 }
            }
        }
        // The band is (2b + 1)² frequencies, wrapped.
        assert_eq!((inside, outside), (25, w * h - 25));
        // The mean (zero frequency) is the target's.
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        assert!((mean(&out) - mean(&tgt)).abs() < 1e-3, "{} vs {}", mean(&out), mean(&tgt));
    }

    #[test]
    fn a_frame_adapted_to_itself_is_unchanged() {
        let img = RgbImage::from_fn(16, 8, |x, y| image::Rgb([(x * 15) as u8, (y * 30) as u8, ((x + y) * 9) as u8]));
        let fda = Fda::new(std::slice::from_ref(&img), 0.1);
        let mut out = img.clone();
        fda.apply(&mut out, 0);
        assert_eq!(out, img);
    }
}
