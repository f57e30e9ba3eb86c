//! How two traversals of one junction relate, for the clip pairs of the IROS 2018 seed
//! (its Table I scenarios "overlap in view and trajectory" and "all combinations"): the
//! relation of their routes (approach and exit arms) and how much of what one clip sees
//! the other sees too.

use crate::scene::Pose;
use glam::Vec2;
use serde::Serialize;

/// How the routes of two traversals of one junction relate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Relation {
    /// The same approach and exit.
    SameRoute,
    /// The same route driven the other way (approach and exit swapped).
    Reversed,
    /// One arm in common, driven the same way (same approach or same exit).
    SharedArm,
    /// One arm in common, driven opposite ways (one's approach is the other's exit).
    OppositeArm,
    /// No arm in common (a 4-way junction's crossing drives).
    Disjoint,
}

impl Relation {
    /// The relation of routes `(approach, exit)` `a` and `b` (arm indices).
    pub fn of(a: (usize, usize), b: (usize, usize)) -> Self {
        if a == b {
            Relation::SameRoute
        } else if a == (b.1, b.0) {
            Relation::Reversed
        } else if a.0 == b.0 || a.1 == b.1 {
            Relation::SharedArm
        } else if a.0 == b.1 || a.1 == b.0 {
            Relation::OppositeArm
        } else {
            Relation::Disjoint
        }
    }

    /// Whether the two drive a stretch of road the same way: the seed's "overlap in
    /// trajectory".
    pub fn trajectories_overlap(self) -> bool {
        matches!(self, Relation::SameRoute | Relation::SharedArm)
    }
}

/// The share of the ground that clip `a`'s cameras see (in plan: the union of each
/// frame's field-of-view sector, `hfov_deg` wide and `range` metres deep) that clip `b`'s
/// cameras see too, sampled on a `cell`-metre grid. 0 when `a` sees nothing.
pub fn view_overlap(a: &[Pose], b: &[Pose], hfov_deg: f32, range: f32, cell: f32) -> f32 {
    let sectors = |clip: &[Pose]| -> Vec<(Vec2, Vec2)> {
        clip.iter()
            .map(|p| {
                let forward = p.rotation * -glam::Vec3::Z;
                (Vec2::new(p.position.x, p.position.z), Vec2::new(forward.x, forward.z).normalize_or_zero())
            })
            .collect()
    };
    let (sa, sb) = (sectors(a), sectors(b));
    let half = (hfov_deg.to_radians() / 2.0).cos();
    let sees = |s: &[(Vec2, Vec2)], q: Vec2| s.iter().any(|(at, dir)| {
        let d = q - *at;
        let len = d.length();
        len <= range && (len < 1e-6 || d.dot(*dir) / len >= half)
    });
    let Some((lo, hi)) = sa.iter().map(|(at, _)| *at).fold(None, |b: Option<(Vec2, Vec2)>, p| Some(b.map_or((p, p), |(lo, hi)| (lo.min(p), hi.max(p))))) else { return 0.0 };
    let (lo, hi) = (lo - Vec2::splat(range), hi + Vec2::splat(range));
    let (nx, nz) = (((hi.x - lo.x) / cell).ceil() as usize, ((hi.y - lo.y) / cell).ceil() as usize);
    let (mut seen, mut both) = (0usize, 0usize);
    for i in 0..nx {
        for j in 0..nz {
            let q = lo + (Vec2::new(i as f32, j as f32) + 0.5) * cell;
            if sees(&sa, q) {
                seen += 1;
                both += usize::from(sees(&sb, q));
            }
        }
    }
    if seen == 0 { 0.0 } else { both as f32 / seen as f32 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    #[test]
    fn relations_of_routes() {
        assert_eq!(Relation::of((0, 2), (0, 2)), Relation::SameRoute);
        assert_eq!(Relation::of((0, 2), (2, 0)), Relation::Reversed);
        assert_eq!(Relation::of((0, 2), (0, 1)), Relation::SharedArm);
        assert_eq!(Relation::of((0, 2), (1, 2)), Relation::SharedArm);
        assert_eq!(Relation::of((0, 2), (2, 1)), Relation::OppositeArm);
        assert_eq!(Relation::of((0, 2), (1, 3)), Relation::Disjoint);
        assert!(Relation::SharedArm.trajectories_overlap() && !Relation::Reversed.trajectories_overlap());
    }

    #[test]
    fn view_overlap_of_hand_built_clips() {
        // Yaw 0 looks north (−z). A camera at the origin looking north and one 1 m to its
        // right looking north see nearly the same; looking south, nothing of it.
        let at = |x: f32, z: f32, yaw: f32| Pose::from_ypr_deg(Vec3::new(x, 1.5, z), yaw, 0.0, 0.0);
        let north = [at(0.0, 0.0, 0.0)];
        assert!((view_overlap(&north, &north, 90.0, 10.0, 0.1) - 1.0).abs() < 1e-6);
        let beside = view_overlap(&north, &[at(1.0, 0.0, 0.0)], 90.0, 10.0, 0.1);
        assert!(beside > 0.7 && beside < 1.0, "{beside}");
        assert!(view_overlap(&north, &[at(0.0, 0.0, 180.0)], 90.0, 10.0, 0.1) < 0.01);
        // 90° sectors 10 m deep: facing east from the same place shares only the north-east
        // ray with facing north; facing north-east shares the 45° wedge between north and
        // north-east, half of the north sector.
        let east = view_overlap(&north, &[at(0.0, 0.0, -90.0)], 90.0, 10.0, 0.05);
        assert!((east - 0.0).abs() < 0.02, "{east}");
        let north_east = view_overlap(&north, &[at(0.0, 0.0, -45.0)], 90.0, 10.0, 0.05);
        assert!((north_east - 0.5).abs() < 0.02, "{north_east}");
        assert_eq!(view_overlap(&[], &north, 90.0, 10.0, 0.1), 0.0);
    }
}
