//! Feature-level domain adaptation with unlabelled target frames: a term added to the
//! training loss at every step from the model's outputs on the step's renders (source)
//! and on a batch of target frames, or a change made to the trained model after training.
//! One file per method, each behind [`FeatureAligner`]:
//!
//! - [`super::coral`]: CORAL (Sun & Saenko 2016), the distance between the source and
//!   target covariances of a descriptor;
//! - [`super::dann`]: a domain classifier behind a gradient-reversal layer (DANN, Ganin et
//!   al. 2016), so that the features learn not to tell renders from real frames;
//! - [`super::entropy`]: entropy minimisation of the target's class predictions;
//! - [`super::adabn`]: AdaBN (Li et al. 2016), the batch-norm statistics re-estimated on
//!   the target frames after training. LayerNorm models (ViL, ViT, ConvNeXt) normalise each
//!   image by its own statistics and keep none, so AdaBN changes nothing in them.
//!
//! Target batches draw frames of the target folder (never the query walk) uniformly from
//! (seed, epoch, step), so a resumed run sees the same ones. The renders and the target
//! batch go through the model as one batch (a batch-norm model normalises them together).

use super::{coral, dann, entropy, adabn};
use crate::model::{ImageModel, ModelError, Output, Params};
use crate::train::metric::Descriptor;
use candle_core::Tensor;
use rand::Rng;
use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A feature-level adaptation method.
pub trait FeatureAligner: Send + Sync {
    /// Whether [`FeatureAligner::loss`] needs a target batch at every step.
    fn per_step(&self) -> bool {
        true
    }
    /// The method's own trainable parameters (DANN's domain classifier), trained and
    /// checkpointed with the model's.
    fn params(&self) -> Option<&Params> {
        None
    }
    /// The same, for loading a checkpoint.
    fn params_mut(&mut self) -> Option<&mut Params> {
        None
    }
    /// The term for one step (unweighted), from the model's outputs on the renders and on
    /// the target batch; `progress` is the fraction of training done (0 to 1).
    fn loss(&self, _source: &Output, _target: &Output, _progress: f64) -> Result<Option<Tensor>, ModelError> {
        Ok(None)
    }
    /// What the method changes in a trained model (AdaBN's statistics) given the target
    /// frames (N, 3, H, W); a line for the log, or None when it changes nothing.
    fn finish(&self, _model: &mut dyn ImageModel, _target: &Tensor, _batch: usize) -> Result<Option<String>, ModelError> {
        Ok(None)
    }
}

/// The method of [`AlignConfig`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlignMethod {
    /// [`coral::Coral`].
    Coral,
    /// [`dann::Dann`].
    Dann,
    /// [`entropy::Entropy`].
    Entropy,
    /// [`adabn::AdaBn`].
    Adabn,
}

impl AlignMethod {
    /// The names accepted in recipes and on the command line.
    pub const NAMES: &'static str = "coral, dann, entropy, adabn";

    fn label(self) -> &'static str {
        match self {
            AlignMethod::Coral => "CORAL",
            AlignMethod::Dann => "DANN",
            AlignMethod::Entropy => "entropy minimisation",
            AlignMethod::Adabn => "AdaBN",
        }
    }
}

impl std::str::FromStr for AlignMethod {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "coral" => Ok(AlignMethod::Coral),
            "dann" => Ok(AlignMethod::Dann),
            "entropy" => Ok(AlignMethod::Entropy),
            "adabn" => Ok(AlignMethod::Adabn),
            other => Err(format!("unknown feature-level method `{other}` (have: {})", AlignMethod::NAMES)),
        }
    }
}

/// A feature-level adaptation of a training run (saved in its recipe).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlignConfig {
    /// The method.
    pub method: AlignMethod,
    /// Folder of unlabelled target-domain frames (read recursively; never the query walk).
    pub target: PathBuf,
    /// Weight of the term in the loss (CORAL, DANN, entropy).
    #[serde(default = "one")]
    pub weight: f64,
    /// The descriptor CORAL and DANN align (default the pooled embedding).
    #[serde(default)]
    pub on: Descriptor,
    /// Most target frames read (evenly spaced over the folder's sorted files).
    #[serde(default = "super::default_frames")]
    pub max_frames: usize,
}

fn one() -> f64 {
    1.0
}

impl AlignConfig {
    /// What real data a run with this method saw, for tables (`CORAL to unlabelled
    /// corridor/ref`).
    pub fn seen(&self) -> String {
        format!("{} to unlabelled {}", self.method.label(), super::last_parts(&self.target))
    }

    /// Checks the numbers (not the folder, which [`Aligner::build`] reads).
    pub fn validate(&self) -> Result<(), String> {
        if !(self.weight.is_finite() && self.weight >= 0.0) {
            return Err(format!("align.weight = {}: needs a finite weight ≥ 0", self.weight));
        }
        if self.max_frames == 0 {
            return Err("align.max_frames must be at least 1".into());
        }
        Ok(())
    }
}

/// A built feature-level method: the method, its target frames and the step's draws.
pub struct Aligner {
    /// The method.
    pub method: Box<dyn FeatureAligner>,
    /// The target frames, normalised as the loader normalises (N, 3, H, W).
    pub frames: Tensor,
    weight: f64,
    seed: u64,
}

impl Aligner {
    /// Reads `config.target`'s frames at `model`'s input size onto its device and builds
    /// the method for it (DANN's classifier for the width of `model`'s descriptor `on`,
    /// initialised from `seed`).
    pub fn build(config: &AlignConfig, model: &dyn ImageModel, seed: u64) -> Result<Self, ModelError> {
        config.validate().map_err(ModelError::Config)?;
        let (size, device) = (model.input_size(), model.params().device());
        let images = super::target_frames(&config.target, size, config.max_frames)?;
        let data: Vec<f32> = images.iter().flat_map(crate::train::data::normalise).collect();
        let frames = Tensor::from_vec(data, (images.len(), 3, size.height, size.width), device)?;
        let method: Box<dyn FeatureAligner> = match config.method {
            AlignMethod::Coral => Box::new(coral::Coral { on: config.on }),
            AlignMethod::Dann => Box::new(dann::Dann::new(descriptor_width(model, config.on)?, config.on, seed, device)?),
            AlignMethod::Entropy => Box::new(entropy::Entropy),
            AlignMethod::Adabn => Box::new(adabn::AdaBn),
        };
        Ok(Aligner { method, frames, weight: config.weight, seed })
    }

    /// The target batch of `batch` frames for a step of an epoch (the same for the same
    /// seed, epoch and step).
    pub fn target_batch(&self, batch: usize, epoch: u64, step: u64) -> Result<Tensor, ModelError> {
        let n = self.frames.dim(0)?;
        let mut rng = Pcg64::seed_from_u64(crate::dataset::rng::mix(self.seed ^ crate::dataset::rng::mix(epoch.wrapping_mul(0x9e37_79b9) ^ step)));
        let idx: Vec<u32> = (0..batch).map(|_| rng.random_range(0..n) as u32).collect();
        Ok(self.frames.index_select(&Tensor::new(idx, self.frames.device())?, 0)?)
    }

    /// The weighted term of a step, or None.
    pub fn loss(&self, source: &Output, target: &Output, progress: f64) -> Result<Option<Tensor>, ModelError> {
        Ok(self.method.loss(source, target, progress)?.map(|l| l * self.weight).transpose()?)
    }
}

/// Rows `start..start + len` of every tensor of a forward pass's output.
pub fn narrow(out: &Output, start: usize, len: usize) -> Result<Output, ModelError> {
    Ok(Output { logits: out.logits.narrow(0, start, len)?, embedding: out.embedding.narrow(0, start, len)?, features: out.features.narrow(0, start, len)? })
}

/// The width of `on` for a model (what DANN's classifier reads), from a forward pass of
/// one blank image.
fn descriptor_width(model: &dyn ImageModel, on: Descriptor) -> Result<usize, ModelError> {
    let size = model.input_size();
    let x = Tensor::zeros((1, 3, size.height, size.width), candle_core::DType::F32, model.params().device())?;
    Ok(on.of(&model.forward(&x)?)?.dim(1)?)
}

/// Saves the method's own parameters (if any) next to a checkpoint.
pub fn save(aligner: &Aligner, path: &Path) -> Result<(), ModelError> {
    match aligner.method.params() {
        Some(p) => p.save(path),
        None => Ok(()),
    }
}
