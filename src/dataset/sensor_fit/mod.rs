//! Fitting the sensor model ([`super::sensor`]) to a real camera from unlabelled frames:
//! each estimator family measures one effect on a folder of images, [`measure`] gathers
//! them into [`Measured`], and [`Fitted::new`] turns the real frames' measurements,
//! relative to a reference (renders, or an ideal camera), into sensor parameters with a
//! spread, written as a `[randomization.sensor]` profile ([`Fitted::to_toml`]) that the
//! renderer reads as it is.
//!
//! Families: [`tone`] (exposure, tone curve, clipping, white balance), [`noise`] (shot and
//! read noise from flat patches), [`blur`] (defocus from the re-blur ratio), [`lens`]
//! (fisheye image circle and vignetting), [`jpeg`] (quality from the quantisation tables)
//! and [`spectrum`] (histograms and power spectrum, for comparing sets in a report).

pub mod blur;
pub mod jpeg;
pub mod lens;
pub mod noise;
pub mod spectrum;
pub mod tone;

use super::config::Span;
use super::real::{decode_image, is_image};
use super::sensor::SensorModel;
use crate::scene::color::srgb_to_linear;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One decoded frame: 8-bit sRGB RGB, row-major, and its JPEG quality when it was a JPEG.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Where it was read from (or a label for an in-memory frame).
    pub path: PathBuf,
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// RGB8 sRGB pixels.
    pub rgb: Vec<u8>,
    /// Estimated IJG quality when the file was a JPEG with quantisation tables.
    pub jpeg: Option<jpeg::Quality>,
}

impl Frame {
    /// Linear-light RGB of every pixel (the sRGB transfer function undone).
    pub fn linear(&self) -> Vec<[f32; 3]> {
        let lut = linear_lut();
        self.rgb.chunks_exact(3).map(|c| [lut[c[0] as usize], lut[c[1] as usize], lut[c[2] as usize]]).collect()
    }

    /// Linear-light Rec. 709 luminance of every pixel.
    pub fn luminance(&self) -> Vec<f32> {
        self.linear().iter().map(|p| luminance(*p)).collect()
    }
}

/// The 256 sRGB codes in linear light.
pub fn linear_lut() -> [f32; 256] {
    std::array::from_fn(|v| srgb_to_linear(v as f32 / 255.0))
}

/// Rec. 709 luminance of a linear RGB value.
pub fn luminance(p: [f32; 3]) -> f32 {
    crate::scene::color::luminance(glam::Vec3::from(p))
}

/// Every image file under `dir`, recursively, sorted by path (judged by extension, as
/// [`is_image`]); hidden files and folders are skipped.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>, String> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        let entries = std::fs::read_dir(&d).map_err(|e| format!("{}: cannot read folder: {e}", d.display()))?;
        for e in entries {
            let p = e.map_err(|e| format!("{}: cannot read folder: {e}", d.display()))?.path();
            if p.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.')) {
                continue;
            }
            if p.is_dir() {
                todo.push(p);
            } else if is_image(&p) {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Decodes `paths` (at most `max` of them, evenly spaced in path order) as RGB8 frames,
/// reading each JPEG's quality from its header. Frames of a size other than the most
/// common one are left out (counted in the second value). Fails on the first image that
/// does not decode, naming it, or when there is none.
pub fn load_frames(paths: &[PathBuf], max: usize) -> Result<(Vec<Frame>, usize), String> {
    if paths.is_empty() {
        return Err("no images found".into());
    }
    let step = paths.len().div_ceil(max.max(1));
    let mut frames = Vec::new();
    for p in paths.iter().step_by(step) {
        let img = decode_image(p)?.to_rgb8();
        let bytes = std::fs::read(p).map_err(|e| format!("{}: cannot read: {e}", p.display()))?;
        let jpeg = jpeg::quality_of(&bytes);
        frames.push(Frame { path: p.clone(), width: img.width() as usize, height: img.height() as usize, rgb: img.into_raw(), jpeg });
    }
    let mut sizes: Vec<(usize, usize)> = frames.iter().map(|f| (f.width, f.height)).collect();
    sizes.sort();
    let common = sizes.chunk_by(|a, b| a == b).max_by_key(|c| c.len()).map(|c| c[0]).unwrap_or_default();
    let before = frames.len();
    frames.retain(|f| (f.width, f.height) == common);
    let left_out = before - frames.len();
    Ok((frames, left_out))
}

/// Everything measured on one set of frames (real photos or renders).
#[derive(Debug, Clone, Serialize)]
pub struct Measured {
    /// Frames measured.
    pub frames: usize,
    /// Frame size (width, height).
    pub size: (usize, usize),
    /// The fisheye image circle, when the frames have a dark ring around one.
    pub circle: Option<lens::Circle>,
    /// Tone and exposure.
    pub tone: tone::Tone,
    /// Gray-world white balance.
    pub white_balance: tone::WhiteBalance,
    /// Noise variance against signal.
    pub noise: noise::NoiseFit,
    /// Edge sharpness as an equivalent Gaussian σ.
    pub sharpness: blur::Sharpness,
    /// Radial falloff of mean brightness.
    pub vignetting: lens::Vignetting,
    /// JPEG quality over the frames, `None` when they are not JPEGs.
    pub jpeg: Option<jpeg::QualityRange>,
    /// Histograms and power spectrum.
    pub spectrum: spectrum::Distribution,
}

/// Measures every effect on `frames` (all of one size; at least one). Pixels outside the
/// image circle (when one is found) are left out of every statistic but the circle's.
pub fn measure(frames: &[Frame]) -> Result<Measured, String> {
    let first = frames.first().ok_or("no frames to measure")?;
    let (w, h) = (first.width, first.height);
    if frames.iter().any(|f| (f.width, f.height) != (w, h)) {
        return Err("frames of different sizes".into());
    }
    let circle = lens::find_circle(frames);
    let mask = lens::mask(w, h, circle.as_ref());
    let noise = noise::fit_frames(frames, &mask);
    Ok(Measured {
        frames: frames.len(),
        size: (w, h),
        circle,
        tone: tone::Tone::measure(frames, &mask),
        white_balance: tone::WhiteBalance::measure(frames, &mask),
        sharpness: blur::Sharpness::measure(frames, &mask, &noise)?,
        vignetting: lens::Vignetting::measure(frames, &mask),
        jpeg: jpeg::QualityRange::of(frames),
        spectrum: spectrum::Distribution::measure(frames, &mask),
        noise,
    })
}

/// Relative spread given to the pooled estimates (noise, vignetting), which have no
/// per-frame values to take a spread from.
pub const POOLED_SPREAD: f32 = 0.2;

/// One fitted parameter: its value and the range written to the profile.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Param {
    /// The fitted value.
    pub value: f32,
    /// The range written (value ± spread, clamped to the schema's limits).
    pub range: Span,
}

impl Param {
    fn new(value: f32, spread: f32, lo: f32, hi: f32) -> Self {
        let v = value.clamp(lo, hi);
        Param { value: v, range: Span((v - spread.abs()).clamp(lo, hi), (v + spread.abs()).clamp(lo, hi)) }
    }
}

/// The sensor parameters fitted to the real frames, relative to a reference.
#[derive(Debug, Clone, Serialize)]
pub struct Fitted {
    /// What the exposure, white balance, defocus and vignetting are relative to.
    pub reference: String,
    /// Exposure shift (EV): spread = standard deviation of the per-frame shifts, less (in
    /// quadrature) the reference's, which is the part scene content gives.
    pub exposure_ev: Param,
    /// Red and blue gains: spread = standard deviation of the per-frame gains, less (in
    /// quadrature, relative) the reference's.
    pub white_balance: [Param; 2],
    /// Defocus σ (px), in quadrature over the reference's edge σ: spread = half the
    /// interquartile range of the per-frame edge σ.
    pub defocus_px: Param,
    /// Corner light loss.
    pub vignetting: Param,
    /// Shot-noise variance per unit signal.
    pub shot_noise: Param,
    /// Read-noise σ.
    pub read_noise: Param,
    /// Fraction of frames that are JPEGs (the profile's JPEG probability).
    pub jpeg: f32,
    /// JPEG quality, over the frames' range.
    pub jpeg_quality: Option<Param>,
    /// The fisheye image circle (for the scene camera's `circle_px`; not a sensor key).
    pub circle: Option<lens::Circle>,
    /// Tone curve (gamma, contrast) carrying the reference's channel codes, after the
    /// exposure shift, onto the real ones ([`tone::fit_curve`]); `None` without renders
    /// to compare with (an ideal camera has no tone curve to measure against).
    pub tone: Option<[Param; 2]>,
}

/// Edge σ (px) of a sharp, unblurred 8-bit image measured by [`blur::Sharpness`]: the
/// reference for defocus when no renders are given (the value measured on the clean
/// procedural frames of the tests).
pub const SHARP_EDGE_SIGMA_PX: f32 = 0.25;

/// Mean linear luminance of a frame at exposure 0 when no renders are given: 18 % grey.
pub const MID_GREY: f32 = 0.18;

impl Fitted {
    /// Fits the parameters of `real` relative to `reference` (renders of the same size,
    /// measured the same way), or, without one, to an ideal camera: mean luminance 18 %
    /// grey, a gray world, edges of σ [`SHARP_EDGE_SIGMA_PX`] and no vignetting.
    pub fn new(real: &Measured, reference: Option<&Measured>) -> Self {
        let (ref_luma, ref_wb, ref_sigma, ref_vig) = match reference {
            Some(r) => (r.tone.geometric_mean_luminance, r.white_balance.gains, r.sharpness.sigma_px, r.vignetting.corner_loss),
            None => (MID_GREY, [1.0, 1.0], SHARP_EDGE_SIGMA_PX, 0.0),
        };
        // Frame-to-frame spread beyond what the reference's own content gives (in quadrature).
        let extra = |real: f32, reference: Option<f32>| (real * real - reference.unwrap_or(0.0).powi(2)).max(0.0).sqrt();
        let ev = tone::ev_shift(real.tone.geometric_mean_luminance, ref_luma);
        let curve = reference.map(|r| tone::fit_curve(&real.tone, &r.tone, ev));
        let wb = |c: usize| {
            let spread = extra(real.white_balance.spread[c], reference.map(|r| r.white_balance.spread[c] * real.white_balance.gains[c] / r.white_balance.gains[c].max(1e-6)));
            Param::new(real.white_balance.gains[c] / ref_wb[c].max(1e-6), spread / ref_wb[c].max(1e-6), 0.1, 10.0)
        };
        let quad = |s: f32| (s * s - ref_sigma * ref_sigma).max(0.0).sqrt();
        let s = real.sharpness.sigma_px;
        let defocus = quad(s);
        let defocus_spread = (quad(s + real.sharpness.spread_px) - quad((s - real.sharpness.spread_px).max(0.0))) / 2.0;
        let vig = 1.0 - (1.0 - real.vignetting.corner_loss) / (1.0 - ref_vig).max(1e-3);
        let jpegs = real.jpeg.as_ref().map_or(0, |j| j.frames);
        Fitted {
            reference: match reference {
                Some(r) => format!("{} rendered frames ({}×{})", r.frames, r.size.0, r.size.1),
                None => format!("an ideal camera (mean luminance {MID_GREY}, gray world, edge σ {SHARP_EDGE_SIGMA_PX} px, no vignetting)"),
            },
            exposure_ev: Param::new(ev, extra(real.tone.ev_spread, reference.map(|r| r.tone.ev_spread)), -10.0, 10.0),
            white_balance: [wb(0), wb(1)],
            defocus_px: Param::new(defocus, defocus_spread, 0.0, 20.0),
            vignetting: Param::new(vig, POOLED_SPREAD * vig, 0.0, 1.0),
            shot_noise: Param::new(real.noise.shot, POOLED_SPREAD * real.noise.shot, 0.0, 1.0),
            read_noise: Param::new(real.noise.read, POOLED_SPREAD * real.noise.read, 0.0, 1.0),
            jpeg: jpegs as f32 / real.frames.max(1) as f32,
            jpeg_quality: real.jpeg.as_ref().map(|j| {
                let mid = (j.min + j.max) as f32 / 2.0;
                Param::new(mid, (j.max - j.min) as f32 / 2.0, 1.0, 100.0)
            }),
            circle: real.circle,
            tone: curve.map(|c| [Param::new(c.gamma, POOLED_SPREAD * (c.gamma - 1.0), 0.2, 5.0), Param::new(c.contrast, POOLED_SPREAD * c.contrast, -0.9, 4.0)]),
        }
    }

    /// The profile as TOML: one `[[randomization]]` table named `name` with its
    /// `[randomization.sensor]` ranges; what the schema cannot say (per-channel gains,
    /// the image circle) is written as comments.
    pub fn to_toml(&self, name: &str, source: &str) -> String {
        let r = |s: Span| format!("[{}, {}]", fmt(s.0), fmt(s.1));
        let [red, blue] = self.white_balance;
        let wb = Span(red.range.0.min(blue.range.0), red.range.1.max(blue.range.1));
        let mut t = format!("# Sensor profile fitted by `simgap sensor fit` to {source}.\n# Relative to {}.\n# Each range is the fitted value ± its spread (see docs/dataset.md).\n", self.reference);
        t += &format!("# White balance fitted: red {} and blue {}; the schema draws both from one range.\n", fmt(red.value), fmt(blue.value));
        match &self.circle {
            Some(c) => t += &format!("# Fisheye image circle: centre ({}, {}) px, radius {} px, ring level {} (sRGB); a fisheye scene camera's circle_px is its diameter, {}.\n", fmt(c.centre[0]), fmt(c.centre[1]), fmt(c.radius), fmt(c.ring_level), fmt(2.0 * c.radius)),
            None => t += "# No fisheye image circle found.\n",
        }
        if self.tone.is_none() {
            t += "# Tone curve not fitted: it needs renders to compare with (--renders).\n";
        }
        t += "# Not estimated (left at 0): motion_px, chromatic_px, bloom.\n";
        t += &format!("\n[[randomization]]\nname = {}\n\n[randomization.sensor]\n", toml::Value::String(name.to_string()));
        t += &format!("exposure_ev = {}\nwhite_balance = {}\ndefocus_px = {}\nvignetting = {}\nshot_noise = {}\nread_noise = {}\njpeg = {}\n", r(self.exposure_ev.range), r(wb), r(self.defocus_px.range), r(self.vignetting.range), r(self.shot_noise.range), r(self.read_noise.range), fmt(self.jpeg));
        if let Some(q) = &self.jpeg_quality {
            t += &format!("jpeg_quality = {}\n", r(q.range));
        }
        if let Some([gamma, contrast]) = &self.tone {
            t += &format!("tone_gamma = {}\ntone_contrast = {}\n", r(gamma.range), r(contrast.range));
        }
        t
    }

    /// The sensor model the profile text describes, read back through the profile parser
    /// (so what is applied is exactly what was written).
    pub fn model(&self) -> Result<SensorModel, String> {
        let text = self.to_toml("fitted", "frames");
        let config = super::config::parse(&text, Path::new("fitted-profile.toml")).map_err(|e| e.to_string())?;
        config.profiles.into_iter().next().and_then(|p| p.sensor).ok_or_else(|| "the fitted profile has no sensor table".into())
    }
}

/// A number for TOML and reports: four significant digits, no exponent.
fn fmt(v: f32) -> String {
    let digits = (3 - v.abs().max(1e-12).log10().floor() as i32).clamp(0, 9) as usize;
    let s = format!("{v:.digits$}");
    if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s }
}

/// Mean and standard deviation of `values` (0, 0 when empty).
pub fn mean_std(values: &[f32]) -> (f32, f32) {
    if values.is_empty() {
        return (0.0, 0.0);
    }
    let n = values.len() as f64;
    let mean = values.iter().map(|v| *v as f64).sum::<f64>() / n;
    let var = values.iter().map(|v| (*v as f64 - mean).powi(2)).sum::<f64>() / n;
    (mean as f32, var.sqrt() as f32)
}

#[cfg(test)]
pub(crate) mod testing {
    //! Procedural test frames: "Mondrian" compositions of flat rectangles with soft
    //! gradients, which have both flat patches (for noise) and edges (for blur).
    use super::Frame;
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64;

    /// A `w`×`h` RGB8 composition drawn from `seed`.
    pub fn mondrian(seed: u64, w: usize, h: usize) -> Vec<u8> {
        let mut rng = Pcg64::seed_from_u64(seed);
        let mut img = vec![0u8; w * h * 3];
        let base: [f32; 3] = std::array::from_fn(|_| rng.random_range(60.0..190.0));
        for p in img.chunks_exact_mut(3) {
            for c in 0..3 {
                p[c] = base[c] as u8;
            }
        }
        for _ in 0..14 {
            let (x0, y0) = (rng.random_range(0..w), rng.random_range(0..h));
            let (x1, y1) = ((x0 + rng.random_range(6..w / 2)).min(w), (y0 + rng.random_range(6..h / 2)).min(h));
            let col: [f32; 3] = std::array::from_fn(|_| rng.random_range(25.0..235.0));
            let slope = rng.random_range(-0.4..0.4);
            for y in y0..y1 {
                for x in x0..x1 {
                    for c in 0..3 {
                        img[(y * w + x) * 3 + c] = (col[c] + slope * (x - x0) as f32).clamp(0.0, 255.0) as u8;
                    }
                }
            }
        }
        img
    }

    /// `n` frames, each degraded by `degrade(i, rgb)`.
    pub fn frames(n: usize, w: usize, h: usize, mut degrade: impl FnMut(usize, &mut Vec<u8>)) -> Vec<Frame> {
        (0..n)
            .map(|i| {
                let mut rgb = mondrian(i as u64 + 1, w, h);
                degrade(i, &mut rgb);
                Frame { path: format!("frame{i}").into(), width: w, height: h, rgb, jpeg: None }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::sensor::{apply, SensorParams};

    #[test]
    fn numbers_are_short_and_exact_enough() {
        assert_eq!(fmt(0.000123456), "0.0001235");
        assert_eq!(fmt(1.5), "1.5");
        assert_eq!(fmt(95.0), "95");
        assert_eq!(fmt(-0.25), "-0.25");
    }

    #[test]
    fn fitted_profile_parses_back_and_centres_on_the_fit() {
        let (w, h) = (96, 72);
        let clean = testing::frames(24, w, h, |_, _| {});
        // Every estimated effect at once, as a camera would stack them.
        let params = SensorParams { exposure_ev: -0.5, white_balance: [1.2, 0.85], defocus_px: 1.2, vignetting: 0.3, shot_noise: 0.002, read_noise: 0.01, ..SensorParams::identity() };
        let real = testing::frames(24, w, h, |i, rgb| apply(&SensorParams { noise_seed: i as u64, ..params.clone() }, w as u32, h as u32, rgb).unwrap());
        let fit = Fitted::new(&measure(&real).unwrap(), Some(&measure(&clean).unwrap()));
        let model = fit.model().unwrap();
        let near = |p: &Param, want: f32, tol: f32| (p.value - want).abs() <= tol && p.range.contains(p.value);
        // Exposure includes the luminance the gains add (red and blue weigh 0.21 and 0.07).
        let wb_ev = tone::ev_shift(0.2126 * 1.2 + 0.7152 + 0.0722 * 0.85, 1.0);
        // Vignetting darkens the mean too: ∫ (1 − k ρ²) over the frame ≈ 1 − k/3.
        let vig_ev = tone::ev_shift(1.0 - 0.3 / 3.0, 1.0);
        assert!(near(&fit.exposure_ev, -0.5 + wb_ev + vig_ev, 0.1), "{:?}", fit.exposure_ev);
        assert!(near(&fit.white_balance[0], 1.2, 0.05) && near(&fit.white_balance[1], 0.85, 0.04), "{:?}", fit.white_balance);
        // Noise adds edge energy, so defocus reads low with noise on.
        assert!(near(&fit.defocus_px, 1.2, 0.35), "{:?}", fit.defocus_px);
        assert!(near(&fit.vignetting, 0.3, 0.06), "{:?}", fit.vignetting);
        assert!(near(&fit.shot_noise, 0.002, 0.0006) && near(&fit.read_noise, 0.01, 0.003), "{:?} {:?}", fit.shot_noise, fit.read_noise);
        assert!(model.exposure_ev.contains(fit.exposure_ev.value) && model.white_balance.contains(fit.white_balance[0].value) && model.white_balance.contains(fit.white_balance[1].value));
        assert!(model.shot_noise.contains(fit.shot_noise.value) && model.read_noise.contains(fit.read_noise.value) && model.defocus_px.contains(fit.defocus_px.value));
        assert_eq!((model.jpeg, fit.jpeg_quality.is_none()), (0.0, true));
        let text = fit.to_toml("fitted", "test frames");
        assert!(text.contains("[randomization.sensor]") && text.contains("No fisheye image circle"), "{text}");
    }
}
