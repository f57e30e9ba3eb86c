//! The `corridor` builder: straight, L- and T-shaped office corridors with doors,
//! windows, lockers, wall panels, signs, extinguishers, a roller shutter and ceiling light
//! panels at given spacings, expanded into BIM elements.
//!
//! Local frame: the main corridor starts at `origin` and runs `length` metres along
//! `heading_deg` (0° = −Z, 90° = −X, as camera yaw); a branch leaves to the `branch_side`.

use super::bim::{Fixture, Opening, OpeningKind, Shape, Slab, Wall};
use super::load::{Built, Ctx};
use super::schema::{v3, Num, N3};
use super::{Light, SceneError, SemanticClass};
use crate::scene::color::kelvin_to_rgb;
use glam::{Mat4, Quat, Vec2, Vec3};
use serde::Deserialize;
use std::ops::Range;

/// `[[corridor]]` parameters. Lengths in metres; spacings of 0 (the default) omit an item.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CorridorDef {
    /// `straight`, `L` or `T`.
    pub shape: Option<String>,
    pub origin: Option<N3>,
    pub heading_deg: Option<Num>,
    pub length: Num,
    pub width: Option<Num>,
    pub height: Option<Num>,
    pub wall_thickness: Option<Num>,
    /// Distance along the main corridor of the T branch's centreline.
    pub branch_at: Option<Num>,
    pub branch_length: Option<Num>,
    /// `left` or `right`.
    pub branch_side: Option<String>,
    pub door_spacing: Option<Num>,
    pub door_width: Option<Num>,
    pub door_height: Option<Num>,
    pub window_spacing: Option<Num>,
    pub window_width: Option<Num>,
    pub window_height: Option<Num>,
    pub window_sill: Option<Num>,
    pub locker_spacing: Option<Num>,
    pub panel_spacing: Option<Num>,
    pub light_spacing: Option<Num>,
    /// Candela of each ceiling light.
    pub light_intensity: Option<Num>,
    pub light_temperature_k: Option<Num>,
    pub extinguisher_spacing: Option<Num>,
    /// Distance along the main corridor of a roller shutter on the left wall.
    pub shutter_at: Option<Num>,
    pub wall_material: Option<String>,
    pub floor_material: Option<String>,
    pub ceiling_material: Option<String>,
    pub door_material: Option<String>,
    pub glass_material: Option<String>,
    pub locker_material: Option<String>,
    pub panel_material: Option<String>,
    pub light_material: Option<String>,
    pub sign_material: Option<String>,
    pub extinguisher_material: Option<String>,
    pub shutter_material: Option<String>,
    /// Items at given places along the main corridor (`[[corridor.items]]`), placed before
    /// the spaced ones, which fill the gaps: how a twin follows a real floor plan.
    #[serde(default)]
    pub items: Vec<ItemDef>,
}

/// One item at a given place along the main corridor: a door, a window, a locker row or
/// a wall panel on the left or right wall, between `from` and `to` metres from the start.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ItemDef {
    /// `door`, `window`, `lockers` or `panel`.
    pub kind: String,
    /// `left` or `right` (walking from the start).
    pub side: String,
    /// Distance from the corridor's start of the item's near edge (m).
    pub from: Num,
    /// Distance of its far edge (m).
    pub to: Num,
    /// Height (m): of the opening, the locker row or the panel (defaults: the corridor's
    /// door or window height, 1.8, 2.2).
    pub height: Option<Num>,
    /// Height of its bottom above the floor (m; defaults: 0, the window sill, 0, 0.05).
    pub base: Option<Num>,
}

fn num(n: Option<Num>, default: f32) -> f32 {
    n.map(|n| n.0).unwrap_or(default)
}

/// One straight wall run in local plan coordinates, with what is placed along it.
struct Run {
    from: Vec2,
    to: Vec2,
    /// Items are placed on this run (corridor-facing side runs only).
    furnished: bool,
    openings: Vec<Opening>,
    taken: Vec<(f32, f32)>,
}

impl Run {
    fn new(from: Vec2, to: Vec2, furnished: bool) -> Self {
        Run { from, to, furnished, openings: Vec::new(), taken: Vec::new() }
    }
    fn len(&self) -> f32 {
        (self.to - self.from).length()
    }
    fn free(&self, a: f32, b: f32) -> bool {
        a >= 0.3 && b <= self.len() - 0.3 && !self.taken.iter().any(|(x, y)| a < *y + 0.2 && b > *x - 0.2)
    }
    /// The corridor side of the run: runs are drawn so that the corridor is on the right.
    fn inward(&self) -> Vec2 {
        let d = (self.to - self.from).normalize();
        Vec2::new(-d.y, d.x)
    }
    fn at(&self, s: f32) -> Vec2 {
        self.from + (self.to - self.from).normalize() * s
    }
}

/// A corridor's width when its `width` is not given (m).
pub const DEFAULT_WIDTH_M: f32 = 2.0;

/// A corridor's height when its `height` is not given (m).
pub const DEFAULT_HEIGHT_M: f32 = 2.6;

/// Expands a corridor into walls, slabs, fixtures and lights.
pub(crate) fn build(def: &CorridorDef, ctx: &Ctx, span: Range<usize>, name: &str) -> Result<Built, SceneError> {
    let err = |field: &str, msg: String| ctx.err(span.clone(), &format!("{name}.{field}"), msg);
    let mat = |field: &str, value: &Option<String>, default: &str| ctx.material(value.as_deref().unwrap_or(default), span.clone(), &format!("{name}.{field}"));
    let (len, w, h, t) = (def.length.0, num(def.width, DEFAULT_WIDTH_M), num(def.height, DEFAULT_HEIGHT_M), num(def.wall_thickness, 0.15));
    if !(1.0..=2000.0).contains(&len) || !(0.8..=50.0).contains(&w) || !(1.8..=20.0).contains(&h) || !(0.02..=1.0).contains(&t) {
        return Err(err("length", format!("length {len} (1..=2000), width {w} (0.8..=50), height {h} (1.8..=20) or wall_thickness {t} (0.02..=1) out of range")));
    }
    for (field, v) in [("door_spacing", def.door_spacing), ("window_spacing", def.window_spacing), ("locker_spacing", def.locker_spacing), ("panel_spacing", def.panel_spacing), ("light_spacing", def.light_spacing), ("extinguisher_spacing", def.extinguisher_spacing)] {
        if let Some(s) = v {
            if s.0 != 0.0 && s.0 < 0.5 {
                return Err(err(field, format!("{} is below the 0.5 m minimum (0 omits the item)", s.0)));
            }
        }
    }
    let shape = def.shape.as_deref().unwrap_or("straight");
    let branch_len = num(def.branch_length, 10.0);
    let b = match shape {
        "straight" => 0.0,
        "L" => len - w / 2.0,
        "T" => num(def.branch_at, len / 2.0),
        other => return Err(err("shape", format!("unknown corridor shape `{other}` (straight, L or T)"))),
    };
    if shape != "straight" && (b - w / 2.0 < 0.5 || b + w / 2.0 > len + 1e-4 || !(1.0..=2000.0).contains(&branch_len)) {
        return Err(err("branch_at", format!("the branch at {b} m (length {branch_len}) does not fit the {len} m corridor")));
    }
    let mirror = match def.branch_side.as_deref().unwrap_or("right") {
        "right" => 1.0,
        "left" => -1.0,
        other => return Err(err("branch_side", format!("`{other}` is not left or right"))),
    };
    let (wall_m, door_m, glass_m) = (mat("wall_material", &def.wall_material, "plaster")?, mat("door_material", &def.door_material, "door")?, mat("glass_material", &def.glass_material, "glass")?);
    // Local plan: x right, main corridor along -z from z = 0. Runs keep the corridor on their right.
    let (hw, bl) = (w / 2.0, branch_len);
    let p = |x: f32, z: f32| Vec2::new(x, z);
    let mut runs = vec![Run::new(p(hw, 0.0), p(-hw, 0.0), false), Run::new(p(-hw, 0.0), p(-hw, -len), true)];
    match shape {
        "straight" => {
            runs.push(Run::new(p(-hw, -len), p(hw, -len), false));
            runs.push(Run::new(p(hw, -len), p(hw, 0.0), true));
        }
        "L" => {
            runs.push(Run::new(p(-hw, -len), p(hw + bl, -len), true));
            runs.push(Run::new(p(hw + bl, -len), p(hw + bl, -(b - hw)), false));
            runs.push(Run::new(p(hw + bl, -(b - hw)), p(hw, -(b - hw)), true));
            runs.push(Run::new(p(hw, -(b - hw)), p(hw, 0.0), true));
        }
        _ => {
            runs.push(Run::new(p(-hw, -len), p(hw, -len), false));
            if b + hw < len - 1e-3 {
                runs.push(Run::new(p(hw, -len), p(hw, -(b + hw)), true));
            }
            runs.push(Run::new(p(hw, -(b + hw)), p(hw + bl, -(b + hw)), true));
            runs.push(Run::new(p(hw + bl, -(b + hw)), p(hw + bl, -(b - hw)), false));
            runs.push(Run::new(p(hw + bl, -(b - hw)), p(hw, -(b - hw)), true));
            runs.push(Run::new(p(hw, -(b - hw)), p(hw, 0.0), true));
        }
    }
    let mut built = Built::default();
    let mut fixtures: Vec<(SemanticClass, Shape, Mat4, usize)> = Vec::new();
    // Openings: a shutter, then doors alternating sides, then windows in the gaps.
    if let Some(s) = def.shutter_at {
        let run = &mut runs[1];
        let (a, bb) = (s.0 - 1.25, s.0 + 1.25);
        if run.free(a, bb) {
            let m = mat("shutter_material", &def.shutter_material, "shutter")?;
            run.openings.push(Opening { kind: OpeningKind::Door, offset: a + t / 2.0, width: 2.5, height: 2.3_f32.min(h - 0.1), sill: 0.0, fill: Some(m) });
            run.taken.push((a, bb));
        }
    }
    let (dw, dh) = (num(def.door_width, 0.9), num(def.door_height, 2.1).min(h - 0.1));
    let (ww, wh, sill) = (num(def.window_width, 1.5), num(def.window_height, 1.2), num(def.window_sill, 0.9));
    for (k, item) in def.items.iter().enumerate() {
        let field = format!("items[{k}]");
        let (d0, d1) = (item.from.0, item.to.0);
        let x = match item.side.as_str() {
            "left" => -hw,
            "right" => hw,
            other => return Err(err(&format!("{field}.side"), format!("`{other}` is not left or right"))),
        };
        // The furnished run holding both ends of the item on that wall.
        let along = |run: &Run, d: f32| -> Option<f32> {
            let q = p(x, -d);
            let s = (q - run.from).dot((run.to - run.from).normalize());
            ((run.at(s) - q).length() < 1e-3 && (-1e-3..=run.len() + 1e-3).contains(&s)).then_some(s)
        };
        let found = runs.iter().enumerate().filter(|(_, r)| r.furnished).find_map(|(i, r)| Some((i, along(r, d0)?, along(r, d1)?)));
        let Some((i, s0, s1)) = found.filter(|_| d1 > d0) else {
            return Err(err(&format!("{field}.from"), format!("{d0}–{d1} m on the {} wall is not one stretch of wall (does it cross the branch or leave the {len} m corridor?)", item.side)));
        };
        let (a, bb) = (s0.min(s1), s0.max(s1));
        let run = &mut runs[i];
        if !run.free(a, bb) {
            return Err(err(&format!("{field}.from"), format!("{d0}–{d1} m on the {} wall overlaps another item or a wall end", item.side)));
        }
        run.taken.push((a, bb));
        match item.kind.as_str() {
            "door" | "window" => {
                let (kind, height, base, fill) = if item.kind == "door" { (OpeningKind::Door, num(item.height, dh), num(item.base, 0.0), door_m) } else { (OpeningKind::Window, num(item.height, wh), num(item.base, sill), glass_m) };
                if base + height > h - 0.05 {
                    return Err(err(&format!("{field}.height"), format!("base {base} + height {height} exceeds the corridor height {h}")));
                }
                run.openings.push(Opening { kind, offset: a + t / 2.0, width: bb - a, height, sill: base, fill: Some(fill) });
            }
            "lockers" => {
                let m = mat("locker_material", &def.locker_material, "locker")?;
                fixtures.push((SemanticClass::Locker, Shape::Box(Vec3::new(bb - a, num(item.height, 1.8), LOCKER_DEPTH)), against(run, (a + bb) / 2.0, t, LOCKER_DEPTH, num(item.base, 0.0)), m));
            }
            "panel" => {
                let m = mat("panel_material", &def.panel_material, "panel")?;
                fixtures.push((SemanticClass::Fixture, Shape::Box(Vec3::new(bb - a, num(item.height, 2.2), PANEL_DEPTH)), against(run, (a + bb) / 2.0, t, PANEL_DEPTH, num(item.base, 0.05)), m));
            }
            other => return Err(err(&format!("{field}.kind"), format!("unknown item kind `{other}` (door, window, lockers or panel)"))),
        }
    }
    let sign_m = mat("sign_material", &def.sign_material, "sign")?;
    if let Some(spacing) = def.door_spacing.map(|n| n.0).filter(|s| *s > 0.0) {
        for (k, run) in runs.iter_mut().filter(|r| r.furnished).enumerate() {
            let mut s = spacing / 2.0 + (k % 2) as f32 * spacing / 2.0;
            while s + dw / 2.0 < run.len() {
                let (a, bb) = (s - dw / 2.0, s + dw / 2.0);
                if run.free(a, bb) {
                    run.openings.push(Opening { kind: OpeningKind::Door, offset: a + t / 2.0, width: dw, height: dh, sill: 0.0, fill: Some(door_m) });
                    run.taken.push((a, bb));
                    // A room sign beside the door at eye height.
                    let pos = run.at(bb + 0.25) + run.inward() * (t / 2.0 + 0.005);
                    fixtures.push((SemanticClass::Sign, Shape::Panel(Vec2::new(0.2, 0.2)), face(run, pos, 1.5), sign_m));
                }
                s += spacing;
            }
        }
    }
    if let Some(spacing) = def.window_spacing.map(|n| n.0).filter(|s| *s > 0.0) {
        if sill + wh > h - 0.05 {
            return Err(err("window_height", format!("window sill {sill} + height {wh} exceeds the corridor height {h}")));
        }
        for run in runs.iter_mut().filter(|r| r.furnished) {
            let mut s = spacing / 2.0;
            while s + ww / 2.0 < run.len() {
                let (a, bb) = (s - ww / 2.0, s + ww / 2.0);
                if run.free(a, bb) {
                    run.openings.push(Opening { kind: OpeningKind::Window, offset: a + t / 2.0, width: ww, height: wh, sill, fill: Some(glass_m) });
                    run.taken.push((a, bb));
                }
                s += spacing;
            }
        }
    }
    let placements = |runs: &mut Vec<Run>, spacing: Option<Num>, width: f32, out: &mut Vec<(usize, f32)>| {
        let Some(spacing) = spacing.map(|n| n.0).filter(|s| *s > 0.0) else { return };
        for (i, run) in runs.iter_mut().enumerate().filter(|(_, r)| r.furnished) {
            let mut s = spacing / 2.0;
            while s + width / 2.0 < run.len() {
                if run.free(s - width / 2.0, s + width / 2.0) {
                    run.taken.push((s - width / 2.0, s + width / 2.0));
                    out.push((i, s));
                }
                s += spacing;
            }
        }
    };
    let mut lockers = Vec::new();
    placements(&mut runs, def.locker_spacing, 1.2, &mut lockers);
    if !lockers.is_empty() {
        let m = mat("locker_material", &def.locker_material, "locker")?;
        for (i, s) in lockers {
            fixtures.push((SemanticClass::Locker, Shape::Box(Vec3::new(1.2, 1.8, LOCKER_DEPTH)), against(&runs[i], s, t, LOCKER_DEPTH, 0.0), m));
        }
    }
    let mut panels = Vec::new();
    placements(&mut runs, def.panel_spacing, 1.0, &mut panels);
    if !panels.is_empty() {
        let m = mat("panel_material", &def.panel_material, "panel")?;
        for (i, s) in panels {
            fixtures.push((SemanticClass::Fixture, Shape::Box(Vec3::new(1.0, 1.1, PANEL_DEPTH)), against(&runs[i], s, t, PANEL_DEPTH, 0.1), m));
        }
    }
    let mut extinguishers = Vec::new();
    placements(&mut runs, def.extinguisher_spacing, 0.3, &mut extinguishers);
    if !extinguishers.is_empty() {
        let m = mat("extinguisher_material", &def.extinguisher_material, "extinguisher")?;
        for (i, s) in extinguishers {
            let run = &runs[i];
            let pos = run.at(s) + run.inward() * (t / 2.0 + 0.12);
            fixtures.push((SemanticClass::Fixture, Shape::Cylinder { radius: 0.09, height: 0.55 }, face(run, pos, 0.3), m));
        }
    }
    // Ceiling light panels down the centre lines, each with a point light below it.
    let mut light_spots: Vec<Vec2> = Vec::new();
    if let Some(spacing) = def.light_spacing.map(|n| n.0).filter(|s| *s > 0.0) {
        let mut s = spacing / 2.0;
        while s < len - 0.3 {
            light_spots.push(p(0.0, -s));
            s += spacing;
        }
        if shape != "straight" {
            let mut s = w / 2.0 + spacing / 2.0;
            while s < w / 2.0 + bl - 0.3 {
                light_spots.push(p(s, -b));
                s += spacing;
            }
        }
    }
    let light_m = if light_spots.is_empty() { 0 } else { mat("light_material", &def.light_material, "light_panel")? };
    let color = kelvin_to_rgb(num(def.light_temperature_k, 4000.0));
    let intensity = num(def.light_intensity, 600.0);
    let light_range = crate::scene::default_range(intensity);
    // Transform local plan and fixtures into the world.
    let origin = def.origin.as_ref().map(v3).unwrap_or(Vec3::ZERO);
    let world = Mat4::from_rotation_translation(Quat::from_rotation_y(num(def.heading_deg, 0.0).to_radians()), origin) * Mat4::from_scale(Vec3::new(mirror, 1.0, 1.0));
    let plan = |q: Vec2| {
        let v = world.transform_point3(Vec3::new(q.x, 0.0, q.y));
        Vec2::new(v.x, v.z)
    };
    for spot in light_spots {
        let local = Mat4::from_translation(Vec3::new(spot.x, h - 0.01, spot.y)) * Mat4::from_rotation_x(std::f32::consts::FRAC_PI_2);
        fixtures.push((SemanticClass::Light, Shape::Panel(Vec2::new(0.6, 1.2)), local, light_m));
        built.lights.push(Light::Point { position: world.transform_point3(Vec3::new(spot.x, h - 0.3, spot.y)), intensity, color, range: light_range });
    }
    for (k, run) in runs.into_iter().enumerate() {
        // Extend each run by half the thickness so that corners close.
        let d = (run.to - run.from).normalize();
        let (from, to) = (run.from - d * t / 2.0, run.to + d * t / 2.0);
        let (from, to) = if mirror < 0.0 { (plan(to), plan(from)) } else { (plan(from), plan(to)) };
        let total = run.len() + t;
        let openings = run
            .openings
            .into_iter()
            .map(|mut o| {
                if mirror < 0.0 {
                    o.offset = total - o.offset - o.width;
                }
                o
            })
            .collect();
        built.walls.push((format!("{name}.wall[{k}]"), Wall { points: vec![from, to], base: origin.y, height: h, thickness: t, material_left: wall_m, material_right: wall_m, openings }));
    }
    // Floor and ceiling from the outline of wall centrelines.
    let mut outline = vec![p(-hw, 0.0), p(hw, 0.0)];
    match shape {
        "straight" => outline.push(p(hw, -len)),
        _ => {
            outline.extend([p(hw, -(b - hw)), p(hw + bl, -(b - hw)), p(hw + bl, -(b + hw)), p(hw, -(b + hw))]);
            if b + hw < len - 1e-3 {
                outline.push(p(hw, -len));
            }
        }
    }
    outline.push(p(-hw, -len));
    let outline: Vec<Vec2> = outline.into_iter().map(plan).collect();
    let floor_m = mat("floor_material", &def.floor_material, "carpet")?;
    let ceiling_m = mat("ceiling_material", &def.ceiling_material, "ceiling")?;
    built.slabs.push((format!("{name}.floor"), Slab { polygon: outline.clone(), elevation: origin.y, thickness: 0.2, class: SemanticClass::Floor, material: floor_m }));
    built.slabs.push((format!("{name}.ceiling"), Slab { polygon: outline, elevation: origin.y + h, thickness: 0.2, class: SemanticClass::Ceiling, material: ceiling_m }));
    for (k, (class, shape, local, material)) in fixtures.into_iter().enumerate() {
        built.fixtures.push((format!("{name}.{}[{k}]", class.name()), Fixture { class, shape, transform: world * local, material }));
    }
    Ok(built)
}

/// Depth of a locker row (m).
const LOCKER_DEPTH: f32 = 0.5;
/// Depth of a wall panel (m).
const PANEL_DEPTH: f32 = 0.02;

/// The transform of a box `depth` deep standing against `run` (a wall `t` thick) at
/// distance `s` along it, its bottom at height `base`, facing into the corridor.
fn against(run: &Run, s: f32, t: f32, depth: f32, base: f32) -> Mat4 {
    face(run, run.at(s) + run.inward() * (t / 2.0 + depth / 2.0), base)
}

/// A local transform placing an object at plan position `pos`, height `y`, with its
/// local +Z facing into the corridor from `run`.
fn face(run: &Run, pos: Vec2, y: f32) -> Mat4 {
    let n = run.inward();
    let yaw = n.x.atan2(n.y);
    Mat4::from_translation(Vec3::new(pos.x, y, pos.y)) * Mat4::from_rotation_y(yaw)
}

#[cfg(test)]
mod tests {
    use crate::scene::{load_str, SemanticClass};
    use std::path::Path;

    fn scene(items: &str) -> Result<crate::scene::Scene, String> {
        let materials = ["plaster", "carpet", "ceiling", "door", "glass", "locker", "panel", "sign"].map(|m| format!("[[materials]]\nname = \"{m}\"\n")).concat();
        let text = format!("[scene]\nname = \"t\"\n{materials}[[cameras]]\nname = \"c\"\nmodel = \"pinhole\"\nresolution = [32, 32]\nhfov_deg = 90\nposition = [0, 1, -1]\n[[corridor]]\nshape = \"T\"\nlength = 20\nwidth = 2\nbranch_at = 10\n{items}");
        load_str(&text, Path::new("t.toml")).map_err(|e| e.to_string())
    }

    fn item(kind: &str, side: &str, from: f32, to: f32) -> String {
        format!("[[corridor.items]]\nkind = \"{kind}\"\nside = \"{side}\"\nfrom = {from}\nto = {to}\n")
    }

    /// The x and z extent of every vertex of the elements of `class`.
    fn extent(s: &crate::scene::Scene, class: SemanticClass) -> Vec<(f32, f32, f32, f32)> {
        s.elements.iter().filter(|e| e.class == class).map(|e| {
            let ps: Vec<glam::Vec3> = e.surfaces.iter().flat_map(|(_, m)| m.positions.iter().copied()).collect();
            let f = |g: fn(&glam::Vec3) -> f32| ps.iter().map(g).fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
            let ((x0, x1), (z0, z1)) = (f(|p| p.x), f(|p| p.z));
            (x0, x1, z0, z1)
        }).collect()
    }

    #[test]
    fn items_stand_where_they_are_placed() {
        // A door on the left 2–3 m from the start, lockers on the right 13–16 m (past the
        // branch, on the far right run), a window on the right 4–6 m.
        let s = scene(&[item("door", "left", 2.0, 3.0), item("lockers", "right", 13.0, 16.0), item("window", "right", 4.0, 6.0)].concat()).unwrap();
        let doors = extent(&s, SemanticClass::Door);
        assert_eq!(doors.len(), 1);
        let (x0, x1, z0, z1) = doors[0];
        assert!(x1 < -0.9 && x0 > -1.3, "on the left wall (x = −1): {:?}", doors[0]);
        assert!((z0 + 3.0).abs() < 0.05 && (z1 + 2.0).abs() < 0.05, "from 2 to 3 m along −Z: {:?}", doors[0]);
        let lockers = extent(&s, SemanticClass::Locker);
        assert_eq!(lockers.len(), 1);
        let (x0, x1, z0, z1) = lockers[0];
        assert!(x0 > 0.3 && x1 < 1.0, "against the right wall, in the corridor: {:?}", lockers[0]);
        assert!((z0 + 16.0).abs() < 0.05 && (z1 + 13.0).abs() < 0.05, "{:?}", lockers[0]);
        let windows = extent(&s, SemanticClass::Window);
        assert_eq!(windows.len(), 1);
        assert!((windows[0].2 + 6.0).abs() < 0.05 && (windows[0].3 + 4.0).abs() < 0.05, "{:?}", windows[0]);
    }

    #[test]
    fn misplaced_items_are_named() {
        for (items, says) in [
            (item("door", "right", 9.0, 10.5), "items[0].from"),                        // crosses the branch opening
            ([item("panel", "left", 2.0, 4.0), item("door", "left", 3.5, 4.5)].concat(), "overlaps"),
            (item("door", "up", 2.0, 3.0), "`up` is not left or right"),
            (item("sofa", "left", 2.0, 3.0), "unknown item kind `sofa`"),
            (item("door", "left", 3.0, 2.0), "is not one stretch of wall"),
        ] {
            let e = scene(&items).unwrap_err();
            assert!(e.contains(says) && e.contains("t.toml"), "{says}: {e}");
        }
    }
}
