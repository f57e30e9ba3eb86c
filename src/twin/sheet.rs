//! A picture people can read: for each place, the real frame in its middle, the twin
//! rendered at that frame's pose, and their difference.

use image::{Rgb, RgbImage};

/// The sheet: one row per place (top to bottom), columns real | render | |real − render|
/// (the mean over channels, doubled, in grey). Tiles take the render's size; a real frame
/// of another size is resized to it. `pairs` holds (real, render) per place.
pub fn sheet(pairs: &[(RgbImage, RgbImage)]) -> RgbImage {
    let (w, h) = pairs.first().map_or((1, 1), |(_, r)| r.dimensions());
    let mut out = RgbImage::new(3 * w, h * pairs.len().max(1) as u32);
    for (row, (real, render)) in pairs.iter().enumerate() {
        let real = if real.dimensions() == (w, h) { real.clone() } else { image::imageops::resize(real, w, h, image::imageops::FilterType::Triangle) };
        let y0 = row as u32 * h;
        for y in 0..h {
            for x in 0..w {
                let (a, b) = (real.get_pixel(x, y), render.get_pixel(x, y));
                let d = (0..3).map(|c| u32::from(a[c].abs_diff(b[c]))).sum::<u32>() * 2 / 3;
                let d = d.min(255) as u8;
                out.put_pixel(x, y0 + y, *a);
                out.put_pixel(w + x, y0 + y, *b);
                out.put_pixel(2 * w + x, y0 + y, Rgb([d, d, d]));
            }
        }
    }
    out
}

/// The frame in the middle of each of `places` equal parts of a walk of `n` frames.
pub fn middle_frames(n: usize, places: usize) -> Vec<usize> {
    (0..places).map(|p| ((2 * p + 1) * n / (2 * places)).min(n.saturating_sub(1))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_hold_real_render_and_difference() {
        let real = RgbImage::from_pixel(4, 2, Rgb([100, 50, 0]));
        let render = RgbImage::from_pixel(4, 2, Rgb([40, 50, 30]));
        let s = sheet(&[(real.clone(), render.clone()), (render.clone(), render.clone())]);
        assert_eq!(s.dimensions(), (12, 4));
        assert_eq!(*s.get_pixel(1, 0), Rgb([100, 50, 0]));
        assert_eq!(*s.get_pixel(5, 1), Rgb([40, 50, 30]));
        // (60 + 0 + 30) · 2 / 3 = 60; the second row's difference is zero.
        assert_eq!(*s.get_pixel(9, 0), Rgb([60, 60, 60]));
        assert_eq!(*s.get_pixel(9, 3), Rgb([0, 0, 0]));
        assert_eq!(middle_frames(111, 12), [4, 13, 23, 32, 41, 50, 60, 69, 78, 87, 97, 106]);
    }
}
