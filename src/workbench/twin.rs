//! `[twin]`: the twin's fidelity on the real walks, training-free (`crate::twin`): both
//! walks scored against the twin rendered at their poses, each `blocks` entry of the frozen
//! network measured as the descriptor's layer, and, with `fit`, the twin fitted to the
//! reference walk and the query walk scored again with it. Rendering and describing take
//! seconds to a minute, so the stage runs every time instead of being cached. Also the
//! `[render] fit` stage (`Workbench::fitted`): the scene fitted to the reference walk
//! before its training set is rendered, cached like any stage.

use super::experiment::{Experiment, TwinCheck};
use super::WorkbenchError;
use crate::dataset::real::PlaceSet;
use crate::eval::retrieval::cosine;
use crate::eval::vpr::{self, VprFigures};
use crate::render::Renderer;
use crate::twin::{Descriptor, TwinError, TwinScore, WalkRequest};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// One block of the frozen pretrained network as the descriptor's layer, training-free:
/// the query walk retrieved against the reference walk by its 4×4 grid (as described and
/// centred per walk), and the query walk placed among the twin's renders by it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BlockRow {
    /// The block (0–15) whose output the grid pools.
    pub block: usize,
    /// Real-to-real retrieval with the grid.
    pub grid: VprFigures,
    /// The same, each walk less its mean descriptor.
    pub grid_centred: VprFigures,
    /// The query walk's fidelity against the twin's renders at its poses.
    pub twin: crate::twin::Fidelity,
}

/// A renderer of the scene file `path` as a user would load it; errors begin with `what`.
fn renderer_of(path: &Path, what: &str) -> Result<Renderer, WorkbenchError> {
    let err = |e: &dyn std::fmt::Display| WorkbenchError::Experiment(format!("{what}: {e}"));
    let scene = crate::scene::load(path).map_err(|e| err(&e))?;
    Renderer::new(crate::render::device::open(None).map_err(|e| err(&e))?, &scene).map_err(|e| err(&e))
}

/// The folder a walk's frames lie in, for the records.
fn folder_of(frames: &[PathBuf]) -> PathBuf {
    frames.first().and_then(|f| f.parent()).unwrap_or(Path::new("")).to_path_buf()
}

/// Runs `[twin]` into `OUT/twin/`: the scores of the reference walk, of the query walk and,
/// with `fit`, of the query walk through the twin fitted on the reference walk; and the
/// `blocks` rows. One renderer of the experiment's scene serves the walks, the blocks and
/// the fit (the blocks before the fit, which leaves it with the fitted materials); the
/// fitted scene is scored through a renderer of its own, loaded from its file.
pub(super) fn measure(exp: &Experiment, t: &TwinCheck, walks: &PlaceSet, places: usize, out: &Path, log: &mut impl FnMut(String)) -> Result<(Vec<TwinScore>, Vec<BlockRow>), WorkbenchError> {
    let twin_err = |e: TwinError| WorkbenchError::Experiment(format!("[twin]: {e}"));
    let descriptors = [Descriptor::Hog, Descriptor::backbone(&t.weights, t.block, t.size).map_err(|e| WorkbenchError::Experiment(format!("[twin] weights: {e}")))?];
    let mut renderer = renderer_of(&exp.render.scene, "[twin]")?;
    let (ref_dir, query_dir) = (folder_of(&walks.references), folder_of(&walks.queries));
    let (pose_set, camera) = (t.pose_set.as_deref(), t.camera.as_deref());
    let mut scores = Vec::new();
    for (name, real, frames) in [("ref", &ref_dir, &walks.references), ("query", &query_dir, &walks.queries)] {
        let dir = out.join("twin").join(name);
        let req = WalkRequest { scene: &exp.render.scene, real, frames, pose_set, camera, places, out: &dir };
        scores.push(crate::twin::score_walk(&req, &mut renderer, &descriptors, |line| log(format!("twin {name}: {line}"))).map_err(twin_err)?);
    }
    let blocks_dir = out.join("twin").join("blocks");
    let req = WalkRequest { scene: &exp.render.scene, real: &query_dir, frames: &walks.queries, pose_set, camera, places, out: &blocks_dir };
    let blocks = descriptor_blocks(t, walks, &mut renderer, &req, log)?;
    if !t.fit.is_empty() {
        // Fitted on the reference walk (the pretrained descriptor's objective), tested on the query walk.
        let fit_dir = out.join("twin").join("fit");
        let req = WalkRequest { scene: &exp.render.scene, real: &ref_dir, frames: &walks.references, pose_set, camera, places, out: &fit_dir };
        // Photo textures baked with the tiles the experiment trains on.
        let tile_m = exp.render.texture_tile_m.unwrap_or(crate::twin::run::TILE_M);
        let settings = crate::twin::run::FitSettings { parts: crate::twin::run::Parts::of(&t.fit), every: 3, rounds: 6, updates: 6, tile_m };
        let fitted = crate::twin::run::fit_walk(&req, &mut renderer, &descriptors[1], settings, |line| log(format!("twin fit: {line}"))).map_err(twin_err)?;
        // The fitted scene as a user would load it (photo textures change its geometry).
        drop(renderer);
        let mut renderer = renderer_of(&fitted.fitted_scene, "[twin]")?;
        let dir = out.join("twin").join("query-fitted");
        let req = WalkRequest { scene: &fitted.fitted_scene, real: &query_dir, frames: &walks.queries, pose_set, camera, places, out: &dir };
        scores.push(crate::twin::score_walk(&req, &mut renderer, &descriptors, |line| log(format!("twin query, fitted: {line}"))).map_err(twin_err)?);
    }
    Ok((scores, blocks))
}

impl super::Workbench<'_> {
    /// The walk map: the twin the main model trains on (`scene`, the fitted one when
    /// `[render] fit` fitted it) rendered at the nominal pose of each of `frames` real
    /// frames of the `[twin]` walk pose set, through its camera (`twin::run::render_walk`),
    /// each labelled with its place (frame i of n is place ⌊places·i/n⌋, the real walks'
    /// convention) — a labelled map that follows the real walk's track, where the test
    /// renders are drawn about each place. Cached in `render-walk/` by the training
    /// render's hash, the pose set, the camera and the counts. Empty without `[twin]`.
    pub(super) fn walk_map(&mut self, scene: &Path, render_hash: &str, frames: usize, places: usize) -> Result<Vec<crate::train::data::Sample>, WorkbenchError> {
        let Some(t) = self.exp.twin.as_ref() else { return Ok(Vec::new()) };
        let (pose_set, camera) = (t.pose_set.as_deref(), t.camera.as_deref());
        let hash = super::stage::hash_of(&serde_json::json!({"render": render_hash, "pose_set": pose_set, "camera": camera, "frames": frames, "places": places}));
        self.stage("render-walk", "render the walk map", super::Stage::Render, &hash, |d, log| {
            let err = |e: TwinError| WorkbenchError::Experiment(format!("[twin] walk map: {e}"));
            let loaded = crate::scene::load(scene).map_err(|e| err(e.into()))?;
            let walk = crate::twin::run::walk_of(scene, &loaded, pose_set, camera).map_err(err)?;
            let mut renderer = renderer_of(scene, "[twin] walk map")?;
            crate::twin::run::render_walk(&mut renderer, &walk.frames, walk.camera, frames, &d.join("renders")).map_err(err)?;
            log(format!("rendered {frames} poses of `{}` through `{}`", walk.pose_set, walk.camera.name));
            Ok(())
        })?;
        let dir = self.out.join("render-walk").join("renders");
        Ok((0..frames).map(|i| crate::train::data::Sample { path: dir.join(format!("{i:07}.png")), label: PlaceSet::place_of(i, frames, places), split: "test".into(), pose: None }).collect())
    }

    /// The scene `render` renders: with `fit`, `render.scene` fitted to the `[real]`
    /// reference walk into `out/fit-PARTS/` ([`fit_scene`]); None for the scene
    /// as it is — also when `[real]` names a walk that is not there, as on a machine
    /// without the real data, where every real stage is skipped too (logged; the report's
    /// target says so).
    pub(super) fn fitted(&mut self, render: &super::experiment::Render) -> Result<Option<PathBuf>, WorkbenchError> {
        if render.fit.is_empty() {
            return Ok(None);
        }
        let exp = self.exp;
        let real = exp.real.as_ref().ok_or_else(|| WorkbenchError::Experiment("[render] fit: the twin is fitted to the reference walk of [real], which this experiment does not have".into()))?;
        if !PlaceSet::detect(&real.data) {
            (self.stages.log)(format!("fit the twin: skipped, no reference walk at {} (ref/, query/, ground_truth.csv); the scene renders as written", real.data.display()));
            return Ok(None);
        }
        let walks = PlaceSet::open(&real.data, real.on_corrupt())?;
        let parts: Vec<&str> = render.fit.iter().map(|p| p.name()).collect();
        let scene_sha = crate::dataset::manifest::sha256_hex(&std::fs::read(&render.scene).map_err(|e| super::io(&render.scene, e))?);
        let mut key = serde_json::json!({"scene": scene_sha, "parts": parts, "reference": walks.references, "twin": exp.twin.as_ref().map(|t| (&t.pose_set, &t.camera))});
        if let Some(tile_m) = render.texture_tile_m {
            key["tile_m"] = tile_m.into();
        }
        let hash = super::stage::hash_of(&key);
        let main_fit = render.scene == exp.render.scene && render.texture_tile_m == exp.render.texture_tile_m;
        let dir = if main_fit { format!("fit-{}", parts.join("-")) } else { format!("fit-{}-{}", parts.join("-"), &hash[..8]) };
        self.stage(&dir, &format!("fit the twin ({})", parts.join(", ")), super::Stage::Render, &hash, |d, log| fit_scene(exp, render, &walks, d, log))?;
        Ok(Some(self.out.join(dir).join("fitted.toml")))
    }
}

/// Fits `render.scene` to the reference walk of `walks` (`render.fit`'s parts, not the
/// camera) into `dir` (`fit.json`, `fitted.toml` and its photo textures), through the
/// `[twin]` pose set and camera when the experiment has one.
fn fit_scene(exp: &Experiment, render: &crate::workbench::experiment::Render, walks: &PlaceSet, dir: &Path, log: &mut dyn FnMut(String)) -> Result<(), WorkbenchError> {
    // `Experiment::load` refuses the camera and the layout here (their searches need the
    // descriptor).
    let parts = crate::twin::run::Parts { camera: false, layout: false, ..crate::twin::run::Parts::of(&render.fit) };
    let mut renderer = renderer_of(&render.scene, "[render] fit")?;
    let real = folder_of(&walks.references);
    let (pose_set, camera) = exp.twin.as_ref().map_or((None, None), |t| (t.pose_set.as_deref(), t.camera.as_deref()));
    let req = WalkRequest { scene: &render.scene, real: &real, frames: &walks.references, pose_set, camera, places: 1, out: dir };
    // Six rounds of each frame's search when the trajectory is fitted.
    let settings = crate::twin::run::FitSettings { parts, every: 3, rounds: 6, updates: 6, tile_m: render.texture_tile_m.unwrap_or(crate::twin::run::TILE_M) };
    crate::twin::run::fit_walk(&req, &mut renderer, &Descriptor::Hog, settings, |line| log(format!("fit: {line}"))).map_err(|e| WorkbenchError::Experiment(format!("[render] fit: {e}")))?;
    Ok(())
}

/// Each of `[twin] blocks` of the frozen network as the descriptor's layer, training-free
/// (`req`: the query walk, into `OUT/twin/blocks/`): real-to-real retrieval of the walks by
/// its grid, and the query walk's fidelity against the twin's renders at its poses.
fn descriptor_blocks(t: &TwinCheck, walks: &PlaceSet, renderer: &mut Renderer, req: &WalkRequest, log: &mut impl FnMut(String)) -> Result<Vec<BlockRow>, WorkbenchError> {
    if t.blocks.is_empty() {
        return Ok(Vec::new());
    }
    let err = |e: &dyn std::fmt::Display| WorkbenchError::Experiment(format!("[twin] blocks: {e}"));
    let descriptors: Vec<Descriptor> = t.blocks.iter().map(|&b| Descriptor::backbone(&t.weights, b, t.size)).collect::<Result<_, _>>().map_err(|e| err(&e))?;
    let score = crate::twin::score_walk(req, renderer, &descriptors, |line| log(format!("twin blocks: {line}"))).map_err(|e| err(&e))?;
    let mut rows = Vec::new();
    for (d, &block) in descriptors.iter().zip(&t.blocks) {
        let (q, r) = (d.describe(&walks.queries).map_err(|e| err(&e))?, d.describe(&walks.references).map_err(|e| err(&e))?);
        let twin = score.descriptors.iter().find(|(name, _)| *name == d.name()).map(|(_, f)| f.clone()).expect("scored with every descriptor");
        let row = BlockRow { block, grid: vpr::match_walks(&q, &r, cosine, &walks.matches), grid_centred: vpr::match_walks_centred(&q, &r, cosine, &walks.matches), twin };
        log(format!("block {block}: real R@1 grid {:.3} (centred {:.3}), twin query top-1 {:.3}", row.grid.recall_at[0], row.grid_centred.recall_at[0], row.twin.place_top1));
        rows.push(row);
    }
    Ok(rows)
}
