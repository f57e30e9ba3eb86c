//! Training and fine-tuning: the loop (AdamW groups, warm-up + cosine schedule, gradient
//! clipping, label smoothing, background data loading), a checkpoint every epoch that a
//! resumed run continues from bit for bit, per-epoch metrics, and the best-on-validation
//! weights. Fine-tuning freezes the lower layers: frozen parameters get no gradient and no
//! optimiser state.

pub mod adapt;
pub mod clip_groups;
pub mod clips;
pub mod data;
pub mod distill;
pub mod metric;
pub mod optim;
pub mod siamese;

use crate::model::weights::{HeadFit, Loaded};
use crate::model::{self, ImageModel, ModelError};
use candle_core::{Device, Tensor, D};
use data::{Augment, ImageSet};
use optim::{AdamW, AdamWConfig};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Everything that decides a training run (saved as `RUN/recipe.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recipe {
    /// Model preset.
    pub model: String,
    /// Class names, by index (the head's outputs).
    pub classes: Vec<String>,
    /// Input image size (a side, or width × height).
    pub size: model::InputSize,
    /// Epochs.
    pub epochs: u64,
    /// Batch size.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Final learning rate of the cosine.
    pub min_lr: f64,
    /// Warm-up epochs.
    pub warmup_epochs: u64,
    /// AdamW settings.
    pub adamw: AdamWConfig,
    /// Gradient-norm clip.
    pub clip: Option<f64>,
    /// Label smoothing.
    pub label_smoothing: f64,
    /// Augmentation.
    pub augment: Augment,
    /// Seed of initialisation, order and augmentation.
    pub seed: u64,
    /// Training data folder.
    pub data: PathBuf,
    /// Name prefixes of frozen parameters (fine-tuning).
    pub frozen: Vec<String>,
    /// Weights the run started from: a pretrained checkpoint (`simgap train --init`,
    /// `[train] init`; any format `model::weights` reads, or `imagenet` for the preset's
    /// installed ImageNet weights, `model::pretrained`) or, when fine-tuning, the run's
    /// best weights. A head for other classes is re-initialised from `seed`.
    pub init: Option<PathBuf>,
    /// A pose-supervised contrastive term on the pooled embedding or the grid descriptor
    /// (needs poses in the training manifest).
    #[serde(default)]
    pub metric: Option<metric::MetricLoss>,
    /// Image-level domain adaptation of the training images towards unlabelled target
    /// frames ([`adapt`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adapt: Option<adapt::AdaptConfig>,
    /// Feature-level domain adaptation with unlabelled target frames ([`adapt::align`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub align: Option<adapt::align::AlignConfig>,
}

impl Recipe {
    /// What real data training saw beside the renders, for tables: `none`, or each
    /// adaptation and its unlabelled frames.
    pub fn real_data_seen(&self) -> String {
        let seen: Vec<String> = self.adapt.iter().map(|a| a.seen()).chain(self.align.iter().map(|a| a.seen())).collect();
        if seen.is_empty() { "none".to_string() } else { seen.join(" + ") }
    }

    /// The seed paper's defaults: AdamW, lr 1e-3, cosine, 150 epochs, batch 16,
    /// random-resized crop and horizontal flip.
    pub fn paper(model: &str, classes: Vec<String>, size: impl Into<model::InputSize>, data: PathBuf) -> Self {
        Recipe {
            model: model.to_string(),
            classes,
            size: size.into(),
            epochs: 150,
            batch: 16,
            lr: 1e-3,
            min_lr: 1e-6,
            warmup_epochs: 5,
            adamw: AdamWConfig::default(),
            clip: Some(1.0),
            label_smoothing: 0.0,
            augment: Augment { crop_scale: Some((0.6, 1.0)), flip: true },
            seed: 0,
            data,
            frozen: Vec::new(),
            init: None,
            metric: None,
            adapt: None,
            align: None,
        }
    }
}

/// One line of `RUN/metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    /// Epoch, from 1.
    pub epoch: u64,
    /// Mean training loss.
    pub train_loss: f64,
    /// Training accuracy (on augmented batches).
    pub train_acc: f64,
    /// Validation accuracy (None without a validation split).
    pub val_acc: Option<f64>,
    /// Learning rate at the epoch's last step.
    pub lr: f64,
    /// Training images per second.
    pub images_per_s: f64,
    /// Wall-clock seconds of the epoch's training steps (0 in runs written before it was
    /// kept).
    #[serde(default)]
    pub seconds: f64,
}

/// The checkpoint record (`RUN/checkpoint/state.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// Epochs completed.
    pub epoch: u64,
    /// Optimiser steps taken.
    pub step: u64,
    /// Best validation accuracy so far and its epoch.
    pub best: Option<(f64, u64)>,
    /// SHA-256 of each file of the checkpoint beside this record (name → hex), checked on
    /// resume; empty in the record a run starts from.
    #[serde(default)]
    pub files: std::collections::BTreeMap<String, String>,
}

/// The checkpoint folders of a run, newest first: `checkpoint/` and the one before it,
/// `checkpoint.prev/`. A checkpoint is written whole into `checkpoint.next/` and then
/// renamed into place (the last becoming `checkpoint.prev/`), so a kill at any point leaves
/// at least one complete checkpoint, and a corrupt one is found by its hashes.
const CHECKPOINTS: [&str; 2] = ["checkpoint", "checkpoint.prev"];

/// The state of checkpoint folder `dir` when every file it lists has its hash; why not
/// otherwise.
fn verified(dir: &Path) -> Result<State, String> {
    let sp = dir.join("state.json");
    let text = std::fs::read_to_string(&sp).map_err(|e| format!("{}: {e}", sp.display()))?;
    let state: State = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", sp.display()))?;
    if state.files.is_empty() {
        return Err(format!("{}: lists no files (written before checkpoints were hashed)", sp.display()));
    }
    for (name, hash) in &state.files {
        let path = dir.join(name);
        let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        if crate::dataset::manifest::sha256_hex(&bytes) != *hash {
            return Err(format!("{}: its SHA-256 differs from the one state.json recorded (a damaged or half-written file)", path.display()));
        }
    }
    Ok(state)
}

/// The newest complete checkpoint of `run` (folder and state); None when there is none
/// at all; an error naming every damaged one when none is complete. A damaged newest
/// checkpoint with a complete one before it is reported and skipped.
fn latest_checkpoint(run: &Path) -> Result<Option<(PathBuf, State)>, ModelError> {
    let mut problems = Vec::new();
    for name in CHECKPOINTS {
        let dir = run.join(name);
        if !dir.join("state.json").exists() {
            continue;
        }
        match verified(&dir) {
            Ok(state) => {
                for p in &problems {
                    tracing::warn!("{p}; resuming from the checkpoint before it ({}, epoch {})", dir.display(), state.epoch);
                }
                return Ok(Some((dir, state)));
            }
            Err(e) => problems.push(e),
        }
    }
    if problems.is_empty() {
        Ok(None)
    } else {
        Err(ModelError::Config(format!("no complete checkpoint to resume from: {}", problems.join("; "))))
    }
}

/// Keeps the lines of the JSON-lines file `path` (absent: none) whose record (read as `T`)
/// is of an epoch up to `last`: a killed run may have written one more than its checkpoint.
fn keep_epochs<T: serde::de::DeserializeOwned>(path: &Path, last: u64, epoch: impl Fn(&T) -> u64) -> Result<(), ModelError> {
    let kept: String = std::fs::read_to_string(path).unwrap_or_default().lines().filter(|l| serde_json::from_str::<T>(l).is_ok_and(|e| epoch(&e) <= last)).map(|l| format!("{l}\n")).collect();
    std::fs::write(path, kept).map_err(|e| io(path, e))
}

/// Appends `record` as one line to the JSON-lines file `path`.
fn append_line(path: &Path, record: &impl Serialize) -> Result<(), ModelError> {
    let mut f = std::fs::OpenOptions::new().append(true).create(true).open(path).map_err(|e| io(path, e))?;
    writeln!(f, "{}", serde_json::to_string(record).map_err(|e| io(path, e))?).map_err(|e| io(path, e))
}

/// Writes a checkpoint of `run` whole: `write` puts its files into `checkpoint.next/` and
/// names them, `state` is recorded with their hashes, and the folder is renamed into place,
/// the checkpoint before it becoming `checkpoint.prev/` ([`CHECKPOINTS`]).
fn save_checkpoint(run: &Path, state: &mut State, write: impl FnOnce(&Path) -> Result<Vec<&'static str>, ModelError>) -> Result<(), ModelError> {
    let next = run.join("checkpoint.next");
    let _ = std::fs::remove_dir_all(&next);
    std::fs::create_dir_all(&next).map_err(|e| io(&next, e))?;
    state.files = write(&next)?
        .into_iter()
        .map(|name| {
            let path = next.join(name);
            std::fs::read(&path).map(|b| (name.to_string(), crate::dataset::manifest::sha256_hex(&b))).map_err(|e| io(&path, e))
        })
        .collect::<Result<_, _>>()?;
    write_json(&next.join("state.json"), state)?;
    let (ckpt, prev) = (run.join(CHECKPOINTS[0]), run.join(CHECKPOINTS[1]));
    if ckpt.exists() {
        let _ = std::fs::remove_dir_all(&prev);
        std::fs::rename(&ckpt, &prev).map_err(|e| io(&prev, e))?;
    }
    std::fs::rename(&next, &ckpt).map_err(|e| io(&ckpt, e))
}

/// Label-smoothed cross-entropy from log-softmax (differentiable).
pub fn loss(logits: &Tensor, labels: &Tensor, smoothing: f64) -> Result<Tensor, ModelError> {
    let classes = logits.dim(D::Minus1)?;
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let onehot = candle_nn::encoding::one_hot(labels.clone(), classes, 1f32, 0f32)?;
    let target = ((onehot * (1.0 - smoothing))? + smoothing / classes as f64)?;
    Ok((logp * target)?.sum(D::Minus1)?.mean_all()?.neg()?)
}

/// Accuracy of `model` on `samples` (no augmentation).
pub fn accuracy(model: &dyn ImageModel, samples: Vec<data::Sample>, batch: usize) -> Result<f64, ModelError> {
    let n = samples.len();
    if n == 0 {
        return Ok(0.0);
    }
    let mut correct = 0usize;
    for b in data::batches(samples, batch, model.input_size(), None, None, false, 0, 0) {
        let b = b?;
        let device = model.params().device();
        let (x, y) = (b.images, b.labels);
        let (x, y) = (x.to_device(device)?, y.to_device(device)?);
        let pred = model.forward(&x)?.logits.argmax(D::Minus1)?;
        correct += pred.eq(&y)?.to_dtype(candle_core::DType::F32)?.sum_all()?.to_scalar::<f32>()? as usize;
    }
    Ok(correct as f64 / n as f64)
}

fn io(path: &Path, e: impl std::fmt::Display) -> ModelError {
    ModelError::Config(format!("{}: {e}", path.display()))
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<(), ModelError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| io(path, e))?;
    crate::render::frame::write_atomic(path, |f| f.write_all(text.as_bytes())).map_err(|e| io(path, e))
}

/// Reads `RUN/recipe.json`.
pub fn read_recipe(run: &Path) -> Result<Recipe, ModelError> {
    let path = run.join("recipe.json");
    serde_json::from_str(&std::fs::read_to_string(&path).map_err(|e| io(&path, e))?).map_err(|e| io(&path, e))
}

/// Builds the recipe's model with its initial weights (and frozen prefixes); returns what
/// loading `init` did, if the recipe has one.
pub fn build_model(recipe: &Recipe, device: &Device) -> Result<(Box<dyn ImageModel>, Option<Loaded>), ModelError> {
    let mut m = model::build(&recipe.model, recipe.classes.len(), recipe.size, recipe.seed, device)?;
    let loaded = match &recipe.init {
        Some(init) => Some(model::weights::load(m.as_mut(), &model::pretrained::resolve(init, &recipe.model)?, HeadFit::Reinitialise)?),
        None => None,
    };
    m.params_mut().freeze(&recipe.frozen);
    Ok((m, loaded))
}

/// Weight-space ensembling (WiSE-FT): moves `model`, trained by `recipe`, to
/// `(1 − alpha)·start + alpha·trained` where start is the pretrained `init` the recipe
/// starts from, the head kept as trained ([`crate::model::Params::interpolate_from`]).
/// Training on renders narrows a pretrained network to what tells renders apart; part of
/// the way back keeps more of what the start knew of real photos. A recipe without `init`
/// (random start) is an error.
pub fn interpolate_to_start(model: &dyn ImageModel, recipe: &Recipe, alpha: f64) -> Result<(), ModelError> {
    if recipe.init.is_none() {
        return Err(ModelError::Weights(format!("interpolating {} towards its start needs pretrained start weights (`init`): a random start has nothing to keep", recipe.model)));
    }
    if !(0.0..=1.0).contains(&alpha) {
        return Err(ModelError::Weights(format!("interpolation weight {alpha} is not in [0, 1]")));
    }
    let (start, _) = build_model(recipe, &model.params().device().clone())?;
    model.params().interpolate_from(start.params(), alpha, model.head_prefix())
}

/// The model of the finished run in `run` with its `weights` (`best` or `last`), and the
/// run's recipe.
pub fn load_run(run: &Path, weights: &str, device: &Device) -> Result<(Recipe, Box<dyn ImageModel>), ModelError> {
    let recipe = read_recipe(run)?;
    let mut m = model::build(&recipe.model, recipe.classes.len(), recipe.size, recipe.seed, device)?;
    model::weights::load(m.as_mut(), &run.join(format!("{weights}.safetensors")), HeadFit::Exact)?;
    Ok((recipe, m))
}

/// `RUN/init.json`: what the run's model was initialised from (written when the recipe
/// has `init`), for the log and the workbench report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InitRecord {
    /// One line: the file, its naming, buffers ignored, resized embeddings, new head.
    pub summary: String,
    /// The file loaded.
    pub path: PathBuf,
    /// Set when the checkpoint's head did not fit and the model's was kept: (checkpoint
    /// classes, None when it had no head; model classes).
    pub new_head: Option<(Option<usize>, usize)>,
}

impl InitRecord {
    /// Reads `RUN/init.json`; None when the run started from random weights.
    pub fn read(run: &Path) -> Result<Option<InitRecord>, ModelError> {
        let path = run.join("init.json");
        if !path.exists() {
            return Ok(None);
        }
        serde_json::from_str(&std::fs::read_to_string(&path).map_err(|e| io(&path, e))?).map(Some).map_err(|e| io(&path, e))
    }
}

/// Trains `recipe` into `run`. With `resume`, continues from the last checkpoint (the
/// recipe must be the one the run was started with). `progress(epoch, done, total)` is
/// called after every batch; `on_epoch` after every epoch.
pub fn train(recipe: &Recipe, run: &Path, resume: bool, mut progress: impl FnMut(u64, usize, usize), mut on_epoch: impl FnMut(&EpochMetrics)) -> Result<State, ModelError> {
    let device = model::device();
    let set = ImageSet::open(&recipe.data)?;
    if set.classes != recipe.classes {
        return Err(ModelError::Config(format!("{}: classes {:?} differ from the recipe's {:?}", recipe.data.display(), set.classes, recipe.classes)));
    }
    let (train_set, val_set) = (set.split("train"), set.split("val"));
    if train_set.is_empty() {
        return Err(ModelError::Config(format!("{}: no training images", recipe.data.display())));
    }
    std::fs::create_dir_all(run).map_err(|e| io(run, e))?;
    let (mut m, loaded) = build_model(recipe, &device)?;
    if let Some(l) = &loaded {
        tracing::info!("initialised from {l}");
    }
    // A feature-level method reads its target frames; DANN's classifier trains beside the model.
    let mut aligner = match &recipe.align {
        Some(a) => Some(adapt::align::Aligner::build(a, m.as_ref(), recipe.seed)?),
        None => None,
    };
    let own = aligner.as_ref().and_then(|a| a.method.params()).map(|p| p.trainable()).unwrap_or_default();
    let mut opt = AdamW::new(m.params().trainable().into_iter().chain(own).collect::<Vec<_>>(), recipe.adamw)?;
    let mut state = State { epoch: 0, step: 0, best: None, files: Default::default() };
    let found = if resume { latest_checkpoint(run)? } else { None };
    if let Some((ckpt, saved_state)) = found {
        let saved = read_recipe(run)?;
        if saved != *recipe {
            return Err(ModelError::Config(format!("{}: --resume with a different recipe (see recipe.json)", run.display())));
        }
        state = saved_state;
        model::weights::load(m.as_mut(), &ckpt.join("weights.safetensors"), HeadFit::Exact)?;
        if let Some(p) = aligner.as_mut().and_then(|a| a.method.params_mut()) {
            let path = ckpt.join("align.safetensors");
            p.assign(&model::Params::read_safetensors(&path, &device)?, false, &path.display().to_string())?;
        }
        opt.load(&ckpt.join("optimizer.safetensors"), state.step)?;
    } else {
        if run.join("recipe.json").exists() && !resume {
            return Err(ModelError::Config(format!("{} already holds a run; pass --resume or choose another --out", run.display())));
        }
        write_json(&run.join("recipe.json"), recipe)?;
        let _ = std::fs::remove_file(run.join("metrics.jsonl"));
        match &loaded {
            Some(l) => write_json(&run.join("init.json"), &InitRecord { summary: l.to_string(), path: l.path.clone(), new_head: l.new_head.as_ref().map(|h| (h.from, h.to)) })?,
            None => {
                let _ = std::fs::remove_file(run.join("init.json"));
            }
        }
    }
    // Keep only the metrics of completed epochs (a killed run may have written one more).
    let metrics_path = run.join("metrics.jsonl");
    keep_epochs(&metrics_path, state.epoch, |e: &EpochMetrics| e.epoch)?;
    let steps_per_epoch = train_set.len().div_ceil(recipe.batch) as u64;
    let total = steps_per_epoch * recipe.epochs;
    let warmup = steps_per_epoch * recipe.warmup_epochs;
    if recipe.metric.is_some() && train_set.iter().any(|s| s.pose.is_none()) {
        return Err(ModelError::Config(format!("{}: the contrastive term needs a pose for every training image (a simgap manifest)", recipe.data.display())));
    }
    let adapter = recipe.adapt.as_ref().map(|a| adapt::Adapter::build(a, recipe.size)).transpose()?;
    for epoch in state.epoch + 1..=recipe.epochs {
        let started = std::time::Instant::now();
        m.set_training(true);
        let (mut loss_sum, mut correct, mut seen, mut lr) = (0f64, 0usize, 0usize, recipe.lr);
        for (i, b) in data::batches(train_set.clone(), recipe.batch, recipe.size, Some(recipe.augment), adapter.clone(), true, recipe.seed, epoch).into_iter().enumerate() {
            let b = b?;
            let (x, y) = (b.images.to_device(&device)?, b.labels.to_device(&device)?);
            let n = y.dim(0)?;
            // With a per-step feature-level method, a target batch goes through with the renders.
            let step_aligner = aligner.as_ref().filter(|a| a.method.per_step());
            let (out, target_out) = match step_aligner {
                Some(a) => {
                    let both = m.forward(&Tensor::cat(&[&x, &a.target_batch(n, epoch, state.step)?], 0)?)?;
                    (adapt::align::narrow(&both, 0, n)?, Some(adapt::align::narrow(&both, n, n)?))
                }
                None => (m.forward(&x)?, None),
            };
            let mut l = loss(&out.logits, &y, recipe.label_smoothing)?;
            if let (Some(a), Some(t)) = (step_aligner, &target_out) {
                if let Some(term) = a.loss(&out, t, state.step as f64 / total.max(1) as f64)? {
                    l = (l + term)?;
                }
            }
            if let Some(mc) = &recipe.metric {
                let positions: Vec<[f32; 3]> = b.indices.iter().filter_map(|&k| train_set[k].pose.map(|p| p.0)).collect();
                if let Some(c) = metric::contrastive(&mc.on.of(&out)?, &positions, mc)? {
                    l = (l + (c * mc.weight)?)?;
                }
            }
            let grads = l.backward()?;
            lr = optim::cosine_lr(state.step, total, warmup, recipe.lr, recipe.min_lr);
            opt.step(&grads, lr, recipe.clip)?;
            state.step += 1;
            loss_sum += f64::from(l.to_scalar::<f32>()?) * n as f64;
            correct += out.logits.argmax(D::Minus1)?.eq(&y)?.to_dtype(candle_core::DType::F32)?.sum_all()?.to_scalar::<f32>()? as usize;
            seen += n;
            progress(epoch, i + 1, steps_per_epoch as usize);
        }
        let seconds = started.elapsed().as_secs_f64();
        m.set_training(false);
        let val_acc = if val_set.is_empty() { None } else { Some(accuracy(m.as_ref(), val_set.clone(), recipe.batch)?) };
        let metrics = EpochMetrics { epoch, train_loss: loss_sum / seen as f64, train_acc: correct as f64 / seen as f64, val_acc, lr, images_per_s: seen as f64 / seconds, seconds };
        state.epoch = epoch;
        let score = val_acc.unwrap_or(metrics.train_acc);
        if state.best.is_none_or(|(b, _)| score > b) {
            state.best = Some((score, epoch));
            m.params().save(&run.join("best.safetensors"))?;
        }
        save_checkpoint(run, &mut state, |next| {
            m.params().save(&next.join("weights.safetensors"))?;
            opt.save(&next.join("optimizer.safetensors"))?;
            let mut written = vec!["weights.safetensors", "optimizer.safetensors"];
            // The aligner's own parameters, for a method that has any (DANN's classifier).
            if let Some(a) = aligner.as_ref().filter(|a| a.method.params().is_some()) {
                adapt::align::save(a, &next.join("align.safetensors"))?;
                written.push("align.safetensors");
            }
            Ok(written)
        })?;
        append_line(&metrics_path, &metrics)?;
        on_epoch(&metrics);
    }
    // A method that changes the trained model (AdaBN) changes both kept weights.
    if let Some(a) = &aligner {
        m.set_training(false);
        if let Some(line) = a.method.finish(m.as_mut(), &a.frames, recipe.batch)? {
            tracing::info!("{line}");
            let (mut best, _) = build_model(recipe, &device)?;
            model::weights::load(best.as_mut(), &run.join("best.safetensors"), HeadFit::Exact)?;
            a.method.finish(best.as_mut(), &a.frames, recipe.batch)?;
            best.params().save(&run.join("best.safetensors"))?;
        }
    }
    m.params().save(&run.join("last.safetensors"))?;
    Ok(state)
}

/// The recipe of fine-tuning `from` (a finished run) on `data`: the same model, its best
/// weights as the start, the patch embedding and the first `freeze` blocks/stages frozen
/// (or the given name prefixes), a new head when the classes differ.
pub fn finetune_recipe(from: &Path, data: &Path, freeze: &str, epochs: u64, lr: f64) -> Result<Recipe, ModelError> {
    let base = read_recipe(from)?;
    let set = ImageSet::open(data)?;
    let model = model::build(&base.model, set.classes.len(), base.size, base.seed, &Device::Cpu)?;
    let frozen = match freeze.parse::<usize>() {
        Ok(n) => model.freeze_prefixes(n),
        Err(_) => freeze.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect(),
    };
    Ok(Recipe { classes: set.classes, data: data.to_path_buf(), epochs, lr, warmup_epochs: 0, frozen, init: Some(from.join("best.safetensors")), metric: None, adapt: None, align: None, ..base })
}
