//! The sensor model, applied to a rendered RGB image in linear light, in the order a
//! camera produces them: exposure and white balance, bloom (veiling glare around the
//! highlights), defocus blur, motion blur, chromatic aberration, rain streaks (weather),
//! vignetting, shot + read noise, then 8-bit sRGB encoding through the camera's tone curve
//! (gamma and contrast, which clips highlights and crushes shadows) and, optionally, a JPEG
//! round trip. Labels (depth, ids) are not
//! touched: they describe the scene, not the sensor.

use super::config::{span, Source, Span};
use crate::scene::color::{linear_to_srgb, srgb_to_linear};
use crate::scene::error::SceneError;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use std::ops::Range;

/// `[randomization.sensor]`: the range of each sensor effect (a zero range is off).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SensorModel {
    /// Exposure shift (EV).
    pub exposure_ev: Span,
    /// Gain of the red and of the blue channel relative to green.
    pub white_balance: Span,
    /// Defocus: Gaussian blur σ (pixels).
    pub defocus_px: Span,
    /// Motion blur length (pixels), in a random direction.
    pub motion_px: Span,
    /// Lateral chromatic aberration: red/blue shift at the image corner (pixels).
    pub chromatic_px: Span,
    /// Vignetting: fraction of light lost at the image corner.
    pub vignetting: Span,
    /// Shot noise: variance per unit of linear signal.
    pub shot_noise: Span,
    /// Read noise: standard deviation in linear units.
    pub read_noise: Span,
    /// Probability of a JPEG round trip.
    pub jpeg: f32,
    /// JPEG quality (1–100).
    pub jpeg_quality: Span,
    /// Tone-curve gamma on the encoded value ([`tone_curve`]; 1 = none).
    pub tone_gamma: Span,
    /// Tone-curve contrast about mid-grey ([`tone_curve`]; 0 = none, > 0 clips).
    pub tone_contrast: Span,
    /// Bloom: fraction of the light above [`BLOOM_THRESHOLD`] spread around it (0 = none).
    pub bloom: Span,
    /// Bloom spread: Gaussian σ (pixels).
    pub bloom_radius_px: Span,
}

/// Linear level above which light blooms (after exposure, before clipping).
pub const BLOOM_THRESHOLD: f32 = 0.8;

/// The camera's tone curve on an sRGB-encoded value `y` in [0, 1]: first `y^gamma`, then
/// a linear contrast stretch about mid-grey, `0.5 + (1 + contrast)(y − 0.5)`, clipped to
/// [0, 1] — a positive contrast blows out bright walls and light panels the way a small
/// camera's curve does, which the renderer's filmic curve never does. Monotone in `y`.
pub fn tone_curve(y: f32, gamma: f32, contrast: f32) -> f32 {
    (0.5 + (1.0 + contrast) * (y.clamp(0.0, 1.0).powf(gamma) - 0.5)).clamp(0.0, 1.0)
}

/// The sensor parameters drawn for one frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SensorParams {
    /// Exposure shift (EV).
    pub exposure_ev: f32,
    /// Red and blue gains.
    pub white_balance: [f32; 2],
    /// Gaussian blur σ (pixels).
    pub defocus_px: f32,
    /// Motion blur length (pixels) and direction (degrees).
    pub motion: [f32; 2],
    /// Chromatic shift at the corner (pixels).
    pub chromatic_px: f32,
    /// Corner light loss.
    pub vignetting: f32,
    /// Shot-noise variance per unit signal.
    pub shot_noise: f32,
    /// Read-noise standard deviation.
    pub read_noise: f32,
    /// JPEG quality of the round trip, when there is one.
    pub jpeg_quality: Option<u8>,
    /// Rain streaks drawn over the image (from the weather factor).
    pub rain_streaks: u32,
    /// Seed of the per-pixel noise and streak positions.
    pub noise_seed: u64,
    /// Tone-curve gamma.
    pub tone_gamma: f32,
    /// Tone-curve contrast.
    pub tone_contrast: f32,
    /// Bloom strength.
    pub bloom: f32,
    /// Bloom σ (pixels).
    pub bloom_radius_px: f32,
}

impl SensorParams {
    /// Parameters that change nothing.
    pub fn identity() -> Self {
        SensorParams { exposure_ev: 0.0, white_balance: [1.0, 1.0], defocus_px: 0.0, motion: [0.0, 0.0], chromatic_px: 0.0, vignetting: 0.0, shot_noise: 0.0, read_noise: 0.0, jpeg_quality: None, rain_streaks: 0, noise_seed: 0, tone_gamma: 1.0, tone_contrast: 0.0, bloom: 0.0, bloom_radius_px: 0.0 }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SensorDef {
    enabled: Option<bool>,
    exposure_ev: Option<super::config::RangeDef>,
    white_balance: Option<super::config::RangeDef>,
    defocus_px: Option<super::config::RangeDef>,
    motion_px: Option<super::config::RangeDef>,
    chromatic_px: Option<super::config::RangeDef>,
    vignetting: Option<super::config::RangeDef>,
    shot_noise: Option<super::config::RangeDef>,
    read_noise: Option<super::config::RangeDef>,
    jpeg: Option<f64>,
    jpeg_quality: Option<super::config::RangeDef>,
    tone_gamma: Option<super::config::RangeDef>,
    tone_contrast: Option<super::config::RangeDef>,
    bloom: Option<super::config::RangeDef>,
    bloom_radius_px: Option<super::config::RangeDef>,
}


impl SensorModel {
    /// Reads `[randomization.sensor]`; `None` when `enabled = false`.
    pub fn from_table(src: &Source, table: &toml::Table, sp: &Range<usize>, field: &str) -> Result<Option<Self>, SceneError> {
        let d: SensorDef = src.parse(table, sp, field)?;
        let f = |k: &str| format!("{field}.{k}");
        let jpeg = match d.jpeg {
            None => 0.0,
            Some(p) if (0.0..=1.0).contains(&p) => p as f32,
            Some(p) => return Err(src.err(sp, &f("jpeg"), format!("is a probability; {p} is not in [0, 1]"))),
        };
        let model = SensorModel {
            exposure_ev: span(src, sp, &f("exposure_ev"), d.exposure_ev, Span::fixed(0.0), -10.0, 10.0)?,
            white_balance: span(src, sp, &f("white_balance"), d.white_balance, Span::fixed(1.0), 0.1, 10.0)?,
            defocus_px: span(src, sp, &f("defocus_px"), d.defocus_px, Span::fixed(0.0), 0.0, 20.0)?,
            motion_px: span(src, sp, &f("motion_px"), d.motion_px, Span::fixed(0.0), 0.0, 64.0)?,
            chromatic_px: span(src, sp, &f("chromatic_px"), d.chromatic_px, Span::fixed(0.0), 0.0, 16.0)?,
            vignetting: span(src, sp, &f("vignetting"), d.vignetting, Span::fixed(0.0), 0.0, 1.0)?,
            shot_noise: span(src, sp, &f("shot_noise"), d.shot_noise, Span::fixed(0.0), 0.0, 1.0)?,
            read_noise: span(src, sp, &f("read_noise"), d.read_noise, Span::fixed(0.0), 0.0, 1.0)?,
            jpeg,
            jpeg_quality: span(src, sp, &f("jpeg_quality"), d.jpeg_quality, Span(70.0, 95.0), 1.0, 100.0)?,
            tone_gamma: span(src, sp, &f("tone_gamma"), d.tone_gamma, Span::fixed(1.0), 0.2, 5.0)?,
            tone_contrast: span(src, sp, &f("tone_contrast"), d.tone_contrast, Span::fixed(0.0), -0.9, 4.0)?,
            bloom: span(src, sp, &f("bloom"), d.bloom, Span::fixed(0.0), 0.0, 10.0)?,
            bloom_radius_px: span(src, sp, &f("bloom_radius_px"), d.bloom_radius_px, Span::fixed(6.0), 0.5, 64.0)?,
        };
        Ok(d.enabled.unwrap_or(true).then_some(model))
    }

    /// Draws one frame's parameters.
    pub fn draw(&self, rng: &mut Pcg64) -> SensorParams {
        SensorParams {
            exposure_ev: self.exposure_ev.sample(rng),
            white_balance: [self.white_balance.sample(rng), self.white_balance.sample(rng)],
            defocus_px: self.defocus_px.sample(rng),
            motion: [self.motion_px.sample(rng), rng.random_range(0.0..180.0)],
            chromatic_px: self.chromatic_px.sample(rng),
            vignetting: self.vignetting.sample(rng),
            shot_noise: self.shot_noise.sample(rng),
            read_noise: self.read_noise.sample(rng),
            jpeg_quality: (rng.random::<f32>() < self.jpeg).then(|| self.jpeg_quality.sample(rng).round().clamp(1.0, 100.0) as u8),
            rain_streaks: 0,
            noise_seed: rng.random(),
            // Drawn after the others, so profiles without them draw as before.
            tone_gamma: self.tone_gamma.sample(rng),
            tone_contrast: self.tone_contrast.sample(rng),
            bloom: self.bloom.sample(rng),
            bloom_radius_px: self.bloom_radius_px.sample(rng),
        }
    }
}

/// A linear-light RGB image, row-major.
struct Linear {
    w: usize,
    h: usize,
    px: Vec<[f32; 3]>,
}

impl Linear {
    fn at(&self, x: i64, y: i64) -> [f32; 3] {
        let (x, y) = (x.clamp(0, self.w as i64 - 1) as usize, y.clamp(0, self.h as i64 - 1) as usize);
        self.px[y * self.w + x]
    }

    /// Bilinear sample of channel `c` at continuous pixel coordinates (centres at +0.5).
    fn bilinear(&self, x: f32, y: f32, c: usize) -> f32 {
        let (fx, fy) = (x - 0.5, y - 0.5);
        let (x0, y0) = (fx.floor(), fy.floor());
        let (tx, ty) = (fx - x0, fy - y0);
        let (x0, y0) = (x0 as i64, y0 as i64);
        let a = self.at(x0, y0)[c] * (1.0 - tx) + self.at(x0 + 1, y0)[c] * tx;
        let b = self.at(x0, y0 + 1)[c] * (1.0 - tx) + self.at(x0 + 1, y0 + 1)[c] * tx;
        a * (1.0 - ty) + b * ty
    }

    /// Separable Gaussian blur.
    fn gaussian(&mut self, sigma: f32) {
        let r = (3.0 * sigma).ceil() as i64;
        let kernel: Vec<f32> = (-r..=r).map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp()).collect();
        let sum: f32 = kernel.iter().sum();
        for horizontal in [true, false] {
            let src = Linear { w: self.w, h: self.h, px: self.px.clone() };
            for y in 0..self.h {
                for x in 0..self.w {
                    let mut acc = [0.0f32; 3];
                    for (k, wgt) in kernel.iter().enumerate() {
                        let o = k as i64 - r;
                        let p = if horizontal { src.at(x as i64 + o, y as i64) } else { src.at(x as i64, y as i64 + o) };
                        for c in 0..3 {
                            acc[c] += p[c] * wgt / sum;
                        }
                    }
                    self.px[y * self.w + x] = acc;
                }
            }
        }
    }

    /// Veiling glare: the light of each channel above [`BLOOM_THRESHOLD`], blurred with a
    /// Gaussian of σ `radius` and added back `strength` times, so highlights bleed into
    /// their surroundings while an image without highlights is unchanged.
    fn bloom(&mut self, strength: f32, radius: f32) {
        let mut glare = Linear { w: self.w, h: self.h, px: self.px.iter().map(|p| p.map(|v| (v - BLOOM_THRESHOLD).max(0.0))).collect() };
        if glare.px.iter().all(|p| p.iter().all(|v| *v == 0.0)) {
            return;
        }
        glare.gaussian(radius);
        for (p, g) in self.px.iter_mut().zip(&glare.px) {
            for c in 0..3 {
                p[c] += strength * g[c];
            }
        }
    }

    /// Box blur along a line of `length` pixels at `angle_deg`.
    fn motion(&mut self, length: f32, angle_deg: f32) {
        let n = length.ceil().max(1.0) as usize + 1;
        let (dx, dy) = (angle_deg.to_radians().cos(), angle_deg.to_radians().sin());
        let src = Linear { w: self.w, h: self.h, px: self.px.clone() };
        for y in 0..self.h {
            for x in 0..self.w {
                let mut acc = [0.0f32; 3];
                for i in 0..n {
                    let t = (i as f32 / (n - 1) as f32 - 0.5) * length;
                    for (c, a) in acc.iter_mut().enumerate() {
                        *a += src.bilinear(x as f32 + 0.5 + dx * t, y as f32 + 0.5 + dy * t, c) / n as f32;
                    }
                }
                self.px[y * self.w + x] = acc;
            }
        }
    }
}

/// Applies `params` to an 8-bit sRGB RGB image in place.
pub fn apply(params: &SensorParams, width: u32, height: u32, rgb: &mut [u8]) -> Result<(), String> {
    let (w, h) = (width as usize, height as usize);
    let lut: Vec<f32> = (0..256).map(|v| srgb_to_linear(v as f32 / 255.0)).collect();
    let mut img = Linear { w, h, px: rgb.chunks_exact(3).map(|c| [lut[c[0] as usize], lut[c[1] as usize], lut[c[2] as usize]]).collect() };
    let mut rng = Pcg64::seed_from_u64(params.noise_seed);
    let gain = 2f32.powf(params.exposure_ev);
    let gains = [gain * params.white_balance[0], gain, gain * params.white_balance[1]];
    for p in &mut img.px {
        for c in 0..3 {
            p[c] *= gains[c];
        }
    }
    if params.bloom > 0.0 && params.bloom_radius_px > 0.0 {
        img.bloom(params.bloom, params.bloom_radius_px);
    }
    if params.defocus_px > 0.05 {
        img.gaussian(params.defocus_px);
    }
    if params.motion[0] > 0.5 {
        img.motion(params.motion[0], params.motion[1]);
    }
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let corner = (cx * cx + cy * cy).sqrt();
    if params.chromatic_px > 0.01 {
        let k = params.chromatic_px / corner;
        let src = Linear { w, h, px: img.px.clone() };
        for y in 0..h {
            for x in 0..w {
                let (ox, oy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
                let r = src.bilinear(cx + ox * (1.0 + k), cy + oy * (1.0 + k), 0);
                let b = src.bilinear(cx + ox * (1.0 - k), cy + oy * (1.0 - k), 2);
                img.px[y * w + x][0] = r;
                img.px[y * w + x][2] = b;
            }
        }
    }
    for _ in 0..params.rain_streaks {
        let (x0, y0) = (rng.random_range(0.0..w as f32), rng.random_range(0.0..h as f32));
        let len = rng.random_range(0.04..0.12) * h as f32;
        let angle = rng.random_range(-12.0f32..12.0).to_radians();
        let alpha = rng.random_range(0.08..0.25);
        let steps = len.ceil() as usize;
        for i in 0..steps {
            let t = i as f32;
            let (x, y) = ((x0 + t * angle.sin()) as i64, (y0 + t * angle.cos()) as i64);
            if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                let p = &mut img.px[y as usize * w + x as usize];
                for v in p.iter_mut() {
                    *v = *v * (1.0 - alpha) + 0.9 * alpha;
                }
            }
        }
    }
    let noisy = params.shot_noise > 0.0 || params.read_noise > 0.0;
    for y in 0..h {
        for x in 0..w {
            let (ox, oy) = ((x as f32 + 0.5 - cx) / corner, (y as f32 + 0.5 - cy) / corner);
            let v = 1.0 - params.vignetting * (ox * ox + oy * oy);
            let p = &mut img.px[y * w + x];
            for value in p.iter_mut() {
                *value *= v;
                if noisy {
                    let var = params.shot_noise * value.max(0.0) + params.read_noise * params.read_noise;
                    *value += var.sqrt() * super::rng::standard_normal(&mut rng);
                }
            }
        }
    }
    let toned = params.tone_gamma != 1.0 || params.tone_contrast != 0.0;
    for (out, p) in rgb.chunks_exact_mut(3).zip(&img.px) {
        for c in 0..3 {
            let mut y = linear_to_srgb(p[c].clamp(0.0, 1.0));
            if toned {
                y = tone_curve(y, params.tone_gamma, params.tone_contrast);
            }
            out[c] = (y * 255.0).round() as u8;
        }
    }
    if let Some(q) = params.jpeg_quality {
        let mut buf = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, q).encode(rgb, width, height, image::ExtendedColorType::Rgb8).map_err(|e| format!("JPEG encoding failed: {e}"))?;
        let decoded = image::load_from_memory_with_format(&buf, image::ImageFormat::Jpeg).map_err(|e| format!("JPEG decoding failed: {e}"))?.to_rgb8();
        rgb.copy_from_slice(decoded.as_raw());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(v: u8) -> Vec<u8> {
        vec![v; 64 * 64 * 3]
    }

    fn variance(img: &[u8]) -> f64 {
        let n = img.len() as f64;
        let mean = img.iter().map(|v| *v as f64).sum::<f64>() / n;
        img.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / n
    }

    /// Sum of squared horizontal and vertical differences.
    fn gradient_energy(img: &[u8], w: usize) -> f64 {
        let h = img.len() / 3 / w;
        let mut e = 0.0;
        for y in 0..h - 1 {
            for x in 0..w - 1 {
                for c in 0..3 {
                    let p = img[(y * w + x) * 3 + c] as f64;
                    e += (img[(y * w + x + 1) * 3 + c] as f64 - p).powi(2) + (img[((y + 1) * w + x) * 3 + c] as f64 - p).powi(2);
                }
            }
        }
        e
    }

    #[test]
    fn identity_changes_nothing() {
        let mut img: Vec<u8> = (0..64 * 64 * 3).map(|i| (i * 7 % 256) as u8).collect();
        let before = img.clone();
        apply(&SensorParams::identity(), 64, 64, &mut img).unwrap();
        assert_eq!(img, before);
    }

    #[test]
    fn tone_curve_by_hand() {
        // y = 0.25: gamma 2 → 0.0625; contrast 1 → 0.5 + 2·(0.0625 − 0.5) = −0.375 → 0.
        assert_eq!(tone_curve(0.25, 2.0, 1.0), 0.0);
        // gamma 1, contrast 0.5: 0.6 → 0.5 + 1.5·0.1 = 0.65; 0.9 → 1.1 → clipped to 1.
        assert!((tone_curve(0.6, 1.0, 0.5) - 0.65).abs() < 1e-6);
        assert_eq!(tone_curve(0.9, 1.0, 0.5), 1.0);
        assert!((tone_curve(0.5, 0.5, 0.0) - 0.5f32.sqrt()).abs() < 1e-6);
        // Monotone, identity at (1, 0).
        let ys: Vec<f32> = (0..=100).map(|i| i as f32 / 100.0).collect();
        assert!(ys.windows(2).all(|w| tone_curve(w[0], 1.3, 0.4) <= tone_curve(w[1], 1.3, 0.4)));
        assert!(ys.iter().all(|y| (tone_curve(*y, 1.0, 0.0) - y).abs() < 1e-6));
    }

    #[test]
    fn contrast_clips_highlights_in_the_image() {
        let ramp: Vec<u8> = (0..64 * 64).flat_map(|i| [(i % 64 * 4) as u8; 3]).collect();
        let clipped = |img: &[u8]| img.iter().filter(|v| **v == 255).count();
        let mut img = ramp.clone();
        apply(&SensorParams { tone_contrast: 0.5, ..SensorParams::identity() }, 64, 64, &mut img).unwrap();
        // Codes ≥ 0.5 + 0.5/1.5 = 0.833 (212.5) clip: the 10 columns of codes 216..=252.
        assert_eq!(clipped(&ramp), 0);
        assert_eq!(clipped(&img), 10 * 64 * 3);
        // Mid grey stays put.
        assert_eq!(img[32 * 3], ramp[32 * 3]);
    }

    #[test]
    fn bloom_spreads_highlights_and_leaves_dim_images_alone() {
        let (w, h) = (64usize, 64usize);
        let mut dim = flat(150);
        apply(&SensorParams { bloom: 2.0, bloom_radius_px: 4.0, ..SensorParams::identity() }, 64, 64, &mut dim).unwrap();
        assert_eq!(dim, flat(150), "nothing above the threshold: no glare");
        // A white square on a dark wall: the wall next to it brightens, far away it does not.
        let mut img: Vec<u8> = (0..w * h).flat_map(|i| {
            let (x, y) = (i % w, i / w);
            [if (28..36).contains(&x) && (28..36).contains(&y) { 255 } else { 40 }; 3]
        }).collect();
        let before = img.clone();
        apply(&SensorParams { bloom: 1.0, bloom_radius_px: 3.0, ..SensorParams::identity() }, 64, 64, &mut img).unwrap();
        let at = |im: &[u8], x: usize, y: usize| im[(y * w + x) * 3];
        assert!(at(&img, 38, 32) > at(&before, 38, 32) + 10, "next to the light: {} -> {}", at(&before, 38, 32), at(&img, 38, 32));
        assert_eq!(at(&img, 2, 2), at(&before, 2, 2), "far corner unchanged");
        assert_eq!(at(&img, 32, 32), 255);
    }

    #[test]
    fn noise_raises_the_variance_of_a_flat_wall() {
        let mut img = flat(128);
        assert_eq!(variance(&img), 0.0);
        apply(&SensorParams { shot_noise: 0.002, read_noise: 0.01, noise_seed: 3, ..SensorParams::identity() }, 64, 64, &mut img).unwrap();
        // σ in linear ≈ sqrt(0.002·0.216 + 1e-4) ≈ 0.023 → ≈ 4 sRGB codes at mid grey.
        let v = variance(&img);
        assert!(v > 4.0 && v < 100.0, "variance {v}");
    }

    #[test]
    fn blur_lowers_gradient_energy() {
        let checker: Vec<u8> = (0..64 * 64).flat_map(|i| {
            let (x, y) = (i % 64, i / 64);
            let v = if (x / 4 + y / 4) % 2 == 0 { 230 } else { 30 };
            [v, v, v]
        }).collect();
        let before = gradient_energy(&checker, 64);
        for params in [SensorParams { defocus_px: 1.5, ..SensorParams::identity() }, SensorParams { motion: [6.0, 30.0], ..SensorParams::identity() }] {
            let mut img = checker.clone();
            apply(&params, 64, 64, &mut img).unwrap();
            let after = gradient_energy(&img, 64);
            assert!(after < 0.6 * before, "{params:?}: gradient energy {before} -> {after}");
        }
    }

    #[test]
    fn vignetting_darkens_corners_not_the_centre() {
        let mut img = flat(200);
        apply(&SensorParams { vignetting: 0.5, ..SensorParams::identity() }, 64, 64, &mut img).unwrap();
        let at = |x: usize, y: usize| img[(y * 64 + x) * 3];
        assert!(at(32, 32) >= 199, "centre {}", at(32, 32));
        assert!(at(0, 0) < 170, "corner {}", at(0, 0));
    }

    #[test]
    fn exposure_and_white_balance_scale_linear_light() {
        let mut img = flat(128);
        apply(&SensorParams { exposure_ev: -1.0, white_balance: [2.0, 0.5], ..SensorParams::identity() }, 64, 64, &mut img).unwrap();
        // Linear 0.2158: red ×1 (2·0.5), green ×0.5, blue ×0.25.
        let expect = |l: f32| (linear_to_srgb(l) * 255.0).round() as u8;
        assert_eq!(&img[..3], &[expect(0.21586), expect(0.10793), expect(0.053965)]);
    }

    #[test]
    fn chromatic_aberration_separates_channels_at_edges_only() {
        let mut img: Vec<u8> = (0..64 * 64).flat_map(|i| if (i % 64) < 48 { [200, 200, 200] } else { [20, 20, 20] }).collect();
        apply(&SensorParams { chromatic_px: 3.0, ..SensorParams::identity() }, 64, 64, &mut img).unwrap();
        let px = |x: usize, y: usize| &img[(y * 64 + x) * 3..(y * 64 + x) * 3 + 3];
        assert_eq!(px(20, 32)[0], px(20, 32)[2], "flat interior stays grey");
        let split = (40..56).any(|x| px(x, 4)[0].abs_diff(px(x, 4)[2]) > 30);
        assert!(split, "red and blue should separate near the edge at the image side");
    }

    #[test]
    fn jpeg_round_trip_changes_pixels_a_little() {
        let mut img: Vec<u8> = (0..64 * 64 * 3).map(|i| ((i / 3) % 64 * 4) as u8).collect();
        let before = img.clone();
        apply(&SensorParams { jpeg_quality: Some(60), ..SensorParams::identity() }, 64, 64, &mut img).unwrap();
        let diff: f64 = img.iter().zip(&before).map(|(a, b)| (*a as f64 - *b as f64).abs()).sum::<f64>() / img.len() as f64;
        assert!(diff > 0.1 && diff < 8.0, "mean abs change {diff}");
    }
}
