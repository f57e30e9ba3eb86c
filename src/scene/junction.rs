//! The `junction` builder: 3- and 4-way road intersections with lanes and markings,
//! kerbs, sidewalks, building blocks with windowed facades, street lights, signs and
//! trees. A seed varies building heights, setbacks and tree placement.
//!
//! Local frame: the junction centre is at `origin`; by default the arms point along ±X
//! and ±Z (a 3-way junction has no −Z, north, arm); `arms_deg` turns them to any compass
//! directions 30° to 210° apart (over 180°: a bent road). Between each two consecutive arms lies a block — a
//! raised sidewalk bounded by both roads' edges, with a row of buildings along each edge —
//! and the road surface is the junction box (the polygon of the block corners) plus one
//! trapezoid per arm, so no two road slabs overlap.

use super::bim::{Fixture, Shape, Slab};
use super::load::{Built, Ctx};
use super::polygon::intersect;
use super::schema::{v3, Num, N3};
use super::{Light, SceneError, SemanticClass};
use crate::scene::color::kelvin_to_rgb;
use glam::{Mat4, Quat, Vec2, Vec3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::Deserialize;
use std::ops::Range;

/// `[[junction]]` parameters (metres).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JunctionDef {
    /// 3 or 4.
    pub arms: u32,
    /// Compass direction of each arm (degrees, 0 = north = −Z, 90 = east = +X, as the
    /// junction pose set's `arms_deg`); consecutive arms 30° to 210° apart. Default: on
    /// the axes (east, south, west, and north when 4-way).
    pub arms_deg: Option<Vec<Num>>,
    pub origin: Option<N3>,
    pub heading_deg: Option<Num>,
    pub lane_width: Option<Num>,
    /// Lanes per direction.
    pub lanes: Option<u32>,
    /// How far each arm extends beyond the junction box.
    pub arm_length: Option<Num>,
    pub sidewalk_width: Option<Num>,
    pub kerb_height: Option<Num>,
    /// [min, max] building height.
    pub building_height: Option<[Num; 2]>,
    pub seed: Option<u64>,
    /// Candela of each street light (0 turns them off).
    pub street_light_intensity: Option<Num>,
    pub road_material: Option<String>,
    pub marking_material: Option<String>,
    pub sidewalk_material: Option<String>,
    pub kerb_material: Option<String>,
    pub building_material: Option<String>,
    pub window_material: Option<String>,
    pub pole_material: Option<String>,
    pub sign_material: Option<String>,
    pub trunk_material: Option<String>,
    pub foliage_material: Option<String>,
    /// Facade materials each building draws one of (by the seed); default: `building_material`.
    pub building_materials: Option<Vec<String>>,
    /// Shop-sign materials: about half the buildings carry a sign over the ground floor of
    /// their first facade, in one of these. None: no shop signs.
    pub shop_sign_materials: Option<Vec<String>>,
    /// Most cars parked along the kerb of each arm (drawn 0..=n by the seed; only where
    /// there are two lanes or more, so the inner lane stays free). Default 0.
    pub parked_cars: Option<u32>,
    /// Materials the parked cars draw from; default `metal`.
    pub car_materials: Option<Vec<String>>,
    /// Traffic lights at each arm's stop line. Default false.
    pub traffic_lights: Option<bool>,
}

fn num(n: Option<Num>, default: f32) -> f32 {
    n.map(|n| n.0).unwrap_or(default)
}

/// The arm directions (degrees, 0 = north = −Z, 90 = east = +X) of an `arms`-way
/// junction whose arms lie on the axes: the through road east–west, the south arm, and
/// the north arm when 4-way.
pub fn axis_arms_deg(arms: u32) -> Vec<f32> {
    if arms == 4 { vec![0.0, 90.0, 180.0, 270.0] } else { vec![90.0, 180.0, 270.0] }
}

/// How far from the centre the junction box reaches along its longest arm (m): where
/// a drive's turn may start without crossing a kerb, for arms at `arms_deg` (compass
/// order, as `arms_deg` of `[[junction]]`) and road half-width `half_width`. Equals the
/// half-width for arms on the axes; more where two arms meet at an acute angle.
pub fn box_reach(arms_deg: &[f32], half_width: f32) -> f32 {
    Plan::new(arms_deg, half_width, half_width + 10.0).box_edge.into_iter().fold(0.0, f32::max)
}

/// A plan direction from a compass angle (0 = north = −Z, 90 = east = +X).
fn compass(deg: f32) -> Vec2 {
    let a = deg.to_radians();
    Vec2::new(a.sin(), -a.cos())
}

/// One block of the plan: the land between two consecutive arms (in compass order),
/// bounded by their road edges; a raised sidewalk with buildings set back from both edges.
#[derive(Debug, Clone)]
struct Block {
    /// Where the two road edges meet (the kerb corner nearest the centre).
    corner: Vec2,
    /// The block's outline (plan), starting at `corner`.
    outline: Vec<Vec2>,
    /// Both road-facing edges: the arm direction along the edge from `corner`, the
    /// normal into the block, and the edge's length.
    edges: [(Vec2, Vec2, f32); 2],
}

/// The plan of a junction: arms, blocks between them, and where each arm's road leaves
/// the junction box.
#[derive(Debug, Clone)]
struct Plan {
    /// Arm directions in compass order.
    dirs: Vec<Vec2>,
    /// `blocks[k]` lies between arm k and arm k + 1 (mod the arm count).
    blocks: Vec<Block>,
    /// Distance from the centre along each arm to the junction box's edge.
    box_edge: Vec<f32>,
}

impl Plan {
    /// The plan of arms at `arms_deg` (compass order, consecutive gaps in [30°, 210°]),
    /// road half-width `r`, extent `e` (centre to the end of each arm).
    fn new(arms_deg: &[f32], r: f32, e: f32) -> Plan {
        let n = arms_deg.len();
        let dirs: Vec<Vec2> = arms_deg.iter().map(|a| compass(*a)).collect();
        let depth = e - r;
        let blocks: Vec<Block> = (0..n)
            .map(|k| {
                let (a, b) = (arms_deg[k], arms_deg[(k + 1) % n] + if k + 1 == n { 360.0 } else { 0.0 });
                let gap = (b - a).to_radians();
                let (u, w) = (dirs[k], dirs[(k + 1) % n]);
                // Normals into the block: arm u's toward w, arm w's toward u.
                let (nu, nw) = (compass(a + 90.0), compass(b - 90.0));
                // The corner is r from both edge lines: on the bisector of the normals.
                let corner = (nu + nw) * (r / (1.0 - gap.cos()));
                let (ea, eb) = (u * e + nu * r, w * e + nw * r);
                let mut outline = vec![corner, ea];
                if gap <= 90.5f32.to_radians() {
                    // Acute or right: the outer corner where the two outer sides meet.
                    outline.push(intersect(ea, nu, eb, nw).unwrap_or(ea + nu * depth));
                } else {
                    outline.extend([ea + nu * depth, eb + nw * depth]);
                }
                outline.push(eb);
                outline.dedup_by(|p, q| p.distance(*q) < 1e-3);
                if (gap - std::f32::consts::PI).abs() < 0.5f32.to_radians() {
                    outline.remove(0); // the corner is on the straight edge
                }
                Block { corner, outline, edges: [(u, nu, e - corner.dot(u)), (w, nw, e - corner.dot(w))] }
            })
            .collect();
        let box_edge = (0..n).map(|k| blocks[k].corner.dot(dirs[k]).max(blocks[(k + n - 1) % n].corner.dot(dirs[k])).max(0.0)).collect();
        Plan { dirs, blocks, box_edge }
    }

    /// The road surface: the junction box (the polygon of the block corners) and one
    /// trapezoid per arm from the box to the arm's end; none overlap.
    fn roads(&self, r: f32, e: f32) -> Vec<Vec<Vec2>> {
        let n = self.dirs.len();
        let mut out = vec![self.blocks.iter().map(|b| b.corner).collect::<Vec<_>>()];
        for k in 0..n {
            let (u, side) = (self.dirs[k], self.blocks[k].edges[0].1);
            out.push(vec![self.blocks[(k + n - 1) % n].corner, u * e - side * r, u * e + side * r, self.blocks[k].corner]);
        }
        out
    }
}

/// The arms' compass directions, sorted, checked: 3 or 4 distinct arms, consecutive
/// gaps between 30° and 210° (a gap over 180° bends the road between them).
fn arm_angles(def: &JunctionDef) -> Result<Vec<f32>, String> {
    if def.arms != 3 && def.arms != 4 {
        return Err(format!("{} arms: a junction has 3 or 4", def.arms));
    }
    let Some(given) = &def.arms_deg else { return Ok(axis_arms_deg(def.arms)) };
    if given.len() != def.arms as usize {
        return Err(format!("{} directions for {} arms", given.len(), def.arms));
    }
    let mut angles: Vec<f32> = given.iter().map(|a| a.0.rem_euclid(360.0)).collect();
    angles.sort_by(f32::total_cmp);
    for k in 0..angles.len() {
        let next = if k + 1 == angles.len() { angles[0] + 360.0 } else { angles[k + 1] };
        let gap = next - angles[k];
        if !(30.0..=210.0).contains(&gap) {
            return Err(format!("arms at {}° and {}° are {gap}° apart: consecutive arms must be 30° to 210° apart", angles[k], next.rem_euclid(360.0)));
        }
    }
    Ok(angles)
}

/// Whether two convex plan polygons overlap (separating axis test; touching counts as
/// apart).
fn overlap(a: &[Vec2], b: &[Vec2]) -> bool {
    let apart = |p: &[Vec2], q: &[Vec2]| {
        (0..p.len()).any(|i| {
            let axis = (p[(i + 1) % p.len()] - p[i]).perp();
            let span = |s: &[Vec2]| s.iter().fold((f32::MAX, f32::MIN), |(lo, hi), v| (lo.min(v.dot(axis)), hi.max(v.dot(axis))));
            let ((p0, p1), (q0, q1)) = (span(p), span(q));
            p1 <= q0 + 1e-4 || q1 <= p0 + 1e-4
        })
    };
    !(apart(a, b) || apart(b, a))
}

/// A building footprint in an edge's frame: `along` from the block corner, `into` the
/// block from the road edge.
#[derive(Debug, Clone, Copy)]
struct Footprint {
    along: (f32, f32),
    into: (f32, f32),
}

impl Footprint {
    fn corners(&self, corner: Vec2, dir: Vec2, normal: Vec2) -> [Vec2; 4] {
        let at = |s: f32, d: f32| corner + dir * s + normal * d;
        [at(self.along.0, self.into.0), at(self.along.1, self.into.0), at(self.along.1, self.into.1), at(self.along.0, self.into.1)]
    }
}

/// Expands a junction into slabs, fixtures and lights.
pub(crate) fn build(def: &JunctionDef, ctx: &Ctx, span: Range<usize>, name: &str) -> Result<Built, SceneError> {
    let err = |field: &str, msg: String| ctx.err(span.clone(), &format!("{name}.{field}"), msg);
    let mat = |field: &str, value: &Option<String>, default: &str| ctx.material(value.as_deref().unwrap_or(default), span.clone(), &format!("{name}.{field}"));
    let angles = arm_angles(def).map_err(|m| err(if def.arms_deg.is_some() && (def.arms == 3 || def.arms == 4) { "arms_deg" } else { "arms" }, m))?;
    let lanes = def.lanes.unwrap_or(1);
    let (lw, arm, sw, kerb) = (num(def.lane_width, 3.5), num(def.arm_length, 40.0), num(def.sidewalk_width, 3.0), num(def.kerb_height, 0.15));
    if !(1..=4).contains(&lanes) || !(2.0..=6.0).contains(&lw) || !(10.0..=500.0).contains(&arm) || !(1.0..=20.0).contains(&sw) || !(0.0..=0.5).contains(&kerb) {
        return Err(err("lanes", "lanes (1..=4), lane_width (2..=6), arm_length (10..=500), sidewalk_width (1..=20) or kerb_height (0..=0.5) out of range".into()));
    }
    let [hmin, hmax] = def.building_height.map(|h| [h[0].0, h[1].0]).unwrap_or([8.0, 30.0]);
    if !(3.0..=300.0).contains(&hmin) || hmax < hmin || hmax > 300.0 {
        return Err(err("building_height", format!("[{hmin}, {hmax}] must satisfy 3 ≤ min ≤ max ≤ 300")));
    }
    let mut rng = Pcg64Mcg::seed_from_u64(def.seed.unwrap_or(1));
    let m = |f: &str, v: &Option<String>, d: &str| mat(f, v, d);
    let (road_m, mark_m, side_m, kerb_m) = (m("road_material", &def.road_material, "asphalt")?, m("marking_material", &def.marking_material, "marking")?, m("sidewalk_material", &def.sidewalk_material, "concrete")?, m("kerb_material", &def.kerb_material, "concrete")?);
    let (bld_m, win_m, pole_m, sign_m) = (m("building_material", &def.building_material, "brick")?, m("window_material", &def.window_material, "glass")?, m("pole_material", &def.pole_material, "metal")?, m("sign_material", &def.sign_material, "sign")?);
    let (trunk_m, leaf_m) = (m("trunk_material", &def.trunk_material, "wood")?, m("foliage_material", &def.foliage_material, "foliage")?);
    let pick_list = |field: &str, list: &Option<Vec<String>>| -> Result<Vec<usize>, SceneError> { list.iter().flatten().map(|n| ctx.material(n, span.clone(), &format!("{name}.{field}"))).collect() };
    let (facades_m, shop_m, car_m) = (pick_list("building_materials", &def.building_materials)?, pick_list("shop_sign_materials", &def.shop_sign_materials)?, pick_list("car_materials", &def.car_materials)?);
    let r = lanes as f32 * lw; // road half-width
    let e = r + arm; // extent
    let plan = Plan::new(&angles, r, e);
    let mut built = Built::default();
    let mut fixtures: Vec<(SemanticClass, Shape, Mat4, usize)> = Vec::new();
    let mut slabs: Vec<(SemanticClass, Vec<Vec2>, f32, usize)> = plan.roads(r, e).into_iter().map(|p| (SemanticClass::Road, p, 0.0, road_m)).collect();
    // A box of `size` on the ground plan point `at`, its depth (local z) along `dir`.
    let oriented = |size: Vec3, at: Vec2, y: f32, dir: Vec2| (Shape::Box(size), Mat4::from_translation(Vec3::new(at.x, y, at.y)) * Mat4::from_rotation_y(dir.x.atan2(dir.y)));
    for block in &plan.blocks {
        slabs.push((SemanticClass::Sidewalk, block.outline.clone(), kerb, side_m));
        // Kerb stones along both road-facing edges.
        for &(dir, _, length) in &block.edges {
            let (shape, t) = oriented(Vec3::new(0.16, kerb + 0.02, length + 0.16), block.corner + dir * (length / 2.0), 0.0, dir);
            fixtures.push((SemanticClass::Kerb, shape, t, kerb_m));
        }
        // A row of 1–3 buildings along each edge, set back by the sidewalk; the second
        // row starts where it clears the first (near the corner of an acute block).
        let mut placed: Vec<[Vec2; 4]> = Vec::new();
        for (row, &(dir, normal, length)) in block.edges.iter().enumerate() {
            let other_normal = block.edges[1 - row].1;
            let count = rng.random_range(1..=3);
            let depths: Vec<f32> = (0..count).map(|_| rng.random_range(8.0..18.0)).collect();
            let deepest = sw + depths.iter().copied().fold(0.0, f32::max);
            // Off the other arm's sidewalk: the footprint's distance from the other edge
            // line, s·sin(gap) − d·cos(gap) for a point s along and d into this edge, ≥ sw.
            let (sin, cos) = (dir.dot(other_normal), -normal.dot(other_normal));
            let mut start = if sin < 1e-3 { 0.5 } else { ((sw + (if cos > 0.0 { deepest } else { sw }) * cos) / sin).max(0.5) };
            let probe = |s: f32| Footprint { along: (s, s + 4.0), into: (sw, deepest) }.corners(block.corner, dir, normal);
            while start < length && placed.iter().any(|p| overlap(p, &probe(start - 1.0))) {
                start += 1.0;
            }
            let span_len = length - 1.0 - start;
            for (k, depth) in depths.into_iter().enumerate() {
                let setback = rng.random_range(0.3..1.5);
                let height = rng.random_range(hmin..=hmax);
                // Lists draw only when given, so junctions without them keep their seed's look.
                let facade = if facades_m.is_empty() { bld_m } else { facades_m[rng.random_range(0..facades_m.len())] };
                let shop = (!shop_m.is_empty() && rng.random_bool(0.5)).then(|| shop_m[rng.random_range(0..shop_m.len())]);
                let f = Footprint { along: (start + span_len * k as f32 / count as f32 + setback, start + span_len * (k + 1) as f32 / count as f32 - setback), into: (sw + setback, sw + depth) };
                if f.along.1 - f.along.0 < 3.0 {
                    continue;
                }
                let corners = f.corners(block.corner, dir, normal);
                let centre = (corners[0] + corners[2]) / 2.0;
                let (shape, t) = oriented(Vec3::new(f.along.1 - f.along.0, height, f.into.1 - f.into.0), centre, kerb, normal);
                fixtures.push((SemanticClass::Building, shape, t, facade));
                placed.push(corners);
                // Windows on the facade facing the road, and on the end facing the
                // junction of the row's first building.
                facade_windows(&mut fixtures, corners[0], dir, f.along.1 - f.along.0, -normal, kerb, height, win_m, shop);
                if k == 0 {
                    facade_windows(&mut fixtures, corners[0], normal, f.into.1 - f.into.0, -dir, kerb, height, win_m, None);
                }
            }
        }
    }
    // Markings: dashed centre lines, stop lines and zebra crossings on each arm.
    let mark_y = 0.0;
    for (k, &dir) in plan.dirs.iter().enumerate() {
        let b = plan.box_edge[k];
        let side = Vec2::new(-dir.y, dir.x);
        let mut s = b + 8.0;
        while s + 3.0 < e {
            marking(&mut fixtures, dir * (s + 1.5), dir, 3.0, 0.15, mark_y, mark_m);
            s += 6.0;
        }
        for lane in 1..lanes {
            for sign in [-1.0f32, 1.0] {
                let mut s = b + 8.0;
                while s + 3.0 < e {
                    marking(&mut fixtures, dir * (s + 1.5) + side * sign * lane as f32 * lw, dir, 3.0, 0.12, mark_y, mark_m);
                    s += 9.0;
                }
            }
        }
        // Stop line across the inbound half, then a zebra crossing beyond it.
        marking(&mut fixtures, dir * (b + 6.5) + side * (-r / 2.0), side, r, 0.4, mark_y, mark_m);
        let mut x = -r + 0.5;
        while x + 0.5 < r {
            marking(&mut fixtures, dir * (b + 4.0) + side * (x + 0.25), dir, 3.0, 0.5, mark_y, mark_m);
            x += 1.0;
        }
        // A sign post at the kerb on the inbound side.
        let post = dir * (b + 7.0) + side * -(r + 0.6);
        fixtures.push((SemanticClass::Pole, Shape::Cylinder { radius: 0.04, height: 2.4 }, Mat4::from_translation(Vec3::new(post.x, kerb, post.y)), pole_m));
        let yaw = dir.x.atan2(dir.y);
        fixtures.push((SemanticClass::Sign, Shape::Panel(Vec2::new(0.7, 0.7)), Mat4::from_translation(Vec3::new(post.x, kerb + 2.2, post.y) + Vec3::new(dir.x, 0.0, dir.y) * 0.05) * Mat4::from_rotation_y(yaw), sign_m));
    }
    // Street lights at each block's corner, trees along its sidewalks.
    let intensity = num(def.street_light_intensity, 3000.0);
    for block in &plan.blocks {
        let base = block.corner + (block.edges[0].1 + block.edges[1].1).normalize_or_zero() * 1.13;
        fixtures.push((SemanticClass::Pole, Shape::Cylinder { radius: 0.1, height: 7.0 }, Mat4::from_translation(Vec3::new(base.x, kerb, base.y)), pole_m));
        fixtures.push((SemanticClass::Light, Shape::Box(Vec3::new(0.6, 0.2, 0.3)), Mat4::from_translation(Vec3::new(base.x, kerb + 7.0, base.y)), pole_m));
        if intensity > 0.0 {
            built.lights.push(Light::Point { position: Vec3::new(base.x, kerb + 6.8, base.y), intensity, color: kelvin_to_rgb(3000.0), range: 30.0 });
        }
        for &(dir, into, len) in &block.edges {
            let mut s = rng.random_range(6.0..10.0);
            while s < len - 3.0 {
                let p = block.corner + dir * s + into * (sw * 0.5);
                if (p - base).length() > 2.0 {
                    let trunk_h = rng.random_range(2.0..3.5);
                    fixtures.push((SemanticClass::Vegetation, Shape::Cylinder { radius: 0.15, height: trunk_h }, Mat4::from_translation(Vec3::new(p.x, kerb, p.y)), trunk_m));
                    let crown = rng.random_range(1.2..2.2);
                    fixtures.push((SemanticClass::Vegetation, Shape::Cylinder { radius: crown, height: crown * 1.6 }, Mat4::from_translation(Vec3::new(p.x, kerb + trunk_h, p.y)), leaf_m));
                }
                s += rng.random_range(8.0..14.0);
            }
        }
    }
    // Traffic lights on the inbound kerb at each stop line, parked cars along the outer
    // lane (drawn last, so junctions without them keep their seed's look).
    for (k, &dir) in plan.dirs.iter().enumerate() {
        let b = plan.box_edge[k];
        let side = Vec2::new(-dir.y, dir.x);
        if def.traffic_lights.unwrap_or(false) {
            let post = dir * (b + 6.0) + side * -(r + 0.4);
            fixtures.push((SemanticClass::Pole, Shape::Cylinder { radius: 0.07, height: 3.6 }, Mat4::from_translation(Vec3::new(post.x, kerb, post.y)), pole_m));
            fixtures.push((SemanticClass::Sign, Shape::Box(Vec3::new(0.35, 1.0, 0.3)), Mat4::from_translation(Vec3::new(post.x, kerb + 3.6, post.y)), pole_m));
        }
        if lanes >= 2 {
            let cars = rng.random_range(0..=def.parked_cars.unwrap_or(0));
            for _ in 0..cars {
                let s = rng.random_range(b + 10.0..(e - 4.0).max(b + 10.5));
                let at = dir * s + side * -(r - 1.1);
                let material = if car_m.is_empty() { pole_m } else { car_m[rng.random_range(0..car_m.len())] };
                let (shape, t) = oriented(Vec3::new(1.8, 1.45, 4.3), at, 0.0, dir);
                fixtures.push((SemanticClass::Object, shape, t, material));
            }
        }
    }
    let origin = def.origin.as_ref().map(v3).unwrap_or(Vec3::ZERO);
    let world = Mat4::from_rotation_translation(Quat::from_rotation_y(num(def.heading_deg, 0.0).to_radians()), origin);
    let to_world = |q: Vec2| {
        let v = world.transform_point3(Vec3::new(q.x, 0.0, q.y));
        Vec2::new(v.x, v.z)
    };
    for (k, (class, polygon, elevation, material)) in slabs.into_iter().enumerate() {
        let thickness = if class == SemanticClass::Sidewalk { elevation.max(0.05) } else { 0.3 };
        built.slabs.push((format!("{name}.{}[{k}]", class.name()), Slab { polygon: polygon.into_iter().map(to_world).collect(), elevation: origin.y + elevation, thickness, class, material }));
    }
    for (k, (class, shape, local, material)) in fixtures.into_iter().enumerate() {
        built.fixtures.push((format!("{name}.{}[{k}]", class.name()), Fixture { class, shape, transform: world * local, material }));
    }
    for light in &mut built.lights {
        if let Light::Point { position, .. } = light {
            *position = world.transform_point3(*position);
        }
    }
    Ok(built)
}

/// Windows (and a shop sign over the ground floor, when given) on one facade: from
/// `start`, `length` along `along`, facing `outward`, on a building `height` tall.
#[allow(clippy::too_many_arguments)]
fn facade_windows(out: &mut Vec<(SemanticClass, Shape, Mat4, usize)>, start: Vec2, along: Vec2, length: f32, outward: Vec2, kerb: f32, height: f32, window: usize, shop: Option<usize>) {
    let yaw = outward.x.atan2(outward.y);
    if let Some(material) = shop.filter(|_| length > 3.0) {
        let centre = start + along * (length / 2.0) + outward * 0.05;
        out.push((SemanticClass::Sign, Shape::Panel(Vec2::new((length * 0.6).min(7.0), 0.9)), Mat4::from_translation(Vec3::new(centre.x, kerb + 3.4, centre.y)) * Mat4::from_rotation_y(yaw), material));
    }
    let cols = ((length - 1.0) / 3.0).floor().max(0.0) as usize;
    let floors = ((height - 1.0) / 3.2).floor().max(0.0) as usize;
    for c in 0..cols.min(40) {
        for f in 0..floors.min(40) {
            let pos2 = start + along * (0.5 * (length - 3.0 * cols as f32) + 3.0 * c as f32 + 1.5) + outward * 0.02;
            let pos = Vec3::new(pos2.x, kerb + 1.0 + 3.2 * f as f32 + 0.8, pos2.y);
            out.push((SemanticClass::Window, Shape::Panel(Vec2::new(1.4, 1.6)), Mat4::from_translation(pos) * Mat4::from_rotation_y(yaw), window));
        }
    }
}

/// A road marking: a 1 cm thick strip centred at `centre`, `length` along `dir`.
fn marking(out: &mut Vec<(SemanticClass, Shape, Mat4, usize)>, centre: Vec2, dir: Vec2, length: f32, width: f32, y: f32, material: usize) {
    let yaw = dir.x.atan2(dir.y);
    out.push((SemanticClass::LaneMarking, Shape::Box(Vec3::new(width, 0.01, length)), Mat4::from_translation(Vec3::new(centre.x, y, centre.y)) * Mat4::from_rotation_y(yaw), material));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::polygon::{in_triangle, triangulate, validate};
    use crate::scene::{load_str, Scene};
    use std::path::Path;

    fn inside(poly: &[Vec2], p: Vec2) -> bool {
        triangulate(poly).iter().any(|t| in_triangle(p, t.map(|i| poly[i as usize])))
    }

    fn area(poly: &[Vec2]) -> f32 {
        crate::scene::polygon::signed_area2(poly).abs() / 2.0
    }

    #[test]
    fn arms_on_the_axes_give_the_square_blocks() {
        let (r, e) = (3.5, 43.5);
        let plan = Plan::new(&axis_arms_deg(4), r, e);
        // Block 1 lies between east (+X) and south (+Z): the square (r..e)².
        let b = &plan.blocks[1];
        assert!(b.corner.distance(Vec2::new(r, r)) < 1e-4, "{:?}", b.corner);
        assert!((area(&b.outline) - (e - r) * (e - r)).abs() < 1e-2);
        assert!(plan.box_edge.iter().all(|x| (x - r).abs() < 1e-4), "{:?}", plan.box_edge);
        // 3-way: the block north of the through road is the rectangle (−e..e) × (−e..−r).
        let plan = Plan::new(&axis_arms_deg(3), r, e);
        let north = &plan.blocks[2];
        assert_eq!(north.outline.len(), 4, "{:?}", north.outline);
        assert!((area(&north.outline) - 2.0 * e * (e - r)).abs() < 1e-2);
        assert!(inside(&north.outline, Vec2::new(0.0, -r - 1.0)) && !inside(&north.outline, Vec2::new(0.0, -r + 0.5)));
        assert!(plan.box_edge.iter().all(|x| (x - r).abs() < 1e-4), "{:?}", plan.box_edge);
        // Two arms 60° apart: their corner is r / sin 30° = 2r out on the bisector, r·cot 30°
        // along each arm.
        assert!((box_reach(&[0.0, 60.0, 180.0], r) - r * 3f32.sqrt()).abs() < 1e-3);
        assert!((box_reach(&axis_arms_deg(4), r) - r).abs() < 1e-4);
    }

    #[test]
    fn angled_roads_and_blocks_tile_the_plan_without_overlap() {
        let (r, e) = (5.0, 45.0);
        for angles in [vec![8.0, 95.0, 172.0, 268.0], vec![90.0, 152.0, 270.0], vec![0.0, 60.0, 180.0, 300.0], vec![80.0, 200.0, 260.0], vec![95.0, 180.0, 270.0], vec![100.0, 150.0, 266.0]] {
            let plan = Plan::new(&angles, r, e);
            let mut polys = plan.roads(r, e);
            let roads = polys.len();
            polys.extend(plan.blocks.iter().map(|b| b.outline.clone()));
            for p in &polys {
                validate(p).unwrap_or_else(|m| panic!("{angles:?}: {m}: {p:?}"));
            }
            // Every point of the plan within 0.8 e of the centre is in exactly one piece;
            // points on an arm's centre line are road, points well off every road are not.
            let mut rng = Pcg64Mcg::seed_from_u64(5);
            for _ in 0..4000 {
                let p = Vec2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) * e * 0.8;
                if p.length() > e * 0.8 {
                    continue;
                }
                let hits: Vec<usize> = (0..polys.len()).filter(|k| inside(&polys[*k], p)).collect();
                let off_road = plan.dirs.iter().all(|d| (p.dot(*d) < 0.0 && p.length() > r + 0.01) || (p - *d * p.dot(*d).max(0.0)).length() > r + 0.01);
                let on_road = plan.dirs.iter().any(|d| p.dot(*d) > 0.0 && (p - *d * p.dot(*d)).length() < r - 0.01);
                assert!(hits.len() <= 2 && (hits.len() == 1 || hits.iter().all(|k| *k < roads)), "{angles:?}: {p} in {hits:?}");
                if on_road {
                    assert!(hits.iter().any(|k| *k < roads), "{angles:?}: {p} on an arm but not road: {hits:?}");
                }
                if off_road {
                    assert!(hits.len() == 1 && hits[0] >= roads, "{angles:?}: {p} off every road but in {hits:?}");
                }
            }
        }
    }

    fn junction_scene(keys: &str) -> Result<Scene, String> {
        let materials = ["asphalt", "marking", "concrete", "brick", "glass", "metal", "sign", "wood", "foliage"].map(|m| format!("[[materials]]\nname = \"{m}\"\n")).concat();
        let text = format!("[scene]\nname = \"t\"\n{materials}[[cameras]]\nname = \"c\"\nmodel = \"pinhole\"\nresolution = [32, 32]\nhfov_deg = 90\nposition = [0, 1.5, 0]\n[[junction]]\n{keys}");
        load_str(&text, Path::new("t.toml")).map_err(|e| e.to_string())
    }

    /// The plan corners of each element of `class` (its vertices at its lowest level).
    fn footprints(s: &Scene, class: SemanticClass) -> Vec<Vec<Vec2>> {
        s.elements
            .iter()
            .filter(|e| e.class == class)
            .map(|e| {
                let ps: Vec<Vec3> = e.surfaces.iter().flat_map(|(_, m)| m.positions.iter().copied()).collect();
                let low = ps.iter().map(|p| p.y).fold(f32::INFINITY, f32::min);
                let mut plan: Vec<Vec2> = ps.iter().filter(|p| p.y < low + 1e-3).map(|p| Vec2::new(p.x, p.z)).collect();
                plan.dedup_by(|a, b| a.distance(*b) < 1e-3);
                let c = plan.iter().copied().sum::<Vec2>() / plan.len() as f32;
                plan.sort_by(|a, b| (a.y - c.y).atan2(a.x - c.x).total_cmp(&(b.y - c.y).atan2(b.x - c.x)));
                plan.dedup_by(|a, b| a.distance(*b) < 1e-3);
                plan
            })
            .collect()
    }

    #[test]
    fn buildings_of_an_angled_junction_stay_off_the_roads_and_sidewalks_and_apart() {
        let (lanes, lw, sw) = (2, 3.2, 3.0);
        for (arms, angles) in [(4, "[12, 96, 190, 281]"), (3, "[90, 148, 270]"), (3, "[75, 190, 262]"), (3, "[100, 150, 266]"), (4, "[0, 90, 180, 270]")] {
            for seed in 1..4 {
                let s = junction_scene(&format!("arms = {arms}\narms_deg = {angles}\nlanes = {lanes}\nlane_width = {lw}\nsidewalk_width = {sw}\nseed = {seed}\nparked_cars = 3\ntraffic_lights = true\n")).unwrap();
                let dirs: Vec<Vec2> = toml::from_str::<toml::Value>(&format!("a = {angles}")).unwrap()["a"].as_array().unwrap().iter().map(|v| compass(v.as_integer().unwrap() as f32)).collect();
                let buildings = footprints(&s, SemanticClass::Building);
                assert!(buildings.len() >= 2 * arms, "{angles} seed {seed}: {} buildings", buildings.len());
                let r = lanes as f32 * lw;
                for b in &buildings {
                    for p in b {
                        for d in &dirs {
                            let off = (*p - *d * p.dot(*d).max(0.0)).length();
                            assert!(off >= r + sw - 0.02, "{angles} seed {seed}: building corner {p} is {off} m from the arm {d}'s centre line");
                        }
                    }
                }
                for i in 0..buildings.len() {
                    for j in i + 1..buildings.len() {
                        assert!(!overlap(&buildings[i], &buildings[j]), "{angles} seed {seed}: buildings {i} and {j} overlap");
                    }
                }
                // Parked cars stand on the road, parallel to their arm.
                for car in footprints(&s, SemanticClass::Object) {
                    let c = car.iter().copied().sum::<Vec2>() / car.len() as f32;
                    assert!(dirs.iter().any(|d| c.dot(*d) > 0.0 && (c - *d * c.dot(*d)).length() < r), "{angles}: car at {c} is off the roads");
                }
            }
        }
    }

    #[test]
    fn arm_directions_are_checked() {
        let e = junction_scene("arms = 4\narms_deg = [0, 10, 180, 270]\n").unwrap_err();
        assert!(e.contains("junction[0].arms_deg") && e.contains("10° apart"), "{e}");
        let e = junction_scene("arms = 3\narms_deg = [0, 90, 180, 270]\n").unwrap_err();
        assert!(e.contains("arms_deg") && e.contains("4 directions for 3 arms"), "{e}");
        let e = junction_scene("arms = 3\narms_deg = [0, 60, 140]\n").unwrap_err();
        assert!(e.contains("220° apart"), "{e}");
        let e = junction_scene("arms = 5\n").unwrap_err();
        assert!(e.contains("junction[0].arms") && e.contains("3 or 4"), "{e}");
    }
}
