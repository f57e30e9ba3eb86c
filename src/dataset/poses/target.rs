//! `kind = "target"`: views of a point from evenly spaced (or listed) azimuths, one class
//! per direction, with random distance, height, viewing-angle and aim offsets.

use super::{FramePose, PoseSet};
use crate::dataset::collide::Collider;
use crate::dataset::config::{span, RangeDef, Source, Span};
use crate::dataset::DatasetError;
use crate::scene::error::SceneError;
use crate::scene::Pose;
use glam::Vec3;
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use std::ops::Range;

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

impl TargetSpec {
    /// Reads the target keys of a `[[pose_sets]]` table (`rest`: the table less the keys
    /// every kind shares).
    pub(super) fn parse(src: &Source, rest: &toml::Table, sp: &Range<usize>, field: &str) -> Result<Self, SceneError> {
        let f = |k: &str| format!("{field}.{k}");
        let d: TargetDef = src.parse(rest, sp, field)?;
        let azimuths_deg = match (d.azimuths_deg, d.directions) {
            (Some(list), None) if !list.is_empty() && list.len() <= 360 => list.iter().map(|a| *a as f32).collect(),
            (None, Some(n)) if (1..=360).contains(&n) => (0..n).map(|k| d.first_azimuth_deg.unwrap_or(0.0) as f32 + k as f32 * 360.0 / n as f32).collect(),
            _ => return Err(src.err(sp, &f("directions"), "give either `directions` (1..=360) or a non-empty `azimuths_deg` list")),
        };
        Ok(TargetSpec {
            target: Vec3::new(d.target[0] as f32, d.target[1] as f32, d.target[2] as f32),
            azimuths_deg,
            offset_deg: span(src, sp, &f("offset_deg"), d.offset_deg, Span(-10.0, 10.0), -180.0, 180.0)?,
            distance: span(src, sp, &f("distance"), Some(d.distance), Span::fixed(2.0), 0.05, 1e4)?,
            height: span(src, sp, &f("height"), d.height, Span(1.0, 1.6), -1e4, 1e4)?,
            aim_deg: span(src, sp, &f("aim_deg"), d.aim_deg, Span::fixed(0.0), -45.0, 45.0)?,
            per_class: d.per_class,
        })
    }

    /// Frame `index` of `set` (this target's), drawn from `rng` until the camera is free.
    pub(super) fn frame(&self, set: &PoseSet, rng: &mut Pcg64, index: u64, collider: &Collider, classes: &[String]) -> Result<FramePose, DatasetError> {
        let k = (index / self.per_class) as usize;
        let draw = |rng: &mut Pcg64| {
            let offset = self.offset_deg.sample(rng);
            let distance = self.distance.sample(rng);
            let height = self.height.sample(rng);
            let (aim_yaw, aim_pitch) = (self.aim_deg.sample(rng), self.aim_deg.sample(rng));
            let az = (self.azimuths_deg[k] + offset).to_radians();
            let eye = Vec3::new(self.target.x + distance * az.sin(), height, self.target.z - distance * az.cos());
            let (yaw, pitch, _) = Pose::look_at(eye, self.target).ypr_deg();
            let pose = Pose::from_ypr_deg(eye, yaw + aim_yaw, pitch + aim_pitch, 0.0);
            Some((pose, serde_json::json!({"azimuth_deg": self.azimuths_deg[k] + offset, "offset_deg": offset, "distance": distance, "height": height, "aim_deg": [aim_yaw, aim_pitch]})))
        };
        let (pose, drawn, rejected) = set.draw_free(rng, index, collider, &draw)?;
        Ok(FramePose { class: classes[k].clone(), class_index: k, split_key: set.cell_key(pose.position), pose, clip: None, drawn, rejected })
    }
}
