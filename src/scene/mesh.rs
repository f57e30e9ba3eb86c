//! Triangle meshes and the parametric primitives (box, cylinder, panel) that BIM elements
//! and fixtures are made of. Units are metres; +Y is up (glTF convention).

use glam::{Mat4, Vec2, Vec3, Vec4};

/// An indexed triangle mesh with per-vertex normals and texture coordinates.
///
/// UVs of generated geometry are in metres along the surface, so a material's `uv_scale`
/// (repeats per metre) tiles textures at a physical size.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions.
    pub positions: Vec<Vec3>,
    /// Unit vertex normals, one per position.
    pub normals: Vec<Vec3>,
    /// Texture coordinates, one per position.
    pub uvs: Vec<Vec2>,
    /// Triangle list, counter-clockwise seen from the front.
    pub indices: Vec<u32>,
    /// Linear RGBA vertex colours multiplied into the material's base colour (glTF
    /// `COLOR_0`), one per position; empty for white.
    pub colors: Vec<Vec4>,
}

impl Mesh {
    /// Number of triangles.
    pub fn triangle_count(&self) -> usize {
        self.indices.len() / 3
    }

    /// Appends `other` to this mesh.
    pub fn append(&mut self, other: &Mesh) {
        let base = self.positions.len() as u32;
        if !(self.colors.is_empty() && other.colors.is_empty()) {
            self.colors.resize(self.positions.len(), Vec4::ONE);
            if other.colors.is_empty() {
                self.colors.extend(std::iter::repeat_n(Vec4::ONE, other.positions.len()));
            } else {
                self.colors.extend_from_slice(&other.colors);
            }
        }
        self.positions.extend_from_slice(&other.positions);
        self.normals.extend_from_slice(&other.normals);
        self.uvs.extend_from_slice(&other.uvs);
        self.indices.extend(other.indices.iter().map(|i| i + base));
    }

    /// Adds a planar quad `a b c d` (counter-clockwise seen from the front) with the
    /// given corner UVs.
    pub fn quad(&mut self, corners: [Vec3; 4], uvs: [Vec2; 4]) {
        let normal = (corners[1] - corners[0]).cross(corners[2] - corners[0]).normalize_or_zero();
        let base = self.positions.len() as u32;
        for (p, uv) in corners.iter().zip(uvs) {
            self.positions.push(*p);
            self.normals.push(normal);
            self.uvs.push(uv);
        }
        self.indices.extend_from_slice(&[base, base + 1, base + 2, base, base + 2, base + 3]);
    }

    /// Adds a rectangle spanned from `origin` by edge vectors `u` and `v`, facing `u × v`,
    /// with UVs in metres (offset by `uv0`).
    pub fn rect(&mut self, origin: Vec3, u: Vec3, v: Vec3, uv0: Vec2) {
        let (lu, lv) = (u.length(), v.length());
        self.quad(
            [origin, origin + u, origin + u + v, origin + v],
            [uv0, uv0 + Vec2::new(lu, 0.0), uv0 + Vec2::new(lu, lv), uv0 + Vec2::new(0.0, lv)],
        );
    }

    /// Transforms positions and normals by `m` (normals by its inverse transpose).
    pub fn transform(&mut self, m: Mat4) {
        let normal_m = m.inverse().transpose();
        for p in &mut self.positions {
            *p = m.transform_point3(*p);
        }
        for n in &mut self.normals {
            *n = normal_m.transform_vector3(*n).normalize_or_zero();
        }
        if m.determinant() < 0.0 {
            for tri in self.indices.chunks_exact_mut(3) {
                tri.swap(1, 2);
            }
        }
    }

    /// Axis-aligned bounds (min, max); `None` for an empty mesh.
    pub fn bounds(&self) -> Option<(Vec3, Vec3)> {
        let first = *self.positions.first()?;
        Some(self.positions.iter().fold((first, first), |(lo, hi), p| (lo.min(*p), hi.max(*p))))
    }

    /// An axis-aligned box from `min` to `max` with outward faces.
    pub fn cuboid(min: Vec3, max: Vec3) -> Mesh {
        let mut m = Mesh::default();
        let s = max - min;
        let (x, y, z) = (Vec3::X * s.x, Vec3::Y * s.y, Vec3::Z * s.z);
        m.rect(min + z, x, y, Vec2::ZERO); // +Z
        m.rect(min + x, -x, y, Vec2::ZERO); // -Z
        m.rect(min + x + z, -z, y, Vec2::ZERO); // +X
        m.rect(min, z, y, Vec2::ZERO); // -X
        m.rect(min + y + z, x, -z, Vec2::ZERO); // +Y
        m.rect(min, x, z, Vec2::ZERO); // -Y
        m
    }

    /// A box of `size` (width x, height y, depth z) standing on the origin (base centre).
    pub fn box_on_floor(size: Vec3) -> Mesh {
        Mesh::cuboid(Vec3::new(-size.x / 2.0, 0.0, -size.z / 2.0), Vec3::new(size.x / 2.0, size.y, size.z / 2.0))
    }

    /// A capped vertical cylinder of `radius` and `height` standing on the origin.
    pub fn cylinder(radius: f32, height: f32, segments: u32) -> Mesh {
        let mut m = Mesh::default();
        let n = segments.max(3);
        let circumference = std::f32::consts::TAU * radius;
        for i in 0..n {
            let a0 = i as f32 / n as f32 * std::f32::consts::TAU;
            let a1 = (i + 1) as f32 / n as f32 * std::f32::consts::TAU;
            let p0 = Vec3::new(a0.cos() * radius, 0.0, -a0.sin() * radius);
            let p1 = Vec3::new(a1.cos() * radius, 0.0, -a1.sin() * radius);
            let (u0, u1) = (i as f32 / n as f32 * circumference, (i + 1) as f32 / n as f32 * circumference);
            let base = m.positions.len() as u32;
            for (p, u) in [(p0, u0), (p1, u1)] {
                for h in [0.0, height] {
                    m.positions.push(p + Vec3::Y * h);
                    m.normals.push(Vec3::new(p.x, 0.0, p.z).normalize_or_zero());
                    m.uvs.push(Vec2::new(u, h));
                }
            }
            // side: p0 bottom, p0 top, p1 bottom, p1 top
            m.indices.extend_from_slice(&[base, base + 2, base + 3, base, base + 3, base + 1]);
            // caps
            for (y, normal) in [(height, Vec3::Y), (0.0, -Vec3::Y)] {
                let c = m.positions.len() as u32;
                for p in [Vec3::ZERO, p0, p1] {
                    m.positions.push(p + Vec3::Y * y);
                    m.normals.push(normal);
                    m.uvs.push(Vec2::new(p.x, p.z));
                }
                if normal.y > 0.0 {
                    m.indices.extend_from_slice(&[c, c + 1, c + 2]);
                } else {
                    m.indices.extend_from_slice(&[c, c + 2, c + 1]);
                }
            }
        }
        m
    }

    /// A one-sided rectangular panel of `size` (width, height) centred on the origin in
    /// the XY plane, facing +Z. Signs, light panels and glazing are panels.
    pub fn panel(size: Vec2) -> Mesh {
        let mut m = Mesh::default();
        m.rect(Vec3::new(-size.x / 2.0, -size.y / 2.0, 0.0), Vec3::X * size.x, Vec3::Y * size.y, Vec2::ZERO);
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Signed volume by the divergence theorem: positive iff faces wind outward.
    fn volume(m: &Mesh) -> f32 {
        m.indices
            .chunks_exact(3)
            .map(|t| {
                let (a, b, c) = (m.positions[t[0] as usize], m.positions[t[1] as usize], m.positions[t[2] as usize]);
                a.dot(b.cross(c)) / 6.0
            })
            .sum()
    }

    #[test]
    fn cuboid_is_closed_and_outward() {
        let m = Mesh::cuboid(Vec3::ZERO, Vec3::new(2.0, 3.0, 4.0));
        assert_eq!(m.triangle_count(), 12);
        assert!((volume(&m) - 24.0).abs() < 1e-4, "volume {}", volume(&m));
        for (i, t) in m.indices.chunks_exact(3).enumerate() {
            let (a, b, c) = (m.positions[t[0] as usize], m.positions[t[1] as usize], m.positions[t[2] as usize]);
            let geometric = (b - a).cross(c - a).normalize();
            assert!(geometric.dot(m.normals[t[0] as usize]) > 0.99, "triangle {i} normal disagrees");
        }
    }

    #[test]
    fn cylinder_volume_and_winding() {
        let m = Mesh::cylinder(1.0, 2.0, 64);
        let exact = std::f32::consts::PI * 2.0;
        assert!((volume(&m) - exact).abs() / exact < 0.01, "volume {}", volume(&m));
    }

    #[test]
    fn mirrored_transform_keeps_outward_winding() {
        let mut m = Mesh::cuboid(Vec3::ZERO, Vec3::ONE);
        m.transform(Mat4::from_scale(Vec3::new(-1.0, 1.0, 1.0)));
        assert!(volume(&m) > 0.99);
    }
}
