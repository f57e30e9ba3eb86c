//! The clip check on the real walks (`[clips]`, issue #14's real part): no real junction
//! videos exist here, so the real test of a clip model is the corridor — clips of the two
//! real walks, positive where the reference clip's centre is a ground-truth match of the
//! query clip's centre. A BiLSTM is trained Siamese on clips rendered along the twin's
//! walk (per-clip scene draws), on the main model's frozen frame features, and measured on
//! the real pairs beside SeqSLAM-style sequence matching of SAD and HOG descriptors over
//! the same clip length ([`crate::eval::sequence`], the implementation the sequence rows
//! use) and the main model's single centre frame, so the gain of a learned clip model is
//! visible.

use super::experiment::ClipCheck;
use super::{hash_of, io, RenderSpec, Stage, Trained, WalkDescriptor, Workbench, WorkbenchError};
use crate::dataset::manifest;
use crate::dataset::pairs::{walk_clip_pairs, Pair, WalkClip};
use crate::dataset::real::PlaceSet;
use crate::dataset::rng::stream;
use crate::eval::pairs::{best_threshold, euclidean, sweep, PairCounts};
use crate::eval::unit_embeddings;
use crate::eval::retrieval::cosine;
use crate::eval::sequence::{sequence_similarity, SequenceParams};
use crate::eval::vpr;
use crate::model::bilstm::BiLstm;
use crate::model::ModelError;
use crate::train::clips::{self as clip_training, SiameseConfig};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::PathBuf;

/// One method's figures on the real clip pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipRow {
    /// The method.
    pub method: String,
    /// Where its threshold comes from.
    pub threshold_from: String,
    /// θ: "same" below it.
    pub threshold: f32,
    /// Accuracy, precision, recall, F1 at θ.
    pub accuracy: f64,
    /// Precision.
    pub precision: f64,
    /// Recall.
    pub recall: f64,
    /// F1.
    pub f1: f64,
    /// ROC area (no threshold).
    pub auc: f64,
    /// Clip Recall@1: each query clip with a match ranks every reference clip; right when
    /// the first one's centre is a match of the query's centre.
    pub recall_at_1: f64,
}

/// The clip check's figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipFigures {
    /// Frames per clip and between clip starts.
    pub length: usize,
    /// Frames between clip starts.
    pub stride: usize,
    /// Clips cut from the rendered traversals.
    pub rendered_clips: usize,
    /// Rendered pairs: train positives, train negatives, validation positives, negatives.
    pub rendered_pairs: [usize; 4],
    /// Real query and reference clips.
    pub real_clips: [usize; 2],
    /// Real positive and negative pairs.
    pub real_pairs: [usize; 2],
    /// The rows.
    pub rows: Vec<ClipRow>,
    /// The BiLSTM's training loss per epoch.
    pub losses: Vec<f64>,
}

/// A clip of a rendered traversal.
struct Rendered {
    id: u64,
    traversal: u64,
    forward: bool,
    frames: Vec<PathBuf>,
    centre: glam::Vec2,
}

/// Verification at `theta` and the threshold-free figures of one method's distances.
fn row(method: &str, threshold_from: &str, theta: f32, d: &[f32], same: &[bool], recall_at_1: f64) -> ClipRow {
    let c = PairCounts::at(d, same, theta);
    ClipRow { method: method.into(), threshold_from: threshold_from.into(), threshold: theta, accuracy: c.accuracy(), precision: c.precision(), recall: c.recall(), f1: c.f1(), auc: sweep(d, same).1, recall_at_1 }
}

/// Clip Recall@1 of a clip distance over the real walks.
fn recall_at_1(queries: &[WalkClip], references: &[WalkClip], matches: &[Vec<usize>], distance: impl Fn(usize, usize) -> f32) -> f64 {
    let (mut hit, mut n) = (0usize, 0usize);
    for (qi, q) in queries.iter().enumerate() {
        if matches[q.centre()].is_empty() || references.is_empty() {
            continue;
        }
        n += 1;
        let best = (0..references.len()).min_by(|a, b| distance(qi, *a).total_cmp(&distance(qi, *b))).expect("references");
        hit += usize::from(matches[q.centre()].contains(&references[best].centre()));
    }
    if n == 0 { 0.0 } else { hit as f64 / n as f64 }
}

impl Workbench<'_> {
    /// Runs the clip check with the main model's features.
    /// `descriptors`: the walks' training-free descriptors (SAD, HOG) of the baseline rows.
    pub(super) fn walk_clips(&mut self, c: &ClipCheck, main: &Trained, walks: &PlaceSet, descriptors: &[WalkDescriptor; 2]) -> Result<ClipFigures, WorkbenchError> {
        let spec = RenderSpec { profile: Some(&c.profile), per_class: 0, seed: c.seed, without: None, camera: self.exp.render.camera.as_deref(), size: self.exp.render.size, pose_set: Some(&c.pose_set), scene: None };
        let (_, render_hash) = self.render("render-clips", "render walk clips", Stage::Clips, &spec)?;
        let data = self.out.join("render-clips/data");
        // Rendered clips: `length` frames every `stride` within each traversal.
        let mut by_traversal: std::collections::BTreeMap<u64, Vec<manifest::Record>> = std::collections::BTreeMap::new();
        for r in manifest::read(&data.join("manifest.jsonl"))? {
            let t = r.clip.as_ref().map(|k| k.id).ok_or_else(|| WorkbenchError::Experiment(format!("[clips] pose set `{}` is not a walk (its frames have no clips)", c.pose_set)))?;
            by_traversal.entry(t).or_default().push(r);
        }
        let mut rendered = Vec::new();
        for (t, mut frames) in by_traversal {
            frames.sort_by_key(|r| r.clip.as_ref().map_or(0, |k| k.index));
            let forward = frames[0].clip.as_ref().is_some_and(|k| k.name.starts_with("forward"));
            for start in (0..frames.len().saturating_sub(c.length - 1)).step_by(c.stride.max(1)) {
                let mid = &frames[start + c.length / 2].pose.position;
                let files = frames[start..start + c.length].iter().map(|r| r.files.get("rgb").map(|f| data.join(&f.path))).collect::<Option<Vec<_>>>().ok_or_else(|| WorkbenchError::Experiment("walk clip renders lack rgb files".into()))?;
                rendered.push(Rendered { id: t * 100_000 + start as u64, traversal: t, forward, frames: files, centre: glam::Vec2::new(mid[0], mid[2]) });
            }
        }
        // Rendered pairs: two traversals the same way; the last 40 % of the walk (by
        // position: long enough for negatives `far_m` apart) validates, pairs straddling
        // the cut are left out.
        let (lo, hi) = rendered.iter().fold((f32::MAX, f32::MIN), |(lo, hi), r| (lo.min(r.centre.y), hi.max(r.centre.y)));
        let val_region = |r: &Rendered| (r.centre.y - lo) / (hi - lo).max(1e-6) >= 0.6;
        let mut pairs: Vec<Pair> = Vec::new();
        let mut negatives: [Vec<Pair>; 2] = [Vec::new(), Vec::new()];
        for (i, a) in rendered.iter().enumerate() {
            for b in rendered[i + 1..].iter().filter(|b| b.traversal != a.traversal && b.forward == a.forward) {
                if val_region(a) != val_region(b) {
                    continue;
                }
                let split = if val_region(a) { "val" } else { "train" };
                let d = a.centre.distance(b.centre);
                let p = Pair { clips: (a.id, b.id), same: d <= c.near_m, relation: None, split: split.into() };
                if d <= c.near_m {
                    pairs.push(p);
                } else if d >= c.far_m {
                    negatives[usize::from(split == "val")].push(p);
                }
            }
        }
        let mut counts = [0usize; 4];
        for (k, mut neg) in negatives.into_iter().enumerate() {
            let split = if k == 0 { "train" } else { "val" };
            let positives = pairs.iter().filter(|p| p.split == split).count();
            neg.shuffle(&mut stream(c.seed, k as u64, "walk-clip-negatives"));
            neg.truncate((positives as f64 * c.negatives_per_positive).round() as usize);
            counts[2 * k] = positives;
            counts[2 * k + 1] = neg.len();
            pairs.extend(neg);
        }
        // Frame features: rendered and real, by the frozen main model.
        let all_frames: Vec<PathBuf> = rendered.iter().flat_map(|r| r.frames.clone()).collect();
        let embedded = unit_embeddings(main.model.as_ref(), &all_frames)?;
        let mut features: HashMap<u64, Tensor> = HashMap::new();
        for (k, r) in rendered.iter().enumerate() {
            features.insert(r.id, clip_training::clip_tensor(&embedded[k * c.length..(k + 1) * c.length])?);
        }
        let train_pairs: Vec<Pair> = pairs.iter().filter(|p| p.split == "train").cloned().collect();
        let val_pairs: Vec<Pair> = pairs.iter().filter(|p| p.split == "val").cloned().collect();
        let width = embedded.first().map_or(0, Vec::len);
        let hash = hash_of(&serde_json::json!({"render": render_hash, "main": main.hash, "clips": c}));
        let config = SiameseConfig { epochs: c.epochs, lr: c.lr, margin: 1.0, positive_weight: (counts[1] as f64 / counts[0].max(1) as f64).max(1.0), batch: 32, seed: c.seed, weight_decay: 0.0 };
        let build = |map: &VarMap| -> Result<BiLstm, WorkbenchError> {
            let net = BiLstm::new(VarBuilder::from_varmap(map, DType::F32, &Device::Cpu), width, c.hidden).map_err(ModelError::from)?;
            clip_training::init_seeded(map, c.seed)?;
            Ok(net)
        };
        self.stage("clips", &format!("train the walk clip model ({} train pairs)", train_pairs.len()), Stage::Clips, &hash, |d, log| {
            let map = VarMap::new();
            let net = build(&map)?;
            let losses = clip_training::train(&net, clip_training::trainable(&map), &features, &clip_training::Plan::Shuffled(&train_pairs), &config)?;
            log(format!("  walk clips: loss {:.4} → {:.4}", losses.first().unwrap_or(&0.0), losses.last().unwrap_or(&0.0)));
            std::fs::write(d.join("losses.json"), serde_json::to_string(&losses).expect("numbers")).map_err(|e| io(&d.join("losses.json"), e))?;
            map.save(d.join("weights.safetensors")).map_err(|e| io(&d.join("weights.safetensors"), e))
        })?;
        let dir = self.out.join("clips");
        let mut map = VarMap::new();
        let net = build(&map)?;
        map.load(dir.join("weights.safetensors")).map_err(|e| io(&dir.join("weights.safetensors"), e))?;
        let losses: Vec<f64> = serde_json::from_str(&std::fs::read_to_string(dir.join("losses.json")).map_err(|e| io(&dir.join("losses.json"), e))?).map_err(|e| io(&dir.join("losses.json"), e))?;
        // The real pairs.
        let (queries, references, real) = walk_clip_pairs(walks, c.length, c.stride, c.far);
        let (q_emb, r_emb) = (unit_embeddings(main.model.as_ref(), &walks.queries)?, unit_embeddings(main.model.as_ref(), &walks.references)?);
        let (qid, rid) = (|i: usize| 1_000_000_000 + i as u64, |j: usize| 2_000_000_000 + j as u64);
        let mut real_features = HashMap::new();
        for (i, q) in queries.iter().enumerate() {
            real_features.insert(qid(i), clip_training::clip_tensor(&q_emb[q.start..q.start + q.length])?);
        }
        for (j, r) in references.iter().enumerate() {
            real_features.insert(rid(j), clip_training::clip_tensor(&r_emb[r.start..r.start + r.length])?);
        }
        let real_pairs: Vec<Pair> = real.iter().map(|p| Pair { clips: (qid(p.query), rid(p.reference)), same: p.same, relation: None, split: "test".into() }).collect();
        let same: Vec<bool> = real.iter().map(|p| p.same).collect();
        let mut rows = Vec::new();
        // The learned clip model: θ from the rendered validation pairs, the seed's 0.5, and
        // the best θ on these pairs (an upper bound, as for every row below).
        let d = clip_training::distances(&net, &real_features, &real_pairs)?;
        let val_d = clip_training::distances(&net, &features, &val_pairs)?;
        let theta = best_threshold(&val_d, &val_pairs.iter().map(|p| p.same).collect::<Vec<_>>()).0;
        let qd = clip_training::descriptors(&net, &real_features, &(0..queries.len()).map(qid).collect::<Vec<_>>())?;
        let rd = clip_training::descriptors(&net, &real_features, &(0..references.len()).map(rid).collect::<Vec<_>>())?;
        let r1 = recall_at_1(&queries, &references, &walks.matches, |i, j| euclidean(&qd[i], &rd[j]));
        let method = "BiLSTM on the main model's frame features (trained on rendered walk clips)";
        rows.push(row(method, "rendered validation pairs", theta, &d, &same, r1));
        rows.push(row(method, "fixed (the seed's)", 0.5, &d, &same, r1));
        rows.push(row(method, "best on these pairs (upper bound)", best_threshold(&d, &same).0, &d, &same, r1));
        // Training-free sequence matching over the same clip length, and one frame.
        let params = SequenceParams { length: c.length, ..SequenceParams::default() };
        for d in descriptors {
            let name = format!("SeqSLAM-style sequence matching, {}", d.name);
            let s = sequence_similarity(&vpr::similarity_matrix(&d.queries, &d.references, d.similarity), &params);
            let dist = |i: usize, j: usize| -(s[queries[i].start + c.length - 1][references[j].start + c.length - 1] as f32);
            let d: Vec<f32> = real.iter().map(|p| dist(p.query, p.reference)).collect();
            rows.push(row(&name, "best on these pairs (upper bound)", best_threshold(&d, &same).0, &d, &same, recall_at_1(&queries, &references, &walks.matches, dist)));
        }
        let centre = |e: &[Vec<f32>], w: &WalkClip| e[w.centre()].clone();
        let dist = |i: usize, j: usize| 1.0 - cosine(&centre(&q_emb, &queries[i]), &centre(&r_emb, &references[j])) as f32;
        let d: Vec<f32> = real.iter().map(|p| dist(p.query, p.reference)).collect();
        rows.push(row("main model, the clip's centre frame alone (cosine)", "best on these pairs (upper bound)", best_threshold(&d, &same).0, &d, &same, recall_at_1(&queries, &references, &walks.matches, dist)));
        Ok(ClipFigures {
            length: c.length,
            stride: c.stride,
            rendered_clips: rendered.len(),
            rendered_pairs: counts,
            real_clips: [queries.len(), references.len()],
            real_pairs: [same.iter().filter(|s| **s).count(), same.iter().filter(|s| !**s).count()],
            rows,
            losses,
        })
    }
}
