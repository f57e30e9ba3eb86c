//! Histogram matching: each RGB channel of the image mapped through its own CDF and the
//! inverse CDF of the target frame's channel, so that its value distribution becomes the
//! target's (up to ties in 8-bit values).

use super::ImageAdapter;
use image::RgbImage;

/// Cumulative distribution of each channel: `cdf[c][v]` = fraction of values ≤ v.
pub fn cdfs(img: &RgbImage) -> [[f32; 256]; 3] {
    let mut hist = [[0u32; 256]; 3];
    for p in img.pixels() {
        for c in 0..3 {
            hist[c][p.0[c] as usize] += 1;
        }
    }
    let n = (img.width() * img.height()).max(1) as f32;
    hist.map(|h| {
        let mut acc = 0u32;
        let mut out = [0f32; 256];
        for (v, count) in h.iter().enumerate() {
            acc += count;
            out[v] = acc as f32 / n;
        }
        out
    })
}

/// The 8-bit map of each channel that carries `source`'s distribution onto `target`'s:
/// value v goes to the smallest target value whose CDF reaches the source CDF at v.
pub fn mapping(source: &[[f32; 256]; 3], target: &[[f32; 256]; 3]) -> [[u8; 256]; 3] {
    [0, 1, 2].map(|c| std::array::from_fn(|v| target[c].iter().position(|t| *t >= source[c][v] - 1e-6).unwrap_or(255) as u8))
}

/// Histogram matching towards each target frame.
pub struct HistogramMatch {
    targets: Vec<[[f32; 256]; 3]>,
}

impl HistogramMatch {
    /// Measures the target frames' channel CDFs.
    pub fn new(frames: &[RgbImage]) -> Self {
        HistogramMatch { targets: frames.iter().map(cdfs).collect() }
    }
}

impl ImageAdapter for HistogramMatch {
    fn targets(&self) -> usize {
        self.targets.len()
    }

    fn apply(&self, img: &mut RgbImage, target: usize) {
        let map = mapping(&cdfs(img), &self.targets[target]);
        for p in img.pixels_mut() {
            p.0 = [map[0][p.0[0] as usize], map[1][p.0[1] as usize], map[2][p.0[2] as usize]];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_uniform_ramp_takes_the_targets_distribution() {
        // Source: every value 0..=255 once per channel (16×16). Target: a quarter each of
        // 20, 60, 140 and 220 in red, all 100 in green, and a ramp 0..=127 twice in blue.
        let src = RgbImage::from_fn(16, 16, |x, y| {
            let v = (y * 16 + x) as u8;
            image::Rgb([v, v, v])
        });
        let tgt = RgbImage::from_fn(16, 16, |x, y| {
            let i = y * 16 + x;
            image::Rgb([[20, 60, 140, 220][(i / 64) as usize], 100, (i % 128) as u8])
        });
        let mut img = src.clone();
        HistogramMatch::new(std::slice::from_ref(&tgt)).apply(&mut img, 0);
        let sorted = |im: &RgbImage, c: usize| {
            let mut v: Vec<u8> = im.pixels().map(|p| p.0[c]).collect();
            v.sort();
            v
        };
        for c in 0..3 {
            assert_eq!(sorted(&img, c), sorted(&tgt, c), "channel {c}");
        }
        // Monotone: order is kept (the brightest source pixel is the brightest after).
        assert_eq!(img.get_pixel(15, 15).0, [220, 100, 127]);
        assert_eq!(img.get_pixel(0, 0).0, [20, 100, 0]);
        // Matching an image to itself changes nothing.
        let mut same = src.clone();
        HistogramMatch::new(std::slice::from_ref(&src)).apply(&mut same, 0);
        assert_eq!(same, src);
    }
}
