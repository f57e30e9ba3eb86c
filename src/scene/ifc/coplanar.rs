//! Coplanar faces of different elements: where two elements' front faces lie in one plane
//! facing the same way (a wall standing on a slab's underside, a window frame flush with
//! its opening's reveal, two tree billboards in a row), the depth test has no winner and
//! the render z-fights. [`overlaps`] measures them; `cede_shared` cuts the shared area
//! out of all but one of the elements, so every surface is drawn once. Back faces are
//! culled, so opposite faces never fight and are left alone.

use super::Product;
use glam::{DVec2, DVec3, Vec3};
use rustc_hash::FxHashMap;

/// Normals within this (~0.2°) and planes within 1 mm count as the same plane.
const NORMAL_STEP: f64 = 0.0035;
const OFFSET_STEP: f64 = 0.001;
/// Of one part: triangle index → what is left of it (3-D triangles; empty: all of it went).
type Remainders = FxHashMap<usize, Vec<[DVec3; 3]>>;

/// Pieces of less area than this (m²) are slivers of round-off, not surface.
const SLIVER: f64 = 1e-8;

/// One triangle: its element, part and index within the part's triangles.
struct Face {
    element: usize,
    part: u32,
    triangle: u32,
    /// Corners as the mesh holds them (f32: half the memory of f64 over a model's
    /// hundreds of thousands of shared-plane triangles).
    corners: [Vec3; 3],
    normal: Vec3,
}

/// A quantised plane: normal and offset.
type Plane = (i64, i64, i64, i64);

/// Calls `f` with every non-degenerate triangle of `products`: element, part, triangle
/// index, corners, unit normal and quantised plane.
fn each_face(products: &[Product], mut f: impl FnMut(usize, usize, usize, [DVec3; 3], DVec3, Plane)) {
    for (element, p) in products.iter().enumerate() {
        for (part, m) in p.parts.iter().map(|part| &part.mesh).enumerate() {
            for (triangle, t) in m.indices.chunks_exact(3).enumerate() {
                let corners = [t[0], t[1], t[2]].map(|i| m.positions[i as usize].as_dvec3());
                let cross = (corners[1] - corners[0]).cross(corners[2] - corners[0]);
                if cross.length() < 1e-8 {
                    continue;
                }
                let normal = cross.normalize();
                let q = |v: f64, s: f64| (v / s).round() as i64;
                f(element, part, triangle, corners, normal, (q(normal.x, NORMAL_STEP), q(normal.y, NORMAL_STEP), q(normal.z, NORMAL_STEP), q(normal.dot(corners[0]), OFFSET_STEP)));
            }
        }
    }
}

/// The faces of every plane that faces of two or more elements lie in. Two passes, so
/// that only those faces are held (a plane of one element's faces is never shared).
fn planes(products: &[Product]) -> FxHashMap<Plane, Vec<Face>> {
    // Hash of the plane → the first element seen in it, or `SHARED` once another is too
    // (hash collisions only add candidates; the second pass keys by the plane itself).
    const SHARED: u32 = u32::MAX;
    let hash = |key: &Plane| std::hash::BuildHasher::hash_one(&rustc_hash::FxBuildHasher, key);
    let mut seen: FxHashMap<u64, u32> = FxHashMap::default();
    each_face(products, |element, _, _, _, _, key| {
        let first = seen.entry(hash(&key)).or_insert(element as u32);
        if *first != element as u32 {
            *first = SHARED;
        }
    });
    let mut buckets: FxHashMap<Plane, Vec<Face>> = FxHashMap::default();
    each_face(products, |element, part, triangle, corners, normal, key| {
        if seen[&hash(&key)] == SHARED {
            buckets.entry(key).or_default().push(Face { element, part: part as u32, triangle: triangle as u32, corners: corners.map(|c| c.as_vec3()), normal: normal.as_vec3() });
        }
    });
    buckets.retain(|_, faces| faces.iter().any(|f| f.element != faces[0].element));
    buckets
}

/// Whether two faces lie in one plane, facing the same way, with overlapping bounds.
fn coplanar(a: &Face, b: &Face) -> bool {
    let (lo, hi) = (a.corners[0].min(a.corners[1]).min(a.corners[2]), a.corners[0].max(a.corners[1]).max(a.corners[2]));
    let (blo, bhi) = (b.corners[0].min(b.corners[1]).min(b.corners[2]), b.corners[0].max(b.corners[1]).max(b.corners[2]));
    let slack = OFFSET_STEP as f32;
    (blo - hi).max_element() <= slack && (lo - bhi).max_element() <= slack && a.normal.dot(b.normal) >= 0.99999
}

/// The plane of face `a` as a 2-D basis: origin, u, v (u × v = the face's normal).
fn basis(a: &Face) -> (DVec3, DVec3, DVec3) {
    let c = a.corners.map(|p| p.as_dvec3());
    let u = (c[1] - c[0]).normalize();
    (c[0], u, (c[1] - c[0]).cross(c[2] - c[0]).normalize().cross(u))
}

/// `b`'s corners in `a`'s plane basis, counter-clockwise.
fn flat(a: &Face, b: &Face) -> [DVec2; 3] {
    let (o, u, v) = basis(a);
    let mut t = b.corners.map(|p| DVec2::new((p.as_dvec3() - o).dot(u), (p.as_dvec3() - o).dot(v)));
    if (t[1] - t[0]).perp_dot(t[2] - t[0]) < 0.0 {
        t.swap(1, 2);
    }
    t
}

/// The part of convex polygon `poly` on the inner (left) side of the directed edge
/// `e0 → e1`, or on its outer side when `inner` is false (Sutherland–Hodgman, one edge).
fn clip(poly: &[DVec2], e0: DVec2, e1: DVec2, inner: bool) -> Vec<DVec2> {
    let sign = if inner { 1.0 } else { -1.0 };
    let side = |p: DVec2| sign * (e1 - e0).perp_dot(p - e0);
    let mut out = Vec::with_capacity(poly.len() + 1);
    for i in 0..poly.len() {
        let (p, q) = (poly[i], poly[(i + 1) % poly.len()]);
        let (sp, sq) = (side(p), side(q));
        if sp >= 0.0 {
            out.push(p);
        }
        if (sp >= 0.0) != (sq >= 0.0) {
            out.push(p + (q - p) * (sp / (sp - sq)));
        }
    }
    out
}

/// Shoelace area of a polygon.
fn area(poly: &[DVec2]) -> f64 {
    (0..poly.len()).map(|i| poly[i].perp_dot(poly[(i + 1) % poly.len()])).sum::<f64>().abs() / 2.0
}

/// Area of the intersection of two coplanar faces.
fn overlap(a: &Face, b: &Face) -> f64 {
    if !coplanar(a, b) {
        return 0.0;
    }
    let mut poly = flat(a, a).to_vec();
    let c = flat(a, b);
    for k in 0..3 {
        poly = clip(&poly, c[k], c[(k + 1) % 3], true);
        if poly.len() < 3 {
            return 0.0;
        }
    }
    area(&poly)
}

/// Convex polygon `poly` less triangle `c` (counter-clockwise): the convex pieces outside
/// each of `c`'s edges in turn.
fn difference(poly: Vec<DVec2>, c: &[DVec2; 3]) -> Vec<Vec<DVec2>> {
    let (mut rest, mut out) = (poly, Vec::new());
    for k in 0..3 {
        let outside = clip(&rest, c[k], c[(k + 1) % 3], false);
        if outside.len() >= 3 && area(&outside) > SLIVER {
            out.push(outside);
        }
        rest = clip(&rest, c[k], c[(k + 1) % 3], true);
        if rest.len() < 3 {
            break;
        }
    }
    out
}

/// Coplanar same-facing area (m²) per pair of elements (indices into `products`, the
/// smaller first), largest first; pieces under 0.01 mm² (round-off where cut faces
/// meet) not counted.
pub fn overlaps(products: &[Product]) -> Vec<(f64, usize, usize)> {
    let mut pairs: FxHashMap<(usize, usize), f64> = FxHashMap::default();
    for faces in planes(products).values() {
        for (i, a) in faces.iter().enumerate() {
            for b in faces[i + 1..].iter().filter(|b| b.element != a.element) {
                let area = overlap(a, b);
                if area > SLIVER {
                    *pairs.entry((a.element.min(b.element), a.element.max(b.element))).or_default() += area;
                }
            }
        }
    }
    let mut out: Vec<(f64, usize, usize)> = pairs.into_iter().map(|((a, b), area)| (area, a, b)).collect();
    out.sort_by(|x, y| y.0.total_cmp(&x.0).then((x.1, x.2).cmp(&(y.1, y.2))));
    out
}

/// Cuts out of every triangle the area that coplanar same-facing triangles of later
/// elements (in file order) share with it, re-triangulating what is left; so each shared
/// area is drawn by one element only — the last — and a duplicated element keeps one copy.
/// Parts left without triangles are removed. Returns the number of triangles changed.
pub(super) fn cede_shared(products: &mut [Product]) -> usize {
    let mut cut: FxHashMap<(usize, usize), Remainders> = FxHashMap::default();
    for faces in planes(products).values() {
        for a in faces {
            let later: Vec<&Face> = faces.iter().filter(|b| b.element > a.element && overlap(a, b) > SLIVER).collect();
            if later.is_empty() {
                continue;
            }
            let mut pieces = vec![flat(a, a).to_vec()];
            for b in later {
                let c = flat(a, b);
                pieces = pieces.into_iter().flat_map(|p| difference(p, &c)).collect();
            }
            let (o, u, v) = basis(a);
            let lift = |p: DVec2| o + u * p.x + v * p.y;
            let left = pieces.iter().flat_map(|p| (1..p.len() - 1).map(move |k| [lift(p[0]), lift(p[k]), lift(p[k + 1])])).collect();
            cut.entry((a.element, a.part as usize)).or_default().insert(a.triangle as usize, left);
        }
    }
    let mut changed = 0;
    for ((element, part), triangles) in cut {
        changed += triangles.len();
        let mesh = &mut products[element].parts[part].mesh;
        let mut indices: Vec<u32> = mesh.indices.chunks_exact(3).enumerate().filter(|(t, _)| !triangles.contains_key(t)).flat_map(|(_, t)| t.iter().copied()).collect();
        for (t, left) in triangles {
            let first = mesh.indices[t * 3] as usize;
            let color = mesh.colors.get(first).copied();
            for corners in left {
                let normal = (corners[1] - corners[0]).cross(corners[2] - corners[0]).normalize_or_zero().as_vec3();
                for p in corners {
                    let p = p.as_vec3();
                    indices.push(mesh.positions.len() as u32);
                    mesh.positions.push(p);
                    mesh.normals.push(normal);
                    mesh.uvs.push(super::box_uv(p, normal));
                    if let Some(c) = color {
                        mesh.colors.push(c);
                    }
                }
            }
        }
        mesh.indices = indices;
    }
    for p in products.iter_mut() {
        p.parts.retain(|part| !part.mesh.indices.is_empty());
    }
    changed
}
