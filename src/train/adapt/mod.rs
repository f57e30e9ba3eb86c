//! Image-level domain adaptation: each training image is moved towards the target domain
//! (unlabelled real frames) on the fly in the data loader, before normalisation. One file
//! per method, each behind [`ImageAdapter`]:
//!
//! - [`colour`]: colour-statistics transfer (Reinhard et al. 2001): mean and standard
//!   deviation of each channel in the perceptual lαβ space set to a target frame's;
//! - [`histogram`]: histogram matching of each RGB channel to a target frame's;
//! - [`fda`]: Fourier domain adaptation (Yang & Soatto, CVPR 2020): the low-frequency band
//!   of the amplitude spectrum replaced by a target frame's, the phase kept.
//!
//! A run names its method and target folder in the recipe (`[train] adapt`, `simgap train
//! --adapt`); [`Adapter`] picks a random target frame per image (from the image's own
//! augmentation generator, so an epoch is reproducible) and applies the method with
//! probability `probability`. Evaluation never adapts.
//!
//! Feature-level methods (CORAL, DANN, entropy minimisation, AdaBN) work on the model's
//! outputs instead, behind [`align::FeatureAligner`]; see [`align`].

pub mod adabn;
pub mod align;
pub mod colour;
pub mod coral;
pub mod dann;
pub mod entropy;
pub mod fda;
pub mod histogram;

use crate::model::{InputSize, ModelError};
use image::RgbImage;
use rand::Rng;
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A method that moves an image towards one of its target frames.
pub trait ImageAdapter: Send + Sync {
    /// How many target frames the method holds.
    fn targets(&self) -> usize;
    /// Moves `img` (of the size the method was built for) towards target frame `target`.
    fn apply(&self, img: &mut RgbImage, target: usize);
}

/// The method of [`AdaptConfig`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// [`colour::ColourTransfer`].
    Colour,
    /// [`histogram::HistogramMatch`].
    Histogram,
    /// [`fda::Fda`].
    Fda,
}

impl Method {
    /// The names accepted in recipes and on the command line.
    pub const NAMES: &'static str = "colour, histogram, fda";
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "colour" => Ok(Method::Colour),
            "histogram" => Ok(Method::Histogram),
            "fda" => Ok(Method::Fda),
            other => Err(format!("unknown adaptation method `{other}` (have: {})", Method::NAMES)),
        }
    }
}

/// An image-level adaptation of a training run (saved in its recipe).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaptConfig {
    /// The method.
    pub method: Method,
    /// Folder of unlabelled target-domain frames (read recursively; never the query walk).
    pub target: PathBuf,
    /// FDA band: the half-width of the swapped low-frequency square as a fraction of the
    /// image's shorter side (Yang & Soatto's β; they use 0.01–0.09).
    #[serde(default = "default_beta")]
    pub beta: f32,
    /// Probability that an image is adapted (the others stay as rendered).
    #[serde(default = "one")]
    pub probability: f32,
    /// Most target frames read (evenly spaced over the folder's sorted files).
    #[serde(default = "default_frames")]
    pub max_frames: usize,
}

fn default_beta() -> f32 {
    0.01
}

fn one() -> f32 {
    1.0
}

/// Target frames read when a recipe does not say.
pub const DEFAULT_MAX_FRAMES: usize = 64;

/// The serde default of `max_frames` (here and in [`align::AlignConfig`]).
pub(super) fn default_frames() -> usize {
    DEFAULT_MAX_FRAMES
}

impl AdaptConfig {
    /// What real data a run with this adaptation saw, for tables: the method and the
    /// target folder's last two path parts (`fda on unlabelled corridor/ref`).
    pub fn seen(&self) -> String {
        let name = match self.method {
            Method::Colour => "colour transfer",
            Method::Histogram => "histogram matching",
            Method::Fda => "FDA",
        };
        format!("{name} to unlabelled {}", last_parts(&self.target))
    }

    /// Checks the numbers (not the folder, which [`Adapter::build`] reads).
    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.probability) {
            return Err(format!("adapt.probability = {}: needs 0 ≤ p ≤ 1", self.probability));
        }
        if !(self.beta > 0.0 && self.beta <= 0.5) {
            return Err(format!("adapt.beta = {}: needs 0 < β ≤ 0.5", self.beta));
        }
        if self.max_frames == 0 {
            return Err("adapt.max_frames must be at least 1".into());
        }
        Ok(())
    }
}

/// The last two parts of a path (`corridor/ref`), naming a target folder in tables.
pub(crate) fn last_parts(path: &Path) -> String {
    let parts: Vec<String> = path.components().rev().take(2).map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
    parts.into_iter().rev().collect::<Vec<_>>().join("/")
}

/// A built adaptation: the method over its target frames, and how often it applies.
#[derive(Clone)]
pub struct Adapter {
    method: Arc<dyn ImageAdapter>,
    probability: f32,
}

impl Adapter {
    /// Reads `config.target`'s frames at `size` and builds the method over them. Fails,
    /// naming the folder or the file, when there is no frame or one does not decode.
    pub fn build(config: &AdaptConfig, size: InputSize) -> Result<Self, ModelError> {
        config.validate().map_err(ModelError::Config)?;
        let frames = target_frames(&config.target, size, config.max_frames)?;
        let method: Arc<dyn ImageAdapter> = match config.method {
            Method::Colour => Arc::new(colour::ColourTransfer::new(&frames)),
            Method::Histogram => Arc::new(histogram::HistogramMatch::new(&frames)),
            Method::Fda => Arc::new(fda::Fda::new(&frames, config.beta)),
        };
        Ok(Adapter { method, probability: config.probability })
    }

    /// Adapts `img` with draws from `rng`: whether to (probability), and towards which
    /// target frame.
    pub fn apply(&self, img: &mut RgbImage, rng: &mut Pcg64) {
        if rng.random::<f32>() < self.probability {
            let t = rng.random_range(0..self.method.targets());
            self.method.apply(img, t);
        }
    }
}

/// The frames of `dir` (recursively, sorted, at most `max`, evenly spaced), resized to
/// `size` as the loader resizes training images.
pub fn target_frames(dir: &Path, size: InputSize, max: usize) -> Result<Vec<RgbImage>, ModelError> {
    let paths = crate::dataset::sensor_fit::list_images(dir).map_err(|e| ModelError::Config(format!("adaptation target: {e}")))?;
    if paths.is_empty() {
        return Err(ModelError::Config(format!("adaptation target {}: no images", dir.display())));
    }
    let step = paths.len().div_ceil(max.max(1));
    paths
        .iter()
        .step_by(step)
        .map(|p| {
            let img = crate::dataset::real::decode_image(p).map_err(ModelError::Config)?.to_rgb8();
            Ok(image::imageops::resize(&img, size.width as u32, size.height as u32, image::imageops::FilterType::Triangle))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn folder(dir: &Path) {
        for (i, tint) in [[200u8, 120, 60], [60, 140, 210], [90, 90, 90]].iter().enumerate() {
            RgbImage::from_fn(40, 30, |x, y| image::Rgb(tint.map(|t| (t as u32 * (40 + x + y) / 110).min(255) as u8))).save(dir.join(format!("{i}.png"))).unwrap();
        }
    }

    #[test]
    fn the_adapter_reads_its_targets_and_draws_reproducibly() {
        let dir = tempfile::tempdir().unwrap();
        folder(dir.path());
        let size = InputSize { width: 16, height: 12 };
        let frames = target_frames(dir.path(), size, 64).unwrap();
        assert_eq!((frames.len(), frames[0].dimensions()), (3, (16, 12)));
        assert_eq!(target_frames(dir.path(), size, 2).unwrap().len(), 2, "at most max, evenly spaced");
        let img = RgbImage::from_fn(16, 12, |x, y| image::Rgb([(x * 12) as u8, (y * 18) as u8, 128]));
        for method in [Method::Colour, Method::Histogram, Method::Fda] {
            let config = AdaptConfig { method, target: dir.path().to_path_buf(), beta: 0.1, probability: 1.0, max_frames: 64 };
            let a = Adapter::build(&config, size).unwrap();
            let run = |seed: u64| {
                let mut out = img.clone();
                a.apply(&mut out, &mut Pcg64::seed_from_u64(seed));
                out
            };
            assert_eq!(run(5), run(5), "{method:?}: the same draw gives the same image");
            assert_ne!(run(5), img, "{method:?} changes the image");
            let never = Adapter::build(&AdaptConfig { probability: 0.0, ..config.clone() }, size).unwrap();
            let mut out = img.clone();
            never.apply(&mut out, &mut Pcg64::seed_from_u64(5));
            assert_eq!(out, img, "probability 0 leaves images alone");
        }
    }

    #[test]
    fn bad_targets_and_settings_are_errors_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        let size = InputSize { width: 16, height: 12 };
        let config = |target: PathBuf| AdaptConfig { method: Method::Fda, target, beta: 0.01, probability: 1.0, max_frames: 64 };
        let e = Adapter::build(&config(dir.path().to_path_buf()), size).err().unwrap().to_string();
        assert!(e.contains("no images") && e.contains(&dir.path().display().to_string()), "{e}");
        std::fs::write(dir.path().join("broken.png"), b"not a png").unwrap();
        let e = Adapter::build(&config(dir.path().to_path_buf()), size).err().unwrap().to_string();
        assert!(e.contains("broken.png") && e.contains("cannot decode"), "{e}");
        let e = Adapter::build(&config(dir.path().join("missing")), size).err().unwrap().to_string();
        assert!(e.contains("missing"), "{e}");
        assert!(AdaptConfig { beta: 0.0, ..config(dir.path().to_path_buf()) }.validate().unwrap_err().contains("beta"));
        assert!(AdaptConfig { probability: 1.5, ..config(dir.path().to_path_buf()) }.validate().unwrap_err().contains("probability"));
        assert_eq!("fda".parse::<Method>(), Ok(Method::Fda));
        assert!("cycle-gan".parse::<Method>().unwrap_err().contains("colour, histogram, fda"));
    }
}
