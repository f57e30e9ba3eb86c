//! Training data: a simgap dataset folder (its `manifest.jsonl`, folder format) or an
//! ImageFolder tree (`DIR/<class>/*.png|jpg`, optionally under `train/`, `val/`, `test/`),
//! decoded and augmented on a background thread while the model computes.
//!
//! Every random choice (epoch order, crop, flip) comes from a generator seeded with
//! (seed, epoch, index), so an epoch's batches are the same on a resumed run.

use crate::dataset::real::{decode_image, is_image};
use super::adapt::Adapter;
use crate::model::{InputSize, ModelError};
use candle_core::{Device, Tensor};
use image::imageops::FilterType;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use std::path::{Path, PathBuf};
use std::sync::mpsc;

/// ImageNet normalisation (mean, std per RGB channel).
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet standard deviations.
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// One labelled image.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// The image file.
    pub path: PathBuf,
    /// Class index in [`ImageSet::classes`].
    pub label: usize,
    /// `train`, `val` or `test`.
    pub split: String,
    /// Camera position (m) and rotation quaternion (x, y, z, w), when the dataset records it.
    pub pose: Option<([f32; 3], [f32; 4])>,
}

/// A labelled image collection.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageSet {
    /// Class names, by index.
    pub classes: Vec<String>,
    /// The images.
    pub samples: Vec<Sample>,
}

fn sorted_dirs(dir: &Path) -> Result<Vec<PathBuf>, ModelError> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir).map_err(|e| ModelError::Config(format!("{}: {e}", dir.display())))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
    out.sort();
    Ok(out)
}

impl ImageSet {
    /// Opens `dir`: a simgap dataset (has `manifest.jsonl`) or an ImageFolder tree.
    pub fn open(dir: &Path) -> Result<Self, ModelError> {
        if dir.join("manifest.jsonl").exists() {
            return Self::from_manifest(dir);
        }
        let split_dirs: Vec<(String, PathBuf)> = ["train", "val", "test"].iter().map(|s| (s.to_string(), dir.join(s))).filter(|(_, p)| p.is_dir()).collect();
        let roots = if split_dirs.is_empty() { vec![("train".to_string(), dir.to_path_buf())] } else { split_dirs };
        let mut classes: Vec<String> = Vec::new();
        for (_, root) in &roots {
            for c in sorted_dirs(root)? {
                let name = c.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                if !classes.contains(&name) {
                    classes.push(name);
                }
            }
        }
        classes.sort();
        let mut samples = Vec::new();
        for (split, root) in &roots {
            for c in sorted_dirs(root)? {
                let name = c.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                let label = classes.iter().position(|k| *k == name).expect("class listed");
                let mut files: Vec<PathBuf> = std::fs::read_dir(&c).map_err(|e| ModelError::Config(format!("{}: {e}", c.display())))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| is_image(p)).collect();
                files.sort();
                samples.extend(files.into_iter().map(|path| Sample { path, label, split: split.clone(), pose: None }));
            }
        }
        if samples.is_empty() {
            return Err(ModelError::Config(format!("{}: no images (expected a simgap dataset with manifest.jsonl, or CLASS/*.png folders)", dir.display())));
        }
        Ok(ImageSet { classes, samples })
    }

    fn from_manifest(dir: &Path) -> Result<Self, ModelError> {
        let path = dir.join("manifest.jsonl");
        let text = std::fs::read_to_string(&path).map_err(|e| ModelError::Config(format!("{}: {e}", path.display())))?;
        let mut classes: Vec<(usize, String)> = Vec::new();
        let mut samples = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let r: serde_json::Value = serde_json::from_str(line).map_err(|e| ModelError::Config(format!("{}:{}: {e}", path.display(), n + 1)))?;
            let field = |k: &str| r.get(k).ok_or_else(|| ModelError::Config(format!("{}:{}: no `{k}`", path.display(), n + 1)));
            let class = field("class")?.as_str().unwrap_or_default().to_string();
            let index = field("class_index")?.as_u64().unwrap_or(0) as usize;
            let rgb = r["files"]["rgb"].clone();
            if rgb.get("tar").and_then(|t| t.as_str()).is_some() {
                return Err(ModelError::Config(format!("{}: webdataset shards are for other trainers; render with --format folder to train here", dir.display())));
            }
            let file = rgb["path"].as_str().ok_or_else(|| ModelError::Config(format!("{}:{}: no files.rgb.path", path.display(), n + 1)))?;
            if !classes.iter().any(|(i, _)| *i == index) {
                classes.push((index, class));
            }
            let floats = |v: &serde_json::Value| -> Option<Vec<f32>> { v.as_array()?.iter().map(|x| x.as_f64().map(|f| f as f32)).collect() };
            let pose = match (floats(&r["pose"]["position"]), floats(&r["pose"]["quaternion_xyzw"])) {
                (Some(p), Some(q)) if p.len() == 3 && q.len() == 4 => Some(([p[0], p[1], p[2]], [q[0], q[1], q[2], q[3]])),
                _ => None,
            };
            samples.push(Sample { path: dir.join(file), label: index, split: field("split")?.as_str().unwrap_or("train").to_string(), pose });
        }
        classes.sort();
        let names: Vec<String> = classes.iter().map(|(_, c)| c.clone()).collect();
        if classes.iter().enumerate().any(|(i, (k, _))| i != *k) {
            return Err(ModelError::Config(format!("{}: class indices are not 0..{}", path.display(), names.len())));
        }
        Ok(ImageSet { classes: names, samples })
    }

    /// The samples of `split`.
    pub fn split(&self, split: &str) -> Vec<Sample> {
        self.samples.iter().filter(|s| s.split == split).cloned().collect()
    }
}

/// Augmentation of training images.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Augment {
    /// Random-resized-crop area range (fraction of the image); `None`: whole image.
    pub crop_scale: Option<(f32, f32)>,
    /// Horizontal flips (they swap left and right: off for left/right pose classes).
    pub flip: bool,
}

impl Augment {
    /// The crop setting of an experiment or command line, `[lo, hi]` (fractions of the
    /// image area): `[1, 1]` switches cropping off; otherwise `0 < lo ≤ hi ≤ 1`.
    pub fn crop_of(range: [f32; 2]) -> Result<Option<(f32, f32)>, String> {
        let [lo, hi] = range;
        if !(lo > 0.0 && lo <= hi && hi <= 1.0) {
            return Err(format!("crop = [{lo}, {hi}]: needs 0 < lo ≤ hi ≤ 1 (fractions of the image area; [1, 1] switches cropping off)"));
        }
        Ok((lo < 1.0).then_some((lo, hi)))
    }
}

/// Decodes `path` and turns it into a normalised (3, height, width) tensor's values,
/// cropping and flipping with `rng` when `augment` is given.
pub fn load_image(path: &Path, size: InputSize, augment: Option<Augment>, rng: &mut Pcg64) -> Result<Vec<f32>, ModelError> {
    Ok(normalise(&load_rgb(path, size, augment, rng)?))
}

/// Decodes `path`, crops and flips it with `rng` when `augment` is given, and resizes it
/// to `size`: the image a model sees, before normalisation.
pub fn load_rgb(path: &Path, size: InputSize, augment: Option<Augment>, rng: &mut Pcg64) -> Result<image::RgbImage, ModelError> {
    let img = decode_image(path).map_err(ModelError::Config)?.to_rgb8();
    let (w, h) = img.dimensions();
    let mut view = img;
    if let Some(a) = augment {
        if let Some((lo, hi)) = a.crop_scale {
            let area = rng.random_range(lo..=hi) * (w * h) as f32;
            let ratio = (rng.random_range((3.0f32 / 4.0).ln()..=(4.0f32 / 3.0).ln())).exp();
            let cw = ((area * ratio).sqrt().round() as u32).clamp(1, w);
            let ch = ((area / ratio).sqrt().round() as u32).clamp(1, h);
            let (x0, y0) = (rng.random_range(0..=w - cw), rng.random_range(0..=h - ch));
            view = image::imageops::crop_imm(&view, x0, y0, cw, ch).to_image();
        }
        if a.flip && rng.random::<bool>() {
            view = image::imageops::flip_horizontal(&view);
        }
    }
    Ok(image::imageops::resize(&view, size.width as u32, size.height as u32, FilterType::Triangle))
}

/// An image's values as a normalised (3, height, width) tensor's, channel-major.
pub fn normalise(img: &image::RgbImage) -> Vec<f32> {
    let n = (img.width() * img.height()) as usize;
    let mut out = vec![0f32; 3 * n];
    for (i, p) in img.pixels().enumerate() {
        for c in 0..3 {
            out[c * n + i] = (p[c] as f32 / 255.0 - MEAN[c]) / STD[c];
        }
    }
    out
}

/// One seed from two: SplitMix64's finaliser of `a ⊕ b·φ`.
fn mix(a: u64, b: u64) -> u64 {
    crate::dataset::rng::mix(a ^ b.wrapping_mul(0x9e37_79b9_7f4a_7c15))
}

/// The order of an epoch's samples: a Fisher–Yates shuffle seeded by (seed, epoch).
fn epoch_order(n: usize, seed: u64, epoch: u64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = Pcg64::seed_from_u64(mix(seed, epoch));
    for i in (1..n).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    order
}

/// One batch of a pass over a sample list.
pub struct Batch {
    /// Images (B, 3, S, S), normalised.
    pub images: Tensor,
    /// Class labels (B), u32.
    pub labels: Tensor,
    /// Which samples of the list the batch holds, in batch order.
    pub indices: Vec<usize>,
}

/// Streams the batches of one pass over `samples` from a background thread (two batches
/// ahead). With `shuffle`, the order is a shuffle seeded by (seed, epoch); augmentation
/// and adaptation draws come from (seed, epoch, position). `adapter` moves each image
/// towards the target domain after augmentation ([`super::adapt`]).
#[allow(clippy::too_many_arguments)]
pub fn batches(samples: Vec<Sample>, batch: usize, size: InputSize, augment: Option<Augment>, adapter: Option<Adapter>, shuffle: bool, seed: u64, epoch: u64) -> mpsc::Receiver<Result<Batch, ModelError>> {
    let (tx, rx) = mpsc::sync_channel(2);
    std::thread::spawn(move || {
        let order = if shuffle { epoch_order(samples.len(), seed, epoch) } else { (0..samples.len()).collect() };
        for (b, chunk) in order.chunks(batch.max(1)).enumerate() {
            let result = (|| -> Result<Batch, ModelError> {
                let mut data = Vec::with_capacity(chunk.len() * 3 * size.pixels());
                let mut labels = Vec::with_capacity(chunk.len());
                for (k, &i) in chunk.iter().enumerate() {
                    let mut rng = Pcg64::seed_from_u64(mix(mix(seed, epoch), (b * batch + k) as u64));
                    let mut img = load_rgb(&samples[i].path, size, augment, &mut rng)?;
                    if let Some(a) = &adapter {
                        a.apply(&mut img, &mut rng);
                    }
                    data.extend(normalise(&img));
                    labels.push(samples[i].label as u32);
                }
                let n = labels.len();
                Ok(Batch { images: Tensor::from_vec(data, (n, 3, size.height, size.width), &Device::Cpu)?, labels: Tensor::from_vec(labels, n, &Device::Cpu)?, indices: chunk.to_vec() })
            })();
            let stop = result.is_err();
            if tx.send(result).is_err() || stop {
                return;
            }
        }
    });
    rx
}

#[cfg(test)]
mod tests {
    use super::{load_image, Augment, InputSize, MEAN, STD};
    use rand::SeedableRng;

    #[test]
    fn images_are_resized_to_width_and_height_in_row_major_order() {
        // 16×8: the left half red, the right half blue; loaded at 4×2.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("halves.png");
        image::RgbImage::from_fn(16, 8, |x, _| if x < 8 { image::Rgb([255, 0, 0]) } else { image::Rgb([0, 0, 255]) }).save(&path).unwrap();
        let v = load_image(&path, InputSize { width: 4, height: 2 }, None, &mut rand_pcg::Pcg64::seed_from_u64(0)).unwrap();
        assert_eq!(v.len(), 3 * 4 * 2);
        let norm = |c: usize, value: f32| (value - MEAN[c]) / STD[c];
        // Channel-major, then rows, then columns: column 0 is pure red and column 3 pure
        // blue in both rows; the filter blends the middle columns, more red on the left.
        let (red, blue) = (|row: usize, col: usize| v[row * 4 + col], |row: usize, col: usize| v[2 * 8 + row * 4 + col]);
        for row in 0..2 {
            assert!((red(row, 0) - norm(0, 1.0)).abs() < 1e-5 && (blue(row, 0) - norm(2, 0.0)).abs() < 1e-5, "row {row}, column 0");
            assert!((red(row, 3) - norm(0, 0.0)).abs() < 1e-5 && (blue(row, 3) - norm(2, 1.0)).abs() < 1e-5, "row {row}, column 3");
            assert!(red(row, 1) > red(row, 2) && blue(row, 1) < blue(row, 2), "row {row}: the middle columns");
        }
    }

    #[test]
    fn crop_ranges_are_checked_and_one_one_switches_cropping_off() {
        assert_eq!(Augment::crop_of([0.6, 1.0]), Ok(Some((0.6, 1.0))));
        assert_eq!(Augment::crop_of([1.0, 1.0]), Ok(None));
        for bad in [[0.0, 1.0], [0.8, 0.5], [0.5, 1.2], [f32::NAN, 1.0]] {
            assert!(Augment::crop_of(bad).unwrap_err().contains("needs 0 < lo ≤ hi ≤ 1"), "{bad:?}");
        }
    }
}
