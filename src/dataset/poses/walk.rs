//! `kind = "walk"`: frames every `step` metres along a polyline, each traversal (and,
//! optionally, the walk backwards) a clip with its own height and sideways offset.

use super::polyline::{camera_along, frames_along, length};
use super::{polyline, positive, Clip, FramePose, PoseSet};
use crate::dataset::collide::Collider;
use crate::dataset::config::{span, RangeDef, Source, Span};
use crate::dataset::rng::stream;
use crate::dataset::DatasetError;
use crate::scene::error::SceneError;
use glam::Vec2;
use serde::{Deserialize, Serialize};
use std::ops::Range;

/// `kind = "walk"`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WalkSpec {
    /// Plan polyline `(x, z)`.
    pub path: Vec<Vec2>,
    /// Metres between frames.
    pub step: f32,
    /// Camera height (m), drawn once per traversal.
    pub height: Span,
    /// Sideways offset (m), drawn once per traversal.
    pub lateral: Span,
    /// Also walk the path backwards.
    pub both_directions: bool,
    /// Traversals per direction.
    pub traversals: u32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct WalkDef {
    path: Vec<[f64; 2]>,
    step: f64,
    height: Option<RangeDef>,
    lateral: Option<RangeDef>,
    both_directions: Option<bool>,
    traversals: Option<u32>,
}

impl WalkSpec {
    /// Reads the walk keys of a `[[pose_sets]]` table (`rest`: the table less the keys
    /// every kind shares).
    pub(super) fn parse(src: &Source, rest: &toml::Table, sp: &Range<usize>, field: &str) -> Result<Self, SceneError> {
        let f = |k: &str| format!("{field}.{k}");
        let d: WalkDef = src.parse(rest, sp, field)?;
        Ok(WalkSpec {
            path: polyline(src, sp, &f("path"), &d.path)?,
            step: positive(src, sp, &f("step"), d.step, 1e3)?,
            height: span(src, sp, &f("height"), d.height, Span::fixed(1.5), -1e4, 1e4)?,
            lateral: span(src, sp, &f("lateral"), d.lateral, Span::fixed(0.0), -1e3, 1e3)?,
            both_directions: d.both_directions.unwrap_or(false),
            traversals: d.traversals.unwrap_or(1).clamp(1, 100_000),
        })
    }

    /// The nominal walk: every frame of the first forward traversal, the height and the
    /// sideways offset at the middle of their ranges, each with its distance along the path
    /// (m) — where a recorded walk of photos is taken to have been, frame for frame
    /// (twin fidelity, `crate::twin`).
    pub fn nominal(&self) -> Vec<(crate::scene::Pose, f32)> {
        let n = frames_along(length(&self.path), self.step);
        let mid = |s: &Span| 0.5 * (s.0 + s.1);
        (0..n).map(|i| i as f32 * self.step).map(|s| (camera_along(&self.path, s, mid(&self.lateral), mid(&self.height)), s)).collect()
    }

    /// Frame `index` of the pose set `set` (this walk's): its traversal and direction, the
    /// traversal's height and lateral offset drawn from (seed, clip).
    pub(super) fn frame(&self, set: &PoseSet, seed: u64, index: u64, collider: &Collider, class_of: impl Fn(&str) -> usize) -> Result<FramePose, DatasetError> {
        let n = frames_along(length(&self.path), self.step);
        let clip_id = index / n;
        let backward = self.both_directions && clip_id >= u64::from(self.traversals);
        let mut line = self.path.clone();
        if backward {
            line.reverse();
        }
        let mut clip_rng = stream(seed, clip_id, "clip");
        let (height, lateral) = (self.height.sample(&mut clip_rng), self.lateral.sample(&mut clip_rng));
        let s = (index % n) as f32 * self.step;
        let pose = camera_along(&line, s, lateral, height);
        if !collider.is_free(pose.position, set.clearance) {
            return Err(DatasetError::Poses(format!("pose set `{}`, frame {index}: the camera at {:?} is inside or within {} m of geometry", set.name, pose.position, set.clearance)));
        }
        let class = if backward { "backward" } else { "forward" }.to_string();
        Ok(FramePose {
            class_index: class_of(&class),
            clip: Some(Clip { id: clip_id, index: index % n, name: format!("{class}#{}", clip_id % u64::from(self.traversals)) }),
            class,
            pose,
            split_key: format!("clip:{clip_id}"),
            drawn: serde_json::json!({"s": s, "height": height, "lateral": lateral}),
            rejected: 0,
        })
    }
}
