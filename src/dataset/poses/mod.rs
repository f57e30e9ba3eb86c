//! Pose sets: where the camera goes for each frame of a training set, and which class
//! the frame belongs to. Frame `i` of a pose set depends only on `(seed, i)`.
//!
//! Kinds: views of a target (K directions), places or orientations along a path,
//! junction trajectories (every approach arm and manoeuvre), walks along a polyline, and
//! explicit poses from a CSV file. Random poses that would put the camera inside or too
//! close to geometry are rejected and drawn again from the same generator.
//!
//! One file per kind as the kinds grow: `junction.rs` (routes, parsing and frames),
//! `walk.rs`, `explicit.rs` (CSV poses), and `polyline.rs` (the plan geometry paths,
//! walks and drives share); the target and path kinds still live here.

use super::collide::Collider;
use super::config::{span, RangeDef, Source, Span};
use super::rng::{stream, unit_hash};
use super::DatasetError;
use crate::scene::error::SceneError;
use crate::scene::Pose;
use glam::{Vec2, Vec3};
use serde::{Deserialize, Serialize};
use std::ops::Range;

mod explicit;
mod junction;
mod polyline;
mod walk;

pub use explicit::{read_csv, ExplicitPose};
pub use junction::{ClassBy, JunctionSpec, Route};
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
    /// Poses listed in a CSV file.
    Explicit(Vec<ExplicitPose>),
}

/// `kind = "target"`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TargetSpec {
    /// The point looked at (m).
    pub target: Vec3,
    /// Azimuth of each class: direction from the target to the camera (degrees; 0 =
    /// north = −Z, 90 = east = +X, as for the sun).
    pub azimuths_deg: Vec<f32>,
    /// Viewing-angle offset range about each class azimuth (degrees).
    pub offset_deg: Span,
    /// Horizontal distance from the target (m).
    pub distance: Span,
    /// Camera height above the floor (world y, m).
    pub height: Span,
    /// Aim jitter: yaw/pitch offsets from looking exactly at the target (degrees).
    pub aim_deg: Span,
    /// Frames per class.
    pub per_class: u64,
}

/// How a path pose set labels its frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PathClasses {
    /// The path is cut into equal-length places; the camera heads along the path.
    Places,
    /// Each class is a heading relative to the path direction.
    Orientations,
}

/// `kind = "path"`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PathSpec {
    /// Plan polyline `(x, z)`.
    pub path: Vec<Vec2>,
    /// Places or orientations.
    pub classes: PathClasses,
    /// Number of places (for `places`).
    pub places: usize,
    /// Heading of each orientation class relative to the path direction (degrees).
    pub yaws_deg: Vec<f32>,
    /// Left/right swing about the class heading (degrees).
    pub swing_deg: Span,
    /// Pitch range (degrees).
    pub pitch_deg: Span,
    /// Camera height (m).
    pub height: Span,
    /// Sideways offset from the path (m, + is to the right of the path direction).
    pub lateral: Span,
    /// Frames per class.
    pub per_class: u64,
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
struct TargetDef {
    target: [f64; 3],
    directions: Option<u32>,
    first_azimuth_deg: Option<f64>,
    azimuths_deg: Option<Vec<f64>>,
    offset_deg: Option<RangeDef>,
    distance: RangeDef,
    height: Option<RangeDef>,
    aim_deg: Option<RangeDef>,
    per_class: u64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PathDef {
    path: Vec<[f64; 2]>,
    classes: PathClasses,
    places: Option<usize>,
    orientations: Option<usize>,
    yaws_deg: Option<Vec<f64>>,
    swing_deg: Option<RangeDef>,
    pitch_deg: Option<RangeDef>,
    height: Option<RangeDef>,
    lateral: Option<RangeDef>,
    per_class: u64,
}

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
            "target" => {
                let d: TargetDef = src.parse(&rest, sp, field)?;
                let azimuths_deg = match (d.azimuths_deg, d.directions) {
                    (Some(list), None) if !list.is_empty() && list.len() <= 360 => list.iter().map(|a| *a as f32).collect(),
                    (None, Some(n)) if (1..=360).contains(&n) => (0..n).map(|k| d.first_azimuth_deg.unwrap_or(0.0) as f32 + k as f32 * 360.0 / n as f32).collect(),
                    _ => return Err(src.err(sp, &f("directions"), "give either `directions` (1..=360) or a non-empty `azimuths_deg` list")),
                };
                PoseSetKind::Target(TargetSpec {
                    target: Vec3::new(d.target[0] as f32, d.target[1] as f32, d.target[2] as f32),
                    azimuths_deg,
                    offset_deg: span(src, sp, &f("offset_deg"), d.offset_deg, Span(-10.0, 10.0), -180.0, 180.0)?,
                    distance: span(src, sp, &f("distance"), Some(d.distance), Span::fixed(2.0), 0.05, 1e4)?,
                    height: span(src, sp, &f("height"), d.height, Span(1.0, 1.6), -1e4, 1e4)?,
                    aim_deg: span(src, sp, &f("aim_deg"), d.aim_deg, Span::fixed(0.0), -45.0, 45.0)?,
                    per_class: d.per_class,
                })
            }
            "path" => {
                let d: PathDef = src.parse(&rest, sp, field)?;
                let path = polyline(src, sp, &f("path"), &d.path)?;
                let yaws_deg: Vec<f32> = match (d.classes, d.yaws_deg, d.orientations) {
                    (PathClasses::Orientations, Some(list), None) if !list.is_empty() => list.iter().map(|a| *a as f32).collect(),
                    (PathClasses::Orientations, None, Some(n)) if (1..=360).contains(&n) => (0..n).map(|k| k as f32 * 360.0 / n as f32).collect(),
                    (PathClasses::Orientations, ..) => return Err(src.err(sp, &f("orientations"), "orientation classes need `orientations` (1..=360) or a `yaws_deg` list")),
                    (PathClasses::Places, ..) => vec![0.0],
                };
                let places = match d.classes {
                    PathClasses::Places => d.places.filter(|n| (1..=100_000).contains(n)).ok_or_else(|| src.err(sp, &f("places"), "place classes need `places` in 1..=100000"))?,
                    PathClasses::Orientations => 1,
                };
                PoseSetKind::Path(PathSpec {
                    path,
                    classes: d.classes,
                    places,
                    yaws_deg,
                    swing_deg: span(src, sp, &f("swing_deg"), d.swing_deg, Span(-10.0, 10.0), -180.0, 180.0)?,
                    pitch_deg: span(src, sp, &f("pitch_deg"), d.pitch_deg, Span::fixed(0.0), -89.0, 89.0)?,
                    height: span(src, sp, &f("height"), d.height, Span(1.0, 1.2), -1e4, 1e4)?,
                    lateral: span(src, sp, &f("lateral"), d.lateral, Span::fixed(0.0), -1e3, 1e3)?,
                    per_class: d.per_class,
                })
            }
            "junction" => PoseSetKind::Junction(JunctionSpec::parse(src, &rest, sp, field)?),
            "walk" => PoseSetKind::Walk(WalkSpec::parse(src, &rest, sp, field)?),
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
            PoseSetKind::Path(p) => p.per_class.saturating_mul(if p.classes == PathClasses::Places { p.places } else { p.yaws_deg.len() } as u64),
            PoseSetKind::Junction(j) => j.routes().iter().map(|r| r.frames(j.step)).sum::<u64>() * u64::from(j.traversals),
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
            _ => return Err(format!("pose set `{}` is a sequence or a list; --per-class applies to target and path pose sets", self.name)),
        }
        if n == 0 || self.len() > MAX_FRAMES {
            return Err(format!("--per-class {n} gives {} frames; between 1 and {MAX_FRAMES} are allowed", self.len()));
        }
        Ok(self)
    }

    /// Frame `index`: its class, pose, clip and split key, from `(seed, index)` only.
    pub fn frame(&self, seed: u64, index: u64, collider: &Collider) -> Result<FramePose, DatasetError> {
        let classes = self.classes();
        let class_of = |name: &str| classes.iter().position(|c| c == name).unwrap_or(0);
        let mut rng = stream(seed, index, "pose");
        let cell = |p: Vec3| {
            let c = (p / self.split_cell).floor();
            format!("cell:{}:{}:{}", c.x as i64, c.y as i64, c.z as i64)
        };
        let sample = |rng: &mut rand_pcg::Pcg64, draw: &dyn Fn(&mut rand_pcg::Pcg64) -> (Pose, serde_json::Value)| -> Result<(Pose, serde_json::Value, u32), DatasetError> {
            for attempt in 0..MAX_ATTEMPTS {
                let (pose, drawn) = draw(rng);
                if collider.is_free(pose.position, self.clearance) {
                    return Ok((pose, drawn, attempt));
                }
            }
            Err(DatasetError::Poses(format!("pose set `{}`, frame {index}: no free camera position in {MAX_ATTEMPTS} draws (every draw was inside or within {} m of geometry)", self.name, self.clearance)))
        };
        match &self.kind {
            PoseSetKind::Target(t) => {
                let k = (index / t.per_class) as usize;
                let draw = |rng: &mut rand_pcg::Pcg64| {
                    let offset = t.offset_deg.sample(rng);
                    let distance = t.distance.sample(rng);
                    let height = t.height.sample(rng);
                    let (aim_yaw, aim_pitch) = (t.aim_deg.sample(rng), t.aim_deg.sample(rng));
                    let az = (t.azimuths_deg[k] + offset).to_radians();
                    let eye = Vec3::new(t.target.x + distance * az.sin(), height, t.target.z - distance * az.cos());
                    let look = Pose::look_at(eye, t.target);
                    let (yaw, pitch, _) = look.ypr_deg();
                    let pose = Pose::from_ypr_deg(eye, yaw + aim_yaw, pitch + aim_pitch, 0.0);
                    (pose, serde_json::json!({"azimuth_deg": t.azimuths_deg[k] + offset, "offset_deg": offset, "distance": distance, "height": height, "aim_deg": [aim_yaw, aim_pitch]}))
                };
                let (pose, drawn, rejected) = sample(&mut rng, &draw)?;
                Ok(FramePose { class: classes[k].clone(), class_index: k, split_key: cell(pose.position), pose, clip: None, drawn, rejected })
            }
            PoseSetKind::Path(p) => {
                let k = (index / p.per_class) as usize;
                let total = length(&p.path);
                let (s_range, yaw_class) = match p.classes {
                    PathClasses::Places => (Span(total * k as f32 / p.places as f32, total * (k + 1) as f32 / p.places as f32), 0.0),
                    PathClasses::Orientations => (Span(0.0, total), p.yaws_deg[k]),
                };
                let draw = |rng: &mut rand_pcg::Pcg64| {
                    let s = s_range.sample(rng);
                    let (lateral, height) = (p.lateral.sample(rng), p.height.sample(rng));
                    let (swing, pitch) = (p.swing_deg.sample(rng), p.pitch_deg.sample(rng));
                    let (at, dir) = point_at(&p.path, s);
                    let plan = at + right_of(dir) * lateral;
                    let yaw = heading_deg(dir) + yaw_class + swing;
                    let pose = Pose::from_ypr_deg(Vec3::new(plan.x, height, plan.y), yaw, pitch, 0.0);
                    (pose, serde_json::json!({"s": s, "lateral": lateral, "height": height, "swing_deg": swing, "pitch_deg": pitch, "yaw_deg": yaw}))
                };
                let (pose, drawn, rejected) = sample(&mut rng, &draw)?;
                Ok(FramePose { class: classes[k].clone(), class_index: k, split_key: cell(pose.position), pose, clip: None, drawn, rejected })
            }
            PoseSetKind::Junction(j) => j.frame(self, seed, index, collider, class_of),
            PoseSetKind::Walk(w) => w.frame(self, seed, index, collider, class_of),
            PoseSetKind::Explicit(rows) => {
                let row = rows.get(index as usize).ok_or_else(|| DatasetError::Poses(format!("pose set `{}` has {} rows; frame {index} does not exist", self.name, rows.len())))?;
                let clip = row.clip.map(|id| Clip { id, index: rows[..index as usize].iter().filter(|r| r.clip == Some(id)).count() as u64, name: format!("clip{id}") });
                Ok(FramePose {
                    class_index: class_of(&row.class),
                    class: row.class.clone(),
                    pose: row.pose,
                    split_key: clip.as_ref().map_or_else(|| cell(row.pose.position), |c| format!("clip:{}", c.id)),
                    clip,
                    drawn: serde_json::json!({"row": index}),
                    rejected: 0,
                })
            }
        }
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
