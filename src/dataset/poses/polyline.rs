//! Plan polylines (x, z) that paths, walks and junction drives follow: length, the point
//! and direction at a distance along them, and the frames a line holds.

use crate::scene::Pose;
use glam::{Vec2, Vec3};

/// Frames at `0, step, 2·step, ...` along a line of `len` metres (at least one).
pub(super) fn frames_along(len: f32, step: f32) -> u64 {
    (len / step).floor() as u64 + 1
}

/// Length of a polyline.
pub fn length(line: &[Vec2]) -> f32 {
    line.windows(2).map(|w| w[0].distance(w[1])).sum()
}

/// The point `s` metres along a polyline and the unit direction there.
pub fn point_at(line: &[Vec2], s: f32) -> (Vec2, Vec2) {
    let mut left = s.max(0.0);
    for w in line.windows(2) {
        let seg = w[0].distance(w[1]);
        let dir = (w[1] - w[0]) / seg;
        if left <= seg {
            return (w[0] + dir * left, dir);
        }
        left -= seg;
    }
    let n = line.len();
    (line[n - 1], (line[n - 1] - line[n - 2]).normalize())
}

/// The unit vector to the right of plan direction `d` (x right, z towards the viewer).
pub fn right_of(d: Vec2) -> Vec2 {
    Vec2::new(-d.y, d.x)
}

/// The camera yaw (degrees) that looks along plan direction `d`.
pub fn heading_deg(d: Vec2) -> f32 {
    (-d.x).atan2(-d.y).to_degrees()
}

/// The camera of a drive or walk: `s` metres along `line` (clamped to its end), `lateral`
/// metres to the right of it, at `height`, looking along the line (level, no roll).
pub(super) fn camera_along(line: &[Vec2], s: f32, lateral: f32, height: f32) -> Pose {
    let (at, dir) = point_at(line, s.min(length(line)));
    let plan = at + right_of(dir) * lateral;
    Pose::from_ypr_deg(Vec3::new(plan.x, height, plan.y), heading_deg(dir), 0.0, 0.0)
}
