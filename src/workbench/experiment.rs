//! Experiment files (`experiments/*.toml`): what to render, how to train, which real data
//! to measure on, how to fine-tune, and the CI gates. Paths are relative to the file.

use super::WorkbenchError;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A whole experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    /// `[experiment]`.
    pub experiment: Header,
    /// `[render]`.
    pub render: Render,
    /// `[train]`.
    pub train: TrainSettings,
    /// `[real]`: the real photos (optional).
    pub real: Option<Real>,
    /// `[held_out]`: the synthetic target domain measured when the real data is absent.
    pub held_out: Option<HeldOut>,
    /// `[finetune]`.
    #[serde(default)]
    pub finetune: Finetune,
    /// `[gates]`: minimum figures CI checks.
    #[serde(default)]
    pub gates: Gates,
    /// `[compare]`: other models trained on the same renders for the comparison table.
    #[serde(default)]
    pub compare: Compare,
    /// `[ablation]`: the experiment again with each randomisation factor off in turn.
    #[serde(default)]
    pub ablation: Ablation,
    /// `[test_renders]`: a second synthetic test set, rendered with a new seed.
    #[serde(default)]
    pub test_renders: Option<TestRenders>,
    /// `[[levers]]`: recipe variants, each trained with every seed of the main recipe and
    /// measured like it: one row each of the report's lever table.
    #[serde(default)]
    pub levers: Vec<Lever>,
    /// `[clips]`: the clip check on the real walks (issue #14): a clip model trained on
    /// clips rendered along the twin's walk, on the main model's frame features.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clips: Option<ClipCheck>,
    /// `[twin]`: twin fidelity on the real walks (`crate::twin`), training-free.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub twin: Option<TwinCheck>,
}

/// `[twin]`: the twin rendered at the nominal poses of the walk pose set `pose_set` (the
/// scene's first walk set when absent) through `camera` (the set's when absent), and each
/// real frame of both walks placed among those renders by HOG and by the ImageNet
/// EfficientNet-Lite0's 4×4 grid after `block` (`weights`: `imagenet`, or a checkpoint path
/// relative to the experiment file) at `size`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TwinCheck {
    /// The scene's walk pose set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose_set: Option<String>,
    /// The camera to render through.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<String>,
    /// The pretrained descriptor's weights (`imagenet` by default).
    #[serde(default = "TwinCheck::imagenet")]
    pub weights: PathBuf,
    /// The block the pretrained descriptor's grid pools (12 by default).
    #[serde(default = "TwinCheck::block")]
    pub block: usize,
    /// The pretrained descriptor's input size (224×168 by default).
    #[serde(default = "TwinCheck::size")]
    pub size: crate::model::InputSize,
    /// Parts of the twin to fit to the reference walk (`["camera", "appearance"]`; none by
    /// default); the query walk is then scored again with the fitted twin (photo textures
    /// with `[render] texture_tile_m` when it is set).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fit: Vec<crate::twin::run::Part>,
    /// Blocks of the frozen network to measure as the descriptor's layer, training-free:
    /// real-to-real grid retrieval and the query walk's fidelity with each (none by default).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub blocks: Vec<usize>,
}

impl TwinCheck {
    fn imagenet() -> PathBuf {
        PathBuf::from(crate::model::pretrained::IMAGENET)
    }

    fn block() -> usize {
        12
    }

    fn size() -> crate::model::InputSize {
        crate::model::InputSize { width: 224, height: 168 }
    }
}

/// `[clips]`: clips of `length` frames every `stride` frames, on renders of the walk pose
/// set `pose_set` (profile `profile`, drawn per clip) and on the real walks; a BiLSTM
/// trained Siamese on the rendered pairs (positives: two traversals the same way with
/// centres within `near_m`; negatives: at least `far_m` apart) and measured on the real
/// pairs (positives at ground-truth matches, negatives at least `far` frames from every
/// match), beside SeqSLAM-style sequence matching of SAD and HOG over the same length and
/// the main model's single centre frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClipCheck {
    /// The scene's walk pose set (`kind = "walk"`).
    pub pose_set: String,
    /// Randomisation profile of the clip renders (one with `per_clip = true`).
    pub profile: String,
    /// Frames per clip.
    pub length: usize,
    /// Frames between clip starts.
    pub stride: usize,
    /// Real negatives: frames from every ground-truth match.
    pub far: usize,
    /// Rendered positives: most metres between the clips' centres.
    pub near_m: f32,
    /// Rendered negatives: least metres between the clips' centres.
    pub far_m: f32,
    /// Hidden units per direction.
    #[serde(default = "default_hidden")]
    pub hidden: usize,
    /// Epochs.
    pub epochs: usize,
    /// Adam's learning rate.
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Negative pairs per positive (rendered).
    #[serde(default = "default_ratio")]
    pub negatives_per_positive: f64,
    /// Seed of the clip renders, pairs, initialisation and order.
    #[serde(default)]
    pub seed: u64,
}

fn default_hidden() -> usize {
    250
}
fn default_ratio() -> f64 {
    1.0
}

/// `[test_renders]`: the experiment's pose set rendered again with the training profile
/// and a new seed, so with new poses, lighting, materials and sensor draws. The render's
/// own test split holds unseen 1 m cells of positions but few frames and not every class;
/// this set has `per_class` frames of every class.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestRenders {
    /// Frames per class.
    pub per_class: u64,
    /// Dataset seed (must differ from the training set's).
    pub seed: u64,
}

/// One `[[levers]]` entry: a change of the `[render]` and `[train]` settings, given as
/// the keys that differ (`render = { per_class = 200 }`, `train = { crop = [1, 1] }`).
/// Its own render (when `render` changes anything) and one model per seed of the main
/// recipe (`[train] seed` and `spread_seeds`), so that each row reads as mean ± sd.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Lever {
    /// Row name in the report; also names its stage folders.
    pub name: String,
    /// `[render]` keys to change: `scene` (another file of the same place, e.g. the twin
    /// `simgap twin fit` fitted; relative to the experiment file), `profile`, `per_class`,
    /// `size`, `camera` (not `pose_set` or `seed`: the same pose set and seed keep the same
    /// 1 m cells of positions in the test split for every row).
    #[serde(default)]
    pub render: toml::Table,
    /// `[train]` keys to change (any but `seed`, `spread_seeds` and `init`).
    #[serde(default)]
    pub train: toml::Table,
}

impl Lever {
    /// The lever's `[render]` and `[train]` settings: the experiment's with its keys
    /// replaced. Unknown keys and wrong types are errors naming the lever.
    pub fn apply(&self, render: &Render, train: &TrainSettings) -> Result<(Render, TrainSettings), String> {
        for (table, fixed) in [(&self.render, &["pose_set", "seed"][..]), (&self.train, &["seed", "spread_seeds", "init"][..])] {
            if let Some(k) = table.keys().find(|k| fixed.contains(&k.as_str())) {
                return Err(format!("lever `{}`: `{k}` cannot change in a lever", self.name));
            }
        }
        fn merged<T: Serialize + serde::de::DeserializeOwned>(base: &T, changes: &toml::Table, lever: &str, section: &str) -> Result<T, String> {
            let mut table = toml::Table::try_from(base).map_err(|e| format!("lever `{lever}`: {e}"))?;
            table.extend(changes.clone());
            table.try_into().map_err(|e: toml::de::Error| format!("lever `{lever}`: {section}: {}", e.message().trim()))
        }
        let r = merged(render, &self.render, &self.name, "render")?;
        let mut t = merged(train, &self.train, &self.name, "train")?;
        t.init = train.init.clone();
        if let Some(c) = t.crop {
            crate::train::data::Augment::crop_of(c).map_err(|e| format!("lever `{}`: train: {e}", self.name))?;
        }
        Ok((r, t))
    }

    /// The changes as one line (`render.per_class = 200; train.crop = [1, 1]`).
    pub fn changes(&self) -> String {
        let part = |section: &str, t: &toml::Table| t.iter().map(|(k, v)| format!("{section}.{k} = {v}")).collect::<Vec<_>>();
        let all: Vec<String> = part("render", &self.render).into_iter().chain(part("train", &self.train)).collect();
        if all.is_empty() { "none (the main recipe)".into() } else { all.join("; ") }
    }

    /// The lever's folder-name part: lower-case letters and digits, others as `-`.
    pub fn slug(&self) -> String {
        self.name.chars().map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '-' }).collect()
    }
}

/// A randomisation factor the ablation switches off.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Factor {
    /// Lighting presets, lamp and ambient draws (the scene's own lights stay).
    Lighting,
    /// Material colour, roughness, texture and UV draws.
    Materials,
    /// Distractor objects.
    Distractors,
    /// The sensor model (exposure, white balance, blur, noise, JPEG).
    Sensor,
    /// Fog, wet floors and rain.
    Weather,
    /// Camera pose jitter.
    CameraJitter,
    /// The fisheye lens: renders through `[ablation] lens_camera` (a pinhole) instead.
    Fisheye,
}

impl Factor {
    /// The name used in experiment files and reports.
    pub fn name(self) -> &'static str {
        match self {
            Factor::Lighting => "lighting",
            Factor::Materials => "materials",
            Factor::Distractors => "distractors",
            Factor::Sensor => "sensor",
            Factor::Weather => "weather",
            Factor::CameraJitter => "camera_jitter",
            Factor::Fisheye => "fisheye",
        }
    }
}

/// `[ablation]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ablation {
    /// Factors switched off one at a time; each gives a render set and a model trained with
    /// the `[train]` recipe, measured like the main model.
    pub factors: Vec<Factor>,
    /// The scene camera used when `fisheye` is off (required then).
    pub lens_camera: Option<String>,
}

/// `[compare]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Compare {
    /// Models trained besides the main one on the same renders.
    pub models: Vec<CompareModel>,
}

/// A `[compare]` model: a preset name, trained with the `[train]` recipe, or a table that
/// also sets its own input size, epochs, batch, learning rate and warm-up (a network
/// trained from scratch beside a pretrained main model needs its own recipe). It starts
/// from random weights either way.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum CompareModel {
    /// `"vil-micro"`.
    Preset(String),
    /// `{ model = "vil-micro", size = 64, epochs = 20, lr = 2e-3 }`.
    Own {
        /// The model preset.
        model: String,
        /// Its input size (the main recipe's when absent).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        size: Option<crate::model::InputSize>,
        /// Its epochs.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        epochs: Option<u64>,
        /// Its batch size.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        batch: Option<usize>,
        /// Its peak learning rate.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        lr: Option<f64>,
        /// Its warm-up epochs.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        warmup_epochs: Option<u64>,
        /// Distil it from the frozen ImageNet EfficientNet-Lite0 first
        /// ([`crate::train::distill`]), then train it on the renders from the distilled
        /// weights (its row: `MODEL, distilled`).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        distill: Option<DistillSettings>,
    },
}

/// `distill = { epochs = 60, lr = 1e-3, real = true }` of a `[compare]` model: the student
/// learns the teacher's 4×4 grid after block 12 at 224×168 (twin fidelity's descriptor)
/// on the main render's training split and, with `real`, the reference walk's frames,
/// unlabelled (never the query walk).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DistillSettings {
    /// Epochs.
    pub epochs: u64,
    /// Peak learning rate.
    #[serde(default = "DistillSettings::default_lr")]
    pub lr: f64,
    /// Batch size.
    #[serde(default = "DistillSettings::default_batch")]
    pub batch: usize,
    /// Whether the reference walk's frames join the renders (unlabelled).
    #[serde(default = "DistillSettings::default_real")]
    pub real: bool,
}

impl DistillSettings {
    fn default_lr() -> f64 {
        1e-3
    }

    fn default_batch() -> usize {
        32
    }

    fn default_real() -> bool {
        true
    }
}

impl CompareModel {
    /// The model preset.
    pub fn model(&self) -> &str {
        match self {
            CompareModel::Preset(m) | CompareModel::Own { model: m, .. } => m,
        }
    }

    /// Its distillation, when it has one.
    pub fn distill(&self) -> Option<DistillSettings> {
        match self {
            CompareModel::Own { distill, .. } => *distill,
            CompareModel::Preset(_) => None,
        }
    }

    /// Its recipe: `main`'s with this model, random initial weights and its own settings.
    pub fn recipe(&self, main: &crate::train::Recipe) -> crate::train::Recipe {
        // Every layer trains: the main recipe's frozen prefixes name the main model's layers.
        let mut r = crate::train::Recipe { model: self.model().to_string(), init: None, frozen: Vec::new(), ..main.clone() };
        if let CompareModel::Own { size, epochs, batch, lr, warmup_epochs, .. } = self {
            r.size = size.unwrap_or(r.size);
            r.epochs = epochs.unwrap_or(r.epochs);
            r.batch = batch.unwrap_or(r.batch);
            r.lr = lr.unwrap_or(r.lr);
            r.warmup_epochs = warmup_epochs.unwrap_or(r.warmup_epochs).min(r.epochs);
        }
        r
    }
}

/// `[experiment]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Header {
    /// Name shown in the report.
    pub name: String,
    /// The experiment kind: `corridor` (the default: place recognition of a walk, this
    /// file's schema) or `junctions` ([`super::junctions`]: junction recognition from clip
    /// pairs, its own schema).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<String>,
}

impl Header {
    /// The kind named in the file at `path` (`corridor` when none), read before the rest
    /// so the file is parsed by its kind's schema.
    pub fn kind_of(path: &Path) -> Result<String, WorkbenchError> {
        let text = std::fs::read_to_string(path).map_err(|e| WorkbenchError::Experiment(format!("{}: cannot read: {e}", path.display())))?;
        let table: toml::Table = toml::from_str(&text).map_err(|e| WorkbenchError::Experiment(format!("{}: {}", path.display(), e.message().trim())))?;
        let kind = table.get("experiment").and_then(|e| e.get("kind"));
        match kind {
            None => Ok("corridor".into()),
            Some(toml::Value::String(k)) if k == "corridor" || k == "junctions" => Ok(k.clone()),
            Some(k) => Err(WorkbenchError::Experiment(format!("{}: experiment.kind = {k}: the kinds are `corridor` and `junctions`", path.display()))),
        }
    }
}

/// `[render]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Render {
    /// Scene file.
    pub scene: PathBuf,
    /// Pose set name (its classes are the places).
    pub pose_set: String,
    /// Randomisation profile name, or `none`.
    pub profile: Option<String>,
    /// Frames per class.
    pub per_class: u64,
    /// Image size `[w, h]` (default: the pose set camera's).
    pub size: Option<[u32; 2]>,
    /// Scene camera to render through instead of the pose set's (same poses, another
    /// lens: e.g. one with the image circle `simgap sensor fit` measured).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<String>,
    /// Dataset seed.
    #[serde(default)]
    pub seed: u64,
    /// Parts of the twin fitted to the `[real]` reference walk before rendering
    /// (`["texture"]`, `["appearance", "texture"]`, `["texture", "trajectory"]`; not
    /// `camera`, which needs the
    /// descriptor: fit it with `simgap twin fit` and name its `fitted.toml` as `scene`).
    /// The renders come from the fitted scene; the query walk stays the test.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fit: Vec<crate::twin::run::Part>,
    /// Side of the photo-texture tiles `fit = ["texture"]` bakes, in metres (default
    /// [`crate::twin::run::TILE_M`]); finer tiles are sharper where the walk saw a surface
    /// closely and blurrier where few frames saw it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub texture_tile_m: Option<f32>,
}

/// `[train]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSettings {
    /// Model preset.
    pub model: String,
    /// Input image size: a side (`64`) or `[width, height]` (`[96, 72]`, the camera's
    /// aspect instead of a squashed square).
    pub size: crate::model::InputSize,
    /// Epochs.
    pub epochs: u64,
    /// Batch size.
    #[serde(default = "default_batch")]
    pub batch: usize,
    /// Peak learning rate.
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Warm-up epochs.
    #[serde(default = "default_warmup")]
    pub warmup_epochs: u64,
    /// Horizontal flips (off for left/right-sensitive classes).
    #[serde(default)]
    pub flip: bool,
    /// Which weights of each run are measured: `best` (highest validation accuracy, the
    /// default) or `last` (the final epoch's; the validation split is a few 1 m cells of
    /// positions, so its best epoch can be an early one).
    #[serde(default)]
    pub weights: Weights,
    /// Random-resized-crop area range `[lo, hi]` (fractions of the image area; `[1, 1]`:
    /// no cropping). Default: the seed paper's `[0.6, 1.0]`.
    #[serde(default)]
    pub crop: Option<[f32; 2]>,
    /// Seed.
    #[serde(default)]
    pub seed: u64,
    /// Other seeds to retrain the main recipe with, for the report's run-to-run spread
    /// (stage `compare`).
    #[serde(default)]
    pub spread_seeds: Vec<u64>,
    /// A pose-supervised contrastive term on the pooled embedding or the grid descriptor
    /// (`metric = { weight = 1.0, temperature = 0.1, radius_m = 1.5, on = "grid" }`; `on`
    /// defaults to `"embedding"`).
    #[serde(default)]
    pub metric: Option<crate::train::metric::MetricLoss>,
    /// Pretrained weights the main model starts from instead of random ones (any checkpoint
    /// `simgap model convert` reads, or `imagenet`: the preset's installed ImageNet weights,
    /// `model::pretrained`; a head for other classes is re-initialised). The
    /// `[compare]` models start from random weights.
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// Image-level domain adaptation of the training images towards unlabelled real
    /// frames (`adapt = { method = "fda", target = "../real/ref", beta = 0.01 }`; methods
    /// `colour`, `histogram`, `fda`; the target folder relative to the experiment file and
    /// never the query walk).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adapt: Option<crate::train::adapt::AdaptConfig>,
    /// Feature-level domain adaptation with unlabelled real frames (`align = { method =
    /// "coral", target = "../real/ref", weight = 1.0 }`; methods `coral`, `dann`, `entropy`,
    /// `adabn`; the target folder relative to the experiment file and never the query walk).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub align: Option<crate::train::adapt::align::AlignConfig>,
    /// Layers kept frozen while training on the renders, as `[finetune] freeze` counts them
    /// (the stem / patch embedding and the first `freeze` stages or blocks; a pretrained
    /// start keeps what ImageNet learned there); none by default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub freeze: Option<usize>,
    /// A lever setting: measure each run's weights moved back towards the pretrained start,
    /// `(1 − α)·init + α·trained` with the trained head (WiSE-FT,
    /// [`crate::train::interpolate_to_start`]); α in [0, 1]. The runs are the same as
    /// without it (cached and shared), only what is measured changes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interpolate: Option<f64>,
}

/// `[train] weights`: which weights of a training run are measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Weights {
    /// The epoch with the highest validation accuracy.
    #[default]
    Best,
    /// The final epoch.
    Last,
}

impl Weights {
    /// The run file's stem (`best`, `last`).
    pub fn name(self) -> &'static str {
        match self {
            Weights::Best => "best",
            Weights::Last => "last",
        }
    }
}

fn default_batch() -> usize {
    16
}
fn default_lr() -> f64 {
    1e-3
}
fn default_warmup() -> u64 {
    1
}

/// `[real]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Real {
    /// The real photos: a place-recognition folder (`ref/`, `query/`,
    /// `ground_truth.csv`), an ImageFolder tree (a folder per class, named as the pose
    /// set's classes), or a CSV file with `path` and `class` columns and optionally a
    /// camera pose (`x,y,z` and `yaw,pitch,roll` or `qx,qy,qz,qw`).
    pub data: PathBuf,
    /// Place classes the walks are cut into by frame index (must equal the pose set's;
    /// default: the pose set's count). Not used by labelled layouts.
    pub places: Option<usize>,
    /// Skip undecodable images (reported) instead of failing.
    #[serde(default)]
    pub skip_corrupt: bool,
}

impl Real {
    /// What to do with a photo that does not decode (`skip_corrupt`).
    pub fn on_corrupt(&self) -> crate::dataset::real::OnCorrupt {
        if self.skip_corrupt { crate::dataset::real::OnCorrupt::Skip } else { crate::dataset::real::OnCorrupt::Fail }
    }
}

/// `[held_out]`: renders of the same pose set under another profile and seed, the
/// target when no real photos are available (a synthetic-to-synthetic gap).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeldOut {
    /// Randomisation profile of the target domain.
    pub profile: String,
    /// Frames per class.
    pub per_class: u64,
    /// Dataset seed (differs from the training set's).
    pub seed: u64,
}

/// `[finetune]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Finetune {
    /// Fractions of the reference walk to fine-tune on.
    pub fractions: Vec<f64>,
    /// Frozen lower blocks/stages (besides the patch embedding).
    pub freeze: usize,
    /// Epochs.
    pub epochs: u64,
    /// Learning rate.
    pub lr: f64,
    /// Fine-tune the `[train] spread_seeds` models too, so the fine-tuning rows have a
    /// mean ± sd over the same seeds as every other row (default: the main model only).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub every_seed: bool,
}

impl Default for Finetune {
    fn default() -> Self {
        Finetune { fractions: vec![0.1, 0.2], freeze: 1, epochs: 5, lr: 5e-4, every_seed: false }
    }
}

/// `[gates]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gates {
    /// Minimum synthetic test top-1.
    pub synthetic_top1: Option<f64>,
    /// Minimum real Recall@1 before fine-tuning.
    pub real_recall_at_1: Option<f64>,
    /// Minimum real Recall@1 after fine-tuning on the largest fraction.
    pub real_recall_at_1_after: Option<f64>,
    /// Minimum real classification top-1 before fine-tuning.
    pub real_top1: Option<f64>,
    /// Minimum top-1 on the `[test_renders]`.
    pub test_renders_top1: Option<f64>,
    /// Minimum query-walk top-1 before fine-tuning by the class means of the test renders,
    /// centred on the reference walk ([`crate::eval::prototypes`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub real_class_means_top1: Option<f64>,
    /// The same by those class means self-labelled on the unlabelled reference walk
    /// ([`crate::eval::prototypes::Prototypes::self_labelled`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub real_class_means_self_labelled_top1: Option<f64>,
    /// The same by the renders' class means read along the walk's order
    /// ([`crate::eval::walk_filter`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub real_class_means_along_walk_top1: Option<f64>,
    /// Minimum ROC area of the `[clips]` clip model on the real walk pairs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clips_auc: Option<f64>,
    /// Minimum place top-1 of the query walk's frames among the `[twin]` renders, with the
    /// pretrained descriptor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub twin_query_top1: Option<f64>,
    /// The same through the twin `[twin] fit` fitted to the reference walk.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub twin_query_fitted_top1: Option<f64>,
    /// Minimum real Recall@1 with the grid descriptor of a `[[levers]]` row, the mean over
    /// its seeds, by lever name (`levers = { "histogram matching" = 0.3 }`).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub levers: std::collections::BTreeMap<String, f64>,
}

/// Checks the numbers of `train`'s contrastive term and adaptations (`adapt`, `align`),
/// and that no adaptation target folder reads the real query walk — it may be the
/// reference walk or other unlabelled frames, never the query walk or a folder holding it
/// (the query walk is what is measured). Errors start with `prefix` (`[train] `, or `lever `x`: train.`).
fn check_train_settings(exp: &Experiment, train: &TrainSettings, prefix: &str) -> Result<(), String> {
    if let Some(a) = train.interpolate {
        if !(0.0..=1.0).contains(&a) {
            return Err(format!("{prefix}interpolate = {a}: the weight of the trained weights must lie in [0, 1]"));
        }
        if train.init.is_none() {
            return Err(format!("{prefix}interpolate needs [train] init (the pretrained weights to interpolate towards)"));
        }
    }
    if let Some(m) = &train.metric {
        m.validate("metric").map_err(|e| format!("{prefix}{e}"))?;
    }
    let checked = train.adapt.iter().map(|a| ("adapt", &a.target, a.validate())).chain(train.align.iter().map(|a| ("align", &a.target, a.validate())));
    let query = exp.real.as_ref().map(|r| r.data.join("query")).and_then(|q| q.canonicalize().ok());
    for (key, target, valid) in checked {
        valid.map_err(|e| format!("{prefix}{e}"))?;
        if let Some(query) = &query {
            if target.canonicalize().is_ok_and(|t| query.starts_with(&t)) {
                return Err(format!("{prefix}{key}.target {} holds the real query walk {}: adaptation may see the reference walk or other unlabelled frames, never the frames it is measured on", target.display(), query.display()));
            }
        }
    }
    Ok(())
}

/// The folder an experiment file's relative paths are read from: its own, canonical (the
/// file was just read, so it exists), so that every resolved path — and every stage key
/// holding one — is the same whichever working directory the experiment runs from.
pub(crate) fn base_of(file: &Path) -> PathBuf {
    let dir = file.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf())
}

/// `path` read from `base` ([`base_of`]): canonical where it exists (no `..`, no links), else
/// joined as written (a missing real folder is skipped, or named in the error, later).
pub(crate) fn resolved(base: &Path, path: &Path) -> PathBuf {
    let joined = base.join(path);
    std::fs::canonicalize(&joined).unwrap_or(joined)
}

impl Experiment {
    /// Reads an experiment file, resolving its paths relative to it ([`resolved`]).
    pub fn load(path: &Path) -> Result<Self, WorkbenchError> {
        let text = std::fs::read_to_string(path).map_err(|e| WorkbenchError::Experiment(format!("{}: cannot read: {e}", path.display())))?;
        let lines = crate::scene::error::LineIndex::new(&text);
        let mut exp: Experiment = toml::from_str(&text).map_err(|e| WorkbenchError::Experiment(format!("{}:{}: {}", path.display(), lines.line(e.span().map_or(0, |s| s.start)), e.message().trim())))?;
        if let Some(kind) = exp.experiment.kind.as_deref().filter(|k| *k != "corridor") {
            return Err(WorkbenchError::Experiment(format!("{}: experiment.kind = `{kind}` is not read by the corridor workbench (use `simgap workbench`, which reads each kind)", path.display())));
        }
        let base = &base_of(path);
        let resolve = |p: &Path| resolved(base, p);
        exp.render.scene = resolve(&exp.render.scene);
        if let Some(r) = &mut exp.real {
            r.data = resolve(&r.data);
        }
        if let Some(init) = &mut exp.train.init {
            *init = crate::model::pretrained::resolve(init, &exp.train.model).map(|p| if p == *init { resolve(&p) } else { p }).map_err(|e| WorkbenchError::Experiment(format!("{}: train.init: {e}", path.display())))?;
        }
        if let Some(a) = &mut exp.train.adapt {
            a.target = resolve(&a.target);
        }
        if let Some(t) = &mut exp.twin {
            if t.weights != Path::new(crate::model::pretrained::IMAGENET) {
                t.weights = resolve(&t.weights);
            }
        }
        if let Some(a) = &mut exp.train.align {
            a.target = resolve(&a.target);
        }
        // A lever's scene and adaptation targets are relative to the experiment file too.
        for lever in &mut exp.levers {
            if let Some(toml::Value::String(s)) = lever.render.get("scene") {
                let scene = resolve(Path::new(s)).to_string_lossy().into_owned();
                lever.render.insert("scene".into(), toml::Value::String(scene));
            }
            for key in ["adapt", "align"] {
                if let Some(toml::Value::Table(a)) = lever.train.get_mut(key) {
                    if let Some(toml::Value::String(t)) = a.get("target") {
                        let target = resolve(Path::new(t)).to_string_lossy().into_owned();
                        a.insert("target".into(), toml::Value::String(target));
                    }
                }
            }
        }
        if exp.ablation.factors.contains(&Factor::Fisheye) && exp.ablation.lens_camera.is_none() {
            return Err(WorkbenchError::Experiment(format!("{}: ablation factor `fisheye` needs ablation.lens_camera (the scene camera to render through instead)", path.display())));
        }
        if exp.finetune.fractions.iter().any(|f| !(*f > 0.0 && *f <= 1.0)) {
            return Err(WorkbenchError::Experiment(format!("{}: finetune.fractions must lie in (0, 1]", path.display())));
        }
        if let Some(c) = exp.train.crop {
            crate::train::data::Augment::crop_of(c).map_err(|e| WorkbenchError::Experiment(format!("{}: [train] {e}", path.display())))?;
        }
        check_train_settings(&exp, &exp.train, "[train] ").map_err(|e| WorkbenchError::Experiment(format!("{}: {e}", path.display())))?;
        if exp.train.interpolate.is_some() {
            // The main model is fine-tuned and its stages keyed by its run: only levers
            // measure interpolated weights.
            return Err(WorkbenchError::Experiment(format!("{}: [train] interpolate is a lever setting (`[[levers]] train = {{ interpolate = 0.5 }}`): the main model is the trained one", path.display())));
        }
        // `[render] fit` fits what needs no descriptor (the camera's and the layout's
        // searches do).
        let fit_check = |r: &Render, what: &str| {
            if let Some(part) = r.fit.iter().find(|p| matches!(p, crate::twin::run::Part::Camera | crate::twin::run::Part::Layout)) {
                return Err(WorkbenchError::Experiment(format!("{}: {what}fit: `{}` needs the descriptor's search: fit it with `simgap twin fit` and name its fitted.toml as the scene", path.display(), part.name())));
            }
            if let Some(tile_m) = r.texture_tile_m {
                if !r.fit.contains(&crate::twin::run::Part::Texture) {
                    return Err(WorkbenchError::Experiment(format!("{}: {what}texture_tile_m needs `texture` among the fitted parts (fit = [\"texture\"])", path.display())));
                }
                crate::scene::photo_texture::check_tile_m(tile_m).map_err(|e| WorkbenchError::Experiment(format!("{}: {what}texture_{e}", path.display())))?;
            }
            crate::twin::run::Parts::of(&r.fit).check().map_err(|e| WorkbenchError::Experiment(format!("{}: {what}fit: {e}", path.display())))
        };
        fit_check(&exp.render, "[render] ")?;
        let mut slugs = std::collections::HashSet::new();
        for lever in &exp.levers {
            let (r, t) = lever.apply(&exp.render, &exp.train).map_err(|e| WorkbenchError::Experiment(format!("{}: {e}", path.display())))?;
            fit_check(&r, &format!("lever `{}`: render.", lever.name))?;
            check_train_settings(&exp, &t, &format!("lever `{}`: train.", lever.name)).map_err(|e| WorkbenchError::Experiment(format!("{}: {e}", path.display())))?;
            if !slugs.insert(lever.slug()) {
                return Err(WorkbenchError::Experiment(format!("{}: two levers named like `{}`", path.display(), lever.name)));
            }
        }
        let mut folders = std::collections::HashSet::new();
        for m in &exp.compare.models {
            // Each entry trains into `train-MODEL` (`train-MODEL-distilled`): two sharing one
            // would overwrite each other's cached stage on every run.
            if !folders.insert((m.model(), m.distill().is_some())) {
                return Err(WorkbenchError::Experiment(format!("{}: [compare] has two {}entries for `{}`; they would share one stage folder (measure the other recipe as its own experiment)", path.display(), if m.distill().is_some() { "distilled " } else { "" }, m.model())));
            }
            if let Some(d) = m.distill().filter(|d| d.epochs == 0 || d.batch == 0 || !(d.lr > 0.0 && d.lr.is_finite())) {
                return Err(WorkbenchError::Experiment(format!("{}: [compare] `{}`: distill needs epochs ≥ 1, batch ≥ 1 and a positive lr (got {}, {}, {})", path.display(), m.model(), d.epochs, d.batch, d.lr)));
            }
        }
        if let Some(name) = exp.gates.levers.keys().find(|n| !exp.levers.iter().any(|l| &l.name == *n)) {
            return Err(WorkbenchError::Experiment(format!("{}: gates.levers names `{name}`, which is not a lever of this experiment", path.display())));
        }
        if exp.test_renders.as_ref().is_some_and(|t| t.seed == exp.render.seed || t.per_class == 0) {
            return Err(WorkbenchError::Experiment(format!("{}: [test_renders] needs per_class > 0 and a seed other than [render] seed {}", path.display(), exp.render.seed)));
        }
        Ok(exp)
    }
}
