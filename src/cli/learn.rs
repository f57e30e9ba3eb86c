//! `simgap train`, `simgap finetune` and `simgap eval`.

use crate::eval::Classification;
use crate::model;
use crate::train::{self, data::ImageSet, Recipe};
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

/// `simgap train` flags (defaults: the seed paper's recipe).
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Dataset folder (a simgap dataset or an ImageFolder tree).
    #[arg(long)]
    pub data: PathBuf,
    /// Model preset.
    #[arg(long, default_value = "vil-t")]
    pub model: String,
    /// Epochs.
    #[arg(long, default_value_t = 150)]
    pub epochs: u64,
    /// Batch size.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Peak learning rate (AdamW, cosine annealing).
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Input image size: a side (`224`) or width×height (`96x72`, the camera's aspect).
    #[arg(long, default_value = "224")]
    pub size: model::InputSize,
    /// Warm-up epochs.
    #[arg(long, default_value_t = 5)]
    pub warmup: u64,
    /// AdamW weight decay (not on biases, norms, position embeddings).
    #[arg(long, default_value_t = 0.05)]
    pub weight_decay: f64,
    /// Gradient-norm clip (0: off).
    #[arg(long, default_value_t = 1.0)]
    pub clip: f64,
    /// Label smoothing.
    #[arg(long, default_value_t = 0.0)]
    pub label_smoothing: f64,
    /// No horizontal flips (they swap left and right pose classes).
    #[arg(long)]
    pub no_flip: bool,
    /// Random-resized-crop area range `LO,HI` (fractions of the image; `1,1`: no crop).
    #[arg(long, value_delimiter = ',', default_values_t = [0.6f32, 1.0])]
    pub crop: Vec<f32>,
    /// Seed (initialisation, order, augmentation).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Run folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue the run in OUT from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Start from these weights instead of random ones: a pretrained checkpoint from timm,
    /// torchvision, the official ConvNeXt V2 or Vision-LSTM releases, efficientnet_pytorch,
    /// or simgap (.safetensors, .pth, .pt), or `imagenet` for the preset's ImageNet weights
    /// that `./simgap.sh weights` installs; a head for other classes is re-initialised.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Image-level domain adaptation of every training image towards unlabelled target
    /// frames: `colour` (lαβ moments), `histogram` (per-channel matching) or `fda`
    /// (Fourier low-frequency amplitude); needs --adapt-target.
    #[arg(long, requires = "adapt_target")]
    pub adapt: Option<train::adapt::Method>,
    /// Folder of unlabelled target frames for --adapt (e.g. a real reference walk).
    #[arg(long, requires = "adapt")]
    pub adapt_target: Option<PathBuf>,
    /// FDA band β (fraction of the shorter side).
    #[arg(long, default_value_t = 0.01)]
    pub adapt_beta: f32,
    /// Probability that a training image is adapted.
    #[arg(long, default_value_t = 1.0)]
    pub adapt_probability: f32,
    /// Feature-level domain adaptation with unlabelled target frames: `coral`
    /// (covariance alignment), `dann` (domain classifier behind gradient reversal),
    /// `entropy` (confident target predictions) or `adabn` (batch-norm statistics of the
    /// target, after training); needs --align-target.
    #[arg(long, requires = "align_target")]
    pub align: Option<train::adapt::align::AlignMethod>,
    /// Folder of unlabelled target frames for --align (e.g. a real reference walk).
    #[arg(long, requires = "align")]
    pub align_target: Option<PathBuf>,
    /// Weight of the --align term in the loss.
    #[arg(long, default_value_t = 1.0)]
    pub align_weight: f64,
}

/// `simgap finetune` flags.
#[derive(Debug, Args)]
pub struct FinetuneArgs {
    /// The run to start from (its best weights).
    #[arg(long)]
    pub from: PathBuf,
    /// Fine-tuning data (e.g. 10–20 % real images).
    #[arg(long)]
    pub data: PathBuf,
    /// Freeze the patch embedding and the first N blocks (or stages), or a comma-separated
    /// list of parameter-name prefixes.
    #[arg(long, default_value = "6")]
    pub freeze: String,
    /// Epochs.
    #[arg(long, default_value_t = 20)]
    pub epochs: u64,
    /// Learning rate.
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// Run folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from the last checkpoint.
    #[arg(long)]
    pub resume: bool,
}

/// `simgap eval` flags.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The run to evaluate.
    #[arg(long)]
    pub run: PathBuf,
    /// Data to evaluate on (class names must be the run's).
    #[arg(long)]
    pub data: PathBuf,
    /// Split of the data to use (`all` for every image).
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Which weights: best or last.
    #[arg(long, default_value = "best")]
    pub weights: String,
    /// Output JSON of the metrics.
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the pooled embedding of every image as JSON lines (for retrieval).
    #[arg(long)]
    pub embeddings: Option<PathBuf>,
    /// Retrieval: the reference images (a dataset folder); each evaluated image takes the
    /// pose of its most similar reference (cosine similarity of embeddings). A reference
    /// of the same class is a correct match.
    #[arg(long)]
    pub references: Option<PathBuf>,
    /// Split of the references (`all` for every image).
    #[arg(long, default_value = "train")]
    pub reference_split: String,
}

fn bar(len: u64) -> indicatif::ProgressBar {
    let b = indicatif::ProgressBar::new(len);
    b.set_style(indicatif::ProgressStyle::with_template("{msg} {bar:30} {pos}/{len} batches  ETA {eta}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    b
}

fn run_training(recipe: &Recipe, out: &Path, resume: bool) -> Result<()> {
    let pb = bar(0);
    let state = train::train(
        recipe,
        out,
        resume,
        |epoch, done, total| {
            pb.set_length(total as u64);
            pb.set_position(done as u64);
            pb.set_message(format!("epoch {epoch}/{}", recipe.epochs));
        },
        |m| pb.println(format!("epoch {:>3}: loss {:.4}  train acc {:.3}  val acc {}  lr {:.2e}  {:.1} img/s", m.epoch, m.train_loss, m.train_acc, m.val_acc.map_or("-".into(), |v| format!("{v:.3}")), m.lr, m.images_per_s)),
    )
    .with_context(|| format!("training into {}", out.display()))?;
    pb.finish_and_clear();
    if let Some(init) = train::InitRecord::read(out)? {
        println!("initialised from {}", init.summary);
    }
    println!("{}: {} epochs; best {} at epoch {}", out.display(), state.epoch, state.best.map_or("-".into(), |b| format!("{:.3}", b.0)), state.best.map_or(0, |b| b.1));
    Ok(())
}

/// Runs `simgap train`.
pub fn train(a: TrainArgs) -> Result<()> {
    let set = ImageSet::open(&a.data)?;
    let mut r = Recipe::paper(&a.model, set.classes, a.size, a.data.clone());
    r.epochs = a.epochs;
    r.batch = a.batch;
    r.lr = a.lr;
    r.warmup_epochs = a.warmup.min(a.epochs);
    r.adamw.weight_decay = a.weight_decay;
    r.clip = (a.clip > 0.0).then_some(a.clip);
    r.label_smoothing = a.label_smoothing;
    r.augment.flip = !a.no_flip;
    let [lo, hi] = a.crop[..] else { bail!("--crop takes two numbers, LO,HI (got {:?})", a.crop) };
    r.augment.crop_scale = train::data::Augment::crop_of([lo, hi]).map_err(|e| anyhow::anyhow!("--crop: {e}"))?;
    r.seed = a.seed;
    r.init = a.init;
    if let (Some(method), Some(target)) = (a.adapt, a.adapt_target) {
        let config = train::adapt::AdaptConfig { method, target, beta: a.adapt_beta, probability: a.adapt_probability, max_frames: train::adapt::DEFAULT_MAX_FRAMES };
        config.validate().map_err(|e| anyhow::anyhow!("--adapt: {e}"))?;
        r.adapt = Some(config);
    }
    if let (Some(method), Some(target)) = (a.align, a.align_target) {
        let config = train::adapt::align::AlignConfig { method, target, weight: a.align_weight, on: train::metric::Descriptor::Embedding, max_frames: train::adapt::DEFAULT_MAX_FRAMES };
        config.validate().map_err(|e| anyhow::anyhow!("--align: {e}"))?;
        r.align = Some(config);
    }
    if a.batch == 0 || a.epochs == 0 || a.lr.is_nan() || a.lr <= 0.0 {
        bail!("--batch, --epochs and --lr must be positive");
    }
    run_training(&r, &a.out, a.resume)
}

/// Runs `simgap finetune`.
pub fn finetune(a: FinetuneArgs) -> Result<()> {
    let r = train::finetune_recipe(&a.from, &a.data, &a.freeze, a.epochs, a.lr)?;
    eprintln!("fine-tuning {} from {}: frozen {}", r.model, a.from.display(), r.frozen.join(" "));
    run_training(&r, &a.out, a.resume)
}

/// Runs `simgap eval`.
pub fn eval(a: EvalArgs) -> Result<()> {
    let (recipe, m) = train::load_run(&a.run, &a.weights, &model::device())?;
    let weights = a.run.join(format!("{}.safetensors", a.weights));
    let set = ImageSet::open(&a.data)?;
    let mut samples = if a.split == "all" { set.samples.clone() } else { set.split(&a.split) };
    if samples.is_empty() {
        bail!("{}: no images in split `{}`", a.data.display(), a.split);
    }
    // Map the data's class indices to the run's by name.
    for s in &mut samples {
        let name = &set.classes[s.label];
        s.label = recipe.classes.iter().position(|c| c == name).with_context(|| format!("class `{name}` of {} is not one of the run's classes", a.data.display()))?;
    }
    let crate::eval::Predictions { truth, predicted, embeddings, .. } = crate::eval::predict(m.as_ref(), &samples)?;
    let metrics = Classification::of(&recipe.classes, &truth, &predicted);
    let mut json = serde_json::json!({"run": a.run, "weights": weights, "data": a.data, "split": a.split, "classification": metrics});
    if let Some(refs_dir) = &a.references {
        let refs_set = ImageSet::open(refs_dir)?;
        let refs = if a.reference_split == "all" { refs_set.samples.clone() } else { refs_set.split(&a.reference_split) };
        if refs.is_empty() {
            bail!("{}: no reference images in split `{}`", refs_dir.display(), a.reference_split);
        }
        let ref_pred = crate::eval::predict(m.as_ref(), &refs)?;
        let ref_class: Vec<&String> = refs.iter().map(|r| &refs_set.classes[r.label]).collect();
        let query_class: Vec<&String> = samples.iter().map(|s| &recipe.classes[s.label]).collect();
        let poses: Option<(Vec<_>, Vec<_>)> = samples.iter().map(|s| s.pose).collect::<Option<Vec<_>>>().zip(refs.iter().map(|r| r.pose).collect::<Option<Vec<_>>>());
        let retrieval = crate::eval::Retrieval::of(&embeddings, &ref_pred.embeddings, |q, r| query_class[q] == ref_class[r], poses.as_ref().map(|(q, r)| (q.as_slice(), r.as_slice())));
        println!("retrieval: Recall@1 {:.4}, @5 {:.4}, @10 {:.4}{}", retrieval.recall_at[0], retrieval.recall_at[1], retrieval.recall_at[2], retrieval.median_position_error_m.map_or(String::new(), |e| format!("; median position error {e:.2} m, orientation {:.1}°", retrieval.median_orientation_error_deg.unwrap_or(f64::NAN))));
        json["retrieval"] = serde_json::json!({"references": refs_dir, "reference_split": a.reference_split, "figures": retrieval});
    }
    std::fs::write(&a.out, serde_json::to_string_pretty(&json)?).with_context(|| format!("writing {}", a.out.display()))?;
    if let Some(path) = &a.embeddings {
        let mut text = String::new();
        for (s, e) in samples.iter().zip(&embeddings) {
            text += &serde_json::to_string(&serde_json::json!({"path": s.path, "label": s.label, "embedding": e}))?;
            text.push('\n');
        }
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    println!("{}: top-1 {:.4}, macro P {:.4} R {:.4} F1 {:.4} on {} images", a.out.display(), metrics.top1, metrics.macro_precision, metrics.macro_recall, metrics.macro_f1, metrics.samples);
    Ok(())
}

/// `simgap distill` flags.
#[derive(Debug, Args)]
pub struct DistillArgs {
    /// A rendered training set whose `train` split the student sees (repeatable).
    #[arg(long)]
    pub renders: Vec<PathBuf>,
    /// A folder of unlabelled real frames the student also sees (repeatable; never the
    /// walk a model is then tested on).
    #[arg(long)]
    pub real: Vec<PathBuf>,
    /// The student's model preset.
    #[arg(long, default_value = "vil-micro")]
    pub student: String,
    /// The student's input size.
    #[arg(long, default_value = "64")]
    pub size: model::InputSize,
    /// The teacher: EfficientNet-Lite0 weights, `imagenet` (the file `./simgap.sh weights`
    /// installs) or a checkpoint path.
    #[arg(long, default_value = "imagenet")]
    pub teacher: PathBuf,
    /// The teacher block whose output the grid describes (0–15).
    #[arg(long, default_value_t = 12)]
    pub teacher_block: usize,
    /// The teacher's input size.
    #[arg(long, default_value = "224x168")]
    pub teacher_size: model::InputSize,
    /// Epochs.
    #[arg(long, default_value_t = 30)]
    pub epochs: u64,
    /// Batch size.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Peak learning rate (AdamW, warm-up, cosine).
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Warm-up epochs.
    #[arg(long, default_value_t = 1)]
    pub warmup: u64,
    /// Seed (initialisation, order).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Run folder: `student.safetensors` at the end, to pass to `simgap train --init`.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue the run in OUT from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
}

/// Runs `simgap distill`.
pub fn distill(a: DistillArgs) -> Result<()> {
    if a.teacher_block > 15 {
        bail!("--teacher-block {}: EfficientNet-Lite0 has blocks 0 to 15", a.teacher_block);
    }
    if a.lr.is_nan() || a.lr <= 0.0 {
        bail!("--lr must be positive");
    }
    let mut images = Vec::new();
    for d in &a.renders {
        images.extend(ImageSet::open(d)?.split("train").into_iter().map(|s| s.path));
    }
    for d in &a.real {
        images.extend(crate::dataset::real::sorted_images(d)?);
    }
    let recipe = train::distill::DistillRecipe {
        student: a.student,
        size: a.size,
        teacher: a.teacher,
        teacher_block: a.teacher_block,
        teacher_size: a.teacher_size,
        images,
        epochs: a.epochs,
        batch: a.batch,
        lr: a.lr,
        warmup_epochs: a.warmup,
        seed: a.seed,
    };
    let n = recipe.images.len();
    eprintln!("distilling {} from EfficientNet-Lite0 block {} on {n} images", recipe.student, recipe.teacher_block);
    let state = train::distill::distill(&recipe, &a.out, a.resume, |e| eprintln!("epoch {}: cell cosine {:.4}, lr {:.2e}, {:.1} s", e.epoch, e.cosine, e.lr, e.seconds))?;
    println!("{} epochs; student weights: {}", state.epoch, a.out.join("student.safetensors").display());
    Ok(())
}
