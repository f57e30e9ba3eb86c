//! BIM-style building elements (walls with openings, slabs, columns, fixtures) and their
//! conversion into meshes. Builders and scene files both produce these values.

use super::mesh::Mesh;
use super::polygon;
use super::{MaterialId, SemanticClass};
use glam::{Mat4, Vec2, Vec3};

/// A door or window cut into a wall.
#[derive(Debug, Clone, PartialEq)]
pub struct Opening {
    /// Door (with a leaf) or window (with glazing).
    pub kind: OpeningKind,
    /// Distance from the wall polyline's start to the opening's near edge (m).
    pub offset: f32,
    /// Width along the wall (m).
    pub width: f32,
    /// Height of the hole (m).
    pub height: f32,
    /// Height of the hole's bottom above the wall base (m); 0 for doors.
    pub sill: f32,
    /// Material of the door leaf or the glazing; `None` leaves the hole open.
    pub fill: Option<MaterialId>,
}

/// What fills an opening.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpeningKind {
    /// A door leaf (semantic class `door`).
    Door,
    /// A glazing pane (semantic class `window`).
    Window,
}

/// A wall extruded from a floor-plan polyline.
#[derive(Debug, Clone, PartialEq)]
pub struct Wall {
    /// Plan polyline (x, z) of the wall's centreline; closed when first == last.
    pub points: Vec<Vec2>,
    /// Height of the base above y = 0 (m).
    pub base: f32,
    /// Wall height (m).
    pub height: f32,
    /// Wall thickness (m), centred on the polyline.
    pub thickness: f32,
    /// Material of the face on the left when walking the polyline.
    pub material_left: MaterialId,
    /// Material of the face on the right.
    pub material_right: MaterialId,
    /// Openings, by offset along the polyline.
    pub openings: Vec<Opening>,
}

/// A floor or ceiling slab from a plan polygon.
#[derive(Debug, Clone, PartialEq)]
pub struct Slab {
    /// Plan polygon (x, z), simple, either orientation.
    pub polygon: Vec<Vec2>,
    /// Height of the visible face: the top of a floor, the underside of a ceiling (m).
    pub elevation: f32,
    /// Slab thickness (m).
    pub thickness: f32,
    /// `Floor` slabs grow downwards from `elevation`, `Ceiling` slabs upwards; any
    /// other class (road, sidewalk) behaves like a floor.
    pub class: SemanticClass,
    /// Surface material.
    pub material: MaterialId,
}

/// The parametric shape of a fixture or column.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// A box of (width x, height y, depth z) standing on its base centre.
    Box(Vec3),
    /// A vertical cylinder standing on its base centre.
    Cylinder { radius: f32, height: f32 },
    /// A one-sided rectangle (width, height) centred on the position, facing local +Z.
    Panel(Vec2),
}

impl Shape {
    /// The shape's mesh in its local frame.
    pub fn mesh(&self) -> Mesh {
        match *self {
            Shape::Box(size) => Mesh::box_on_floor(size),
            Shape::Cylinder { radius, height } => Mesh::cylinder(radius, height, 24),
            Shape::Panel(size) => Mesh::panel(size),
        }
    }
}

/// A parametric object placed in the scene: a column, locker, light panel, sign...
#[derive(Debug, Clone, PartialEq)]
pub struct Fixture {
    /// What it is, for the semantic mask.
    pub class: SemanticClass,
    /// Its geometry.
    pub shape: Shape,
    /// Placement (world-from-object).
    pub transform: Mat4,
    /// Surface material.
    pub material: MaterialId,
}

/// One material's geometry within an element.
pub type Surface = (MaterialId, Mesh);

fn wall_frame(origin: Vec3, dir: Vec3) -> Mat4 {
    // Local x along the wall, y up, z = x × y (towards the wall's right side).
    Mat4::from_cols(dir.extend(0.0), Vec3::Y.extend(0.0), dir.cross(Vec3::Y).extend(0.0), origin.extend(1.0))
}

impl Wall {
    /// Lengths of the polyline's segments.
    fn segment_lengths(&self) -> Vec<f32> {
        self.points.windows(2).map(|w| (w[1] - w[0]).length()).collect()
    }

    /// Checks the wall's geometry and openings; the message names the problem.
    pub fn validate(&self) -> Result<(), String> {
        if self.points.len() < 2 {
            return Err("a wall needs at least 2 points".into());
        }
        if !(self.height > 0.0 && self.thickness > 0.0) {
            return Err("height and thickness must be positive".into());
        }
        let lengths = self.segment_lengths();
        if let Some(i) = lengths.iter().position(|l| *l < 1e-3) {
            return Err(format!("segment {i} has zero length (degenerate wall)"));
        }
        let mut spans: Vec<(f32, f32)> = Vec::new();
        for (k, o) in self.openings.iter().enumerate() {
            if !(o.width > 0.0 && o.height > 0.0 && o.offset >= 0.0 && o.sill >= 0.0) {
                return Err(format!("opening {k}: width and height must be positive, offset and sill not negative"));
            }
            if o.sill + o.height > self.height + 1e-4 {
                return Err(format!("opening {k}: sill + height ({}) exceeds the wall height ({})", o.sill + o.height, self.height));
            }
            let mut start = 0.0;
            let fits = lengths.iter().any(|l| {
                let ok = o.offset >= start - 1e-4 && o.offset + o.width <= start + l + 1e-4;
                start += l;
                ok
            });
            if !fits {
                return Err(format!("opening {k}: [{}, {}] m does not lie within one straight segment of the wall", o.offset, o.offset + o.width));
            }
            if spans.iter().any(|(a, b)| o.offset < *b && o.offset + o.width > *a) {
                return Err(format!("opening {k} overlaps another opening"));
            }
            spans.push((o.offset, o.offset + o.width));
        }
        Ok(())
    }

    /// The wall's surfaces (left faces, right faces, and top/reveals/caps with the left
    /// material) and the fills of its openings as separate elements.
    pub fn build(&self) -> (Vec<Surface>, Vec<(SemanticClass, Surface)>) {
        let (mut left, mut right) = (Mesh::default(), Mesh::default());
        let mut fills = Vec::new();
        let lengths = self.segment_lengths();
        let closed = self.points.len() > 2 && (self.points[0] - self.points[self.points.len() - 1]).length() < 1e-4;
        let (t, h) = (self.thickness, self.height);
        let mut start = 0.0;
        for (k, w) in self.points.windows(2).enumerate() {
            let len = lengths[k];
            let d2 = (w[1] - w[0]) / len;
            let dir = Vec3::new(d2.x, 0.0, d2.y);
            let frame = wall_frame(Vec3::new(w[0].x, self.base, w[0].y), dir);
            let first = k == 0 && !closed;
            let last = k == lengths.len() - 1 && !closed;
            let s0 = if first { 0.0 } else { -t / 2.0 };
            let s1 = if last { len } else { len + t / 2.0 };
            let mut holes: Vec<&Opening> =
                self.openings.iter().filter(|o| o.offset >= start - 1e-4 && o.offset + o.width <= start + len + 1e-4).collect();
            holes.sort_by(|a, b| a.offset.total_cmp(&b.offset));
            // Local wall faces: x along the wall, y up; left face at z = -t/2, right at +t/2.
            let mut seg_left = Mesh::default();
            let mut seg_right = Mesh::default();
            let mut face = |x0: f32, x1: f32, y0: f32, y1: f32| {
                if x1 - x0 < 1e-5 || y1 - y0 < 1e-5 {
                    return;
                }
                let (u, v) = (Vec3::X * (x1 - x0), Vec3::Y * (y1 - y0));
                seg_left.rect(Vec3::new(x1, y0, -t / 2.0), -u, v, Vec2::new(-(start + x1), y0));
                seg_right.rect(Vec3::new(x0, y0, t / 2.0), u, v, Vec2::new(start + x0, y0));
            };
            let mut x = s0;
            for o in &holes {
                let (a, b) = (o.offset - start, o.offset - start + o.width);
                face(x, a, 0.0, h);
                face(a, b, 0.0, o.sill);
                face(a, b, o.sill + o.height, h);
                x = b;
            }
            face(x, s1, 0.0, h);
            // Top, reveals and caps go with the left material.
            let mut edges = Mesh::default();
            edges.rect(Vec3::new(s0, h, t / 2.0), Vec3::X * (s1 - s0), Vec3::Z * -t, Vec2::new(start + s0, 0.0));
            for o in &holes {
                let (a, b, y0, y1) = (o.offset - start, o.offset - start + o.width, o.sill, o.sill + o.height);
                edges.rect(Vec3::new(a, y0, t / 2.0), Vec3::Z * -t, Vec3::Y * o.height, Vec2::ZERO);
                edges.rect(Vec3::new(b, y0, -t / 2.0), Vec3::Z * t, Vec3::Y * o.height, Vec2::ZERO);
                if y0 > 1e-5 {
                    edges.rect(Vec3::new(a, y0, t / 2.0), Vec3::X * o.width, Vec3::Z * -t, Vec2::ZERO);
                }
                edges.rect(Vec3::new(a, y1, -t / 2.0), Vec3::X * o.width, Vec3::Z * t, Vec2::ZERO);
                if let Some(material) = o.fill {
                    let (class, depth, inset) = match o.kind {
                        OpeningKind::Door => (SemanticClass::Door, 0.04_f32.min(t), 0.0),
                        OpeningKind::Window => (SemanticClass::Window, 0.01_f32.min(t), 0.0),
                    };
                    let mut m = Mesh::cuboid(Vec3::new(a + inset, y0, -depth / 2.0), Vec3::new(b - inset, y1, depth / 2.0));
                    m.transform(frame);
                    fills.push((class, (material, m)));
                }
            }
            if first {
                edges.rect(Vec3::new(0.0, 0.0, -t / 2.0), Vec3::Z * t, Vec3::Y * h, Vec2::ZERO);
            }
            if last {
                edges.rect(Vec3::new(len, 0.0, t / 2.0), Vec3::Z * -t, Vec3::Y * h, Vec2::ZERO);
            }
            for m in [&mut seg_left, &mut seg_right, &mut edges] {
                m.transform(frame);
            }
            left.append(&seg_left);
            left.append(&edges);
            right.append(&seg_right);
            start += len;
        }
        (vec![(self.material_left, left), (self.material_right, right)], fills)
    }
}

impl Slab {
    /// Checks the polygon and thickness.
    pub fn validate(&self) -> Result<(), String> {
        if self.thickness <= 0.0 {
            return Err("thickness must be positive".into());
        }
        polygon::validate(&self.polygon)
    }

    /// The slab's closed mesh.
    pub fn build(&self) -> Mesh {
        let (y0, y1) = if self.class == SemanticClass::Ceiling {
            (self.elevation, self.elevation + self.thickness)
        } else {
            (self.elevation - self.thickness, self.elevation)
        };
        let mut pts = self.polygon.clone();
        if polygon::signed_area2(&pts) < 0.0 {
            pts.reverse();
        }
        let tris = polygon::triangulate(&pts);
        let mut m = Mesh::default();
        // Counter-clockwise in (x, z) faces -Y; the top therefore reverses each triangle.
        for (y, normal) in [(y1, Vec3::Y), (y0, -Vec3::Y)] {
            let base = m.positions.len() as u32;
            for p in &pts {
                m.positions.push(Vec3::new(p.x, y, p.y));
                m.normals.push(normal);
                m.uvs.push(*p);
            }
            for t in &tris {
                if normal.y > 0.0 {
                    m.indices.extend_from_slice(&[base + t[0], base + t[2], base + t[1]]);
                } else {
                    m.indices.extend_from_slice(&[base + t[0], base + t[1], base + t[2]]);
                }
            }
        }
        // Sides: with CCW (x, z) order the outward normal of edge a→b is (dz, -dx)·(-1).
        let mut s = 0.0;
        for i in 0..pts.len() {
            let (a, b) = (pts[i], pts[(i + 1) % pts.len()]);
            let (pa, pb) = (Vec3::new(a.x, y0, a.y), Vec3::new(b.x, y0, b.y));
            let len = (b - a).length();
            m.rect(pb, pa - pb, Vec3::Y * (y1 - y0), Vec2::new(s, y0));
            s += len;
        }
        m
    }
}

impl Fixture {
    /// The fixture's mesh in world coordinates.
    pub fn build(&self) -> Mesh {
        let mut m = self.shape.mesh();
        m.transform(self.transform);
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wall(openings: Vec<Opening>) -> Wall {
        Wall { points: vec![Vec2::ZERO, Vec2::new(4.0, 0.0)], base: 0.0, height: 2.5, thickness: 0.2, material_left: 0, material_right: 1, openings }
    }

    fn door(offset: f32) -> Opening {
        Opening { kind: OpeningKind::Door, offset, width: 1.0, height: 2.0, sill: 0.0, fill: Some(2) }
    }

    #[test]
    fn wall_faces_point_outwards_and_cover_area() {
        let (surfaces, fills) = wall(vec![door(1.0)]).build();
        let right = &surfaces[1].1;
        // Walking +X, the right side is +Z: every right face normal is +Z.
        assert!(right.normals.iter().all(|n| (*n - Vec3::Z).length() < 1e-5));
        let area: f32 = right.indices.chunks_exact(3).map(|t| {
            let (a, b, c) = (right.positions[t[0] as usize], right.positions[t[1] as usize], right.positions[t[2] as usize]);
            (b - a).cross(c - a).length() / 2.0
        }).sum();
        assert!((area - (4.0 * 2.5 - 2.0)).abs() < 1e-4, "area {area}");
        assert_eq!(fills.len(), 1);
        assert_eq!(fills[0].0, SemanticClass::Door);
        let (lo, hi) = fills[0].1 .1.bounds().unwrap();
        assert!((lo.x - 1.0).abs() < 1e-5 && (hi.x - 2.0).abs() < 1e-5 && (hi.y - 2.0).abs() < 1e-5);
    }

    #[test]
    fn bad_openings_are_rejected() {
        assert!(wall(vec![door(3.5)]).validate().unwrap_err().contains("segment"));
        assert!(wall(vec![door(1.0), door(1.5)]).validate().unwrap_err().contains("overlaps"));
        let mut tall = door(0.0);
        tall.height = 3.0;
        assert!(wall(vec![tall]).validate().unwrap_err().contains("exceeds"));
    }

    #[test]
    fn slab_faces_up_and_down() {
        let s = Slab {
            polygon: vec![Vec2::ZERO, Vec2::new(2.0, 0.0), Vec2::new(2.0, 3.0), Vec2::new(0.0, 3.0)],
            elevation: 0.0, thickness: 0.1, class: SemanticClass::Floor, material: 0,
        };
        let m = s.build();
        for t in m.indices.chunks_exact(3) {
            let (a, b, c) = (m.positions[t[0] as usize], m.positions[t[1] as usize], m.positions[t[2] as usize]);
            let geometric = (b - a).cross(c - a).normalize();
            assert!(geometric.dot(m.normals[t[0] as usize]) > 0.99);
        }
        let (lo, hi) = m.bounds().unwrap();
        assert!((hi.y - 0.0).abs() < 1e-6 && (lo.y + 0.1).abs() < 1e-6);
    }
}
