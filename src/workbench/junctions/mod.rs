//! The junction experiment (`[experiment] kind = "junctions"`), the IROS 2018 seed end to
//! end: a set of distinct junctions rendered drive by drive (every route, a few
//! traversals, per-clip lighting and weather) under each lighting setting; a frame encoder
//! trained on the train junctions' frames as a junction classifier (optionally with a
//! contrastive term on the frames' poses beside it), frozen, its per-frame features cached;
//! Siamese clip models (the seed's BiLSTM, and the mLSTM over time) trained with the
//! contrastive loss on the pairs of each scenario; the Siamese-CNN baseline on
//! frame pairs; verification (Table II) and clip retrieval on the test junctions; the
//! report. Every stage is cached like the corridor experiment's (`workbench/stage.rs`).

mod clips;
mod end_to_end;
pub mod experiment;
pub mod report;
pub mod set;

use super::stage::{hash_of, link_folder, Stages};
use super::{git_revision, io, WorkbenchError};
use crate::dataset::pairs::{self, Pair, Relation};
use crate::dataset::real::OnCorrupt;
use crate::dataset::real_clips::ClipFolder;
use crate::dataset::poses::PoseSet;
use crate::dataset::{self, config, Extras, Format, Job, Shard};
use crate::eval::pairs::{best_threshold, euclidean, frame_vote_distance, retrieval_recall, sweep, PairCounts};
use crate::model::bilstm::BiLstm;
use crate::model::temporal::{ClipEncoder, FrameHead, MlstmClip};
use crate::model::{self, ModelError};
use crate::train::clips::{self as clip_training, Plan, SiameseConfig};
use crate::train::{self, Recipe};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use clips::{ClipData, Scenario};
use experiment::{JunctionsExperiment, LightingSetting};
pub use report::{JunctionResults, LightingResults, PairMetrics, PairRow, RealClipResults};
use set::Junction;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The junction experiment's stages in order; `--from STAGE` reruns that stage and every
/// later one even when cached.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum JunctionStage {
    /// Rendering each junction's drives.
    Render,
    /// Training the frame encoder.
    Encoder,
    /// Caching the per-frame features.
    Features,
    /// Training the clip models.
    Temporal,
    /// Training the Siamese-CNN baseline.
    Baseline,
}

impl JunctionStage {
    /// Every stage, in order.
    pub const ALL: [JunctionStage; 5] = [JunctionStage::Render, JunctionStage::Encoder, JunctionStage::Features, JunctionStage::Temporal, JunctionStage::Baseline];

    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            JunctionStage::Render => "render",
            JunctionStage::Encoder => "encoder",
            JunctionStage::Features => "features",
            JunctionStage::Temporal => "temporal",
            JunctionStage::Baseline => "baseline",
        }
    }
}

impl std::str::FromStr for JunctionStage {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        JunctionStage::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| format!("unknown stage `{s}` of a junction experiment (stages: {})", JunctionStage::ALL.map(JunctionStage::name).join(", ")))
    }
}

/// Seconds a stage took and how much it did, kept in its folder (`timing.json`) so the
/// report's throughput figures survive a cached rerun.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
struct Timing {
    seconds: f64,
    /// Clips rendered, or pairs trained (pairs × epochs).
    count: f64,
}

fn write_json(path: &Path, v: &impl serde::Serialize) -> Result<(), WorkbenchError> {
    std::fs::write(path, serde_json::to_string_pretty(v).expect("serialisable")).map_err(|e| io(path, e))
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, WorkbenchError> {
    let text = std::fs::read_to_string(path).map_err(|e| io(path, e))?;
    serde_json::from_str(&text).map_err(|e| io(path, e))
}

/// The frozen frame encoder: the network, its run folder, stage hash and training curves.
struct Encoder {
    model: Box<dyn model::ImageModel>,
    run: PathBuf,
    hash: String,
    curves: Vec<train::EpochMetrics>,
}

/// The cached per-frame features of every clip (clip id → (T, F)) and their stage hash.
struct FeatureCache {
    tensors: HashMap<u64, Tensor>,
    hash: String,
}

/// A trained clip model with its stage hash, epoch losses, training timing and, when
/// selected on validation, the epoch it kept.
struct ClipModel {
    net: Box<dyn ClipEncoder>,
    hash: String,
    losses: Vec<f64>,
    timing: Timing,
    kept: Option<report::KeptEpoch>,
}

/// The stage folder of clip model `name` trained on a scenario's pairs with a lighting
/// setting (greedy; the end-to-end stage adds `-e2e`, a spread seed `-seed-N`).
fn clip_dir(lighting: &LightingSetting, scenario: Scenario, name: &str) -> String {
    format!("temporal-{}/{}-{name}", lighting.slug(), scenario.name())
}

/// The trained Siamese-CNN: every frame's descriptor (frame id → descriptor) and the
/// epoch losses.
struct Baseline {
    frames: HashMap<u64, Vec<f32>>,
    losses: Vec<f64>,
    head: FrameHead,
}

/// A method as trained on the rendered all-combinations pairs, for the real clips: its
/// clip model (None: the Siamese-CNN), its own frame encoder when trained end to end
/// (None: the greedy one), validation distances and labels, epoch losses.
struct Validated {
    method: String,
    net: Option<Box<dyn ClipEncoder>>,
    encoder: Option<Box<dyn model::ImageModel>>,
    val_distances: Vec<f32>,
    val_same: Vec<bool>,
    losses: Vec<f64>,
}

/// The running junction experiment.
struct Run<'a> {
    exp: &'a JunctionsExperiment,
    from: Option<JunctionStage>,
    stages: Stages<'a>,
    base_text: String,
    junctions: Vec<Junction>,
}

/// A clip model by name, its parameters in `map`, initialised from `seed`.
fn clip_model(name: &str, map: &VarMap, features: usize, hidden: usize, seed: u64) -> Result<Box<dyn ClipEncoder>, ModelError> {
    let vb = VarBuilder::from_varmap(map, DType::F32, &Device::Cpu);
    let net: Box<dyn ClipEncoder> = match name {
        "bilstm" => Box::new(BiLstm::new(vb, features, hidden)?),
        "mlstm" => Box::new(MlstmClip::new(vb, features, hidden)?),
        other => return Err(ModelError::Config(format!("unknown clip model `{other}`"))),
    };
    clip_training::init_seeded(map, seed)?;
    Ok(net)
}


impl Run<'_> {
    fn force(&self, kind: JunctionStage) -> bool {
        self.from.is_some_and(|f| f <= kind)
    }

    /// Renders junction `j` under `lighting` (cached); returns its render hash, folder and
    /// drive pose set (its scene text is parsed once, whether or not the stage runs).
    fn render(&mut self, lighting: &LightingSetting, j: &Junction) -> Result<(String, PathBuf, PoseSet), WorkbenchError> {
        let exp = self.exp;
        let r = &exp.render;
        let text = set::scene_text(&self.base_text, &exp.junctions.pose_set, j, r.frames, r.traversals, r.speed).map_err(|e| WorkbenchError::Experiment(format!("{}: {e}", exp.junctions.scene.display())))?;
        let hash = hash_of(&serde_json::json!({"scene": text, "profile": lighting.profile, "size": r.size, "seed": r.seed}));
        let dir = format!("render-{}/{}", lighting.slug(), j.name);
        let scene_path = &exp.junctions.scene;
        let cfg = config::parse(&text, scene_path)?;
        let pose_set = config::pick(&cfg.pose_sets, |s| &s.name, Some(&exp.junctions.pose_set), "pose set", scene_path)?.clone();
        let force = self.force(JunctionStage::Render);
        self.stages.run(&dir, &format!("render {} {} ({}-way)", lighting.name, j.name, j.arms), force, &hash, |d, _| {
            std::fs::write(d.join("scene.toml"), &text).map_err(|e| io(&d.join("scene.toml"), e))?;
            let scene = crate::scene::load_str(&text, scene_path)?;
            let profile = config::pick(&cfg.profiles, |p| &p.name, Some(&lighting.profile), "profile", scene_path)?.clone();
            let clips = pose_set.clip_count().unwrap_or(0);
            let started = Instant::now();
            let job = Job { scene, scene_text: &text, pose_set: pose_set.clone(), profile: Some(profile), seed: r.seed, size: Some((r.size[0], r.size[1])), extras: Extras::default(), format: Format::Folder, splits: [0.8, 0.1, 0.1], shard: Shard::ALL, resume: false, jobs: 1, msaa: 1, max_tar_bytes: dataset::run::DEFAULT_TAR_BYTES, adapter: None, out: d.join("data") };
            dataset::render(job, |_, _| {})?;
            write_json(&d.join("timing.json"), &Timing { seconds: started.elapsed().as_secs_f64(), count: clips as f64 })
        })?;
        Ok((hash, self.stages.out.join(dir), pose_set))
    }

    /// The clips of every junction under `lighting`, rendering what is missing; with the
    /// render hashes, the camera's field of view and the render timing (seconds, clips).
    fn clips(&mut self, lighting: &LightingSetting) -> Result<(Vec<ClipData>, Vec<String>, f32, Timing), WorkbenchError> {
        let (mut all, mut hashes, mut hfov, mut timing) = (Vec::new(), Vec::new(), 90.0, Timing::default());
        let junctions = self.junctions.clone();
        for (k, j) in junctions.iter().enumerate() {
            let (hash, dir, set) = self.render(lighting, j)?;
            let (clips, h) = clips::read(&dir.join("data"), k, &set)?;
            let t: Timing = read_json(&dir.join("timing.json"))?;
            timing.seconds += t.seconds;
            timing.count += t.count;
            hfov = h;
            all.extend(clips);
            hashes.push(hash);
        }
        Ok((all, hashes, hfov, timing))
    }

    /// Trains the frame encoder on the train junctions' frames (a junction classifier;
    /// the render's val and test clips of those junctions validate) and loads it.
    fn encoder(&mut self, lighting: &LightingSetting, clips: &[ClipData], render_hashes: &[String]) -> Result<Encoder, WorkbenchError> {
        let exp = self.exp;
        let classes: Vec<String> = self.junctions.iter().filter(|j| j.split == "train").map(|j| j.name.clone()).collect();
        let hash = hash_of(&serde_json::json!({"renders": render_hashes, "encoder": exp.encoder}));
        let dir = format!("encoder-{}", lighting.slug());
        let junctions = self.junctions.clone();
        let force = self.force(JunctionStage::Encoder);
        self.stages.run(&dir, &format!("train frame encoder ({})", lighting.name), force, &hash, |d, log| {
            // The train junctions' frames: the render's train clips train, its val clips validate.
            let frames = clips.iter().filter(|c| junctions[c.junction].split == "train").flat_map(|c| {
                let class = classes.iter().position(|n| *n == junctions[c.junction].name).expect("a train junction");
                let split = if c.render_split == "train" { "train" } else { "val" };
                c.frames.iter().zip(&c.poses).map(move |(f, pose)| EncoderFrame { path: f, class, split, junction: c.junction, pose })
            });
            if exp.encoder.contrastive.is_some() {
                write_encoder_manifest(&d.join("data"), frames, &classes)?;
            } else {
                let frames: Vec<EncoderFrame> = frames.collect();
                for split in ["train", "val"] {
                    // Linked as `<junction>-<file name>` (frame file names repeat across junctions).
                    let chosen: Vec<(PathBuf, usize, String)> = frames.iter().filter(|f| f.split == split).map(|f| (f.path.clone(), f.class, format!("{}-{}", classes[f.class], f.path.file_name().unwrap_or_default().to_string_lossy()))).collect();
                    link_folder(&d.join("data").join(split), &chosen, &classes)?;
                }
            }
            let e = &exp.encoder;
            let mut recipe = Recipe::paper(&e.model, classes.clone(), e.size, d.join("data"));
            recipe.epochs = e.epochs;
            recipe.batch = e.batch;
            recipe.lr = e.lr;
            recipe.warmup_epochs = 1.min(e.epochs);
            recipe.augment.flip = false;
            recipe.seed = e.seed;
            recipe.metric = e.contrastive;
            let label = format!("encoder {}", lighting.name);
            let progress = |m: &train::EpochMetrics| log(format!("  {label}: epoch {}: loss {:.4}, train acc {:.3}, val acc {}", m.epoch, m.train_loss, m.train_acc, m.val_acc.map_or("-".into(), |v| format!("{v:.3}"))));
            train::train(&recipe, &d.join("run"), false, |_, _, _| {}, progress)?;
            Ok(())
        })?;
        let run_dir = self.stages.out.join(&dir).join("run");
        let (_, m) = train::load_run(&run_dir, "last", &model::device())?;
        let curves = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap_or_default().lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
        Ok(Encoder { model: m, run: run_dir, hash, curves })
    }

    /// The L2-normalised per-frame features of every clip (cached): clip id → (T, F).
    fn features(&mut self, lighting: &LightingSetting, clips: &[ClipData], encoder: &dyn model::ImageModel, encoder_hash: &str) -> Result<FeatureCache, WorkbenchError> {
        let hash = hash_of(&serde_json::json!({"encoder": encoder_hash, "clips": clips.len()}));
        let dir = format!("features-{}", lighting.slug());
        let force = self.force(JunctionStage::Features);
        self.stages.run(&dir, &format!("cache frame features ({})", lighting.name), force, &hash, |d, _| {
            let tensors = clip_features(encoder, clips.iter().map(|c| (c.id, c.frames.as_slice())))?.into_iter().map(|(id, t)| (format!("c{id}"), t)).collect();
            model::params::save_safetensors(&tensors, &d.join("features.safetensors"))?;
            Ok(())
        })?;
        let path = self.stages.out.join(&dir).join("features.safetensors");
        let loaded = candle_core::safetensors::load(&path, &Device::Cpu).map_err(|e| io(&path, e))?;
        let tensors = loaded.into_iter().filter_map(|(k, v)| Some((k.strip_prefix('c')?.parse::<u64>().ok()?, v))).collect();
        Ok(FeatureCache { tensors, hash })
    }

    /// Trains clip model `name` on the train pairs of a scenario (cached).
    /// `seed` is the initialisation and pair-order seed (`[temporal] seed` or a spread
    /// seed, whose runs have folders of their own).
    fn temporal(&mut self, lighting: &LightingSetting, scenario: Scenario, name: &str, cache: &FeatureCache, pairs: &[Pair], seed: u64) -> Result<ClipModel, WorkbenchError> {
        let (features, features_hash) = (&cache.tensors, &cache.hash);
        let t = &experiment::TemporalSettings { seed, spread_seeds: Vec::new(), spread_models: Vec::new(), ..self.exp.temporal.clone() };
        let tag = if seed == self.exp.temporal.seed { String::new() } else { format!("-seed-{seed}") };
        let width = features.values().next().map_or(0, |f| f.dim(1).unwrap_or(0));
        let train_pairs: Vec<Pair> = pairs.iter().filter(|p| p.split == "train").cloned().collect();
        let config = SiameseConfig { epochs: t.epochs, lr: t.lr, margin: t.margin, positive_weight: positive_weight(t, &train_pairs), batch: t.batch, seed: t.seed, weight_decay: t.weight_decay };
        let hash = hash_of(&serde_json::json!({"features": features_hash, "temporal": t, "scenario": scenario.name(), "model": name}));
        let dir = format!("{}{tag}", clip_dir(lighting, scenario, name));
        let force = self.force(JunctionStage::Temporal);
        self.stages.run(&dir, &format!("train {name}{tag} on {} pairs ({}, {} train pairs)", scenario.title(), lighting.name, train_pairs.len()), force, &hash, |d, log| {
            let map = VarMap::new();
            let net = clip_model(name, &map, width, t.hidden, t.seed)?;
            let started = Instant::now();
            let vars = clip_training::trainable(&map);
            let losses = match t.select {
                experiment::EpochSelection::Last => clip_training::train(net.as_ref(), vars, features, &Plan::Shuffled(&train_pairs), &config)?,
                experiment::EpochSelection::Validation => {
                    let val: Vec<Pair> = pairs.iter().filter(|p| p.split == "val").cloned().collect();
                    let same: Vec<bool> = val.iter().map(|p| p.same).collect();
                    let kept = clip_training::train_selecting(net.as_ref(), vars, features, &Plan::Shuffled(&train_pairs), &config, |net| Ok(sweep(&clip_training::distances(net, features, &val)?, &same).1))?;
                    record_kept(d, name, kept, log)?
                }
            };
            log(format!("  {name}: loss {:.4} → {:.4}", losses.first().unwrap_or(&0.0), losses.last().unwrap_or(&0.0)));
            write_json(&d.join("timing.json"), &Timing { seconds: started.elapsed().as_secs_f64(), count: (train_pairs.len() * t.epochs) as f64 })?;
            write_json(&d.join("losses.json"), &losses)?;
            map.save(d.join("weights.safetensors")).map_err(|e| io(&d.join("weights.safetensors"), e))
        })?;
        read_clip_model(&self.stages.out.join(&dir), name, width, t, hash, t.select)
    }

    /// Trains the Siamese-CNN head on frame pairs of the train junctions (cached).
    fn baseline(&mut self, lighting: &LightingSetting, clips: &[ClipData], cache: &FeatureCache) -> Result<Baseline, WorkbenchError> {
        let (features, features_hash) = (&cache.tensors, &cache.hash);
        let (b, t) = (&self.exp.baseline, &self.exp.temporal);
        let mut frames: HashMap<u64, Tensor> = HashMap::new();
        let mut metas = Vec::new();
        for c in clips {
            let f = &features[&c.id];
            for k in 0..c.frames.len() {
                frames.insert(c.frame_id(k), f.narrow(0, k, 1).map_err(ModelError::from)?);
                metas.push(pairs::ClipMeta { id: c.frame_id(k), junction: c.junction, route: c.route, split: self.junctions[c.junction].split.clone() });
            }
        }
        let width = features.values().next().map_or(0, |f| f.dim(1).unwrap_or(0));
        let hash = hash_of(&serde_json::json!({"features": features_hash, "baseline": b, "ratio": t.negatives_per_positive, "margin": t.margin, "lr": t.lr, "batch": t.batch, "seed": t.seed}));
        let dir = format!("baseline-{}", lighting.slug());
        let force = self.force(JunctionStage::Baseline);
        self.stages.run(&dir, &format!("train Siamese-CNN on frame pairs ({})", lighting.name), force, &hash, |d, log| {
            let frame_pairs: Vec<Pair> = pairs::sample(&metas, t.negatives_per_positive, Some(b.frame_pairs), t.seed).map_err(WorkbenchError::Experiment)?.into_iter().filter(|p| p.split == "train").collect();
            let config = SiameseConfig { epochs: b.epochs, lr: t.lr, margin: t.margin, positive_weight: clip_training::balance(&frame_pairs), batch: t.batch, seed: t.seed, weight_decay: 0.0 };
            let map = VarMap::new();
            let head = FrameHead::new(VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu), width, b.hidden, b.width).map_err(ModelError::from)?;
            clip_training::init_seeded(&map, t.seed)?;
            let losses = clip_training::train(&head, clip_training::trainable(&map), &frames, &Plan::Shuffled(&frame_pairs), &config)?;
            log(format!("  Siamese-CNN: {} frame pairs, loss {:.4} → {:.4}", frame_pairs.len(), losses.first().unwrap_or(&0.0), losses.last().unwrap_or(&0.0)));
            write_json(&d.join("losses.json"), &losses)?;
            map.save(d.join("weights.safetensors")).map_err(|e| io(&d.join("weights.safetensors"), e))
        })?;
        let d = self.stages.out.join(&dir);
        let mut map = VarMap::new();
        let head = FrameHead::new(VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu), width, b.hidden, b.width).map_err(ModelError::from)?;
        map.load(d.join("weights.safetensors")).map_err(|e| io(&d.join("weights.safetensors"), e))?;
        let mut out = HashMap::new();
        for c in clips {
            let rows = head.descriptor(&features[&c.id].unsqueeze(1).map_err(ModelError::from)?).map_err(ModelError::from)?.to_vec2::<f32>().map_err(ModelError::from)?;
            for (k, r) in rows.into_iter().enumerate() {
                out.insert(c.frame_id(k), r);
            }
        }
        Ok(Baseline { frames: out, losses: read_json(&d.join("losses.json"))?, head })
    }
}

/// One frame of the frame encoder's training set.
struct EncoderFrame<'a> {
    path: &'a PathBuf,
    /// Its junction's class index among the train junctions.
    class: usize,
    /// `train` or `val`.
    split: &'static str,
    /// Its junction's index in the set.
    junction: usize,
    /// Its camera pose in its junction's frame.
    pose: &'a crate::scene::Pose,
}

/// How far apart the encoder manifest places two junctions (m): every junction is built
/// around the origin, so their frames are moved this far apart along x per junction index
/// and no contrastive radius below it makes frames of two junctions positives (f32 keeps
/// ~3 cm of a position 27 junctions out).
const JUNCTION_SPACING_M: f32 = 10_000.0;

/// The frame encoder's training set as a simgap manifest (`dir/manifest.jsonl`, absolute
/// frame paths) instead of an ImageFolder, so that each frame carries the pose the
/// contrastive term needs: its own position, shifted by [`JUNCTION_SPACING_M`] × its
/// junction's index.
fn write_encoder_manifest<'a>(dir: &Path, frames: impl Iterator<Item = EncoderFrame<'a>>, classes: &[String]) -> Result<(), WorkbenchError> {
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let mut text = String::new();
    for f in frames {
        let path = std::fs::canonicalize(f.path).map_err(|e| io(f.path, e))?;
        let p = f.pose.position + glam::Vec3::X * JUNCTION_SPACING_M * f.junction as f32;
        let record = serde_json::json!({"class": classes[f.class], "class_index": f.class, "split": f.split, "files": {"rgb": {"path": path}}, "pose": {"position": [p.x, p.y, p.z], "quaternion_xyzw": f.pose.rotation.to_array()}});
        text += &format!("{record}\n");
    }
    let path = dir.join("manifest.jsonl");
    std::fs::write(&path, text).map_err(|e| io(&path, e))
}

/// What an epoch-selecting training kept, logged (each epoch's validation AUC, the kept
/// epoch) and written to the stage folder `d` as `kept.json` (read back by
/// [`read_clip_model`]); returns each epoch's loss.
fn record_kept(d: &Path, label: &str, kept: clip_training::Selected, log: &mut dyn FnMut(String)) -> Result<Vec<f64>, WorkbenchError> {
    log(format!("  {label}: validation AUC per epoch {:?}: epoch {} kept", kept.scores.iter().map(|a| (a * 1000.0).round() / 1000.0).collect::<Vec<_>>(), kept.epoch + 1));
    write_json(&d.join("kept.json"), &report::KeptEpoch { epoch: kept.epoch + 1, val_auc: kept.scores })?;
    Ok(kept.losses)
}

/// A clip model's stage folder `d` read back: its weights into a fresh `name` model (of
/// `width` features and `t`'s hidden size), its losses and timing and, with `select =
/// "validation"`, the epoch it kept.
fn read_clip_model(d: &Path, name: &str, width: usize, t: &experiment::TemporalSettings, hash: String, select: experiment::EpochSelection) -> Result<ClipModel, WorkbenchError> {
    let mut map = VarMap::new();
    let net = clip_model(name, &map, width, t.hidden, t.seed)?;
    map.load(d.join("weights.safetensors")).map_err(|e| io(&d.join("weights.safetensors"), e))?;
    let kept = match select {
        experiment::EpochSelection::Validation => Some(read_json(&d.join("kept.json"))?),
        experiment::EpochSelection::Last => None,
    };
    Ok(ClipModel { net, hash, losses: read_json(&d.join("losses.json"))?, timing: read_json(&d.join("timing.json"))?, kept })
}

/// The clip models' contrastive weight of positive pairs: `[temporal] positive_weight`, or
/// [`clip_training::balance`] of their training pairs (the Siamese-CNN's frame pairs always
/// take the balance: `positive_weight` is a setting of the clip models, not of the baseline).
fn positive_weight(t: &experiment::TemporalSettings, train_pairs: &[Pair]) -> f64 {
    t.positive_weight.unwrap_or_else(|| clip_training::balance(train_pairs))
}

/// A clip model's distances of the validation and the test pairs.
fn val_test_distances(net: &dyn ClipEncoder, features: &HashMap<u64, Tensor>, val: &[Pair], test: &[Pair]) -> Result<(Vec<f32>, Vec<f32>), WorkbenchError> {
    Ok((clip_training::distances(net, features, val)?, clip_training::distances(net, features, test)?))
}

/// The unit-length per-frame features (T, F) of each clip `(id, frames)` by `encoder`, all
/// frames embedded in one pass.
fn clip_features<'c>(encoder: &dyn model::ImageModel, clips: impl Iterator<Item = (u64, &'c [PathBuf])> + Clone) -> Result<Vec<(u64, Tensor)>, WorkbenchError> {
    let frames: Vec<PathBuf> = clips.clone().flat_map(|(_, f)| f.iter().cloned()).collect();
    let mut rows = crate::eval::unit_embeddings(encoder, &frames)?.into_iter();
    clips.map(|(id, f)| Ok((id, clip_training::clip_tensor(&rows.by_ref().take(f.len()).collect::<Vec<_>>())?))).collect()
}

/// Verification figures of one method on one scenario: θ fixed (the seed's 0.5) when
/// given, and θ chosen on the validation pairs; ROC and precision–recall curves, distance
/// histograms and recall per route relation on the test pairs.
fn pair_row(method: &str, scenario: Scenario, fixed: Option<f32>, val: (&[f32], &[bool]), test: (&[f32], &[bool], &[Option<Relation>]), losses: Vec<f64>) -> PairRow {
    let metrics = |theta: f32| {
        let c = PairCounts::at(test.0, test.1, theta);
        PairMetrics { threshold: theta, accuracy: c.accuracy(), precision: c.precision(), recall: c.recall(), f1: c.f1(), counts: c }
    };
    let (theta, val_accuracy) = best_threshold(val.0, val.1);
    let (curve, auc) = sweep(test.0, test.1);
    let relations = [Relation::SameRoute, Relation::Reversed, Relation::SharedArm, Relation::OppositeArm, Relation::Disjoint]
        .into_iter()
        .filter_map(|rel| {
            let idx: Vec<usize> = (0..test.0.len()).filter(|&i| test.2[i] == Some(rel)).collect();
            (!idx.is_empty()).then(|| (rel, idx.len(), idx.iter().filter(|&&i| test.0[i] < theta).count()))
        })
        .collect();
    PairRow {
        method: method.to_string(),
        scenario,
        fixed: fixed.map(metrics),
        validated: metrics(theta),
        val_accuracy,
        auc,
        roc: curve.iter().map(|p| (p.false_positive_rate, p.true_positive_rate)).collect(),
        pr: curve.iter().map(|p| (p.true_positive_rate, p.precision)).collect(),
        histogram: report::Histogram::of(test.0, test.1, 20),
        relations,
        losses,
        spread: Vec::new(),
        kept: None,
    }
}

/// The real clips measured with one lighting setting's models: every positive pair (two
/// clips of one junction) and negatives to the experiment's ratio, each method at the θ
/// it validated on the rendered junctions (and 0.5 for the clip models), and clip
/// retrieval among the real clips.
fn real_clips(folder: &ClipFolder, settings: &experiment::RealClips, encoder: &dyn model::ImageModel, head: &FrameHead, models: &[Validated], t: &experiment::TemporalSettings) -> Result<RealClipResults, WorkbenchError> {
    let features: HashMap<u64, Tensor> = clip_features(encoder, folder.clips.iter().enumerate().map(|(k, c)| (k as u64, c.frames.as_slice())))?.into_iter().collect();
    let mut metas = Vec::new();
    for (k, c) in folder.clips.iter().enumerate() {
        let junction = folder.junctions.iter().position(|j| *j == c.junction).expect("listed");
        // Clips without arms get routes of their own (their relation is left unknown).
        metas.push(pairs::ClipMeta { id: k as u64, junction, route: c.route.unwrap_or((usize::MAX - 2 * k, usize::MAX - 2 * k - 1)), split: "real".into() });
    }
    let mut all = pairs::sample(&metas, t.negatives_per_positive, None, t.seed).map_err(WorkbenchError::Experiment)?;
    for p in all.iter_mut().filter(|p| p.same) {
        if folder.clips[p.clips.0 as usize].route.is_none() || folder.clips[p.clips.1 as usize].route.is_none() {
            p.relation = None;
        }
    }
    let same: Vec<bool> = all.iter().map(|p| p.same).collect();
    let relations: Vec<Option<Relation>> = all.iter().map(|p| p.relation).collect();
    let groups: Vec<usize> = metas.iter().map(|m| m.junction).collect();
    let n = folder.clips.len();
    let frames: Vec<Vec<Vec<f32>>> = (0..n).map(|k| head.descriptor(&features[&(k as u64)].unsqueeze(1)?)?.to_vec2::<f32>()).collect::<candle_core::Result<_>>().map_err(ModelError::from)?;
    let vote = |a: usize, b: usize| frame_vote_distance(&frames[a].iter().flat_map(|x| frames[b].iter().map(move |y| euclidean(x, y))).collect::<Vec<_>>(), 0.5);
    let (mut rows, mut retrieval) = (Vec::new(), Vec::new());
    for Validated { method: name, net, encoder: tuned, val_distances: val_d, val_same, losses } in models {
        let (d, r) = match net {
            Some(net) => {
                let tuned_features: Option<HashMap<u64, Tensor>> = match tuned {
                    Some(e) => Some(clip_features(e.as_ref(), folder.clips.iter().enumerate().map(|(k, c)| (k as u64, c.frames.as_slice())))?.into_iter().collect()),
                    None => None,
                };
                let descriptors = clip_training::descriptors(net.as_ref(), tuned_features.as_ref().unwrap_or(&features), &(0..n as u64).collect::<Vec<_>>())?;
                let d: Vec<f32> = all.iter().map(|p| euclidean(&descriptors[p.clips.0 as usize], &descriptors[p.clips.1 as usize])).collect();
                (d, retrieval_recall(n, &groups, |q, r| euclidean(&descriptors[q], &descriptors[r]), &[1, 5]))
            }
            None => (all.iter().map(|p| vote(p.clips.0 as usize, p.clips.1 as usize)).collect(), retrieval_recall(n, &groups, vote, &[1, 5])),
        };
        rows.push(pair_row(name, Scenario::All, net.is_some().then_some(0.5), (val_d, val_same), (&d, &same, &relations), losses.clone()));
        retrieval.push((name.clone(), [r[0], r[1]]));
    }
    Ok(RealClipResults { data: settings.data.clone(), clips: n, junctions: folder.junctions.len(), pairs: [same.iter().filter(|s| **s).count(), same.iter().filter(|s| !**s).count()], rows, retrieval, skipped: folder.skipped.clone() })
}

/// Runs the junction experiment into `out`; `from` reruns that stage and every later one
/// even when cached; `log` receives progress lines.
pub fn run(exp: &JunctionsExperiment, out: &Path, from: Option<JunctionStage>, mut log: impl FnMut(String)) -> Result<JunctionResults, WorkbenchError> {
    let out = &crate::workbench::stage::out_folder(out)?;
    let base_text = std::fs::read_to_string(&exp.junctions.scene).map_err(|e| io(&exp.junctions.scene, e))?;
    let junctions = exp.junctions.junctions();
    let settings = serde_json::to_value(exp).map_err(|e| io(out, e))?;
    let real_folder = match &exp.real_clips {
        Some(r) => Some(ClipFolder::open(&r.data, if r.skip_corrupt { OnCorrupt::Skip } else { OnCorrupt::Fail })?),
        None => None,
    };
    let mut run = Run { exp, from, stages: Stages::new(out, &mut log), base_text, junctions: junctions.clone() };
    let t = &exp.temporal;
    let mut results = JunctionResults {
        experiment: exp.experiment.name.clone(),
        config_hash: hash_of(&settings),
        git_revision: git_revision(),
        seeds: vec![("junction set".into(), exp.junctions.seed), ("renders".into(), exp.render.seed), ("frame encoder".into(), exp.encoder.seed), ("pairs, clip models, baseline".into(), t.seed)],
        junctions: junctions.clone(),
        lighting: Vec::new(),
        gates: Vec::new(),
    };
    for lighting in &exp.lighting {
        let (clips, render_hashes, hfov, render_timing) = run.clips(lighting)?;
        let encoder = run.encoder(lighting, &clips, &render_hashes)?;
        let cache = run.features(lighting, &clips, encoder.model.as_ref(), &encoder.hash)?;
        let features = &cache.tensors;
        let encoder_curves = encoder.curves.clone();
        let metas = clips::metas(&clips, &junctions);
        let all = pairs::sample(&metas, t.negatives_per_positive, None, t.seed).map_err(WorkbenchError::Experiment)?;
        let clips::ScenarioPairs { all, overlap, views } = clips::scenarios(&clips, all, hfov, t.view_overlap);
        let by_id: HashMap<u64, &ClipData> = clips.iter().map(|c| (c.id, c)).collect();
        let split_of = |ps: &[Pair], split: &str| -> Vec<Pair> { ps.iter().filter(|p| p.split == split).cloned().collect() };
        let Baseline { frames: frame_descriptors, losses: baseline_losses, head } = run.baseline(lighting, &clips, &cache)?;
        // The baseline's clip-pair distance: the share of its n·m frame pairs not called
        // same at the seed's θ = 0.5.
        let vote = |a: u64, b: u64| {
            let (ca, cb) = (by_id[&a], by_id[&b]);
            let d: Vec<f32> = (0..ca.frames.len()).flat_map(|i| (0..cb.frames.len()).map(move |k| (i, k))).map(|(i, k)| euclidean(&frame_descriptors[&ca.frame_id(i)], &frame_descriptors[&cb.frame_id(k)])).collect();
            frame_vote_distance(&d, 0.5)
        };
        let mut rows = Vec::new();
        let mut table1 = Vec::new();
        let mut retrieval = Vec::new();
        let mut pair_seconds = Timing::default();
        let test_clips: Vec<&ClipData> = clips.iter().filter(|c| junctions[c.junction].split == "test").collect();
        let groups: Vec<usize> = test_clips.iter().map(|c| c.junction).collect();
        let mut sample_distances: HashMap<(u64, u64), Vec<(String, f32)>> = HashMap::new();
        // What the real clips need of the all-combinations models: each, with its
        // validation distances.
        let mut for_real: Vec<Validated> = Vec::new();
        for scenario in Scenario::BOTH {
            let pairs = if scenario == Scenario::All { &all } else { &overlap };
            table1.push((scenario, pairs::table(&metas, pairs)));
            let (val, test) = (split_of(pairs, "val"), split_of(pairs, "test"));
            let labels = |ps: &[Pair]| ps.iter().map(|p| p.same).collect::<Vec<bool>>();
            let relations: Vec<Option<Relation>> = test.iter().map(|p| p.relation).collect();
            // A clip model's test-clip retrieval and sample-pair distances (all combinations).
            let mut retrieved = |method: &str, net: &dyn ClipEncoder, features: &HashMap<u64, Tensor>, dt: &[f32]| -> Result<(), WorkbenchError> {
                if scenario == Scenario::All {
                    let descriptors = clip_training::descriptors(net, features, &test_clips.iter().map(|c| c.id).collect::<Vec<_>>())?;
                    let r = retrieval_recall(test_clips.len(), &groups, |q, r| euclidean(&descriptors[q], &descriptors[r]), &[1, 5]);
                    retrieval.push((method.to_string(), [r[0], r[1]]));
                    for (p, d) in test.iter().zip(dt) {
                        sample_distances.entry(p.clips).or_default().push((method.to_string(), *d));
                    }
                }
                Ok(())
            };
            for name in &t.models {
                let ClipModel { net, hash: greedy_hash, losses, timing, kept } = run.temporal(lighting, scenario, name, &cache, pairs, t.seed)?;
                pair_seconds.seconds += timing.seconds;
                pair_seconds.count += timing.count;
                let (dv, dt) = val_test_distances(net.as_ref(), features, &val, &test)?;
                retrieved(name, net.as_ref(), features, &dt)?;
                let mut row = pair_row(name, scenario, Some(0.5), (&dv, &labels(&val)), (&dt, &labels(&test), &relations), losses.clone());
                row.kept = kept;
                // The spread: the same model and pairs with other seeds.
                row.spread.push(report::SeedFigures::of(t.seed, &row));
                for &seed in t.spread_seeds_of(name) {
                    let again = run.temporal(lighting, scenario, name, &cache, pairs, seed)?;
                    let (sv, st) = val_test_distances(again.net.as_ref(), features, &val, &test)?;
                    let other = pair_row(name, scenario, Some(0.5), (&sv, &labels(&val)), (&st, &labels(&test), &relations), Vec::new());
                    row.spread.push(report::SeedFigures::of(seed, &other));
                }
                rows.push(row);
                if scenario == Scenario::All {
                    for_real.push(Validated { method: name.clone(), net: Some(net), encoder: None, val_distances: dv, val_same: labels(&val), losses });
                }
                // End to end: encoder and clip model tuned together from their greedy
                // weights, every clip's features recomputed with the tuned encoder.
                if let Some(e2e) = exp.end_to_end.as_ref().filter(|e| e.covers(name)) {
                    let width = features.values().next().map_or(0, |f| f.dim(1).unwrap_or(0));
                    let (tuned, tuned_model) = run.end_to_end(lighting, scenario, name, e2e, &encoder, &greedy_hash, &clips, pairs, width)?;
                    let tuned_features: HashMap<u64, Tensor> = clip_features(tuned.as_ref(), clips.iter().map(|c| (c.id, c.frames.as_slice())))?.into_iter().collect();
                    let method = format!("{name}-e2e");
                    let (dv, dt) = val_test_distances(tuned_model.net.as_ref(), &tuned_features, &val, &test)?;
                    retrieved(&method, tuned_model.net.as_ref(), &tuned_features, &dt)?;
                    let mut row = pair_row(&method, scenario, Some(0.5), (&dv, &labels(&val)), (&dt, &labels(&test), &relations), tuned_model.losses.clone());
                    row.kept = tuned_model.kept;
                    rows.push(row);
                    if scenario == Scenario::All {
                        for_real.push(Validated { method, net: Some(tuned_model.net), encoder: Some(tuned), val_distances: dv, val_same: labels(&val), losses: tuned_model.losses });
                    }
                }
            }
            let (dv, dt): (Vec<f32>, Vec<f32>) = (val.iter().map(|p| vote(p.clips.0, p.clips.1)).collect(), test.iter().map(|p| vote(p.clips.0, p.clips.1)).collect());
            if scenario == Scenario::All {
                let r = retrieval_recall(test_clips.len(), &groups, |q, r| vote(test_clips[q].id, test_clips[r].id), &[1, 5]);
                retrieval.push(("siamese-cnn".into(), [r[0], r[1]]));
                for (p, d) in test.iter().zip(&dt) {
                    sample_distances.entry(p.clips).or_default().push(("siamese-cnn".into(), *d));
                }
            }
            rows.push(pair_row("siamese-cnn", scenario, None, (&dv, &labels(&val)), (&dt, &labels(&test), &relations), baseline_losses.clone()));
            if scenario == Scenario::All {
                for_real.push(Validated { method: "siamese-cnn".into(), net: None, encoder: None, val_distances: dv, val_same: labels(&val), losses: baseline_losses.clone() });
            }
        }
        let real = match (&real_folder, &exp.real_clips) {
            (Some(folder), Some(settings)) => Some(real_clips(folder, settings, encoder.model.as_ref(), &head, &for_real, t)?),
            _ => None,
        };
        let samples = report::pick_samples(&all, &by_id, &junctions, &views, &sample_distances);
        results.lighting.push(LightingResults {
            lighting: lighting.name.clone(),
            profile: lighting.profile.clone(),
            clips: clips.len(),
            frames: clips.iter().map(|c| c.frames.len()).sum(),
            table1,
            encoder_val_top1: encoder_curves.last().and_then(|m| m.val_acc),
            encoder_epochs: encoder_curves.len(),
            rows,
            retrieval,
            samples,
            clips_per_second: (render_timing.seconds > 0.0).then(|| render_timing.count / render_timing.seconds),
            pairs_per_second: (pair_seconds.seconds > 0.0).then(|| pair_seconds.count / pair_seconds.seconds),
            real,
        });
    }
    for g in &exp.gates {
        let value = results.lighting.iter().find(|l| l.lighting == g.lighting).and_then(|l| {
            if g.metric == "recall_at_1" {
                return l.retrieval.iter().find(|(m, _)| *m == g.method).map(|(_, r)| r[0]);
            }
            let row = l.rows.iter().find(|r| r.method == g.method && r.scenario.name() == g.scenario)?;
            Some(match g.metric.as_str() {
                "accuracy" => row.validated.accuracy,
                "f1" => row.validated.f1,
                _ => row.auc,
            })
        });
        if let Some(v) = value {
            results.gates.push((format!("{} / {} / {} {}", g.lighting, g.scenario, g.method, g.metric), v, g.min, v >= g.min));
        }
    }
    report::write(out, &results)?;
    Ok(results)
}
