//! Is a camera position free? A point is rejected when it is within a clearance of any
//! surface, or inside a closed element (an odd number of crossings along three rays).

use crate::scene::{Element, Scene};
use glam::Vec3;

/// Directions of the inside test: off-axis, so that rays through a box centre do not run
/// along the diagonal shared by a face's two triangles (which would count twice).
const RAYS: [Vec3; 3] = [Vec3::new(0.0131, 0.9998, 0.0173), Vec3::new(-0.0211, -0.9997, 0.0113), Vec3::new(0.6, 0.0031, 0.8)];

/// One element's triangles and bounds.
struct Solid {
    lo: Vec3,
    hi: Vec3,
    triangles: Vec<[Vec3; 3]>,
}

/// The scene's geometry, for free-space tests on the CPU.
pub struct Collider {
    solids: Vec<Solid>,
}

impl Collider {
    /// Collects the triangles of every element of `scene` (and of `extra` elements).
    pub fn new(scene: &Scene) -> Self {
        Collider { solids: scene.elements.iter().filter_map(solid).collect() }
    }

    /// A collider over `elements` only.
    pub fn of_elements(elements: &[Element]) -> Self {
        Collider { solids: elements.iter().filter_map(solid).collect() }
    }

    /// True when `p` is at least `clearance` metres from every surface and inside no
    /// closed element.
    pub fn is_free(&self, p: Vec3, clearance: f32) -> bool {
        let c2 = clearance * clearance;
        for s in &self.solids {
            if p.cmplt(s.lo - clearance).any() || p.cmpgt(s.hi + clearance).any() {
                continue;
            }
            if clearance > 0.0 && s.triangles.iter().any(|t| closest_on_triangle(p, t).distance_squared(p) < c2) {
                return false;
            }
            if p.cmpge(s.lo).all() && p.cmple(s.hi).all() && RAYS.iter().all(|d| s.triangles.iter().filter(|t| ray_hits(p, *d, t)).count() % 2 == 1) {
                return false;
            }
        }
        true
    }
}

impl Collider {
    /// How far below `p` the nearest surface lies, straight down, if any: a camera over a
    /// stairwell or a gallery's void has none within its height.
    pub fn drop_below(&self, p: Vec3) -> Option<f32> {
        let down = Vec3::NEG_Y;
        self.solids
            .iter()
            .filter(|s| p.x >= s.lo.x && p.x <= s.hi.x && p.z >= s.lo.z && p.z <= s.hi.z && s.lo.y <= p.y)
            .flat_map(|s| s.triangles.iter().filter_map(|t| ray_distance(p, down, t)))
            .min_by(f32::total_cmp)
    }
}

fn solid(e: &Element) -> Option<Solid> {
    let triangles: Vec<[Vec3; 3]> = e.surfaces.iter().flat_map(|(_, m)| m.indices.chunks_exact(3).map(move |t| [m.positions[t[0] as usize], m.positions[t[1] as usize], m.positions[t[2] as usize]])).collect();
    let lo = triangles.iter().flatten().copied().reduce(Vec3::min)?;
    let hi = triangles.iter().flatten().copied().reduce(Vec3::max)?;
    Some(Solid { lo, hi, triangles })
}

/// Möller–Trumbore: does the ray `p + t·d`, t > 0, cross the triangle?
fn ray_hits(p: Vec3, d: Vec3, t: &[Vec3; 3]) -> bool {
    ray_distance(p, d, t).is_some()
}

/// Möller–Trumbore: the `t > 0` at which the ray `p + t·d` crosses the triangle, if it does.
fn ray_distance(p: Vec3, d: Vec3, [a, b, c]: &[Vec3; 3]) -> Option<f32> {
    let (e1, e2) = (*b - *a, *c - *a);
    let h = d.cross(e2);
    let det = e1.dot(h);
    if det.abs() < 1e-9 {
        return None;
    }
    let f = 1.0 / det;
    let s = p - *a;
    let u = f * s.dot(h);
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let q = s.cross(e1);
    let v = f * d.dot(q);
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    Some(f * e2.dot(q)).filter(|t| *t > 1e-6)
}

/// The point of triangle `abc` closest to `p` (Ericson, Real-Time Collision Detection 5.1.5).
fn closest_on_triangle(p: Vec3, [a, b, c]: &[Vec3; 3]) -> Vec3 {
    let (a, b, c) = (*a, *b, *c);
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let denom = 1.0 / (va + vb + vc);
    a + ab * (vb * denom) + ac * (vc * denom)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Mesh, SemanticClass};

    fn cube() -> Collider {
        let e = Element { name: "box".into(), class: SemanticClass::Fixture, instance: 1, surfaces: vec![(0, Mesh::cuboid(Vec3::ZERO, Vec3::ONE))] };
        Collider::of_elements(&[e])
    }

    #[test]
    fn inside_a_closed_box_is_not_free() {
        let c = cube();
        assert!(!c.is_free(Vec3::splat(0.5), 0.0), "centre of the box");
        assert!(c.is_free(Vec3::new(2.0, 0.5, 0.5), 0.0), "outside the box");
    }

    #[test]
    fn clearance_is_the_distance_to_the_nearest_face() {
        let c = cube();
        // 0.3 m from the +X face.
        let p = Vec3::new(1.3, 0.5, 0.5);
        assert!(c.is_free(p, 0.29));
        assert!(!c.is_free(p, 0.31));
        // Off a corner: distance sqrt(3) * 0.2 = 0.346.
        let q = Vec3::splat(1.2);
        assert!(c.is_free(q, 0.34));
        assert!(!c.is_free(q, 0.35));
    }

    #[test]
    fn the_drop_below_is_the_distance_to_the_surface_under_the_point() {
        let c = cube();
        assert!((c.drop_below(Vec3::new(0.5, 2.5, 0.5)).unwrap() - 1.5).abs() < 1e-5);
        assert!((c.drop_below(Vec3::new(0.5, 0.25, 0.5)).unwrap() - 0.25).abs() < 1e-5, "inside: the bottom face");
        assert_eq!(c.drop_below(Vec3::new(1.5, 2.5, 0.5)), None, "beside the box");
        assert_eq!(c.drop_below(Vec3::new(0.5, -0.5, 0.5)), None, "under the box");
    }
}
