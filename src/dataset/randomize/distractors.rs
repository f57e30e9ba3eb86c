//! The distractors draw: boxes, cylinders, capsules and people placed on the floors near
//! the camera, and their meshes.

use super::{DistractorDraw, DistractorRanges, Randomizer, Shape, DISTRACTOR_MATERIALS, MAX_DISTRACTORS};
use super::materials::shift_hsv;
use crate::scene::{Element, Material, Mesh, Pose, SemanticClass};
use glam::{Mat4, Vec2, Vec3};
use rand::Rng;
use rand_pcg::Pcg64;

impl Randomizer {
    pub(super) fn draw_distractors(&self, d: &DistractorRanges, rng: &mut Pcg64, pose: Pose, materials: &mut [Material], extras: &mut Vec<Element>) -> Vec<DistractorDraw> {
        let count = d.count.sample(rng).round() as u32;
        let mut placed = Vec::new();
        let Some(&(_, total)) = self.floors.last() else { return placed };
        for k in 0..count.min(MAX_DISTRACTORS) {
            let shape = d.shapes[rng.random_range(0..d.shapes.len())];
            let size = match shape {
                Shape::Box => Vec3::new(rng.random_range(0.2..1.0), rng.random_range(0.2..1.0), rng.random_range(0.2..1.0)),
                Shape::Cylinder => Vec3::new(rng.random_range(0.1..0.4), rng.random_range(0.3..1.2), 0.0),
                Shape::Capsule => Vec3::new(rng.random_range(0.18..0.28), rng.random_range(1.5..1.9), 0.0),
                // Build (girth relative to an average build), height.
                Shape::Person => Vec3::new(rng.random_range(0.85..1.2), rng.random_range(1.55..1.95), 0.0),
            };
            let yaw = rng.random_range(0.0..360.0f32);
            let color = shift_hsv(Vec3::new(0.6, 0.3, 0.2), rng.random_range(0.0..360.0), rng.random_range(0.3..1.3), rng.random_range(0.3..1.5));
            // A point on the floors, uniform by area, near the camera and clear of it.
            let mut foot = None;
            for _ in 0..32 {
                let r = rng.random_range(0.0..total);
                let (tri, _) = self.floors[self.floors.partition_point(|(_, c)| *c < r).min(self.floors.len() - 1)];
                let (mut u, mut v) = (rng.random::<f32>(), rng.random::<f32>());
                if u + v > 1.0 {
                    (u, v) = (1.0 - u, 1.0 - v);
                }
                let p = tri[0] + (tri[1] - tri[0]) * u + (tri[2] - tri[0]) * v;
                let dist = Vec2::new(p.x - pose.position.x, p.z - pose.position.z).length();
                if dist >= d.min_distance && dist <= d.max_distance {
                    foot = Some(p);
                    break;
                }
            }
            let Some(foot) = foot else { continue };
            let mesh = distractor_mesh(shape, size, foot, yaw);
            let material = self.distractor_material + (k as usize % DISTRACTOR_MATERIALS);
            materials[material].base_color = color;
            let instance = self.first_instance.saturating_add(k as u16);
            extras.push(Element { name: format!("distractor{k}"), class: SemanticClass::Distractor, instance, surfaces: vec![(material, mesh)] });
            placed.push(DistractorDraw { shape, position: foot.to_array(), size: size.to_array(), yaw_deg: yaw, color: color.to_array(), instance });
        }
        placed
    }
}

/// A standing person `height` metres tall, facing −Z, feet at the origin; `build` scales
/// widths and depths (1: average). Proportions as fractions of the height: legs to 0.47,
/// torso 0.47–0.82 and 0.2 wide, arms beside it, head 0.86–1.0.
fn person(build: f32, height: f32) -> Mesh {
    let (h, b) = (height, build);
    let part = |x0: f32, x1: f32, y0: f32, y1: f32, depth: f32| Mesh::cuboid(Vec3::new(x0 * h * b, y0 * h, -depth * h * b / 2.0), Vec3::new(x1 * h * b, y1 * h, depth * h * b / 2.0));
    let mut m = part(-0.095, -0.01, 0.0, 0.47, 0.08);
    for p in [part(0.01, 0.095, 0.0, 0.47, 0.08), part(-0.1, 0.1, 0.46, 0.82, 0.11), part(-0.15, -0.1, 0.45, 0.81, 0.06), part(0.1, 0.15, 0.45, 0.81, 0.06)] {
        m.append(&p);
    }
    let mut neck = Mesh::cylinder(0.03 * h * b, 0.05 * h, 8);
    neck.transform(Mat4::from_translation(Vec3::Y * 0.82 * h));
    let mut head = Mesh::cylinder(0.05 * h, 0.14 * h, 12);
    head.transform(Mat4::from_translation(Vec3::Y * 0.86 * h));
    m.append(&neck);
    m.append(&head);
    m
}

/// The mesh of a distractor standing at `foot`.
fn distractor_mesh(shape: Shape, size: Vec3, foot: Vec3, yaw_deg: f32) -> Mesh {
    let mut mesh = match shape {
        Shape::Box => Mesh::box_on_floor(size),
        Shape::Cylinder => Mesh::cylinder(size.x, size.y, 16),
        Shape::Capsule => {
            // A cylinder with a hemispherical cap of the same radius on top, sitting on a
            // slightly narrower base: human-sized and cheap.
            let mut m = Mesh::cylinder(size.x, size.y - size.x, 16);
            let mut head = Mesh::cylinder(size.x * 0.7, size.x * 1.2, 12);
            head.transform(Mat4::from_translation(Vec3::new(0.0, size.y - size.x * 1.2, 0.0)));
            m.append(&head);
            m
        }
        Shape::Person => person(size.x, size.y),
    };
    mesh.transform(Mat4::from_translation(foot + Vec3::Y * 0.002) * Mat4::from_rotation_y(yaw_deg.to_radians()));
    mesh
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_person_has_human_proportions_and_stands_on_its_foot_point() {
        let foot = Vec3::new(2.0, 0.5, -3.0);
        let m = distractor_mesh(Shape::Person, Vec3::new(1.0, 1.8, 0.0), foot, 90.0);
        let (lo, hi) = m.bounds().unwrap();
        assert!((lo.y - 0.502).abs() < 1e-4 && (hi.y - (0.502 + 1.8)).abs() < 1e-4, "{lo} {hi}");
        // 0.3 h wide across the arms, 0.11 h deep; yawed 90°, the width lies along z.
        let (dx, dz) = (hi.x - lo.x, hi.z - lo.z);
        assert!((dz - 0.3 * 1.8).abs() < 0.01 && (dx - 0.11 * 1.8).abs() < 0.01, "{dx} × {dz}");
        assert!(((lo.x + hi.x) / 2.0 - foot.x).abs() < 1e-3 && ((lo.z + hi.z) / 2.0 - foot.z).abs() < 1e-3);
        // A broader build is wider but not taller.
        let (blo, bhi) = distractor_mesh(Shape::Person, Vec3::new(1.2, 1.8, 0.0), Vec3::ZERO, 0.0).bounds().unwrap();
        assert!(((bhi.x - blo.x) - 1.2 * 0.3 * 1.8).abs() < 0.01 && (bhi.y - blo.y - 1.8).abs() < 0.01);
    }
}
