//! Feature distillation: a student network (the seed paper's ViL) trained to reproduce a
//! frozen teacher's grid descriptor, the ImageNet EfficientNet-Lite0's 4×4 grid of cell
//! means after one block ([`crate::model::ops::grid_descriptor`]), on renders and unlabelled
//! real frames. No ImageNet ViL weights can be reached here (`docs/models.md`), so this is
//! how the student starts its render training from features that already know photographs.
//!
//! The student's last feature map is cut into the same 4×4 cells. Each cell's mean goes
//! through a learned linear map into the teacher's channels and is normalised
//! ([`crate::model::ops::grid_descriptor_mapped`]). The loss is one minus the mean cosine of
//! the cells with the teacher's. AdamW with warm-up and cosine decay, as in training. A
//! checkpoint is written every epoch, and a resumed run continues from it bit for bit.
//! The student's weights (`RUN/student.safetensors`, head for one class) then serve as a
//! training run's `init`; its head is re-initialised for the places.

use super::data::{batches, Sample};
use super::optim::{cosine_lr, AdamW, AdamWConfig};
use super::{append_line, io, keep_epochs, latest_checkpoint, save_checkpoint, write_json, State};
use crate::model::efficientnet::EfficientNet;
use crate::model::ops::{grid_descriptor, grid_descriptor_mapped, linear, GRID_CELLS};
use crate::model::params::Init;
use crate::model::weights::HeadFit;
use crate::model::{self, ImageModel, InputSize, ModelError, Params};
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Everything that decides a distillation run (saved as `RUN/distill.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DistillRecipe {
    /// The student's model preset (`vil-micro`, `vil-t`, …).
    pub student: String,
    /// The student's input size.
    pub size: InputSize,
    /// The teacher's weights: an EfficientNet-Lite0 checkpoint, or `imagenet` for the file
    /// `./simgap.sh weights` installs.
    pub teacher: PathBuf,
    /// The teacher block whose output is described (12: twin fidelity's descriptor).
    pub teacher_block: usize,
    /// The teacher's input size.
    pub teacher_size: InputSize,
    /// The images, renders and unlabelled real frames: never the frames a model is then
    /// tested on.
    pub images: Vec<PathBuf>,
    /// Epochs.
    pub epochs: u64,
    /// Batch size.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Warm-up epochs.
    pub warmup_epochs: u64,
    /// Seed of the student's and the map's initialisation and of the order.
    pub seed: u64,
}

/// One epoch of distillation (a line of `RUN/distill.jsonl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DistillEpoch {
    /// Epoch (from 1).
    pub epoch: u64,
    /// Mean cosine of the student's cells with the teacher's over the epoch's batches
    /// (the loss is one minus it).
    pub cosine: f64,
    /// Learning rate at the epoch's last step.
    pub lr: f64,
    /// Seconds the epoch took.
    pub seconds: f64,
}

/// The student's projected grid descriptor (B, cells²·teacher channels) of images `x`.
fn student_grid(student: &dyn ImageModel, map: &Params, x: &Tensor) -> Result<Tensor, ModelError> {
    let (w, b) = (map.get("distill.map.weight")?, map.get("distill.map.bias")?);
    Ok(grid_descriptor_mapped(&student.forward(x)?.features, GRID_CELLS, |cell| linear(cell, &w, Some(&b)))?)
}

/// The teacher's grid descriptor of every sample, in order (N, cells²·channels), on `device`.
fn teacher_grids(recipe: &DistillRecipe, samples: &[Sample], device: &Device) -> Result<Tensor, ModelError> {
    let teacher = EfficientNet::lite0_at_block(&recipe.teacher, recipe.teacher_block, recipe.teacher_size)?;
    let mut rows = Vec::new();
    for b in batches(samples.to_vec(), 16, recipe.teacher_size, None, None, false, 0, 0) {
        // Detached: the teacher is frozen, and a kept graph would hold every activation.
        rows.push(grid_descriptor(&teacher.forward(&b?.images)?.features, GRID_CELLS)?.detach());
    }
    Ok(Tensor::cat(&rows, 0)?.to_device(device)?)
}

/// The mean cosine of the cells of `student` and `teacher` grid descriptors (both with
/// unit cells), (B, cells²·C) each.
fn mean_cell_cosine(student: &Tensor, teacher: &Tensor) -> Result<Tensor, ModelError> {
    let n = student.dim(0)? * GRID_CELLS * GRID_CELLS;
    Ok(((student * teacher)?.sum_all()? / n as f64)?)
}

/// Distils `recipe` into `run`; `resume` continues a killed run from its newest complete
/// checkpoint (the recipe must be the same). `on_epoch` gets each finished epoch. Writes
/// `distill.json`, `distill.jsonl`, the checkpoints and, at the end, `student.safetensors`.
pub fn distill(recipe: &DistillRecipe, run: &Path, resume: bool, mut on_epoch: impl FnMut(&DistillEpoch)) -> Result<State, ModelError> {
    if recipe.images.is_empty() {
        return Err(ModelError::Config(format!("{}: distillation needs images (renders, unlabelled real frames)", run.display())));
    }
    if recipe.epochs == 0 || recipe.batch == 0 {
        return Err(ModelError::Config(format!("{}: distillation needs at least one epoch and a batch of at least one", run.display())));
    }
    let device = model::device();
    std::fs::create_dir_all(run).map_err(|e| io(run, e))?;
    let samples: Vec<Sample> = recipe.images.iter().map(|p| Sample { path: p.clone(), label: 0, split: "train".into(), pose: None }).collect();
    let mut student = model::build(&recipe.student, 1, recipe.size, recipe.seed, &device)?;
    let probe = Tensor::zeros((1, 3, recipe.size.height, recipe.size.width), DType::F32, &device)?;
    let channels = student.forward(&probe)?.features.dim(1)?;
    let targets = teacher_grids(recipe, &samples, &device)?;
    let per_cell = targets.dim(1)? / (GRID_CELLS * GRID_CELLS);
    let mut map = Params::new(recipe.seed ^ 0xd157, &device);
    map.make("distill.map.weight", &[per_cell, channels], Init::Uniform(1.0 / (channels as f32).sqrt()))?;
    map.make("distill.map.bias", &[per_cell], Init::Zeros)?;
    let mut opt = AdamW::new(student.params().trainable().into_iter().chain(map.trainable()).collect::<Vec<_>>(), AdamWConfig::default())?;
    let mut state = State { epoch: 0, step: 0, best: None, files: Default::default() };
    let recipe_path = run.join("distill.json");
    let found = if resume { latest_checkpoint(run)? } else { None };
    if let Some((ckpt, saved_state)) = found {
        let saved: DistillRecipe = serde_json::from_str(&std::fs::read_to_string(&recipe_path).map_err(|e| io(&recipe_path, e))?).map_err(|e| io(&recipe_path, e))?;
        if saved != *recipe {
            return Err(ModelError::Config(format!("{}: --resume with a different recipe (see distill.json)", run.display())));
        }
        state = saved_state;
        model::weights::load(student.as_mut(), &ckpt.join("student.safetensors"), HeadFit::Exact)?;
        let path = ckpt.join("map.safetensors");
        map.assign(&Params::read_safetensors(&path, &device)?, false, &path.display().to_string())?;
        opt.load(&ckpt.join("optimizer.safetensors"), state.step)?;
    } else {
        if recipe_path.exists() && !resume {
            return Err(ModelError::Config(format!("{} already holds a distillation; pass --resume or choose another --out", run.display())));
        }
        write_json(&recipe_path, recipe)?;
        let _ = std::fs::remove_file(run.join("distill.jsonl"));
    }
    // Keep only the lines of completed epochs (a killed run may have written one more).
    let metrics_path = run.join("distill.jsonl");
    keep_epochs(&metrics_path, state.epoch, |e: &DistillEpoch| e.epoch)?;
    let steps_per_epoch = samples.len().div_ceil(recipe.batch) as u64;
    let (total, warmup) = (steps_per_epoch * recipe.epochs, steps_per_epoch * recipe.warmup_epochs.min(recipe.epochs));
    for epoch in state.epoch + 1..=recipe.epochs {
        let started = std::time::Instant::now();
        let (mut cosine_sum, mut seen, mut lr) = (0f64, 0usize, recipe.lr);
        for b in batches(samples.clone(), recipe.batch, recipe.size, None, None, true, recipe.seed, epoch) {
            let b = b?;
            let n = b.indices.len();
            let rows = Tensor::from_vec(b.indices.iter().map(|&i| i as u32).collect::<Vec<_>>(), n, &device)?;
            let cosine = mean_cell_cosine(&student_grid(student.as_ref(), &map, &b.images.to_device(&device)?)?, &targets.index_select(&rows, 0)?)?;
            let grads = (cosine.neg()? + 1.0)?.backward()?;
            lr = cosine_lr(state.step, total, warmup, recipe.lr, recipe.lr * 0.01);
            opt.step(&grads, lr, None)?;
            state.step += 1;
            cosine_sum += f64::from(cosine.to_scalar::<f32>()?) * n as f64;
            seen += n;
        }
        state.epoch = epoch;
        save_checkpoint(run, &mut state, |next| {
            student.params().save(&next.join("student.safetensors"))?;
            map.save(&next.join("map.safetensors"))?;
            opt.save(&next.join("optimizer.safetensors"))?;
            Ok(vec!["student.safetensors", "map.safetensors", "optimizer.safetensors"])
        })?;
        let line = DistillEpoch { epoch, cosine: cosine_sum / seen as f64, lr, seconds: started.elapsed().as_secs_f64() };
        append_line(&metrics_path, &line)?;
        on_epoch(&line);
    }
    student.params().save(&run.join("student.safetensors"))?;
    Ok(state)
}

/// The mean cell cosine of `recipe`'s student with weights `student_weights` (a
/// `student.safetensors`) against the teacher on `images`, with the map of the run's last
/// checkpoint in `run`: how closely the student reproduces the teacher on frames it may
/// not have seen.
pub fn agreement(recipe: &DistillRecipe, run: &Path, images: &[PathBuf]) -> Result<f64, ModelError> {
    let device = model::device();
    let mut student = model::build(&recipe.student, 1, recipe.size, recipe.seed, &device)?;
    model::weights::load(student.as_mut(), &run.join("student.safetensors"), HeadFit::Exact)?;
    let mut map = Params::new(0, &device);
    let path = run.join("checkpoint").join("map.safetensors");
    let saved = Params::read_safetensors(&path, &device)?;
    for (name, t) in &saved {
        map.make(name, t.dims(), Init::Zeros)?;
    }
    map.assign(&saved, false, &path.display().to_string())?;
    let samples: Vec<Sample> = images.iter().map(|p| Sample { path: p.clone(), label: 0, split: "test".into(), pose: None }).collect();
    let targets = teacher_grids(recipe, &samples, &device)?;
    let (mut sum, mut at) = (0f64, 0usize);
    for b in batches(samples.clone(), recipe.batch, recipe.size, None, None, false, 0, 0) {
        let b = b?;
        let n = b.indices.len();
        let c = mean_cell_cosine(&student_grid(student.as_ref(), &map, &b.images.to_device(&device)?)?, &targets.narrow(0, at, n)?)?;
        sum += f64::from(c.to_scalar::<f32>()?) * n as f64;
        at += n;
    }
    Ok(sum / at.max(1) as f64)
}
