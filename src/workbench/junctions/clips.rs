//! The clips of a rendered junction set: each traversal's frames in driving order with
//! their camera poses and route, read back from the junctions' manifests; their per-frame
//! features from the frozen encoder; and the pairs of the seed's two scenarios.

use super::set::Junction;
use crate::dataset::manifest;
use crate::dataset::pairs::{self, ClipMeta, Pair};
use crate::dataset::poses::{PoseSet, PoseSetKind};
use crate::scene::Pose;
use crate::workbench::WorkbenchError;
use glam::{Quat, Vec3};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Frames per clip at most (frame ids are `clip id × MAX_FRAMES + index`).
pub const MAX_FRAMES: u64 = 1024;

/// One rendered traversal.
#[derive(Debug, Clone)]
pub struct ClipData {
    /// Unique in the set: `junction << 20 | clip id in the junction`.
    pub id: u64,
    /// Index of its junction in the set.
    pub junction: usize,
    /// Approach and exit arm.
    pub route: (usize, usize),
    /// `arm0-left#1`.
    pub name: String,
    /// Frame files in driving order.
    pub frames: Vec<PathBuf>,
    /// Camera poses of the frames.
    pub poses: Vec<Pose>,
    /// The render's own split of the clip (the encoder's train/val within train junctions).
    pub render_split: String,
}

impl ClipData {
    /// Frame `k`'s id among all frames of the set.
    pub fn frame_id(&self, k: usize) -> u64 {
        self.id * MAX_FRAMES + k as u64
    }
}

/// The clips of junction `index` rendered into `data` with pose set `set`, and the
/// camera's horizontal field of view (degrees).
pub fn read(data: &Path, index: usize, set: &PoseSet) -> Result<(Vec<ClipData>, f32), WorkbenchError> {
    let PoseSetKind::Junction(spec) = &set.kind else {
        return Err(WorkbenchError::Experiment(format!("pose set `{}` is not of kind `junction`", set.name)));
    };
    let routes = spec.routes();
    let records = manifest::read(&data.join("manifest.jsonl"))?;
    let mut hfov = 90.0;
    let mut by_clip: BTreeMap<u64, Vec<&manifest::Record>> = BTreeMap::new();
    for r in &records {
        let clip = r.clip.as_ref().ok_or_else(|| WorkbenchError::Experiment(format!("{}: frame {} has no clip", data.display(), r.id)))?;
        by_clip.entry(clip.id).or_default().push(r);
        let lens = &r.camera["intrinsics"];
        if let (Some(w), Some(fx)) = (lens["width"].as_f64(), lens["lens"]["fx"].as_f64()) {
            hfov = (2.0 * (w / 2.0 / fx).atan()).to_degrees() as f32;
        }
    }
    let mut out = Vec::with_capacity(by_clip.len());
    for (clip, mut frames) in by_clip {
        frames.sort_by_key(|r| r.clip.as_ref().map_or(0, |c| c.index));
        let route = &routes[(clip / u64::from(spec.traversals)) as usize];
        let file = |r: &manifest::Record| -> Result<PathBuf, WorkbenchError> { Ok(data.join(&r.files.get("rgb").ok_or_else(|| WorkbenchError::Experiment(format!("{}: frame {} has no rgb file", data.display(), r.id)))?.path)) };
        out.push(ClipData {
            id: ((index as u64) << 20) | clip,
            junction: index,
            route: (route.arm, route.exit),
            name: frames[0].clip.as_ref().map_or_else(String::new, |c| c.name.clone()),
            frames: frames.iter().map(|r| file(r)).collect::<Result<_, _>>()?,
            poses: frames.iter().map(|r| Pose { position: Vec3::from_array(r.pose.position), rotation: Quat::from_array(r.pose.quaternion_xyzw) }).collect(),
            render_split: frames[0].split.clone(),
        });
    }
    Ok((out, hfov))
}

/// The pair-sampling view of clips: junction splits, not render splits.
pub fn metas(clips: &[ClipData], junctions: &[Junction]) -> Vec<ClipMeta> {
    clips.iter().map(|c| ClipMeta { id: c.id, junction: c.junction, route: c.route, split: junctions[c.junction].split.clone() }).collect()
}

/// The seed's two trajectory scenarios.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scenario {
    /// Every positive and negative pair: "all combinations".
    All,
    /// Positives whose trajectories overlap and whose views overlap by at least the
    /// experiment's share, with every negative: "overlap in view and trajectory".
    Overlap,
}

impl Scenario {
    /// Both, in table order.
    pub const BOTH: [Scenario; 2] = [Scenario::All, Scenario::Overlap];

    /// Short name (`all`, `overlap`): folder names and gates.
    pub fn name(self) -> &'static str {
        match self {
            Scenario::All => "all",
            Scenario::Overlap => "overlap",
        }
    }

    /// The seed's wording.
    pub fn title(self) -> &'static str {
        match self {
            Scenario::All => "all combinations",
            Scenario::Overlap => "overlap in view and trajectory",
        }
    }
}

/// The pairs of both scenarios.
#[derive(Debug, Clone)]
pub struct ScenarioPairs {
    /// Every pair.
    pub all: Vec<Pair>,
    /// Overlapping positives and every negative.
    pub overlap: Vec<Pair>,
    /// Each positive's view overlap (both ways averaged).
    pub views: HashMap<(u64, u64), f32>,
}

/// The pairs of each scenario: all pairs, and those whose positives overlap in view
/// (mean of both ways of [`pairs::view_overlap`] at least `min_view`) and trajectory.
pub fn scenarios(clips: &[ClipData], all: Vec<Pair>, hfov_deg: f32, min_view: f32) -> ScenarioPairs {
    let by_id: HashMap<u64, &ClipData> = clips.iter().map(|c| (c.id, c)).collect();
    let mut views = HashMap::new();
    for p in all.iter().filter(|p| p.same) {
        let (a, b) = (&by_id[&p.clips.0].poses, &by_id[&p.clips.1].poses);
        let v = 0.5 * (pairs::view_overlap(a, b, hfov_deg, 30.0, 1.0) + pairs::view_overlap(b, a, hfov_deg, 30.0, 1.0));
        views.insert(p.clips, v);
    }
    let overlap = all.iter().filter(|p| !p.same || (p.relation.is_some_and(|r| r.trajectories_overlap()) && views[&p.clips] >= min_view)).cloned().collect();
    ScenarioPairs { all, overlap, views }
}
