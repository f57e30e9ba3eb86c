//! `kind = "path"`: positions along a plan polyline, labelled by place (the line cut into
//! equal lengths, the camera heading along it) or by orientation (a heading relative to
//! the line), with random swing, pitch, height and sideways offset.

use super::polyline::{heading_deg, length, point_at, right_of};
use super::{polyline, FramePose, PoseSet};
use crate::dataset::collide::Collider;
use crate::dataset::config::{span, RangeDef, Source, Span};
use crate::dataset::DatasetError;
use crate::scene::error::SceneError;
use crate::scene::Pose;
use glam::{Vec2, Vec3};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use std::ops::Range;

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

/// The heading of each orientation class (degrees): a `yaws_deg` list or `orientations`
/// evenly spaced ones; an error naming `field.orientations` if neither (or both) is given.
pub(super) fn orientation_yaws(src: &Source, sp: &Range<usize>, field: &str, list: Option<Vec<f64>>, count: Option<usize>) -> Result<Vec<f32>, SceneError> {
    match (list, count) {
        (Some(list), None) if !list.is_empty() && list.len() <= 360 => Ok(list.iter().map(|a| *a as f32).collect()),
        (None, Some(n)) if (1..=360).contains(&n) => Ok((0..n).map(|k| k as f32 * 360.0 / n as f32).collect()),
        _ => Err(src.err(sp, &format!("{field}.orientations"), "orientation classes need `orientations` (1..=360) or a `yaws_deg` list")),
    }
}

impl PathSpec {
    /// Reads the path keys of a `[[pose_sets]]` table (`rest`: the table less the keys
    /// every kind shares).
    pub(super) fn parse(src: &Source, rest: &toml::Table, sp: &Range<usize>, field: &str) -> Result<Self, SceneError> {
        let f = |k: &str| format!("{field}.{k}");
        let d: PathDef = src.parse(rest, sp, field)?;
        let path = polyline(src, sp, &f("path"), &d.path)?;
        let yaws_deg = match d.classes {
            PathClasses::Orientations => orientation_yaws(src, sp, field, d.yaws_deg, d.orientations)?,
            PathClasses::Places => vec![0.0],
        };
        let places = match d.classes {
            PathClasses::Places => d.places.filter(|n| (1..=100_000).contains(n)).ok_or_else(|| src.err(sp, &f("places"), "place classes need `places` in 1..=100000"))?,
            PathClasses::Orientations => 1,
        };
        Ok(PathSpec {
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

    /// Number of classes: places, or orientations.
    pub(super) fn class_count(&self) -> usize {
        match self.classes {
            PathClasses::Places => self.places,
            PathClasses::Orientations => self.yaws_deg.len(),
        }
    }

    /// Frame `index` of `set` (this path's), drawn from `rng` until the camera is free.
    pub(super) fn frame(&self, set: &PoseSet, rng: &mut Pcg64, index: u64, collider: &Collider, classes: &[String]) -> Result<FramePose, DatasetError> {
        let k = (index / self.per_class) as usize;
        let total = length(&self.path);
        let (s_range, yaw_class) = match self.classes {
            PathClasses::Places => (Span(total * k as f32 / self.places as f32, total * (k + 1) as f32 / self.places as f32), 0.0),
            PathClasses::Orientations => (Span(0.0, total), self.yaws_deg[k]),
        };
        let draw = |rng: &mut Pcg64| {
            let s = s_range.sample(rng);
            let (lateral, height) = (self.lateral.sample(rng), self.height.sample(rng));
            let (swing, pitch) = (self.swing_deg.sample(rng), self.pitch_deg.sample(rng));
            let (at, dir) = point_at(&self.path, s);
            let plan = at + right_of(dir) * lateral;
            let yaw = heading_deg(dir) + yaw_class + swing;
            let pose = Pose::from_ypr_deg(Vec3::new(plan.x, height, plan.y), yaw, pitch, 0.0);
            Some((pose, serde_json::json!({"s": s, "lateral": lateral, "height": height, "swing_deg": swing, "pitch_deg": pitch, "yaw_deg": yaw})))
        };
        let (pose, drawn, rejected) = set.draw_free(rng, index, collider, &draw)?;
        Ok(FramePose { class: classes[k].clone(), class_index: k, split_key: set.cell_key(pose.position), pose, clip: None, drawn, rejected })
    }
}
