//! Pose sets: where the camera goes for each frame of a training set, and which class
//! the frame belongs to. Frame `i` of a pose set depends only on `(seed, i)`.
//!
//! Kinds: views of a target (K directions), places or orientations along a path,
//! junction trajectories (every approach arm and manoeuvre), walks along a polyline,
//! places, headings, views and junctions from the spaces of an IFC model, and explicit
//! poses from a CSV file. Random poses that would put the camera inside or too
//! close to geometry are rejected and drawn again from the same generator.
//!
//! One file per kind: `target.rs`, `path.rs`, `junction.rs` (routes, parsing and frames),
//! `walk.rs`, `space.rs` (IFC spaces), `explicit.rs` (CSV poses); `polyline.rs` holds the plan geometry paths,
//! walks and drives share. This file holds what every kind shares: the common keys,
//! labels, frame counts, rejection of blocked cameras and splits.

use super::collide::Collider;
use super::config::Source;
use super::rng::{stream, unit_hash};
use super::DatasetError;
use crate::scene::error::SceneError;
use crate::scene::Pose;
use glam::{Vec2, Vec3};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use std::ops::Range;

mod explicit;
mod junction;
mod path;
mod polyline;
mod space;
mod target;
mod walk;

pub use explicit::{read_csv, ExplicitPose};
pub use junction::{ClassBy, JunctionSpec, Route};
pub use path::{PathClasses, PathSpec};
pub use space::{SpaceArea, SpaceClasses, SpaceSpec};
pub use target::TargetSpec;
pub use polyline::{heading_deg, length, point_at, right_of};
pub use walk::WalkSpec;
use polyline::frames_along;

/// Most frames one pose set may describe.
pub const MAX_FRAMES: u64 = 100_000_000;
/// Draws before a random pose set gives up finding a free camera position.
const MAX_ATTEMPTS: u32 = 200;

/// A named set of camera poses with class labels.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PoseSet {
    /// Name (unique in its file).
    pub name: String,
    /// Scene camera whose lens and image size the frames use (`None`: the default camera).
    pub camera: Option<String>,
    /// Minimum distance from the camera to any surface (m).
    pub clearance: f32,
    /// Side of the position grid whose cells are assigned to splits (m).
    pub split_cell: f32,
    /// What generates the poses.
    pub kind: PoseSetKind,
    /// The mount of the camera the set renders through ([`crate::scene::CameraSpec::mount`],
    /// set by [`PoseSet::mounted`]; the identity as read): every frame's pose is the drawn
    /// rig pose followed by it, and a draw is free when the mounted camera is.
    #[serde(skip_serializing_if = "Pose::is_identity")]
    pub mount: Pose,
}

/// The pose generators.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum PoseSetKind {
    /// Views of a target from `directions` evenly spaced azimuths.
    Target(TargetSpec),
    /// Positions along a polyline, in place or orientation classes.
    Path(PathSpec),
    /// Smooth drives through a road junction: every approach arm and manoeuvre.
    Junction(JunctionSpec),
    /// Walks along a polyline at a fixed step.
    Walk(WalkSpec),
    /// Places, headings, views or junctions from the spaces of an IFC model.
    Space(SpaceSpec),
    /// Poses listed in a CSV file.
    Explicit(Vec<ExplicitPose>),
}

/// A frame's place in a sequence.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Clip {
    /// Traversal number, unique in the pose set.
    pub id: u64,
    /// Frame number within the traversal, from 0, in driving order.
    pub index: u64,
    /// What the traversal is (`arm0-left#1`, `forward#0`).
    pub name: String,
}

/// Everything the pose set decides about one frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FramePose {
    /// Class label.
    pub class: String,
    /// Index of the class in [`PoseSet::classes`].
    pub class_index: usize,
    /// The camera pose.
    pub pose: Pose,
    /// Sequence membership (trajectories, walks, CSV files with clips).
    pub clip: Option<Clip>,
    /// The leakage unit: frames with the same key always share a split (a grid cell of
    /// positions, or a clip).
    pub split_key: String,
    /// Values drawn for this pose (offsets, distances, path position...), for the manifest.
    pub drawn: serde_json::Value,
    /// Draws rejected because the camera was inside or too close to geometry.
    pub rejected: u32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Common {
    name: String,
    kind: String,
    camera: Option<String>,
    clearance: Option<f64>,
    split_cell: Option<f64>,
}

const COMMON: [&str; 5] = ["name", "kind", "camera", "clearance", "split_cell"];

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CsvDef {
    file: String,
}

fn without_common(table: &toml::Table) -> toml::Table {
    table.iter().filter(|(k, _)| !COMMON.contains(&k.as_str())).map(|(k, v)| (k.clone(), v.clone())).collect()
}

/// A plan polyline of at least two finite points, no two consecutive ones within 1 mm,
/// from `points`; else an error naming `field`.
pub(super) fn polyline(src: &Source, span: &Range<usize>, field: &str, points: &[[f64; 2]]) -> Result<Vec<Vec2>, SceneError> {
    let pts: Vec<Vec2> = points.iter().map(|p| Vec2::new(p[0] as f32, p[1] as f32)).collect();
    if pts.len() < 2 || pts.iter().any(|p| !p.is_finite()) {
        return Err(src.err(span, field, "needs at least two finite [x, z] points"));
    }
    if pts.windows(2).any(|w| w[0].distance(w[1]) < 1e-3) {
        return Err(src.err(span, field, "has two consecutive points closer than 1 mm"));
    }
    Ok(pts)
}

/// `v` as a positive f32 no larger than `max`, else an error naming `field`.
pub(super) fn positive(src: &Source, span: &Range<usize>, field: &str, v: f64, max: f64) -> Result<f32, SceneError> {
    if !(v.is_finite() && v > 0.0 && v <= max) {
        return Err(src.err(span, field, format!("must be a number in (0, {max}], got {v}")));
    }
    Ok(v as f32)
}

impl PoseSet {
    /// Reads one `[[pose_sets]]` table.
    pub fn from_table(src: &Source, table: &toml::Table, sp: &Range<usize>, field: &str) -> Result<Self, SceneError> {
        let common_table: toml::Table = table.iter().filter(|(k, _)| COMMON.contains(&k.as_str())).map(|(k, v)| (k.clone(), v.clone())).collect();
        let common: Common = src.parse(&common_table, sp, field)?;
        let rest = without_common(table);
        let f = |k: &str| format!("{field}.{k}");
        let kind = match common.kind.as_str() {
            "target" => PoseSetKind::Target(TargetSpec::parse(src, &rest, sp, field)?),
            "path" => PoseSetKind::Path(PathSpec::parse(src, &rest, sp, field)?),
            "junction" => PoseSetKind::Junction(JunctionSpec::parse(src, &rest, sp, field)?),
            "walk" => PoseSetKind::Walk(WalkSpec::parse(src, &rest, sp, field)?),
            "space" => PoseSetKind::Space(SpaceSpec::parse(src, &rest, sp, field)?),
            "csv" => {
                let d: CsvDef = src.parse(&rest, sp, field)?;
                PoseSetKind::Explicit(read_csv(&src.resolve(&d.file), &common.name)?)
            }
            other => return Err(src.err(sp, &f("kind"), format!("unknown pose-set kind `{other}` (expected one of {})", PoseSetKind::KINDS))),
        };
        let set = PoseSet {
            name: common.name,
            camera: common.camera,
            clearance: common.clearance.map_or(Ok(0.15), |c| if (0.0..=10.0).contains(&c) { Ok(c as f32) } else { Err(src.err(sp, &f("clearance"), "must be in [0, 10] m")) })?,
            split_cell: common.split_cell.map_or(Ok(1.0), |c| if c > 0.0 && c <= 1e4 { Ok(c as f32) } else { Err(src.err(sp, &f("split_cell"), "must be in (0, 10000] m")) })?,
            kind,
            mount: Pose::IDENTITY,
        };
        let n = set.len();
        if n == 0 || n > MAX_FRAMES {
            return Err(src.err(sp, field, format!("describes {n} frames; between 1 and {MAX_FRAMES} are allowed")));
        }
        Ok(set)
    }

    /// The class labels, in index order.
    pub fn classes(&self) -> Vec<String> {
        match &self.kind {
            PoseSetKind::Target(t) => (0..t.azimuths_deg.len()).map(|k| format!("dir{k}")).collect(),
            PoseSetKind::Path(p) => match p.classes {
                PathClasses::Places => (0..p.places).map(|k| format!("place{k:03}")).collect(),
                PathClasses::Orientations => (0..p.yaws_deg.len()).map(|k| format!("orient{k}")).collect(),
            },
            PoseSetKind::Junction(j) => {
                let mut names: Vec<String> = Vec::new();
                for r in j.routes() {
                    let c = j.class_of(&self.name, &r);
                    if !names.contains(&c) {
                        names.push(c);
                    }
                }
                names
            }
            PoseSetKind::Walk(w) => if w.both_directions { vec!["forward".into(), "backward".into()] } else { vec!["forward".into()] },
            PoseSetKind::Space(s) => s.labels(),
            PoseSetKind::Explicit(rows) => {
                let mut names: Vec<String> = Vec::new();
                for r in rows {
                    if !names.contains(&r.class) {
                        names.push(r.class.clone());
                    }
                }
                names
            }
        }
    }

    /// Number of frames.
    pub fn len(&self) -> u64 {
        match &self.kind {
            PoseSetKind::Target(t) => t.per_class.saturating_mul(t.azimuths_deg.len() as u64),
            PoseSetKind::Path(p) => p.per_class.saturating_mul(p.class_count() as u64),
            PoseSetKind::Space(s) => s.per_class.saturating_mul(s.labels().len() as u64),
            PoseSetKind::Junction(j) => j.routes().iter().map(|r| r.frames(j.step, j.frames)).sum::<u64>() * u64::from(j.traversals),
            PoseSetKind::Walk(w) => frames_along(length(&w.path), w.step) * u64::from(w.traversals) * if w.both_directions { 2 } else { 1 },
            PoseSetKind::Explicit(rows) => rows.len() as u64,
        }
    }

    /// Always false: a pose set has at least one frame.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Replaces the per-class count of a class-based pose set (`--per-class`); sequences
    /// and CSV files keep their own length.
    pub fn with_per_class(mut self, n: u64) -> Result<Self, String> {
        match &mut self.kind {
            PoseSetKind::Target(t) => t.per_class = n,
            PoseSetKind::Path(p) => p.per_class = n,
            PoseSetKind::Space(s) => s.per_class = n,
            _ => return Err(format!("pose set `{}` is a sequence or a list; --per-class applies to target, path and space pose sets", self.name)),
        }
        if n == 0 || self.len() > MAX_FRAMES {
            return Err(format!("--per-class {n} gives {} frames; between 1 and {MAX_FRAMES} are allowed", self.len()));
        }
        Ok(self)
    }

    /// The nominal frames of a `walk` set ([`WalkSpec::nominal`]: the first forward
    /// traversal at the middle of its height and offset ranges), each with its distance
    /// along the path; None for other kinds.
    pub fn nominal_walk(&self) -> Option<Vec<(Pose, f32)>> {
        match &self.kind {
            PoseSetKind::Walk(w) => Some(w.nominal().into_iter().map(|(pose, s)| (pose.then(&self.mount), s)).collect()),
            _ => None,
        }
    }

    /// This set rendering through a camera with `mount` on the rig.
    pub fn mounted(self, mount: Pose) -> Self {
        PoseSet { mount, ..self }
    }

    /// Frame `index`: its class, pose, clip and split key, from `(seed, index)` only.
    pub fn frame(&self, seed: u64, index: u64, collider: &Collider) -> Result<FramePose, DatasetError> {
        let mut frame = self.rig_frame(seed, index, collider)?;
        frame.pose = frame.pose.then(&self.mount);
        Ok(frame)
    }

    /// Frame `index` with the rig's pose, before the camera's mount.
    fn rig_frame(&self, seed: u64, index: u64, collider: &Collider) -> Result<FramePose, DatasetError> {
        let classes = self.classes();
        let class_of = |name: &str| classes.iter().position(|c| c == name).unwrap_or(0);
        let mut rng = stream(seed, index, "pose");
        match &self.kind {
            PoseSetKind::Target(t) => t.frame(self, &mut rng, index, collider, &classes),
            PoseSetKind::Path(p) => p.frame(self, &mut rng, index, collider, &classes),
            PoseSetKind::Space(s) => s.frame(self, &mut rng, index, collider, &classes),
            PoseSetKind::Junction(j) => j.frame(self, seed, index, collider, class_of),
            PoseSetKind::Walk(w) => w.frame(self, seed, index, collider, class_of),
            PoseSetKind::Explicit(rows) => {
                let row = rows.get(index as usize).ok_or_else(|| DatasetError::Poses(format!("pose set `{}` has {} rows; frame {index} does not exist", self.name, rows.len())))?;
                let clip = row.clip.map(|id| Clip { id, index: rows[..index as usize].iter().filter(|r| r.clip == Some(id)).count() as u64, name: format!("clip{id}") });
                Ok(FramePose {
                    class_index: class_of(&row.class),
                    class: row.class.clone(),
                    pose: row.pose,
                    split_key: clip.as_ref().map_or_else(|| self.cell_key(row.pose.position), |c| format!("clip:{}", c.id)),
                    clip,
                    drawn: serde_json::json!({"row": index}),
                    rejected: 0,
                })
            }
        }
    }

    /// The split key of a free-standing frame at `p`: its cell of the split grid.
    pub(super) fn cell_key(&self, p: Vec3) -> String {
        let c = (p / self.split_cell).floor();
        format!("cell:{}:{}:{}", c.x as i64, c.y as i64, c.z as i64)
    }

    /// A pose from `draw`, drawn again from the same generator while the camera is inside
    /// or within the clearance of geometry or `draw` itself rejects it (returns `None`), at
    /// most [`MAX_ATTEMPTS`] draws; with the values drawn and the number of rejected draws.
    /// Frame `index` only names the frame in errors.
    pub(super) fn draw_free(&self, rng: &mut Pcg64, index: u64, collider: &Collider, draw: &dyn Fn(&mut Pcg64) -> Option<(Pose, serde_json::Value)>) -> Result<(Pose, serde_json::Value, u32), DatasetError> {
        for attempt in 0..MAX_ATTEMPTS {
            if let Some((pose, drawn)) = draw(rng).filter(|(pose, _)| collider.is_free(pose.then(&self.mount).position, self.clearance)) {
                return Ok((pose, drawn, attempt));
            }
        }
        let extra = if matches!(self.kind, PoseSetKind::Space(_)) { ", or had no floor under it" } else { "" };
        Err(DatasetError::Poses(format!("pose set `{}`, frame {index}: no free camera position in {MAX_ATTEMPTS} draws (every draw was inside or within {} m of geometry{extra})", self.name, self.clearance)))
    }

    /// Number of clips of a sequence pose set (junction, walk), known before rendering.
    pub fn clip_count(&self) -> Option<u64> {
        match &self.kind {
            PoseSetKind::Junction(j) => Some(j.routes().len() as u64 * u64::from(j.traversals)),
            PoseSetKind::Walk(w) => Some(u64::from(w.traversals) * if w.both_directions { 2 } else { 1 }),
            _ => None,
        }
    }

    /// The split of a frame from its split key. Frames that share a key share a split,
    /// so no grid cell of positions and no clip is in two splits. Clips of a sequence
    /// pose set are ranked by a hash of (seed, clip) and cut by the fractions, so even a
    /// few clips fill every split with a non-zero fraction; grid cells (not known in
    /// advance) compare their hash with the cumulative fractions.
    pub fn split_of(&self, seed: u64, split_key: &str, fractions: [f32; 3]) -> &'static str {
        let u = match (self.clip_count(), split_key.strip_prefix("clip:").and_then(|c| c.parse::<u64>().ok())) {
            (Some(n), Some(clip)) if n >= 3 => {
                let mine = unit_hash(seed, split_key);
                let rank = (0..n).filter(|c| { let h = unit_hash(seed, &format!("clip:{c}")); h < mine || (h == mine && *c < clip) }).count();
                // Whole clips per split, at least one for each non-zero fraction.
                let share = |f: f32| ((f as f64 * n as f64).round() as u64).max(u64::from(f > 0.0));
                let (val, test) = (share(fractions[1]), share(fractions[2]));
                let train = n.saturating_sub(val + test);
                let rank = rank as u64;
                return if rank < train { "train" } else if rank < train + val { "val" } else { "test" };
            }
            _ => unit_hash(seed, split_key),
        };
        if u < fractions[0] as f64 {
            "train"
        } else if u < (fractions[0] + fractions[1]) as f64 {
            "val"
        } else {
            "test"
        }
    }
}
