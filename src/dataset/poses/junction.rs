//! `kind = "junction"`: every drive through a road junction (from each arm into each
//! other arm, classified by the turn), sampled along its driving line.

use super::polyline::{camera_along, frames_along, length, right_of};
use super::{positive, Clip, FramePose, PoseSet};
use crate::dataset::collide::Collider;
use crate::dataset::config::{span, RangeDef, Source, Span};
use crate::dataset::rng::stream;
use crate::dataset::DatasetError;
use crate::scene::error::SceneError;
use crate::scene::polygon::intersect;
use glam::Vec2;
use serde::{Deserialize, Serialize};
use std::ops::Range;

/// `kind = "junction"`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JunctionSpec {
    /// Plan centre `(x, z)`.
    pub centre: Vec2,
    /// Direction of each arm from the centre (degrees; 0 = north = −Z, 90 = east = +X).
    pub arms_deg: Vec<f32>,
    /// Distance from the centre where a drive starts and ends (m).
    pub arm_length: f32,
    /// Distance from the centre to the junction box edge, where turns start (m).
    pub box_half: f32,
    /// Distance of the driving line right of the road centre (m; right-hand traffic).
    pub lane_offset: f32,
    /// Metres between frames.
    pub step: f32,
    /// Frames per traversal, evenly spread from start to end of the drive (`frames = 8`:
    /// a clip of 8 frames whatever the route's length); overrides `step`.
    pub frames: Option<u32>,
    /// Camera height (m), drawn once per traversal.
    pub height: Span,
    /// Sideways offset of a traversal from the lane line (m), drawn once per traversal.
    pub lateral: Span,
    /// The share of the drive a traversal's `frames` cover, centred on the drive's middle,
    /// drawn once per traversal: the speed of the car relative to the fastest (at one frame
    /// rate, a slower car's frames cover less road). `[1, 1]` (the default): the whole drive.
    pub speed: Span,
    /// Traversals of each route.
    pub traversals: u32,
    /// How frames are labelled.
    pub class_by: ClassBy,
}

/// Labels of junction frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClassBy {
    /// One class: the junction (the pose set's name), for junction recognition.
    Junction,
    /// The approach arm (`arm0`, `arm1`, ...).
    Approach,
    /// `left`, `straight` or `right`.
    Manoeuvre,
    /// Arm and manoeuvre (`arm0-left`).
    Route,
}

/// One drive through a junction.
#[derive(Debug, Clone)]
pub struct Route {
    /// `arm0-left`.
    pub name: String,
    /// Approach arm index.
    pub arm: usize,
    /// Exit arm index.
    pub exit: usize,
    /// `left`, `straight` or `right`.
    pub manoeuvre: &'static str,
    /// The driving line (plan), densely sampled.
    pub line: Vec<Vec2>,
}

impl Route {
    /// Frames of one traversal: `frames` when set, else one every `step` metres.
    pub(super) fn frames(&self, step: f32, frames: Option<u32>) -> u64 {
        frames.map_or_else(|| frames_along(length(&self.line), step), u64::from)
    }

    /// Metres along the driving line of frame `k` of a traversal whose frames cover the
    /// share `speed` of the drive (with `frames`).
    fn at(&self, k: u64, step: f32, frames: Option<u32>, speed: f32) -> f32 {
        let l = length(&self.line);
        match frames {
            Some(n) if n > 1 => l * (1.0 - speed) / 2.0 + l * speed * k as f32 / (n - 1) as f32,
            Some(_) => l / 2.0,
            None => k as f32 * step,
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct JunctionDef {
    centre: Option<[f64; 2]>,
    arms_deg: Vec<f64>,
    arm_length: f64,
    box_half: f64,
    lane_offset: f64,
    step: Option<f64>,
    frames: Option<u32>,
    height: Option<RangeDef>,
    lateral: Option<RangeDef>,
    speed: Option<RangeDef>,
    traversals: Option<u32>,
    class_by: Option<ClassBy>,
}

impl JunctionSpec {
    /// Reads the junction keys of a `[[pose_sets]]` table (`rest`: the table less the
    /// keys every kind shares).
    pub(super) fn parse(src: &Source, rest: &toml::Table, sp: &Range<usize>, field: &str) -> Result<Self, SceneError> {
        let f = |k: &str| format!("{field}.{k}");
        let d: JunctionDef = src.parse(rest, sp, field)?;
        if !(2..=8).contains(&d.arms_deg.len()) {
            return Err(src.err(sp, &f("arms_deg"), "a junction has 2 to 8 arms"));
        }
        let arm_length = positive(src, sp, &f("arm_length"), d.arm_length, 1e4)?;
        let box_half = positive(src, sp, &f("box_half"), d.box_half, 1e4)?;
        if box_half >= arm_length {
            return Err(src.err(sp, &f("box_half"), "must be less than `arm_length`"));
        }
        Ok(JunctionSpec {
            centre: d.centre.map_or(Vec2::ZERO, |c| Vec2::new(c[0] as f32, c[1] as f32)),
            arms_deg: d.arms_deg.iter().map(|a| *a as f32).collect(),
            arm_length,
            box_half,
            lane_offset: span(src, sp, &f("lane_offset"), Some(RangeDef::One(d.lane_offset)), Span::fixed(0.0), 0.0, 1e3)?.0,
            step: match (d.step, d.frames) {
                (Some(step), _) => positive(src, sp, &f("step"), step, 1e3)?,
                (None, Some(_)) => 1.0,
                (None, None) => return Err(src.err(sp, &f("step"), "a junction pose set needs `step` (metres between frames) or `frames` (per traversal)")),
            },
            frames: match d.frames {
                Some(n) if !(1..=10_000).contains(&n) => return Err(src.err(sp, &f("frames"), format!("{n} frames per traversal: 1 to 10000"))),
                n => n,
            },
            height: span(src, sp, &f("height"), d.height, Span(1.3, 1.6), -1e4, 1e4)?,
            lateral: span(src, sp, &f("lateral"), d.lateral, Span::fixed(0.0), -1e3, 1e3)?,
            speed: match (d.speed, d.frames) {
                (Some(_), None) => return Err(src.err(sp, &f("speed"), "`speed` (the share of the drive a traversal's frames cover) needs `frames`")),
                (speed, _) => span(src, sp, &f("speed"), speed, Span::fixed(1.0), 0.1, 1.0)?,
            },
            traversals: d.traversals.unwrap_or(1).clamp(1, 100_000),
            class_by: d.class_by.unwrap_or(ClassBy::Route),
        })
    }

    /// Frame `index` of the pose set `set` (this junction's): the route and traversal it
    /// falls in, that traversal's height, lateral offset and speed drawn from (seed, clip).
    pub(super) fn frame(&self, set: &PoseSet, seed: u64, index: u64, collider: &Collider, class_of: impl Fn(&str) -> usize) -> Result<FramePose, DatasetError> {
        let routes = self.routes();
        let mut rest = index;
        let mut clip_id = 0u64;
        for route in &routes {
            let n = route.frames(self.step, self.frames);
            for traversal in 0..self.traversals {
                if rest < n {
                    // Height and lateral offset are per traversal: drawn from (seed, clip).
                    let mut clip_rng = stream(seed, clip_id, "clip");
                    let (height, lateral) = (self.height.sample(&mut clip_rng), self.lateral.sample(&mut clip_rng));
                    // Drawn after the others, so traversals without a speed range keep theirs.
                    let speed = self.speed.sample(&mut clip_rng);
                    let s = route.at(rest, self.step, self.frames, speed);
                    let pose = camera_along(&route.line, s, lateral, height);
                    if !collider.is_free(pose.position, set.clearance) {
                        return Err(DatasetError::Poses(format!("pose set `{}`, frame {index} ({}): the camera at {:?} is inside or within {} m of geometry; move the junction centre/arms or lower `lateral`", set.name, route.name, pose.position, set.clearance)));
                    }
                    let class = self.class_of(&set.name, route);
                    let name = format!("{}#{traversal}", route.name);
                    return Ok(FramePose {
                        class_index: class_of(&class),
                        class,
                        pose,
                        split_key: format!("clip:{clip_id}"),
                        clip: Some(Clip { id: clip_id, index: rest, name }),
                        drawn: serde_json::json!({"route": route.name, "manoeuvre": route.manoeuvre, "s": s, "height": height, "lateral": lateral, "speed": speed}),
                        rejected: 0,
                    });
                }
                rest -= n;
                clip_id += 1;
            }
        }
        Err(DatasetError::Poses(format!("pose set `{}` has {} frames; frame {index} does not exist", set.name, set.len())))
    }

    fn arm_dir(&self, k: usize) -> Vec2 {
        let a = self.arms_deg[k].to_radians();
        Vec2::new(a.sin(), -a.cos())
    }

    /// Every route: from each arm into each other arm, classified by the turn angle.
    pub fn routes(&self) -> Vec<Route> {
        let mut out = Vec::new();
        for a in 0..self.arms_deg.len() {
            let inbound = -self.arm_dir(a);
            for b in (0..self.arms_deg.len()).filter(|b| *b != a) {
                let outbound = self.arm_dir(b);
                // Signed turn from inbound to outbound heading; positive = turning left
                // (counter-clockwise seen from above, with plan axes x right, z down).
                let turn = inbound.perp_dot(outbound).atan2(inbound.dot(outbound)).to_degrees();
                let manoeuvre = if turn.abs() < 30.0 {
                    "straight"
                } else if turn < 0.0 {
                    "left"
                } else {
                    "right"
                };
                if turn.abs() > 170.0 {
                    continue; // a U-turn is not a manoeuvre here
                }
                let entry_start = self.centre - inbound * self.arm_length + right_of(inbound) * self.lane_offset;
                let entry_end = self.centre - inbound * self.box_half + right_of(inbound) * self.lane_offset;
                let exit_start = self.centre + outbound * self.box_half + right_of(outbound) * self.lane_offset;
                let exit_end = self.centre + outbound * self.arm_length + right_of(outbound) * self.lane_offset;
                // The turn: a quadratic Bézier whose control point is where the two lane
                // lines cross (the box edge midpoint for a straight drive).
                let control = intersect(entry_end, inbound, exit_start, outbound).unwrap_or((entry_end + exit_start) / 2.0);
                let mut line = vec![entry_start];
                let n = 48;
                for i in 0..=n {
                    let t = i as f32 / n as f32;
                    line.push(entry_end * (1.0 - t) * (1.0 - t) + control * 2.0 * t * (1.0 - t) + exit_start * t * t);
                }
                line.push(exit_end);
                line.dedup_by(|p, q| p.distance(*q) < 1e-4);
                out.push(Route { name: format!("arm{a}-{manoeuvre}"), arm: a, exit: b, manoeuvre, line });
            }
        }
        out
    }

    pub(super) fn class_of(&self, set: &str, r: &Route) -> String {
        match self.class_by {
            ClassBy::Junction => set.to_string(),
            ClassBy::Approach => format!("arm{}", r.arm),
            ClassBy::Manoeuvre => r.manoeuvre.to_string(),
            ClassBy::Route => r.name.clone(),
        }
    }
}
