//! The junction experiment file (`[experiment] kind = "junctions"`): the junction set, how
//! its drives are rendered (clips), the lighting settings, the frame encoder, the temporal
//! models, the Siamese-CNN baseline and the CI gates. Paths are relative to the file.

use super::set::JunctionSet;
use crate::train::metric::MetricLoss;
use crate::train::clip_groups::Groups;
use crate::workbench::experiment::Header;
use crate::workbench::WorkbenchError;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A whole junction experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JunctionsExperiment {
    /// `[experiment]` (`kind = "junctions"`).
    pub experiment: Header,
    /// `[junctions]`: the junction set.
    pub junctions: JunctionSet,
    /// `[render]`: how each junction's drives are rendered.
    pub render: ClipRender,
    /// `[[lighting]]`: the lighting settings, each rendered and learned on its own (the
    /// seed's `day` and `day and night`).
    pub lighting: Vec<LightingSetting>,
    /// `[encoder]`: the frame encoder.
    pub encoder: EncoderSettings,
    /// `[temporal]`: the clip models and their Siamese training.
    pub temporal: TemporalSettings,
    /// `[baseline]`: the Siamese-CNN on frame pairs.
    #[serde(default)]
    pub baseline: BaselineSettings,
    /// `[[gates]]`: minimum figures CI checks.
    #[serde(default)]
    pub gates: Vec<Gate>,
    /// `[end_to_end]`: clip models trained again together with the frame encoder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub end_to_end: Option<EndToEndSettings>,
    /// `[real_clips]`: a folder of real clips measured with each lighting's models.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub real_clips: Option<RealClips>,
}

/// `[real_clips]`: real clips ([`crate::dataset::real_clips`]: a folder per clip and
/// `clips.csv` naming each clip's junction), every pair of them verified and every clip
/// retrieved with the models trained on the renders, thresholds from the rendered
/// validation pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RealClips {
    /// The folder.
    pub data: std::path::PathBuf,
    /// Leave out undecodable frames (listed in the report) instead of failing.
    #[serde(default)]
    pub skip_corrupt: bool,
}

/// `[render]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClipRender {
    /// Image size `[w, h]` (the camera's field of view is kept).
    pub size: [u32; 2],
    /// Frames per clip (a traversal, from before the junction box to after it).
    pub frames: u32,
    /// Traversals of each route (each with its own lateral offset, height, speed and
    /// scene draws).
    pub traversals: u32,
    /// Speed of a traversal as the share of the drive its frames cover, `[min, max]` in
    /// (0.1, 1], drawn per traversal (default `[1, 1]`: every clip covers the whole drive).
    #[serde(default = "full_speed")]
    pub speed: [f64; 2],
    /// Dataset seed.
    #[serde(default)]
    pub seed: u64,
}

/// One `[[lighting]]` setting: a name for the tables and a randomisation profile of the
/// set's scene (drawn per clip: `per_clip = true` in the profile).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightingSetting {
    /// `day`, `day and night`.
    pub name: String,
    /// Profile name in the scene file.
    pub profile: String,
}

impl LightingSetting {
    /// The setting's name as a folder name (`day-and-night`).
    pub fn slug(&self) -> String {
        self.name.chars().map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '-' }).collect()
    }
}

/// `[encoder]`: the frame encoder, trained first on the train junctions' renders as a
/// junction classifier, then frozen (the seed's greedy training).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderSettings {
    /// Model preset (`resnet-micro`, `vil-micro`, ...).
    pub model: String,
    /// Input side (square).
    pub size: usize,
    /// Epochs.
    pub epochs: u64,
    /// Batch size.
    #[serde(default = "default_batch")]
    pub batch: usize,
    /// Peak learning rate.
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Seed of initialisation, order and augmentation.
    #[serde(default)]
    pub seed: u64,
    /// A contrastive term beside the junction classification (the corridor recipe's
    /// `metric`, `train::metric`): frames of the same junction taken within `radius_m` of
    /// each other are positives, every other frame of the batch (other junctions' frames
    /// always) a negative. Left out of the stage hash when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub contrastive: Option<MetricLoss>,
}

fn full_speed() -> [f64; 2] {
    [1.0, 1.0]
}
fn default_batch() -> usize {
    16
}
fn default_lr() -> f64 {
    1e-3
}

/// `[temporal]`: the clip models, trained as Siamese networks on cached frame features.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TemporalSettings {
    /// `bilstm` (the seed's) and/or `mlstm` (the ViL cell over time).
    pub models: Vec<String>,
    /// Hidden units per direction (the seed: 250).
    #[serde(default = "default_hidden")]
    pub hidden: usize,
    /// Contrastive margin m (the seed: 1).
    #[serde(default = "default_margin")]
    pub margin: f64,
    /// Weight of positive pairs in the loss; default: negatives / positives of the
    /// training pairs (the seed's choice).
    pub positive_weight: Option<f64>,
    /// Epochs.
    pub epochs: usize,
    /// Adam's learning rate.
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Pairs per step.
    #[serde(default = "default_pairs_batch")]
    pub batch: usize,
    /// Negative pairs per positive (sampled per split, without repeats).
    #[serde(default = "default_ratio")]
    pub negatives_per_positive: f64,
    /// Least share of view (plan field-of-view overlap, both ways averaged) for a
    /// positive to count as "overlap in view and trajectory".
    #[serde(default = "default_view_overlap")]
    pub view_overlap: f32,
    /// Seed of pair sampling, initialisation and pair order.
    #[serde(default)]
    pub seed: u64,
    /// Each clip model trained again with these seeds (initialisation and pair order; the
    /// pairs stay the same): the run-to-run spread beside every Table II row.
    #[serde(default)]
    pub spread_seeds: Vec<u64>,
    /// The clip models retrained with `spread_seeds` (empty, the default: every model of
    /// `models`) — e.g. only the gated model in a short CI run. Left out of the stage
    /// hashes (each run's own seed is hashed instead), so it never reruns a stage.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub spread_models: Vec<String>,
    /// Which epoch's weights each clip model keeps: `last` (the seed's) or `validation`.
    #[serde(default)]
    pub select: EpochSelection,
    /// AdamW's decoupled weight decay of the clip models' weight matrices (0: plain Adam, the
    /// seed's optimiser).
    #[serde(default)]
    pub weight_decay: f64,
}

/// `[temporal] select`: which epoch of a clip model's training is kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EpochSelection {
    /// The last epoch's weights (the seed's training).
    #[default]
    Last,
    /// The weights of the epoch whose validation pairs score the highest ROC AUC — early
    /// stopping on the validation junctions (every epoch still runs; each one's AUC is
    /// reported).
    Validation,
}

impl EpochSelection {
    /// Whether it is the default, [`EpochSelection::Last`] (left out of stage hashes, so
    /// files without the key keep their caches).
    pub fn is_last(&self) -> bool {
        *self == EpochSelection::Last
    }
}

fn default_hidden() -> usize {
    250
}
fn default_margin() -> f64 {
    1.0
}
fn default_pairs_batch() -> usize {
    32
}
fn default_ratio() -> f64 {
    1.0
}
fn default_view_overlap() -> f32 {
    0.3
}

/// `[end_to_end]`: the seed's end-to-end option after its greedy training — each named
/// clip model and the frame encoder, both from their greedy weights, trained together on
/// the same train pairs with the contrastive loss (the encoder no longer frozen); reported
/// as `<model>-e2e` beside the greedy rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EndToEndSettings {
    /// Which of `[temporal] models` (default: all of them).
    #[serde(default)]
    pub models: Vec<String>,
    /// Epochs over the pairs.
    #[serde(default = "default_e2e_epochs")]
    pub epochs: usize,
    /// Adam's learning rate (both networks; lower than the greedy stages').
    #[serde(default = "default_e2e_lr")]
    pub lr: f64,
    /// The frame encoder's own learning rate, where it should move slower than the clip
    /// model (default: `lr`, the same for both).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoder_lr: Option<f64>,
    /// Tune the encoder with its batch norms on their running statistics (the encoder in
    /// evaluation mode; their affine parameters still train) instead of each step's batch
    /// statistics: the features then stay of the kind the greedy clip model was trained on
    /// and validation scores.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub running_statistics: bool,
    /// Seed of the pair order or the group draws (default: `[temporal] seed`). The start,
    /// the greedy weights, stays the same, so other seeds give the spread of the tuning.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Pairs per step: every clip of a step's pairs goes through the encoder once, so a
    /// batch of many pairs over few train clips costs little more than one of few pairs.
    /// Not read with `groups`.
    #[serde(default = "default_e2e_batch")]
    pub batch: usize,
    /// `groups = { junctions = P, clips = K }`: each step P train junctions' K clips and
    /// every pair among them ([`crate::train::clip_groups`]) instead of `batch` shuffled
    /// pairs — what keeps a step's images few when there are many train clips.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub groups: Option<Groups>,
    /// Which epoch is kept, as `[temporal] select`: `last`, or `validation` (the epoch
    /// whose validation pairs, through the tuned encoder, score the best ROC AUC).
    #[serde(default, skip_serializing_if = "EpochSelection::is_last")]
    pub select: EpochSelection,
}

fn default_e2e_epochs() -> usize {
    3
}
fn default_e2e_lr() -> f64 {
    1e-4
}
fn default_e2e_batch() -> usize {
    256
}

impl TemporalSettings {
    /// The seeds clip model `name` is trained with beside `seed`: `spread_seeds` when
    /// `spread_models` names it (or is empty), none otherwise.
    pub fn spread_seeds_of(&self, name: &str) -> &[u64] {
        if names(&self.spread_models, name) {
            &self.spread_seeds
        } else {
            &[]
        }
    }
}

impl EndToEndSettings {
    /// Whether clip model `name` is also trained end to end.
    pub fn covers(&self, name: &str) -> bool {
        names(&self.models, name)
    }
}

/// Whether a list of clip models (`spread_models`, `[end_to_end] models`) takes in `name`:
/// an empty list means every model.
fn names(list: &[String], name: &str) -> bool {
    list.is_empty() || list.iter().any(|m| m == name)
}

/// The first name of `list` (the key `key`) that is not one of `models`, as an error.
fn only_temporal_models(key: &str, list: &[String], models: &[String]) -> Result<(), String> {
    match list.iter().find(|m| !models.contains(m)) {
        Some(m) => Err(format!("{key}: `{m}` is not one of temporal.models ({})", models.join(", "))),
        None => Ok(()),
    }
}

/// `[baseline]`: the seed's Siamese-CNN — a Siamese head on single frames of the same
/// frozen encoder, trained on frame pairs; a clip pair's score is the sum of its n·m
/// frame-pair calls at θ = 0.5, its threshold learned on validation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaselineSettings {
    /// Positive frame pairs per split (a seeded subset; negatives as `[temporal]`'s ratio).
    pub frame_pairs: usize,
    /// Epochs.
    pub epochs: usize,
    /// Hidden units of the head.
    pub hidden: usize,
    /// Descriptor width.
    pub width: usize,
}

impl Default for BaselineSettings {
    fn default() -> Self {
        BaselineSettings { frame_pairs: 4000, epochs: 10, hidden: 256, width: 128 }
    }
}

/// One `[[gates]]` entry: a Table II figure (or clip retrieval) that must reach `min`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gate {
    /// The lighting setting's name.
    pub lighting: String,
    /// `all` or `overlap`.
    pub scenario: String,
    /// `bilstm`, `mlstm`, `siamese-cnn`, or a clip model trained end to end
    /// (`bilstm-e2e`).
    pub method: String,
    /// `accuracy` (at the validation threshold), `f1`, `auc` or `recall_at_1`.
    pub metric: String,
    /// The least value that passes.
    pub min: f64,
}

/// The temporal models this build knows.
pub const TEMPORAL_MODELS: [&str; 2] = ["bilstm", "mlstm"];
/// The metrics a gate may name.
pub const GATE_METRICS: [&str; 4] = ["accuracy", "f1", "auc", "recall_at_1"];

impl JunctionsExperiment {
    /// Reads a junction experiment file, resolving its paths relative to it.
    pub fn load(path: &Path) -> Result<Self, WorkbenchError> {
        let text = std::fs::read_to_string(path).map_err(|e| WorkbenchError::Experiment(format!("{}: cannot read: {e}", path.display())))?;
        let lines = crate::scene::error::LineIndex::new(&text);
        let mut exp: JunctionsExperiment = toml::from_str(&text).map_err(|e| WorkbenchError::Experiment(format!("{}:{}: {}", path.display(), lines.line(e.span().map_or(0, |s| s.start)), e.message().trim())))?;
        let bad = |m: String| WorkbenchError::Experiment(format!("{}: {m}", path.display()));
        let base = crate::workbench::experiment::base_of(path);
        exp.junctions.scene = crate::workbench::experiment::resolved(&base, &exp.junctions.scene);
        exp.junctions.check().map_err(bad)?;
        if let Some(r) = &mut exp.real_clips {
            r.data = crate::workbench::experiment::resolved(&base, &r.data);
        }
        if exp.lighting.is_empty() {
            return Err(bad("needs at least one [[lighting]] setting".into()));
        }
        if let Some(m) = exp.temporal.models.iter().find(|m| !TEMPORAL_MODELS.contains(&m.as_str())) {
            return Err(bad(format!("temporal.models: unknown model `{m}` (models: {})", TEMPORAL_MODELS.join(", "))));
        }
        let [slow, fast] = exp.render.speed;
        if exp.render.frames < 2 || exp.render.traversals == 0 || exp.render.size.iter().any(|s| *s < 16) || !(0.1..=1.0).contains(&slow) || !(slow..=1.0).contains(&fast) {
            return Err(bad("render: frames ≥ 2, traversals ≥ 1, a size of at least 16 × 16 and speed [min, max] within [0.1, 1]".into()));
        }
        if !(exp.temporal.weight_decay >= 0.0 && exp.temporal.weight_decay < 1.0) {
            return Err(bad(format!("temporal.weight_decay: {} is not in [0, 1)", exp.temporal.weight_decay)));
        }
        if exp.temporal.epochs == 0 || exp.temporal.hidden == 0 || exp.temporal.negatives_per_positive <= 0.0 || exp.encoder.epochs == 0 {
            return Err(bad("temporal.epochs, temporal.hidden, encoder.epochs and temporal.negatives_per_positive must be positive".into()));
        }
        if let Some(m) = &exp.encoder.contrastive {
            m.validate("encoder.contrastive").map_err(bad)?;
        }
        only_temporal_models("temporal.spread_models", &exp.temporal.spread_models, &exp.temporal.models).map_err(bad)?;
        if let Some(e) = &exp.end_to_end {
            only_temporal_models("end_to_end.models", &e.models, &exp.temporal.models).map_err(bad)?;
            let positive = |v: f64| v.is_finite() && v > 0.0;
            if e.epochs == 0 || e.batch == 0 || !positive(e.lr) || !e.encoder_lr.is_none_or(positive) {
                return Err(bad("end_to_end: epochs, batch, lr and encoder_lr must be positive".into()));
            }
            if let Some(g) = e.groups {
                g.check().map_err(|e| bad(format!("end_to_end.groups: {e}")))?;
                if exp.temporal.positive_weight.is_some() {
                    return Err(bad("end_to_end.groups weighs each step's positives by its own balance: it does not take [temporal] positive_weight".into()));
                }
            }
        }
        for g in &exp.gates {
            let e2e = |m: &str| exp.end_to_end.as_ref().is_some_and(|e| e.covers(m) && exp.temporal.models.iter().any(|t| t == m));
            let method_ok = g.method == "siamese-cnn" || exp.temporal.models.contains(&g.method) || g.method.strip_suffix("-e2e").is_some_and(e2e);
            if !exp.lighting.iter().any(|l| l.name == g.lighting) || !["all", "overlap"].contains(&g.scenario.as_str()) || !method_ok || !GATE_METRICS.contains(&g.metric.as_str()) {
                return Err(bad(format!("gate {g:?}: lighting must be a [[lighting]] name, scenario `all` or `overlap`, method a temporal model, `<model>-e2e` (with [end_to_end]) or `siamese-cnn`, metric one of {}", GATE_METRICS.join(", "))));
            }
        }
        Ok(exp)
    }
}
