//! The sim-to-real workbench: an experiment file names a scene and pose set, a
//! randomisation profile, a model recipe, real data and fine-tuning fractions; `run`
//! renders the training set, trains, evaluates on the synthetic test split and on the
//! real photos ("before"), fine-tunes on each real fraction with the lower layers frozen,
//! evaluates again ("after"), and writes the report. Each stage is cached by a hash of
//! its inputs (and of the stages it depends on), so a rerun redoes only what changed.

pub mod experiment;
pub mod plots;
pub mod report;

use crate::dataset::real::{OnCorrupt, PlaceSet};
use crate::dataset::{self, config, Extras, Format, Job, Shard};
use crate::eval::gap::{self, GapFigures};
use crate::eval::vpr::{self, VprFigures};
use crate::eval::{self as evaluation, Classification};
use crate::model::{self, ImageModel};
use crate::train::{self, Recipe};
use experiment::Experiment;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What can go wrong in the workbench.
#[derive(Debug, thiserror::Error)]
pub enum WorkbenchError {
    /// The experiment file is wrong.
    #[error("{0}")]
    Experiment(String),
    /// Rendering the training set failed.
    #[error("{0}")]
    Dataset(#[from] dataset::DatasetError),
    /// Training or evaluating failed.
    #[error("{0}")]
    Model(#[from] model::ModelError),
    /// A scene or config problem.
    #[error("{0}")]
    Scene(#[from] crate::scene::SceneError),
    /// Writing a result failed.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

fn io(path: &Path, e: impl std::fmt::Display) -> WorkbenchError {
    WorkbenchError::Io { path: path.to_path_buf(), message: e.to_string() }
}

/// One stage's record (`DIR/<stage>/stage.json`): the hash of its inputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StageRecord {
    hash: String,
}

/// Runs `work` into `dir` unless `dir/stage.json` records the same input hash.
/// Returns whether the stage ran.
fn stage(dir: &Path, hash: &str, force: bool, log: &mut dyn FnMut(String), name: &str, work: impl FnOnce(&Path) -> Result<(), WorkbenchError>) -> Result<bool, WorkbenchError> {
    let record = dir.join("stage.json");
    let cached = std::fs::read_to_string(&record).ok().and_then(|t| serde_json::from_str::<StageRecord>(&t).ok()).is_some_and(|r| r.hash == hash);
    if cached && !force {
        log(format!("{name}: cached ({})", &hash[..12]));
        return Ok(false);
    }
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(|e| io(dir, e))?;
    }
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    log(format!("{name}: running"));
    work(dir)?;
    std::fs::write(&record, serde_json::to_string(&StageRecord { hash: hash.to_string() }).expect("serialisable")).map_err(|e| io(&record, e))?;
    Ok(true)
}

/// SHA-256 of a JSON value's text.
fn hash_of(v: &serde_json::Value) -> String {
    dataset::manifest::sha256_hex(v.to_string().as_bytes())
}

/// Figures of one evaluation of the model on the real walks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RealFigures {
    /// Place retrieval on the query walk against the reference walk.
    pub vpr: VprFigures,
    /// Place classification of the evaluated frames (classes by frame index ranges).
    pub classification: Classification,
    /// Which frames were classified.
    pub classified: String,
}

/// One model of the comparison table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ComparisonRow {
    /// Model preset.
    pub model: String,
    /// Parameters.
    pub parameters: usize,
    /// Synthetic test-split classification.
    pub synthetic: Classification,
    /// Real classification of every frame (renders only), when real data is present.
    pub real: Option<Classification>,
    /// Real Recall@1 (renders only), when real data is present.
    pub real_recall_at_1: Option<f64>,
    /// Mean training images per second.
    pub train_images_per_s: f64,
}

/// Everything the report shows (`DIR/metrics.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Results {
    /// Experiment name.
    pub experiment: String,
    /// Hash of the experiment file's resolved settings.
    pub config_hash: String,
    /// Git revision of the simgap checkout, when known.
    pub git_revision: Option<String>,
    /// What the "real" target was: the real corridor photos, or a held-out synthetic domain.
    pub target: String,
    /// Synthetic test-split classification.
    pub synthetic_test: Classification,
    /// Training curves (per epoch).
    pub training: Vec<train::EpochMetrics>,
    /// Real-data figures before fine-tuning.
    pub before: Option<RealFigures>,
    /// Training-free baseline on the same walks (SAD of downsampled pixels).
    pub sad_baseline: Option<VprFigures>,
    /// Training-free baseline on the same walks (HOG, cosine similarity).
    pub hog_baseline: Option<VprFigures>,
    /// After fine-tuning on each fraction of the reference walk: (fraction, figures).
    pub after: Vec<(f64, RealFigures)>,
    /// Domain gap in the trained model's embedding space between the synthetic test split
    /// and the target (real frames, or the held-out synthetic domain).
    pub domain_gap: Option<GapFigures>,
    /// Classification on the held-out synthetic domain (when there is no real data).
    pub held_out: Option<Classification>,
    /// The model comparison (the main model first): the seed paper's Tables 4–5 on this data.
    pub comparison: Vec<ComparisonRow>,
    /// Gate results: (name, value, minimum, passed).
    pub gates: Vec<(String, f64, f64, bool)>,
    /// Model parameter count.
    pub parameters: usize,
}

/// Evaluates `m` on both walks in one pass over their frames (references, then queries;
/// frame i of an n-frame walk is place ⌊places·i/n⌋): VPR figures of the queries against
/// the references from the pooled embeddings, and place classification of every frame or,
/// with `queries_only`, of the query walk. Also returns the embeddings of every frame.
fn real_figures(m: &dyn ImageModel, places: &PlaceSet, classes: &[String], n_places: usize, queries_only: bool) -> Result<(RealFigures, Vec<Vec<f32>>), WorkbenchError> {
    let walk = |frames: &[PathBuf]| frames.iter().enumerate().map(|(i, p)| train::data::Sample { path: p.clone(), label: PlaceSet::place_of(i, frames.len(), n_places), split: "test".into(), pose: None }).collect::<Vec<_>>();
    let mut samples = walk(&places.references);
    samples.extend(walk(&places.queries));
    let p = evaluation::predict(m, &samples)?;
    let nr = places.references.len();
    let (refs, queries) = p.embeddings.split_at(nr);
    let sim: Vec<Vec<f64>> = queries.iter().map(|a| refs.iter().map(|b| evaluation::retrieval::cosine(a, b)).collect()).collect();
    let start = if queries_only { nr } else { 0 };
    let figures = RealFigures {
        vpr: vpr::figures(&sim, &places.matches),
        classification: Classification::of(classes, &p.truth[start..], &p.predicted[start..]),
        classified: if queries_only { "query walk (held out)" } else { "every ref and query frame" }.to_string(),
    };
    Ok((figures, p.embeddings))
}

/// An ImageFolder of symbolic links to the chosen real frames (the photos stay where they
/// are): `dir/<class>/<name>`.
fn link_folder(dir: &Path, frames: &[(PathBuf, usize)], classes: &[String]) -> Result<(), WorkbenchError> {
    for (p, c) in frames {
        let class_dir = dir.join(&classes[*c]);
        std::fs::create_dir_all(&class_dir).map_err(|e| io(&class_dir, e))?;
        let target = std::fs::canonicalize(p).map_err(|e| io(p, e))?;
        let link = class_dir.join(p.file_name().unwrap_or_default());
        #[cfg(unix)]
        std::os::unix::fs::symlink(&target, &link).map_err(|e| io(&link, e))?;
        #[cfg(not(unix))]
        std::fs::copy(&target, &link).map_err(|e| io(&link, e))?;
    }
    Ok(())
}

fn git_revision() -> Option<String> {
    let out = std::process::Command::new("git").args(["rev-parse", "HEAD"]).current_dir(env!("CARGO_MANIFEST_DIR")).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// Renders the experiment's pose set with `profile`, `per_class` and `seed` into `out`.
fn render_set(exp: &Experiment, profile: Option<&str>, per_class: u64, seed: u64, out: &Path) -> Result<(), WorkbenchError> {
    let scene_text = std::fs::read_to_string(&exp.render.scene).map_err(|e| io(&exp.render.scene, e))?;
    let scene = crate::scene::load(&exp.render.scene)?;
    let cfg = config::load(&exp.render.scene)?;
    let set = config::pick(&cfg.pose_sets, |s| &s.name, Some(&exp.render.pose_set), "pose set", &exp.render.scene)?.clone();
    let set = set.with_per_class(per_class).map_err(WorkbenchError::Experiment)?;
    let profile = match profile {
        None | Some("none") => None,
        Some(name) => Some(config::pick(&cfg.profiles, |p| &p.name, Some(name), "profile", &exp.render.scene)?.clone()),
    };
    let job = Job { scene, scene_text: &scene_text, pose_set: set, profile, seed, size: exp.render.size.map(|[w, h]| (w, h)), extras: Extras::default(), format: Format::Folder, splits: [0.8, 0.1, 0.1], shard: Shard::ALL, resume: false, jobs: 1, msaa: 1, max_tar_bytes: dataset::run::DEFAULT_TAR_BYTES, adapter: None, out: out.to_path_buf() };
    dataset::render(job, |_, _| {})?;
    Ok(())
}

/// Runs the experiment into `out`; `force` reruns every stage; `log` receives progress lines.
pub fn run(exp: &Experiment, out: &Path, force: bool, mut log: impl FnMut(String)) -> Result<Results, WorkbenchError> {
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    let settings = serde_json::to_value(exp).map_err(|e| io(out, e))?;
    // Stage 1: render.
    let render_hash = hash_of(&serde_json::json!({"render": settings["render"], "scene": dataset::manifest::sha256_hex(&std::fs::read(&exp.render.scene).map_err(|e| io(&exp.render.scene, e))?)}));
    let render_dir = out.join("render");
    stage(&render_dir, &render_hash, force, &mut log, "render", |dir| render_set(exp, exp.render.profile.as_deref(), exp.render.per_class, exp.render.seed, &dir.join("data")))?;
    let data = render_dir.join("data");
    let set = train::data::ImageSet::open(&data)?;
    // Stage 2: train.
    let mut recipe = Recipe::paper(&exp.train.model, set.classes.clone(), exp.train.size, data.clone());
    recipe.epochs = exp.train.epochs;
    recipe.batch = exp.train.batch;
    recipe.lr = exp.train.lr;
    recipe.warmup_epochs = exp.train.warmup_epochs.min(exp.train.epochs);
    recipe.augment.flip = exp.train.flip;
    recipe.seed = exp.train.seed;
    let train_hash = hash_of(&serde_json::json!({"render": render_hash, "recipe": recipe}));
    let train_dir = out.join("train");
    let mut epochs = Vec::new();
    stage(&train_dir, &train_hash, force, &mut log, "train", |dir| {
        train::train(&recipe, &dir.join("run"), false, |_, _, _| {}, |m| epochs.push(format!("  epoch {}: loss {:.4}, train acc {:.3}, val acc {}", m.epoch, m.train_loss, m.train_acc, m.val_acc.map_or("-".into(), |v| format!("{v:.3}")))))?;
        Ok(())
    })?;
    epochs.into_iter().for_each(&mut log);
    let run_dir = train_dir.join("run");
    let mut m = train::build_model(&recipe, &model::device())?;
    model::weights::load(m.as_mut(), &run_dir.join("best.safetensors"), false)?;
    let synthetic_test_samples = set.split("test");
    let synthetic_pred = evaluation::predict(m.as_ref(), &synthetic_test_samples)?;
    let synthetic_test = Classification::of(&set.classes, &synthetic_pred.truth, &synthetic_pred.predicted);
    let training: Vec<train::EpochMetrics> = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap_or_default().lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let mut results = Results {
        experiment: exp.experiment.name.clone(),
        config_hash: hash_of(&settings),
        git_revision: git_revision(),
        target: String::new(),
        synthetic_test,
        training,
        before: None,
        sad_baseline: None,
        hog_baseline: None,
        after: Vec::new(),
        domain_gap: None,
        held_out: None,
        comparison: Vec::new(),
        gates: Vec::new(),
        parameters: m.params().count(),
    };
    // The real walks, read (and every image decoded) once.
    let real = exp.real.as_ref().filter(|r| PlaceSet::detect(&r.data));
    let places = real.map(|r| PlaceSet::open(&r.data, if r.skip_corrupt { OnCorrupt::Skip } else { OnCorrupt::Fail })).transpose()?;
    if let Some(r) = real {
        if set.classes.len() != r.places {
            return Err(WorkbenchError::Experiment(format!("the pose set has {} classes but [real] places = {}", set.classes.len(), r.places)));
        }
    }
    // The comparison: the main model, then each `[compare]` model on the same renders.
    let mut models: Vec<(String, Box<dyn ImageModel>, Vec<train::EpochMetrics>)> = vec![(exp.train.model.clone(), m, results.training.clone())];
    for other in &exp.compare.models {
        let r2 = Recipe { model: other.clone(), ..recipe.clone() };
        let dir = out.join(format!("train-{other}"));
        let hash = hash_of(&serde_json::json!({"render": render_hash, "recipe": r2}));
        stage(&dir, &hash, force, &mut log, &format!("train {other}"), |d| train::train(&r2, &d.join("run"), false, |_, _, _| {}, |_| {}).map(|_| ()).map_err(Into::into))?;
        let mut m2 = train::build_model(&r2, &model::device())?;
        model::weights::load(m2.as_mut(), &dir.join("run/best.safetensors"), false)?;
        let curves = std::fs::read_to_string(dir.join("run/metrics.jsonl")).unwrap_or_default().lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
        models.push((other.clone(), m2, curves));
    }
    // The main model's real figures ("before") and frame embeddings (for the domain gap).
    let mut main_real: Option<(RealFigures, Vec<Vec<f32>>)> = None;
    for (k, (name, mm, curves)) in models.iter().enumerate() {
        let synthetic = if k == 0 { results.synthetic_test.clone() } else {
            let p = evaluation::predict(mm.as_ref(), &synthetic_test_samples)?;
            Classification::of(&set.classes, &p.truth, &p.predicted)
        };
        let figures = match (&places, real) {
            (Some(places), Some(r)) => {
                if k == 0 {
                    log("evaluate on real (before)".into());
                }
                Some(real_figures(mm.as_ref(), places, &set.classes, r.places, false)?)
            }
            _ => None,
        };
        let speed = if curves.is_empty() { 0.0 } else { curves.iter().map(|e| e.images_per_s).sum::<f64>() / curves.len() as f64 };
        results.comparison.push(ComparisonRow { model: name.clone(), parameters: mm.params().count(), synthetic, real: figures.as_ref().map(|f| f.0.classification.clone()), real_recall_at_1: figures.as_ref().map(|f| f.0.vpr.recall_at[0]), train_images_per_s: speed });
        if k == 0 {
            main_real = figures;
        }
    }
    let m = models.swap_remove(0).1;
    drop(models);
    // Stages 3–5 need the real walks.
    match (real, places, main_real) {
        (Some(r), Some(places), Some((before, real_embeddings))) => {
            results.target = format!("real photographs: {}", r.data.display());
            let classes = &set.classes;
            results.before = Some(before);
            results.domain_gap = Some(gap::figures(&synthetic_pred.embeddings, &real_embeddings));
            let descriptors = |paths: &[PathBuf]| paths.iter().map(|p| vpr::sad_descriptor(p, 32, 24).map_err(WorkbenchError::Experiment)).collect::<Result<Vec<_>, _>>();
            let (dq, dr) = (descriptors(&places.queries)?, descriptors(&places.references)?);
            let sim: Vec<Vec<f64>> = dq.iter().map(|a| dr.iter().map(|b| vpr::sad_similarity(a, b)).collect()).collect();
            results.sad_baseline = Some(vpr::figures(&sim, &places.matches));
            let hog = |paths: &[PathBuf]| paths.iter().map(|p| vpr::hog_descriptor(p, 64, 48).map_err(WorkbenchError::Experiment)).collect::<Result<Vec<_>, _>>();
            let (hq, hr) = (hog(&places.queries)?, hog(&places.references)?);
            let sim: Vec<Vec<f64>> = hq.iter().map(|a| hr.iter().map(|b| evaluation::retrieval::cosine(a, b)).collect()).collect();
            results.hog_baseline = Some(vpr::figures(&sim, &places.matches));
            for &fraction in &exp.finetune.fractions {
                let step = (1.0 / fraction).round().max(1.0) as usize;
                let chosen: Vec<(PathBuf, usize)> = places.references.iter().enumerate().filter(|(i, _)| i % step == 0).map(|(i, p)| (p.clone(), PlaceSet::place_of(i, places.references.len(), r.places))).collect();
                let ft_dir = out.join(format!("finetune-{:02}", (fraction * 100.0).round() as u32));
                let ft_hash = hash_of(&serde_json::json!({"train": train_hash, "finetune": settings["finetune"], "fraction": fraction, "real": settings["real"]}));
                stage(&ft_dir, &ft_hash, force, &mut log, &format!("fine-tune on {:.0} % of ref", fraction * 100.0), |dir| {
                    link_folder(&dir.join("real"), &chosen, classes)?;
                    let mut ft = train::finetune_recipe(&run_dir, &dir.join("real"), &exp.finetune.freeze.to_string(), exp.finetune.epochs, exp.finetune.lr)?;
                    ft.warmup_epochs = 0;
                    // ImageFolder classes are those present; keep the run's full class list.
                    if ft.classes != *classes {
                        return Err(WorkbenchError::Experiment(format!("fine-tuning frames cover {} of {} places; raise the fraction", ft.classes.len(), classes.len())));
                    }
                    train::train(&ft, &dir.join("run"), false, |_, _, _| {}, |_| {})?;
                    Ok(())
                })?;
                let ft_recipe = train::read_recipe(&ft_dir.join("run"))?;
                let mut tuned = train::build_model(&ft_recipe, &model::device())?;
                model::weights::load(tuned.as_mut(), &ft_dir.join("run/last.safetensors"), false)?;
                log(format!("evaluate after fine-tuning on {:.0} %", fraction * 100.0));
                results.after.push((fraction, real_figures(tuned.as_ref(), &places, classes, r.places, true)?.0));
            }
        }
        _ => {
            let missing = exp.real.as_ref().map_or("none configured".into(), |r| r.data.display().to_string());
            match &exp.held_out {
                None => results.target = format!("no real data found ({missing}); figures are synthetic only"),
                Some(h) => {
                    results.target = format!("no real data found ({missing}); target: a held-out synthetic domain (profile `{}`, seed {}) — a synthetic-to-synthetic gap, not a real one", h.profile, h.seed);
                    let dir = out.join("held-out");
                    let hash = hash_of(&serde_json::json!({"render": settings["render"], "held_out": settings["held_out"], "scene": render_hash}));
                    stage(&dir, &hash, force, &mut log, "render held-out domain", |d| render_set(exp, Some(&h.profile), h.per_class, h.seed, &d.join("data")))?;
                    let target = train::data::ImageSet::open(&dir.join("data"))?;
                    let p = evaluation::predict(m.as_ref(), &target.samples)?;
                    results.held_out = Some(Classification::of(&set.classes, &p.truth, &p.predicted));
                    results.domain_gap = Some(gap::figures(&synthetic_pred.embeddings, &p.embeddings));
                }
            }
            log(results.target.clone());
        }
    }
    // Gates.
    let g = &exp.gates;
    let mut gate = |name: &str, value: Option<f64>, min: Option<f64>| {
        if let (Some(v), Some(m)) = (value, min) {
            results.gates.push((name.to_string(), v, m, v >= m));
        }
    };
    gate("synthetic test top-1", Some(results.synthetic_test.top1), g.synthetic_top1);
    gate("real Recall@1 before fine-tuning", results.before.as_ref().map(|b| b.vpr.recall_at[0]), g.real_recall_at_1);
    gate("real Recall@1 after fine-tuning (largest fraction)", results.after.last().map(|a| a.1.vpr.recall_at[0]), g.real_recall_at_1_after);
    report::write(out, &results)?;
    Ok(results)
}
