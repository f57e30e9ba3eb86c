//! JPEG quality from the quantisation tables: the DQT segments of a JPEG header are read
//! (8- or 16-bit entries, in zigzag order) and compared with the IJG (libjpeg) standard
//! luminance and chrominance tables scaled for each quality 1–100 (scale 5000/q below 50,
//! 200 − 2q from 50; entries (t·scale + 50)/100 clamped to 1–255, as libjpeg and the
//! `image` crate's encoder do). The quality with the smallest mean absolute difference
//! wins; the difference is kept, so tables that are not IJG's show as a poor match.

use super::Frame;
use serde::Serialize;

/// The IJG luminance table (Annex K), in natural (row-major) order.
const STD_LUMA: [u8; 64] = [
    16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24, 40, 57, 69, 56, 14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113, 92, 49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99,
];

/// The IJG chrominance table (Annex K), in natural order.
const STD_CHROMA: [u8; 64] = [
    17, 18, 24, 47, 99, 99, 99, 99, 18, 21, 26, 66, 99, 99, 99, 99, 24, 26, 56, 99, 99, 99, 99, 99, 47, 66, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99, 99,
];

/// Natural index of the k-th coefficient in zigzag order.
const ZIGZAG: [u8; 64] = [
    0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34, 27, 20, 13, 6, 7, 14, 21, 28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37, 44, 51, 58, 59, 52, 45, 38, 31, 39, 46, 53, 60, 61, 54, 47, 55, 62, 63,
];

/// The estimated quality of one JPEG.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Quality {
    /// Best-matching IJG quality (1–100).
    pub quality: u8,
    /// Mean absolute difference between the file's tables and the IJG tables at that
    /// quality (0: an exact IJG table).
    pub mismatch: f32,
}

/// The quantisation tables of a JPEG (id 0–3, natural order), up to the first scan;
/// `None` when `bytes` is not a JPEG or is cut short inside a DQT segment.
pub fn tables(bytes: &[u8]) -> Option<Vec<(u8, [u16; 64])>> {
    if !bytes.starts_with(&[0xFF, 0xD8]) {
        return None;
    }
    let mut out = Vec::new();
    let mut i = 2;
    while i + 4 <= bytes.len() && bytes[i] == 0xFF {
        let marker = bytes[i + 1];
        if marker == 0xFF {
            i += 1;
            continue;
        }
        if marker == 0xDA || marker == 0xD9 {
            break;
        }
        let len = usize::from(bytes[i + 2]) << 8 | usize::from(bytes[i + 3]);
        let seg = bytes.get(i + 4..i + 2 + len)?;
        if marker == 0xDB {
            let mut j = 0;
            while j < seg.len() {
                let (wide, id) = (seg[j] >> 4 == 1, seg[j] & 15);
                let n = if wide { 128 } else { 64 };
                let body = seg.get(j + 1..j + 1 + n)?;
                let mut t = [0u16; 64];
                for (k, z) in ZIGZAG.iter().enumerate() {
                    t[*z as usize] = if wide { u16::from(body[2 * k]) << 8 | u16::from(body[2 * k + 1]) } else { u16::from(body[k]) };
                }
                out.push((id, t));
                j += 1 + n;
            }
        }
        i += 2 + len;
    }
    Some(out)
}

/// The IJG table `base` scaled for `quality`.
fn scaled(base: &[u8; 64], quality: u8) -> [u16; 64] {
    let q = u32::from(quality.clamp(1, 100));
    let scale = if q < 50 { 5000 / q } else { 200 - 2 * q };
    std::array::from_fn(|k| ((u32::from(base[k]) * scale + 50) / 100).clamp(1, 255) as u16)
}

/// Estimated quality of the JPEG in `bytes`; `None` when it is not a JPEG or has no
/// quantisation table.
pub fn quality_of(bytes: &[u8]) -> Option<Quality> {
    let tables = tables(bytes)?;
    if tables.is_empty() {
        return None;
    }
    (1..=100u8)
        .map(|q| {
            let err: f32 = tables.iter().map(|(id, t)| {
                let std = scaled(if *id == 0 { &STD_LUMA } else { &STD_CHROMA }, q);
                t.iter().zip(&std).map(|(a, b)| (f32::from(*a) - f32::from(*b)).abs()).sum::<f32>()
            }).sum::<f32>() / (64 * tables.len()) as f32;
            Quality { quality: q, mismatch: err }
        })
        .min_by(|a, b| a.mismatch.total_cmp(&b.mismatch))
}

/// JPEG quality over a set of frames.
#[derive(Debug, Clone, Serialize)]
pub struct QualityRange {
    /// Frames that are JPEGs.
    pub frames: usize,
    /// Lowest and highest estimated quality.
    pub min: u8,
    /// Highest estimated quality.
    pub max: u8,
    /// Largest table mismatch seen.
    pub mismatch: f32,
}

impl QualityRange {
    /// The range over the JPEG frames of `frames`; `None` when none is a JPEG.
    pub fn of(frames: &[Frame]) -> Option<Self> {
        let q: Vec<Quality> = frames.iter().filter_map(|f| f.jpeg).collect();
        Some(QualityRange { frames: q.len(), min: q.iter().map(|q| q.quality).min()?, max: q.iter().map(|q| q.quality).max()?, mismatch: q.iter().map(|q| q.mismatch).fold(0.0, f32::max) })
    }
}

#[cfg(test)]
mod tests {
    use super::super::testing;
    use super::*;

    #[test]
    fn quality_of_the_image_crates_jpegs() {
        let rgb = testing::mondrian(3, 64, 48);
        for q in [30u8, 60, 75, 90, 95] {
            let mut buf = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, q).encode(&rgb, 64, 48, image::ExtendedColorType::Rgb8).unwrap();
            let got = quality_of(&buf).unwrap();
            assert_eq!(got, Quality { quality: q, mismatch: 0.0 }, "quality {q}");
        }
        let mut png = Vec::new();
        image::RgbImage::from_raw(64, 48, rgb).unwrap().write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        assert_eq!(quality_of(&png), None);
        assert_eq!(quality_of(&[0xFF, 0xD8, 0xFF, 0xDB, 0x00, 0x43, 0x00, 1, 2]), None, "cut short");
    }
}
