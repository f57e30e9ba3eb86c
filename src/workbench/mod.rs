//! The sim-to-real workbench: an experiment file names a scene and pose set, a
//! randomisation profile, a model recipe, real data and fine-tuning fractions; `run`
//! renders the training set, trains, evaluates on the synthetic test split and on the
//! real photos ("before"), fine-tunes on each real fraction with the lower layers frozen,
//! evaluates again ("after"), and writes the report. Each stage is cached by a hash of
//! its inputs (and of the stages it depends on), so a rerun redoes only what changed.

pub mod experiment;
mod compare;
mod finetune;
pub mod junctions;
mod levers;
pub mod plots;
pub mod report;
mod rows;
mod stage;
mod target;
pub mod twin;
mod walk_clips;

use crate::dataset::real::{LabelledSet, PlaceSet};
use crate::dataset::{self, config, Extras, Format, Job, Shard};
use crate::eval::gap::{self, GapFigures};
use crate::eval::vpr::{self, VprFigures};
use crate::eval::{self as evaluation, Classification};
use crate::model::{self, ImageModel};
use crate::train::data::{ImageSet, Sample};
use crate::train::{self, Recipe};
use experiment::{Experiment, Factor, TrainSettings};
pub use levers::LeverRow;
pub use rows::ModelRow;
use rows::{row_of, EvalSet};
use target::Target;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What can go wrong in the workbench.
#[derive(Debug, thiserror::Error)]
pub enum WorkbenchError {
    /// The experiment file is wrong.
    #[error("{0}")]
    Experiment(String),
    /// Rendering the training set failed.
    #[error(transparent)]
    Dataset(#[from] dataset::DatasetError),
    /// Training or evaluating failed.
    #[error(transparent)]
    Model(#[from] model::ModelError),
    /// A scene or config problem.
    #[error(transparent)]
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

/// The workbench's stages in pipeline order; `--from STAGE` reruns that stage and every
/// later one even when cached.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Stage {
    /// Rendering the training set.
    Render,
    /// Training the main model.
    Train,
    /// Training the `[compare]` models and the `spread_seeds` reruns.
    Compare,
    /// Rendering and training the `[ablation]` variants.
    Ablation,
    /// Rendering and training the `[[levers]]`.
    Levers,
    /// Rendering the held-out synthetic domain (no real data).
    HeldOut,
    /// Fine-tuning on the real reference walk.
    Finetune,
    /// The clip check on the real walks (`[clips]`).
    Clips,
    /// Twin fidelity on the real walks (`[twin]`).
    Twin,
}

impl Stage {
    /// Every stage, in order.
    pub const ALL: [Stage; 9] = [Stage::Render, Stage::Train, Stage::Compare, Stage::Ablation, Stage::Levers, Stage::HeldOut, Stage::Finetune, Stage::Clips, Stage::Twin];

    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Render => "render",
            Stage::Train => "train",
            Stage::Compare => "compare",
            Stage::Ablation => "ablation",
            Stage::Levers => "levers",
            Stage::HeldOut => "held-out",
            Stage::Finetune => "finetune",
            Stage::Clips => "clips",
            Stage::Twin => "twin",
        }
    }
}

impl std::str::FromStr for Stage {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Stage::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| format!("unknown stage `{s}` (stages: {})", Stage::ALL.map(Stage::name).join(", ")))
    }
}

use stage::{hash_of, Stages};

/// Figures of one evaluation of the model on the real photos.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RealFigures {
    /// Place retrieval on the query walk against the reference walk with the pooled
    /// embeddings (walks only).
    pub vpr: Option<VprFigures>,
    /// The same with the grid descriptors of the last feature map (walks only).
    #[serde(default)]
    pub vpr_grid: Option<VprFigures>,
    /// The grid descriptors centred per walk ([`vpr::centred`]; walks only).
    #[serde(default)]
    pub vpr_grid_centred: Option<VprFigures>,
    /// Sequence matching ([`crate::eval::sequence`], its own protocol) of the pooled
    /// embeddings and of the grid descriptors (walks only).
    #[serde(default)]
    pub vpr_sequence: Option<[VprFigures; 2]>,
    /// The query walk localised against the twin: each frame placed by its nearest render
    /// of the map (the test renders, else the synthetic test split) by grid descriptor
    /// (walks only).
    #[serde(default)]
    pub localisation: Option<crate::eval::localise::Localisation>,
    /// The query walk classified by the class means of the model's grid descriptors of the
    /// map's renders, each domain centred ([`crate::eval::prototypes`]; walks only).
    #[serde(default)]
    pub prototypes: Option<crate::eval::prototypes::PrototypeFigures>,
    /// The same by the class means of the walk map: the twin rendered at the walk's nominal
    /// poses, one render per query frame (`Workbench::walk_map`; walks with `[twin]` only).
    #[serde(default)]
    pub walk_prototypes: Option<crate::eval::prototypes::PrototypeFigures>,
    /// Place classification of the evaluated frames (classes by frame index ranges).
    pub classification: Classification,
    /// Which frames were classified.
    pub classified: String,
    /// Place classification of the query walk alone (walks only): the walk nothing of the
    /// twin or the training was built from, which a twin textured from the reference walk
    /// needs to be judged by.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub query_classification: Option<Classification>,
}

/// One image of the report's grid of synthetic and target samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleView {
    /// `synthetic`, `real` or `held-out synthetic`.
    pub domain: String,
    /// The image, where it lies (real photos are never copied).
    pub path: PathBuf,
    /// True class.
    pub truth: String,
    /// The main model's prediction (before fine-tuning).
    pub predicted: String,
}

/// One embedding in the report's scatter plot: its first two principal components.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScatterPoint {
    /// `synthetic`, `real` or `held-out synthetic`.
    pub domain: String,
    /// Coordinates along the first two principal axes of both domains together.
    pub pc: [f64; 2],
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
    /// Seeds of the training set, the main model and the held-out domain.
    #[serde(default)]
    pub seeds: Vec<(String, u64)>,
    /// What the "real" target was: the real corridor photos, or a held-out synthetic domain.
    pub target: String,
    /// Synthetic test-split classification.
    pub synthetic_test: Classification,
    /// Real-data figures before fine-tuning.
    pub before: Option<RealFigures>,
    /// The control: the main network with its random initial weights (no training), on
    /// the same walks: what training on renders adds.
    #[serde(default)]
    pub untrained: Option<RealFigures>,
    /// Training-free baseline on the same walks (SAD of downsampled pixels).
    pub sad_baseline: Option<VprFigures>,
    /// Training-free baseline on the same walks (HOG, cosine similarity).
    pub hog_baseline: Option<VprFigures>,
    /// The SAD and HOG baselines with their descriptors centred per walk.
    #[serde(default)]
    pub centred_baselines: Option<[VprFigures; 2]>,
    /// The SAD and HOG baselines with sequence matching ([`crate::eval::sequence`]).
    #[serde(default)]
    pub sequence_baselines: Option<[VprFigures; 2]>,
    /// After fine-tuning on each fraction of the reference walk: (fraction, figures).
    pub after: Vec<(f64, RealFigures)>,
    /// The same for each spread seed's model (`[finetune] every_seed`): (seed, figures).
    #[serde(default)]
    pub after_seeds: Vec<(u64, Vec<(f64, RealFigures)>)>,
    /// Domain gap in the trained model's embedding space between the synthetic test split
    /// and the target (real frames, or the held-out synthetic domain).
    pub domain_gap: Option<GapFigures>,
    /// Classification on the held-out synthetic domain (when there is no real data).
    pub held_out: Option<Classification>,
    /// The main model's classification of the `[test_renders]` (a new render seed).
    #[serde(default)]
    pub test_renders: Option<Classification>,
    /// Pose retrieval of posed real photos (a CSV with poses) among the training renders:
    /// each photo takes the pose of its nearest render in the main model's embedding space;
    /// a retrieval is correct when the render shows the photo's class.
    #[serde(default)]
    pub pose_retrieval: Option<crate::eval::Retrieval>,
    /// The model comparison, the main model first (its curves are the training curves):
    /// the seed paper's Tables 4–5 on this data.
    pub comparison: Vec<ModelRow>,
    /// The main model retrained with each randomisation factor off in turn.
    #[serde(default)]
    pub ablation: Vec<ModelRow>,
    /// The main recipe retrained with the `[train] spread_seeds`: the run-to-run spread
    /// that any difference in the other tables should be read against.
    #[serde(default)]
    pub spread: Vec<ModelRow>,
    /// The `[[levers]]`: each recipe variant over the main recipe's seeds.
    #[serde(default)]
    pub levers: Vec<LeverRow>,
    /// One synthetic test image and one target image per class, with predictions.
    #[serde(default)]
    pub samples: Vec<SampleView>,
    /// The main model's embeddings of the synthetic test split and the target, projected
    /// on their first two principal components.
    #[serde(default)]
    pub scatter: Vec<ScatterPoint>,
    /// Gate results: (name, value, minimum, passed).
    pub gates: Vec<(String, f64, f64, bool)>,
    /// Model parameter count.
    pub parameters: usize,
    /// What the main model was initialised from (`[train] init`); None: random weights.
    #[serde(default)]
    pub init: Option<String>,
    /// The clip check on the real walks (`[clips]`).
    #[serde(default)]
    pub clips: Option<walk_clips::ClipFigures>,
    /// Twin fidelity on the real walks (`[twin]`): the reference walk's scores, the query
    /// walk's, and, when `[twin] fit` names parts, the query walk's with the twin fitted on
    /// the reference walk (`OUT/twin/fit/`).
    #[serde(default)]
    pub twin: Vec<crate::twin::TwinScore>,
    /// The frozen network's blocks as the descriptor's layer (`[twin] blocks`).
    #[serde(default)]
    pub descriptor_blocks: Vec<twin::BlockRow>,
}

impl Results {
    /// The main model's training curves.
    pub fn training(&self) -> &[train::EpochMetrics] {
        self.comparison.first().map_or(&[], |r| &r.training)
    }
}

fn git_revision() -> Option<String> {
    let out = std::process::Command::new("git").args(["rev-parse", "HEAD"]).current_dir(env!("CARGO_MANIFEST_DIR")).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// Which variant of the experiment's pose set to render (hashed into the stage's key).
#[derive(Debug, Clone, Serialize)]
struct RenderSpec<'a> {
    /// Randomisation profile (`None` or `none`: no randomisation).
    profile: Option<&'a str>,
    /// Frames per class.
    per_class: u64,
    /// Dataset seed.
    seed: u64,
    /// The factor switched off (ablation).
    without: Option<Factor>,
    /// The camera rendered through instead of the pose set's (`[render] camera`, or the
    /// fisheye ablation's pinhole).
    camera: Option<&'a str>,
    /// Image size `[w, h]` (None: the camera's).
    size: Option<[u32; 2]>,
    /// Another pose set of the scene, rendered as it is (None: `[render] pose_set` with
    /// `per_class`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pose_set: Option<&'a str>,
    /// Another scene file of the place (a lever's fitted twin; None: `[render] scene`).
    #[serde(skip_serializing_if = "Option::is_none")]
    scene: Option<&'a Path>,
}

impl<'a> RenderSpec<'a> {
    /// The `[render]` settings as they are.
    fn of(render: &'a experiment::Render) -> Self {
        RenderSpec { profile: render.profile.as_deref(), per_class: render.per_class, seed: render.seed, without: None, camera: render.camera.as_deref(), size: render.size, pose_set: None, scene: None }
    }
}

/// What real data a model trained on photo-textured renders saw beside `other` (its
/// adaptation's, `none` for none): the reference walk's pixels, without their places.
fn with_photo_textures(other: Option<&str>) -> String {
    let photo = "the reference walk's pixels as photo textures (not its places)";
    match other {
        None | Some("none") => photo.to_string(),
        Some(o) => format!("{o}; {photo}"),
    }
}

/// The training recipe of `[train]` settings on the renders in `data`.
fn recipe_of(t: &TrainSettings, classes: &[String], data: PathBuf) -> Result<Recipe, WorkbenchError> {
    let mut recipe = Recipe::paper(&t.model, classes.to_vec(), t.size, data);
    recipe.epochs = t.epochs;
    recipe.batch = t.batch;
    recipe.lr = t.lr;
    recipe.warmup_epochs = t.warmup_epochs.min(t.epochs);
    recipe.augment.flip = t.flip;
    if let Some(c) = t.crop {
        recipe.augment.crop_scale = train::data::Augment::crop_of(c).map_err(|e| WorkbenchError::Experiment(format!("[train] {e}")))?;
    }
    recipe.seed = t.seed;
    recipe.metric = t.metric;
    recipe.init = t.init.clone();
    recipe.adapt = t.adapt.clone();
    recipe.align = t.align.clone();
    if let Some(k) = t.freeze {
        let (m, _) = train::build_model(&Recipe { init: None, ..recipe.clone() }, &model::device())?;
        recipe.frozen = m.freeze_prefixes(k);
    }
    Ok(recipe)
}

/// A model trained (or found cached) by the workbench.
struct Trained {
    /// The network with its best weights loaded.
    model: Box<dyn ImageModel>,
    /// Its training curves.
    curves: Vec<train::EpochMetrics>,
    /// Hash of its stage's inputs (fine-tuning stages depend on it).
    hash: String,
    /// Its run folder.
    run_dir: PathBuf,
    /// What real data its training saw beside the renders (`none`, or its adaptation).
    real_data: String,
}

/// The running experiment: where it writes, what it forces, where progress goes.
struct Workbench<'a> {
    exp: &'a Experiment,
    out: &'a Path,
    from: Option<Stage>,
    /// The stage cache (and the progress log).
    stages: Stages<'a>,
    /// SHA-256 of the scene file.
    scene_hash: String,
    /// The experiment's resolved settings.
    settings: serde_json::Value,
    /// The stage hash or SHA-256 of each checkpoint a recipe may start from: `[train]
    /// init`, the distilled students.
    init_hashes: std::collections::BTreeMap<PathBuf, String>,
}

impl Workbench<'_> {
    /// Runs `work` into `out/<dir>` unless cached ([`Stages::run`]); `--from` forces
    /// stages of `kind` and later.
    fn stage(&mut self, dir: &str, label: &str, kind: Stage, hash: &str, work: impl FnOnce(&Path, &mut dyn FnMut(String)) -> Result<(), WorkbenchError>) -> Result<bool, WorkbenchError> {
        let force = self.from.is_some_and(|f| f <= kind);
        self.stages.run(dir, label, force, hash, work)
    }

    /// The stage hash of a render: the `[render]` settings, the scene file and the variant
    /// (with another scene file's contents when it names one).
    fn render_hash(&self, spec: &RenderSpec) -> Result<String, WorkbenchError> {
        let mut key = serde_json::json!({"render": self.settings["render"], "scene": self.scene_hash, "spec": spec});
        if let Some(path) = spec.scene {
            key["other_scene"] = serde_json::Value::String(dataset::manifest::sha256_hex(&std::fs::read(path).map_err(|e| io(path, e))?));
        }
        Ok(hash_of(&key))
    }

    /// Renders a variant of the pose set into `out/<dir>/data`; returns the set and its hash.
    fn render(&mut self, dir: &str, label: &str, kind: Stage, spec: &RenderSpec) -> Result<(ImageSet, String), WorkbenchError> {
        let hash = self.render_hash(spec)?;
        let exp = self.exp;
        self.stage(dir, label, kind, &hash, |d, _| render_set(exp, spec, &d.join("data")))?;
        Ok((ImageSet::open(&self.out.join(dir).join("data"))?, hash))
    }

    /// Trains `recipe` into `out/<dir>/run` (epochs logged as they finish) and loads its
    /// best weights.
    fn train(&mut self, dir: &str, label: &str, kind: Stage, recipe: &Recipe, render_hash: &str, weights: experiment::Weights) -> Result<Trained, WorkbenchError> {
        // The weights a recipe starts from count by content, not only by path (a recipe
        // starts from `[train] init` or from random weights).
        let init = recipe.init.as_ref().and_then(|p| self.init_hashes.get(p));
        let hash = hash_of(&serde_json::json!({"render": render_hash, "recipe": recipe, "init": init}));
        self.stage(dir, label, kind, &hash, |d, log| {
            let progress = |m: &train::EpochMetrics| log(format!("  {label}: epoch {}: loss {:.4}, train acc {:.3}, val acc {}", m.epoch, m.train_loss, m.train_acc, m.val_acc.map_or("-".into(), |v| format!("{v:.3}"))));
            train::train(recipe, &d.join("run"), false, |_, _, _| {}, progress)?;
            Ok(())
        })?;
        let run_dir = self.out.join(dir).join("run");
        let (_, model) = train::load_run(&run_dir, weights.name(), &model::device())?;
        let curves = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap_or_default().lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
        let real_data = recipe.real_data_seen();
        Ok(Trained { model, curves, hash, run_dir, real_data })
    }

    /// The target: the real photos when `[real]` names a folder or CSV that exists (walks
    /// or a labelled set), else the held-out synthetic domain when `[held_out]` is set.
    fn target(&mut self, classes: &[String]) -> Result<(Target, String), WorkbenchError> {
        let exp = self.exp;
        if let Some(r) = exp.real.as_ref().filter(|r| PlaceSet::detect(&r.data)) {
            let walks = PlaceSet::open(&r.data, r.on_corrupt())?;
            let places = r.places.unwrap_or(classes.len());
            if places != classes.len() {
                return Err(WorkbenchError::Experiment(format!("the pose set has {} classes but [real] places = {places}", classes.len())));
            }
            return Ok((Target::Walks { walks, places }, format!("real photographs (place-recognition walks): {}", r.data.display())));
        }
        if let Some(r) = exp.real.as_ref().filter(|r| r.data.exists()) {
            if !LabelledSet::detect(&r.data) {
                return Err(WorkbenchError::Experiment(format!("{}: neither a place-recognition folder (ref/, query/, ground_truth.csv), an ImageFolder tree nor a CSV file", r.data.display())));
            }
            let set = LabelledSet::open(&r.data, r.on_corrupt())?;
            let unknown: Vec<&String> = set.classes.iter().filter(|c| !classes.contains(c)).collect();
            if !unknown.is_empty() {
                return Err(WorkbenchError::Experiment(format!("{}: classes {unknown:?} are not classes of pose set `{}`", r.data.display(), exp.render.pose_set)));
            }
            let samples = set.images.iter().map(|i| Sample { path: i.path.clone(), label: classes.iter().position(|c| *c == set.classes[i.class]).expect("checked"), split: "real".into(), pose: i.pose.map(|p| (p.position.to_array(), p.rotation.to_array())) }).collect();
            return Ok((Target::Labelled(samples), format!("real photographs (labelled): {}", r.data.display())));
        }
        let missing = exp.real.as_ref().map_or("none configured".into(), |r| r.data.display().to_string());
        let Some(h) = &exp.held_out else {
            return Ok((Target::Absent, format!("no real data found ({missing}); figures are synthetic only")));
        };
        let spec = RenderSpec { profile: Some(&h.profile), per_class: h.per_class, seed: h.seed, without: None, camera: exp.render.camera.as_deref(), size: exp.render.size, pose_set: None, scene: None };
        let (set, _) = self.render("held-out", "render held-out domain", Stage::HeldOut, &spec)?;
        Ok((Target::Renders(set), format!("no real data found ({missing}); target: a held-out synthetic domain (profile `{}`, seed {}) — a synthetic-to-synthetic gap, not a real one", h.profile, h.seed)))
    }
}

/// Renders the experiment's pose set as `spec` says into `out`.
fn render_set(exp: &Experiment, spec: &RenderSpec, out: &Path) -> Result<(), WorkbenchError> {
    let scene_file = spec.scene.unwrap_or(&exp.render.scene);
    let scene_text = std::fs::read_to_string(scene_file).map_err(|e| io(scene_file, e))?;
    let scene = crate::scene::load(scene_file)?;
    let cfg = config::load(scene_file)?;
    let set = config::pick(&cfg.pose_sets, |s| &s.name, Some(spec.pose_set.unwrap_or(&exp.render.pose_set)), "pose set", scene_file)?.clone();
    let mut set = if spec.pose_set.is_some() { set } else { set.with_per_class(spec.per_class).map_err(WorkbenchError::Experiment)? };
    let mut profile = match spec.profile {
        None | Some("none") => None,
        Some(name) => Some(config::pick(&cfg.profiles, |p| &p.name, Some(name), "profile", scene_file)?.clone()),
    };
    if let Some(camera) = spec.camera {
        set.camera = Some(camera.to_string());
    }
    if let (Some(p), Some(factor)) = (&mut profile, spec.without) {
        match factor {
            Factor::Lighting => p.lighting = None,
            Factor::Materials => p.materials = None,
            Factor::Distractors => p.distractors = None,
            Factor::Sensor => p.sensor = None,
            Factor::Weather => p.weather = None,
            Factor::CameraJitter => p.camera = None,
            Factor::Fisheye => {}
        }
    }
    let job = Job { scene, scene_text: &scene_text, pose_set: set, profile, seed: spec.seed, size: spec.size.map(|[w, h]| (w, h)), extras: Extras::default(), format: Format::Folder, splits: [0.8, 0.1, 0.1], shard: Shard::ALL, resume: false, jobs: 1, msaa: 1, max_tar_bytes: dataset::run::DEFAULT_TAR_BYTES, adapter: None, out: out.to_path_buf() };
    dataset::render(job, |_, _| {})?;
    Ok(())
}

/// One training-free descriptor of both walks: its name, the query and reference
/// descriptors, and its similarity.
struct WalkDescriptor {
    name: &'static str,
    queries: Vec<Vec<f32>>,
    references: Vec<Vec<f32>>,
    similarity: fn(&[f32], &[f32]) -> f64,
}

/// The training-free descriptors of the walks, SAD (grey 32×24) then HOG (64×48, cosine),
/// computed once for the baseline rows and the clip check.
fn walk_descriptors(walks: &PlaceSet) -> Result<[WalkDescriptor; 2], WorkbenchError> {
    let of = |name, describe: &dyn Fn(&Path) -> Result<Vec<f32>, String>, similarity| -> Result<WalkDescriptor, WorkbenchError> {
        let all = |paths: &[PathBuf]| paths.iter().map(|p| describe(p).map_err(WorkbenchError::Experiment)).collect::<Result<Vec<_>, _>>();
        Ok(WalkDescriptor { name, queries: all(&walks.queries)?, references: all(&walks.references)?, similarity })
    };
    Ok([of("SAD", &|p| vpr::sad_descriptor(p, 32, 24), vpr::sad_similarity)?, of("HOG", &|p| vpr::hog_descriptor(p, 64, 48), evaluation::retrieval::cosine)?])
}

/// The training-free baselines on the walks, SAD then HOG, each as it is, centred per
/// walk, and with sequence matching.
fn baselines(walks: &PlaceSet, descriptors: &[WalkDescriptor; 2]) -> [[VprFigures; 3]; 2] {
    descriptors.each_ref().map(|d| {
        let (q, r, similarity) = (&d.queries, &d.references, d.similarity);
        [vpr::match_walks(q, r, similarity, &walks.matches), vpr::match_walks_centred(q, r, similarity, &walks.matches), vpr::match_walks_sequence(q, r, similarity, &walks.matches)]
    })
}

/// Runs the experiment into `out`; `from` reruns that stage and every later one even when
/// cached; `log` receives progress lines.
pub fn run(exp: &Experiment, out: &Path, from: Option<Stage>, mut log: impl FnMut(String)) -> Result<Results, WorkbenchError> {
    let mut init_hashes = std::collections::BTreeMap::new();
    if let Some(p) = &exp.train.init {
        init_hashes.insert(p.clone(), dataset::manifest::sha256_hex(&std::fs::read(p).map_err(|e| WorkbenchError::Experiment(format!("train.init: {}: {e} (download the checkpoint first; see the experiment file)", p.display())))?));
    }
    let out = &stage::out_folder(out)?;
    let settings = serde_json::to_value(exp).map_err(|e| io(out, e))?;
    let scene_hash = dataset::manifest::sha256_hex(&std::fs::read(&exp.render.scene).map_err(|e| io(&exp.render.scene, e))?);
    let mut wb = Workbench { exp, out, from, stages: Stages::new(out, &mut log), scene_hash, settings: settings.clone(), init_hashes };
    // Render and train the main model.
    let main_fitted = wb.fitted(&exp.render)?;
    let main_spec = RenderSpec { scene: main_fitted.as_deref(), ..RenderSpec::of(&exp.render) };
    let (set, render_hash) = wb.render("render", "render", Stage::Render, &main_spec)?;
    let classes = set.classes.clone();
    let recipe = recipe_of(&exp.train, &classes, out.join("render/data"))?;
    let main = wb.train("train", "train", Stage::Train, &recipe, &render_hash, exp.train.weights)?;
    let synthetic_samples = set.split("test");
    let test_renders = match &exp.test_renders {
        Some(t) => {
            let spec = RenderSpec { per_class: t.per_class, seed: t.seed, ..main_spec.clone() };
            wb.render("render-test", "render test renders", Stage::Render, &spec)?.0.samples
        }
        None => Vec::new(),
    };
    // The target, read (and every image decoded) once.
    let (target, mut description) = wb.target(&classes)?;
    if main_fitted.is_none() && !exp.render.fit.is_empty() {
        description += "; `[render] fit` skipped without the reference walk: trained on the scene as written";
    }
    (wb.stages.log)(format!("target: {description}"));
    let walk_map = match &target {
        Target::Walks { walks, places } => wb.walk_map(main_fitted.as_deref().unwrap_or(&exp.render.scene), &render_hash, walks.queries.len(), *places)?,
        _ => Vec::new(),
    };
    let on = EvalSet { synthetic: &synthetic_samples, test_renders: &test_renders, walk_map: &walk_map, classes: &classes, target: &target };
    let (mut main_row, synthetic_pred, main_measured, main_test_renders) = row_of(&exp.train.model, None, &main, &on)?;
    if main_fitted.is_some() && exp.render.fit.contains(&crate::twin::run::Part::Texture) {
        main_row.real_data = Some(with_photo_textures(main_row.real_data.as_deref()));
    }
    let mut results = Results {
        experiment: exp.experiment.name.clone(),
        config_hash: hash_of(&settings),
        git_revision: git_revision(),
        seeds: vec![("training set".into(), exp.render.seed), ("model".into(), exp.train.seed)].into_iter().chain(exp.held_out.as_ref().map(|h| ("held-out domain".to_string(), h.seed))).chain(exp.test_renders.as_ref().map(|t| ("test renders".to_string(), t.seed))).collect(),
        target: description,
        synthetic_test: main_row.synthetic.clone(),
        before: main_measured.walks.clone(),
        untrained: None,
        sad_baseline: None,
        hog_baseline: None,
        centred_baselines: None,
        sequence_baselines: None,
        after: Vec::new(),
        after_seeds: Vec::new(),
        domain_gap: main_row.domain_gap.clone(),
        pose_retrieval: None,
        held_out: main_measured.held_out.clone(),
        test_renders: main_test_renders,
        comparison: vec![main_row],
        ablation: Vec::new(),
        spread: Vec::new(),
        levers: Vec::new(),
        samples: target::grid(&synthetic_samples, &synthetic_pred.truth, &synthetic_pred.predicted, &classes, "synthetic").into_iter().chain(main_measured.grid(&classes, target.domain())).collect(),
        scatter: Vec::new(),
        gates: Vec::new(),
        parameters: main.model.params().count(),
        init: train::InitRecord::read(&main.run_dir)?.map(|i| i.summary),
        clips: None,
        twin: Vec::new(),
        descriptor_blocks: Vec::new(),
    };
    if !main_measured.predictions.embeddings.is_empty() {
        let target_embeddings = &main_measured.predictions.embeddings;
        let both: Vec<Vec<f32>> = synthetic_pred.embeddings.iter().chain(target_embeddings).cloned().collect();
        let n = synthetic_pred.embeddings.len();
        results.scatter = gap::principal_2d(&both).into_iter().enumerate().map(|(i, pc)| ScatterPoint { domain: if i < n { "synthetic" } else { target.domain() }.to_string(), pc }).collect();
    }
    // The comparison: each `[compare]` model on the same renders.
    results.comparison.extend(wb.compare(&recipe, &set, &render_hash, &target, &on)?);
    // The spread: the main recipe with other seeds (initialisation, order, augmentation).
    // Kept for fine-tuning when `[finetune] every_seed`.
    let mut spread_models = Vec::new();
    for &seed in &exp.train.spread_seeds {
        let r = Recipe { seed, ..recipe.clone() };
        let trained = wb.train(&format!("train-seed-{seed}"), &format!("train seed {seed}"), Stage::Compare, &r, &render_hash, exp.train.weights)?;
        let mut row = row_of(&exp.train.model, None, &trained, &on)?.0;
        row.seed = Some(seed);
        results.spread.push(row);
        if exp.finetune.every_seed {
            spread_models.push((seed, trained));
        }
    }
    // The ablation: the main recipe on renders with one factor off.
    for &factor in &exp.ablation.factors {
        let camera = if factor == Factor::Fisheye { exp.ablation.lens_camera.as_deref() } else { main_spec.camera };
        let spec = RenderSpec { without: Some(factor), camera, ..main_spec.clone() };
        let name = factor.name();
        let (_, hash) = wb.render(&format!("render-no-{name}"), &format!("render without {name}"), Stage::Ablation, &spec)?;
        let r = Recipe { data: out.join(format!("render-no-{name}/data")), ..recipe.clone() };
        let trained = wb.train(&format!("train-no-{name}"), &format!("train without {name}"), Stage::Ablation, &r, &hash, exp.train.weights)?;
        results.ablation.push(row_of(&exp.train.model, Some(factor), &trained, &on)?.0);
    }
    results.levers = wb.levers(&recipe, &render_hash, &on)?;
    // The real walks: the untrained control and training-free baselines (their
    // descriptors kept for the clip check).
    let mut walk_baselines = None;
    if let Target::Walks { walks, .. } = &target {
        let (untrained, _) = train::build_model(&recipe, &model::device())?;
        // The control with each fine-tuning fraction's labelled reference frames as class
        // means: what a little real data gives without any render or training.
        let labelled: Vec<Vec<usize>> = exp.finetune.fractions.iter().map(|&f| finetune::labelled_references(walks.references.len(), f)).collect();
        results.untrained = target.measure(untrained.as_ref(), &classes, false, &labelled, on.map(), on.walk_map)?.walks;
        let descriptors = walk_descriptors(walks)?;
        let [[sad, sad_centred, sad_sequence], [hog, hog_centred, hog_sequence]] = baselines(walks, &descriptors);
        results.sad_baseline = Some(sad);
        results.hog_baseline = Some(hog);
        results.centred_baselines = Some([sad_centred, hog_centred]);
        results.sequence_baselines = Some([sad_sequence, hog_sequence]);
        walk_baselines = Some(descriptors);
    }
    // Posed real photos: the pose of the nearest training render.
    if let Target::Labelled(samples) = &target {
        let posed: Vec<usize> = (0..samples.len()).filter(|&i| samples[i].pose.is_some()).collect();
        if !posed.is_empty() {
            let renders: Vec<Sample> = set.split("train").into_iter().filter(|s| s.pose.is_some()).collect();
            let refs = evaluation::predict(main.model.as_ref(), &renders)?;
            let queries: Vec<Vec<f32>> = posed.iter().map(|&i| main_measured.predictions.embeddings[i].clone()).collect();
            let (qp, rp): (Vec<_>, Vec<_>) = (posed.iter().filter_map(|&i| samples[i].pose).collect(), renders.iter().filter_map(|s| s.pose).collect());
            results.pose_retrieval = Some(crate::eval::Retrieval::of(&queries, &refs.embeddings, |q, r| samples[posed[q]].label == renders[r].label, Some((&qp, &rp))));
        }
    }
    results.after = wb.finetune(&main, None, &target, &classes, on.map(), on.walk_map)?;
    if let (Some(c), Target::Walks { walks, .. }, Some(descriptors)) = (&exp.clips, &target, &walk_baselines) {
        results.clips = Some(wb.walk_clips(c, &main, walks, descriptors)?);
    }
    for (seed, trained) in &spread_models {
        let after = wb.finetune(trained, Some(*seed), &target, &classes, on.map(), on.walk_map)?;
        results.after_seeds.push((*seed, after));
    }
    if let (Some(t), Target::Walks { walks, .. }) = (&exp.twin, &target) {
        (results.twin, results.descriptor_blocks) = twin::measure(exp, t, walks, classes.len(), out, &mut log)?;
    }
    // Gates.
    let g = &exp.gates;
    let mut gate = |name: &str, value: Option<f64>, min: Option<f64>| {
        if let (Some(v), Some(m)) = (value, min) {
            results.gates.push((name.to_string(), v, m, v >= m));
        }
    };
    gate("synthetic test top-1", Some(results.synthetic_test.top1), g.synthetic_top1);
    gate("real Recall@1 before fine-tuning", results.before.as_ref().and_then(|b| b.vpr.as_ref()).map(|v| v.recall_at[0]), g.real_recall_at_1);
    gate("real Recall@1 after fine-tuning (largest fraction)", results.after.last().and_then(|a| a.1.vpr.as_ref()).map(|v| v.recall_at[0]), g.real_recall_at_1_after);
    gate("real classification top-1 before fine-tuning", results.before.as_ref().map(|b| b.classification.top1), g.real_top1);
    gate("test renders top-1", results.test_renders.as_ref().map(|t| t.top1), g.test_renders_top1);
    gate("real query walk by the renders' class means, top-1 before fine-tuning", results.before.as_ref().and_then(|b| b.prototypes.as_ref()).map(|p| p.by_reference.top1), g.real_class_means_top1);
    gate("real query walk by the renders' class means self-labelled on ref, top-1 before fine-tuning", results.before.as_ref().and_then(|b| b.prototypes.as_ref()).and_then(|p| p.self_labelled.as_ref()).map(|c| c.top1), g.real_class_means_self_labelled_top1);
    gate("real query walk by the renders' class means along the walk, top-1 before fine-tuning", results.before.as_ref().and_then(|b| b.prototypes.as_ref()).and_then(|p| p.along_walk.as_ref()).map(|a| a.strict.top1), g.real_class_means_along_walk_top1);
    gate("real walk clip pairs: clip model ROC AUC", results.clips.as_ref().and_then(|c| c.rows.first()).map(|r| r.auc), g.clips_auc);
    let lite0 = |k: usize| results.twin.get(k).and_then(|s| s.descriptors.iter().find(|(d, _)| d.starts_with("lite0"))).map(|(_, f)| f.place_top1);
    gate("twin fidelity: query frames' place top-1 among the renders (pretrained grid)", lite0(1), g.twin_query_top1);
    gate("twin fidelity through the fitted twin: query frames' place top-1 (pretrained grid)", lite0(2), g.twin_query_fitted_top1);
    for (name, min) in &g.levers {
        let values: Vec<f64> = results.levers.iter().filter(|l| &l.name == name).flat_map(|l| l.runs.iter().filter_map(|r| r.target_grid_recall_at_1)).collect();
        let mean = (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64);
        gate(&format!("lever `{name}`: real Recall@1 grid, mean over seeds"), mean, Some(*min));
    }
    report::write(out, &results)?;
    Ok(results)
}
