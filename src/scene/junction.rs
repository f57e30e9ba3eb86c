//! The `junction` builder: 3- and 4-way road intersections with lanes and markings,
//! kerbs, sidewalks, building blocks with windowed facades, street lights, signs and
//! trees. A seed varies building heights, setbacks and tree placement.
//!
//! Local frame: the junction centre is at `origin`; arms point along ±X and ±Z; a 3-way
//! junction has no −Z (north) arm.

use super::bim::{Fixture, Shape, Slab};
use super::load::{Built, Ctx};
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

fn rect(x0: f32, z0: f32, x1: f32, z1: f32) -> Vec<Vec2> {
    vec![Vec2::new(x0, z0), Vec2::new(x1, z0), Vec2::new(x1, z1), Vec2::new(x0, z1)]
}

/// Expands a junction into slabs, fixtures and lights.
pub(crate) fn build(def: &JunctionDef, ctx: &Ctx, span: Range<usize>, name: &str) -> Result<Built, SceneError> {
    let err = |field: &str, msg: String| ctx.err(span.clone(), &format!("{name}.{field}"), msg);
    let mat = |field: &str, value: &Option<String>, default: &str| ctx.material(value.as_deref().unwrap_or(default), span.clone(), &format!("{name}.{field}"));
    if def.arms != 3 && def.arms != 4 {
        return Err(err("arms", format!("{} arms: a junction has 3 or 4", def.arms)));
    }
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
    let four = def.arms == 4;
    let mut built = Built::default();
    let mut fixtures: Vec<(SemanticClass, Shape, Mat4, usize)> = Vec::new();
    let mut slabs: Vec<(SemanticClass, Vec<Vec2>, f32, usize)> = Vec::new();
    // Roads: the through road along X, the south arm, and the north arm when 4-way.
    slabs.push((SemanticClass::Road, rect(-e, -r, e, r), 0.0, road_m));
    slabs.push((SemanticClass::Road, rect(-r, r, r, e), 0.0, road_m));
    if four {
        slabs.push((SemanticClass::Road, rect(-r, -e, r, -r), 0.0, road_m));
    }
    // Blocks: raised sidewalks, one per quadrant (the north two merge without a north arm).
    let mut blocks: Vec<(f32, f32, f32, f32)> = vec![(r, r, e, e), (-e, r, -r, e)];
    if four {
        blocks.extend([(r, -e, e, -r), (-e, -e, -r, -r)]);
    } else {
        blocks.push((-e, -e, e, -r));
    }
    let box_at = |min: Vec3, max: Vec3| (Shape::Box(max - min), Mat4::from_translation(Vec3::new((min.x + max.x) / 2.0, min.y, (min.z + max.z) / 2.0)));
    for &(x0, z0, x1, z1) in &blocks {
        slabs.push((SemanticClass::Sidewalk, rect(x0, z0, x1, z1), kerb, side_m));
        // Kerb stones along the road-facing edges.
        for (a, b) in block_road_edges(x0, z0, x1, z1, r) {
            let (lo, hi) = (a.min(b) - Vec2::splat(0.08), a.max(b) + Vec2::splat(0.08));
            let (shape, t) = box_at(Vec3::new(lo.x, 0.0, lo.y), Vec3::new(hi.x, kerb + 0.02, hi.y));
            fixtures.push((SemanticClass::Kerb, shape, t, kerb_m));
        }
        // Buildings set back from the road edges, filling the block in a row of 1–3.
        let (bx0, bz0, bx1, bz1) = (x0 + if x0 >= r - 1e-3 { sw } else { 0.0 }, z0 + if z0 >= r - 1e-3 { sw } else { 0.0 }, x1 - if x1 <= -r + 1e-3 { sw } else { 0.0 }, z1 - if z1 <= -r + 1e-3 { sw } else { 0.0 });
        let count = rng.random_range(1..=3);
        let wide = bx1 - bx0 >= bz1 - bz0;
        for k in 0..count {
            let f0 = k as f32 / count as f32;
            let f1 = (k + 1) as f32 / count as f32;
            let (mut lo, mut hi) = if wide { (Vec2::new(bx0 + (bx1 - bx0) * f0, bz0), Vec2::new(bx0 + (bx1 - bx0) * f1, bz1)) } else { (Vec2::new(bx0, bz0 + (bz1 - bz0) * f0), Vec2::new(bx1, bz0 + (bz1 - bz0) * f1)) };
            let setback = rng.random_range(0.3..1.5);
            lo += Vec2::splat(setback);
            hi -= Vec2::splat(setback);
            let height = rng.random_range(hmin..=hmax);
            let (shape, t) = box_at(Vec3::new(lo.x, kerb, lo.y), Vec3::new(hi.x, kerb + height, hi.y));
            // Lists draw only when given, so junctions without them keep their seed's look.
            let facade = if facades_m.is_empty() { bld_m } else { facades_m[rng.random_range(0..facades_m.len())] };
            fixtures.push((SemanticClass::Building, shape, t, facade));
            let shop = (!shop_m.is_empty() && rng.random_bool(0.5)).then(|| shop_m[rng.random_range(0..shop_m.len())]);
            // Windows on the two facades that face the junction centre.
            let facades = [(Vec2::new(lo.x, if lo.y.abs() < hi.y.abs() { lo.y } else { hi.y }), Vec2::X, hi.x - lo.x, if lo.y.abs() < hi.y.abs() { -1.0 } else { 1.0 }), (Vec2::new(if lo.x.abs() < hi.x.abs() { lo.x } else { hi.x }, lo.y), Vec2::Y, hi.y - lo.y, if lo.x.abs() < hi.x.abs() { -1.0 } else { 1.0 })];
            for (side, (start, along, length, outward)) in facades.into_iter().enumerate() {
                let normal = if along == Vec2::X { Vec2::new(0.0, outward) } else { Vec2::new(outward, 0.0) };
                let yaw = normal.x.atan2(normal.y);
                if let Some(material) = shop.filter(|_| side == 0 && length > 3.0) {
                    let centre = start + along * (length / 2.0) + normal * 0.05;
                    fixtures.push((SemanticClass::Sign, Shape::Panel(Vec2::new((length * 0.6).min(7.0), 0.9)), Mat4::from_translation(Vec3::new(centre.x, kerb + 3.4, centre.y)) * Mat4::from_rotation_y(yaw), material));
                }
                let cols = ((length - 1.0) / 3.0).floor().max(0.0) as usize;
                let floors = ((height - 1.0) / 3.2).floor().max(0.0) as usize;
                for c in 0..cols.min(40) {
                    for f in 0..floors.min(40) {
                        let pos2 = start + along * (1.5 + 0.5 * (length - 3.0 * cols as f32) + 3.0 * c as f32 + 0.5) + normal * 0.02;
                        let pos = Vec3::new(pos2.x, kerb + 1.0 + 3.2 * f as f32 + 0.8, pos2.y);
                        fixtures.push((SemanticClass::Window, Shape::Panel(Vec2::new(1.4, 1.6)), Mat4::from_translation(pos) * Mat4::from_rotation_y(yaw), win_m));
                    }
                }
            }
        }
    }
    // Markings: dashed centre lines, stop lines and zebra crossings on each arm.
    let mark_y = 0.0;
    let mut arms: Vec<Vec2> = vec![Vec2::X, -Vec2::X, Vec2::Y];
    if four {
        arms.push(-Vec2::Y);
    }
    for &dir in &arms {
        let side = Vec2::new(-dir.y, dir.x);
        let mut s = r + 8.0;
        while s + 3.0 < e {
            marking(&mut fixtures, dir * (s + 1.5), dir, 3.0, 0.15, mark_y, mark_m);
            s += 6.0;
        }
        for lane in 1..lanes {
            for sign in [-1.0f32, 1.0] {
                let mut s = r + 8.0;
                while s + 3.0 < e {
                    marking(&mut fixtures, dir * (s + 1.5) + side * sign * lane as f32 * lw, dir, 3.0, 0.12, mark_y, mark_m);
                    s += 9.0;
                }
            }
        }
        // Stop line across the inbound half, then a zebra crossing beyond it.
        marking(&mut fixtures, dir * (r + 6.5) + side * (-r / 2.0), side, r, 0.4, mark_y, mark_m);
        let mut x = -r + 0.5;
        while x + 0.5 < r {
            marking(&mut fixtures, dir * (r + 4.0) + side * (x + 0.25), dir, 3.0, 0.5, mark_y, mark_m);
            x += 1.0;
        }
        // A sign post at the kerb on the inbound side.
        let post = dir * (r + 7.0) + side * -(r + 0.6);
        fixtures.push((SemanticClass::Pole, Shape::Cylinder { radius: 0.04, height: 2.4 }, Mat4::from_translation(Vec3::new(post.x, kerb, post.y)), pole_m));
        let yaw = dir.x.atan2(dir.y);
        fixtures.push((SemanticClass::Sign, Shape::Panel(Vec2::new(0.7, 0.7)), Mat4::from_translation(Vec3::new(post.x, kerb + 2.2, post.y) + Vec3::new(dir.x, 0.0, dir.y) * 0.05) * Mat4::from_rotation_y(yaw), sign_m));
    }
    // Street lights at the corners of each block nearest the junction, trees along sidewalks.
    let intensity = num(def.street_light_intensity, 3000.0);
    for &(x0, z0, x1, z1) in &blocks {
        let corner = Vec2::new(if x0.abs() < x1.abs() { x0 } else { x1 }, if z0.abs() < z1.abs() { z0 } else { z1 });
        let inward = Vec2::new(corner.x.signum(), corner.y.signum()) * 0.8;
        let base = corner + inward;
        fixtures.push((SemanticClass::Pole, Shape::Cylinder { radius: 0.1, height: 7.0 }, Mat4::from_translation(Vec3::new(base.x, kerb, base.y)), pole_m));
        fixtures.push((SemanticClass::Light, Shape::Box(Vec3::new(0.6, 0.2, 0.3)), Mat4::from_translation(Vec3::new(base.x, kerb + 7.0, base.y)), pole_m));
        if intensity > 0.0 {
            built.lights.push(Light::Point { position: Vec3::new(base.x, kerb + 6.8, base.y), intensity, color: kelvin_to_rgb(3000.0), range: 30.0 });
        }
        for (a, b) in block_road_edges(x0, z0, x1, z1, r) {
            let len = (b - a).length();
            let d = (b - a) / len;
            let into = Vec2::new(-d.y, d.x) * if (a + Vec2::new(-d.y, d.x)).length() > a.length() { 1.0 } else { -1.0 };
            let mut s = rng.random_range(6.0..10.0);
            while s < len - 3.0 {
                let p = a + d * s + into * (sw * 0.5);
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
    for &dir in &arms {
        let side = Vec2::new(-dir.y, dir.x);
        if def.traffic_lights.unwrap_or(false) {
            let post = dir * (r + 6.0) + side * -(r + 0.4);
            fixtures.push((SemanticClass::Pole, Shape::Cylinder { radius: 0.07, height: 3.6 }, Mat4::from_translation(Vec3::new(post.x, kerb, post.y)), pole_m));
            fixtures.push((SemanticClass::Sign, Shape::Box(Vec3::new(0.35, 1.0, 0.3)), Mat4::from_translation(Vec3::new(post.x, kerb + 3.6, post.y)), pole_m));
        }
        if lanes >= 2 {
            let cars = rng.random_range(0..=def.parked_cars.unwrap_or(0));
            for _ in 0..cars {
                let s = rng.random_range(r + 10.0..(e - 4.0).max(r + 10.5));
                let at = dir * s + side * -(r - 1.1);
                let material = if car_m.is_empty() { pole_m } else { car_m[rng.random_range(0..car_m.len())] };
                let yaw = dir.x.atan2(dir.y);
                fixtures.push((SemanticClass::Object, Shape::Box(Vec3::new(1.8, 1.45, 4.3)), Mat4::from_translation(Vec3::new(at.x, 0.0, at.y)) * Mat4::from_rotation_y(yaw), material));
            }
        }
    }
    let origin = def.origin.as_ref().map(v3).unwrap_or(Vec3::ZERO);
    let world = Mat4::from_rotation_translation(Quat::from_rotation_y(num(def.heading_deg, 0.0).to_radians()), origin);
    let plan = |q: Vec2| {
        let v = world.transform_point3(Vec3::new(q.x, 0.0, q.y));
        Vec2::new(v.x, v.z)
    };
    for (k, (class, polygon, elevation, material)) in slabs.into_iter().enumerate() {
        let thickness = if class == SemanticClass::Sidewalk { elevation.max(0.05) } else { 0.3 };
        built.slabs.push((format!("{name}.{}[{k}]", class.name()), Slab { polygon: polygon.into_iter().map(plan).collect(), elevation: origin.y + elevation, thickness, class, material }));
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

/// The block edges that face a road (|coordinate| == road half-width `r`).
fn block_road_edges(x0: f32, z0: f32, x1: f32, z1: f32, r: f32) -> Vec<(Vec2, Vec2)> {
    let near = |v: f32| (v.abs() - r).abs() < 1e-3;
    let mut edges = Vec::new();
    if near(z0) {
        edges.push((Vec2::new(x0, z0), Vec2::new(x1, z0)));
    }
    if near(z1) {
        edges.push((Vec2::new(x0, z1), Vec2::new(x1, z1)));
    }
    if near(x0) {
        edges.push((Vec2::new(x0, z0), Vec2::new(x0, z1)));
    }
    if near(x1) {
        edges.push((Vec2::new(x1, z0), Vec2::new(x1, z1)));
    }
    edges
}

/// A road marking: a 1 cm thick strip centred at `centre`, `length` along `dir`.
fn marking(out: &mut Vec<(SemanticClass, Shape, Mat4, usize)>, centre: Vec2, dir: Vec2, length: f32, width: f32, y: f32, material: usize) {
    let yaw = dir.x.atan2(dir.y);
    out.push((SemanticClass::LaneMarking, Shape::Box(Vec3::new(width, 0.01, length)), Mat4::from_translation(Vec3::new(centre.x, y, centre.y)) * Mat4::from_rotation_y(yaw), material));
}
