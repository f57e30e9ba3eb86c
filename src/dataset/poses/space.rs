//! `kind = "space"`: poses from the spaces of an IFC model (`space = "Flur*"`, matched
//! against each space's name and long name), so a corridor twin needs no hand-placed
//! path. The spaces' footprints on each storey are joined and their centre lines found
//! (the medial axis, [`crate::scene::medial`]); the frames are then
//!
//! - `places`: places along the centre lines (each line cut into places of about
//!   `place_length` metres), the camera heading along the line;
//! - `orientations`: anywhere along the lines, one class per heading relative to the line;
//! - `views`: anywhere inside each space (uniform over its footprint), any heading, one
//!   class per space;
//! - `junctions`: about each point where three or more centre lines meet (corridors
//!   crossing or branching), any heading, one class per junction.
//!
//! Heights are above the floor of the space under the camera. The IFC file is the scene's
//! `[[ifc]]` element (`ifc = k`, the only one by default), placed and filtered by storey as
//! the scene places it, or a file of its own (`ifc = "path.ifc"`); `storeys = [...]` keeps
//! the spaces of some of those storeys.

use super::path::orientation_yaws;
use super::polyline::{heading_deg, point_at, right_of};
use super::{FramePose, PoseSet};
use crate::dataset::collide::Collider;
use crate::dataset::config::{span, RangeDef, Source, Span};
use crate::dataset::DatasetError;
use crate::scene::error::SceneError;
use crate::scene::medial::{covered_area, skeleton, CentreLine, Junction};
use crate::scene::{ifc, Pose, SemanticClass};
use glam::{Mat4, Vec2, Vec3};
use rand::Rng;
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use std::ops::Range;
use std::path::PathBuf;

/// Centre lines shorter than this are dropped (m).
const MIN_LINE: f32 = 0.5;
/// Spaces with less floor than this to stand on (m²) are left out (a stairwell's void).
const MIN_STANDING_M2: f32 = 0.5;
/// How far a floor face or the surface under a camera may lie from the space's floor (m).
const FLOOR_SLACK: f32 = 0.35;

/// How a space pose set labels its frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpaceClasses {
    /// Places along the centre lines.
    Places,
    /// Headings relative to the centre lines.
    Orientations,
    /// One class per space: views from anywhere inside it.
    Views,
    /// One class per junction of the centre lines.
    Junctions,
}

/// A space the pose set draws from, in the scene's frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SpaceArea {
    /// Class label for `views`: the long name (else the name), made unique.
    pub label: String,
    /// The space's `Name` and `LongName`.
    pub names: [String; 2],
    /// `GlobalId`.
    pub global_id: String,
    /// Floor height (scene y, m).
    pub floor: f32,
    /// Footprint area (m²).
    pub area_m2: f32,
    /// Footprint triangles in the scene's plan.
    #[serde(skip)]
    pub footprint: Vec<[Vec2; 3]>,
}

/// `kind = "space"`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SpaceSpec {
    /// The glob matched against space names and long names.
    pub space: String,
    /// The IFC file.
    pub file: PathBuf,
    /// How frames are labelled.
    pub classes: SpaceClasses,
    /// The spaces matched.
    pub areas: Vec<SpaceArea>,
    /// Their centre lines (scene plan), at least `MIN_LINE` long.
    pub lines: Vec<CentreLine>,
    /// Where three or more lines meet.
    pub junctions: Vec<Junction>,
    /// Each place class: its line and the stretch `[s0, s1]` along it (m).
    pub places: Vec<(usize, f32, f32)>,
    /// Heading of each orientation class relative to the line (degrees).
    pub yaws_deg: Vec<f32>,
    /// Left/right swing about the class heading (degrees; places and orientations).
    pub swing_deg: Span,
    /// Pitch range (degrees).
    pub pitch_deg: Span,
    /// Camera height above the floor (m).
    pub height: Span,
    /// Sideways offset from the centre line (m, + to the right; places and orientations).
    pub lateral: Span,
    /// Largest distance of a junction view from its junction (m).
    pub radius: f32,
    /// Frames per class.
    pub per_class: u64,
}

/// The matched spaces of one storey: their footprints and the floor faces under them
/// (scene plan), whose centre lines are found together.
struct Level {
    storey: Option<String>,
    footprint: Vec<[Vec2; 3]>,
    floor: Vec<[Vec2; 3]>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SpaceDef {
    space: String,
    ifc: Option<toml::Value>,
    storeys: Option<Vec<String>>,
    classes: SpaceClasses,
    place_length: Option<f64>,
    orientations: Option<usize>,
    yaws_deg: Option<Vec<f64>>,
    swing_deg: Option<RangeDef>,
    pitch_deg: Option<RangeDef>,
    height: Option<RangeDef>,
    lateral: Option<RangeDef>,
    radius: Option<f64>,
    cell: Option<f64>,
    per_class: u64,
}

/// The keys of a scene's `[[ifc]]` element a space pose set needs (the scene loader
/// checks the rest).
#[derive(Deserialize)]
struct IfcElement {
    path: String,
    position: Option<[f32; 3]>,
    ypr_deg: Option<[f32; 3]>,
    #[serde(default)]
    storeys: Vec<String>,
}

impl SpaceSpec {
    /// Reads the space keys of a `[[pose_sets]]` table (`rest`: the table less the keys
    /// every kind shares), reading the IFC file's spaces and finding their centre lines.
    pub(super) fn parse(src: &Source, rest: &toml::Table, sp: &Range<usize>, field: &str) -> Result<Self, SceneError> {
        let f = |k: &str| format!("{field}.{k}");
        let d: SpaceDef = src.parse(rest, sp, field)?;
        let element = match &d.ifc {
            None if src.ifc.len() == 1 => src.ifc[0].clone(),
            None if src.ifc.is_empty() => return Err(src.err(sp, &f("ifc"), "the file has no [[ifc]] element; name the IFC file with `ifc = \"building.ifc\"`")),
            None => return Err(src.err(sp, &f("ifc"), format!("the file has {} [[ifc]] elements; say which with `ifc = k` (from 0)", src.ifc.len()))),
            Some(toml::Value::Integer(k)) => usize::try_from(*k).ok().and_then(|k| src.ifc.get(k)).cloned().ok_or_else(|| src.err(sp, &f("ifc"), format!("no [[ifc]] element {k}: the file has {}", src.ifc.len())))?,
            Some(toml::Value::String(path)) => toml::Table::from_iter([("path".to_string(), toml::Value::String(path.clone()))]),
            Some(_) => return Err(src.err(sp, &f("ifc"), "must be the index of the scene's [[ifc]] element or an IFC file's path")),
        };
        let element: IfcElement = element.try_into().map_err(|e: toml::de::Error| src.err(sp, &f("ifc"), format!("the [[ifc]] element: {}", e.message())))?;
        let file = src.resolve(&element.path);
        // The spaces, and the floor slabs and coverings that say where one can stand in them
        // (read once per file for all the space pose sets of the config).
        let cached = src.ifc_floors.borrow().get(&file).cloned();
        let model = match cached {
            Some(m) => m,
            None => {
                let floors = ifc::Filter { only: vec!["IfcSlab".into(), "IfcCovering".into()], ..ifc::Filter::default() };
                let m = std::rc::Rc::new(ifc::read(&file, &floors).map_err(|e| src.err(sp, &f("ifc"), e.to_string()))?);
                src.ifc_floors.borrow_mut().insert(file.clone(), m.clone());
                m
            }
        };
        let info = &model.info;
        let pattern = glob::Pattern::new(&d.space).map_err(|e| src.err(sp, &f("space"), format!("not a glob: {e}")))?;
        let [yaw, pitch, roll] = element.ypr_deg.unwrap_or([0.0; 3]);
        let placement = Mat4::from_rotation_translation(Pose::from_ypr_deg(Vec3::ZERO, yaw, pitch, roll).rotation, Vec3::from(element.position.unwrap_or([0.0; 3])));
        let storeys = d.storeys.clone().unwrap_or_default();
        for name in &storeys {
            if !info.storeys.iter().any(|t| &t.name == name) || !(element.storeys.is_empty() || element.storeys.contains(name)) {
                return Err(src.err(sp, &f("storeys"), format!("storey `{name}` is not one of the scene's storeys of {}", file.display())));
            }
        }
        let on = |names: &[String], s: &ifc::Space| names.is_empty() || s.storey.as_ref().is_some_and(|t| names.contains(t));
        let on_storeys = |s: &ifc::Space| on(&element.storeys, s) && on(&storeys, s);
        let matched: Vec<&ifc::Space> = info.spaces.iter().filter(|s| on_storeys(s) && (pattern.matches(&s.name) || pattern.matches(&s.long_name))).collect();
        if matched.is_empty() {
            let names: Vec<String> = info.spaces.iter().filter(|s| on_storeys(s)).take(12).map(|s| format!("`{}` ({})", s.long_name, s.name)).collect();
            return Err(src.err(sp, &f("space"), format!("no space of {} (on the element's storeys) is named `{}`; some it has: {}", file.display(), d.space, names.join(", "))));
        }
        let cell = within_or(src, sp, &f("cell"), d.cell, 0.1, 0.01, 2.0)?;
        let mut areas: Vec<SpaceArea> = Vec::new();
        let mut levels: Vec<Level> = Vec::new();
        for s in matched {
            let Some(centre) = s.floor_centre.filter(|_| !s.footprint.is_empty()) else {
                tracing::warn!("{}: space #{} `{}` has no footprint; pose set `{}` leaves it out", file.display(), s.id, s.long_name, d.space);
                continue;
            };
            let plan = |p: Vec2| {
                let w = placement.transform_point3(Vec3::new(p.x, centre[1] as f32, p.y));
                Vec2::new(w.x, w.z)
            };
            let footprint: Vec<[Vec2; 3]> = s.footprint.iter().map(|t| t.map(plan)).collect();
            let faces = floor_faces(&model.products, centre[1] as f32, &placement);
            if faces.is_empty() {
                tracing::warn!("{}: no floor slab under space #{} `{}`; its centre lines ignore floor openings", file.display(), s.id, s.long_name);
            } else if covered_area(&footprint, &faces, cell) < MIN_STANDING_M2 {
                tracing::warn!("{}: space #{} `{}` has less than {MIN_STANDING_M2} m² of floor to stand on; pose set `{}` leaves it out", file.display(), s.id, s.long_name, d.space);
                continue;
            }
            let base = if s.long_name.is_empty() { s.name.clone() } else { s.long_name.clone() };
            let label = if areas.iter().any(|a| a.label == base) { format!("{base} #{}", s.id) } else { base };
            match levels.iter_mut().find(|l| l.storey == s.storey) {
                Some(level) => {
                    level.footprint.extend_from_slice(&footprint);
                    level.floor.extend_from_slice(&faces);
                }
                None => levels.push(Level { storey: s.storey.clone(), footprint: footprint.clone(), floor: faces }),
            }
            let floor = placement.transform_point3(Vec3::new(centre[0] as f32, centre[1] as f32, centre[2] as f32)).y;
            areas.push(SpaceArea { label, names: [s.name.clone(), s.long_name.clone()], global_id: s.global_id.clone(), floor, area_m2: s.area_m2.unwrap_or(0.0) as f32, footprint });
        }
        if areas.is_empty() {
            return Err(src.err(sp, &f("space"), format!("no space named `{}` has a footprint and floor to draw poses in", d.space)));
        }
        let (mut lines, mut junctions) = (Vec::new(), Vec::new());
        for level in &levels {
            let s = skeleton(&level.footprint, Some(level.floor.as_slice()).filter(|t| !t.is_empty()), cell);
            lines.extend(s.lines.into_iter().filter(|l| l.length() >= MIN_LINE));
            junctions.extend(s.junctions);
        }
        let place_length = within_or(src, sp, &f("place_length"), d.place_length, 5.0, 0.1, 1e4)?;
        let places = lines
            .iter()
            .enumerate()
            .flat_map(|(l, line)| {
                let len = line.length();
                let n = ((len / place_length).round() as usize).max(1);
                (0..n).map(move |k| (l, len * k as f32 / n as f32, len * (k + 1) as f32 / n as f32))
            })
            .collect::<Vec<_>>();
        let classes = d.classes;
        if matches!(classes, SpaceClasses::Places | SpaceClasses::Orientations) && lines.is_empty() {
            return Err(src.err(sp, &f("space"), format!("the spaces named `{}` have no centre line of {MIN_LINE} m or more (too small for the {cell} m raster?)", d.space)));
        }
        if classes == SpaceClasses::Junctions && junctions.is_empty() {
            return Err(src.err(sp, &f("classes"), format!("the centre lines of the spaces named `{}` have no junction (no place where three or more meet)", d.space)));
        }
        let yaws_deg = match classes {
            SpaceClasses::Orientations => orientation_yaws(src, sp, field, d.yaws_deg, d.orientations)?,
            _ => vec![0.0],
        };
        Ok(SpaceSpec {
            space: d.space,
            file,
            classes,
            areas,
            lines,
            junctions,
            places,
            yaws_deg,
            swing_deg: span(src, sp, &f("swing_deg"), d.swing_deg, Span(-10.0, 10.0), -180.0, 180.0)?,
            pitch_deg: span(src, sp, &f("pitch_deg"), d.pitch_deg, Span::fixed(0.0), -89.0, 89.0)?,
            height: span(src, sp, &f("height"), d.height, Span(1.4, 1.7), 0.0, 1e3)?,
            lateral: span(src, sp, &f("lateral"), d.lateral, Span::fixed(0.0), -1e3, 1e3)?,
            radius: within_or(src, sp, &f("radius"), d.radius, 1.0, 0.0, 1e3)?,
            per_class: d.per_class,
        })
    }

    /// The class labels, in index order.
    pub(super) fn labels(&self) -> Vec<String> {
        match self.classes {
            SpaceClasses::Places => (0..self.places.len()).map(|k| format!("place{k:03}")).collect(),
            SpaceClasses::Orientations => (0..self.yaws_deg.len()).map(|k| format!("orient{k}")).collect(),
            SpaceClasses::Views => self.areas.iter().map(|a| a.label.clone()).collect(),
            SpaceClasses::Junctions => (0..self.junctions.len()).map(|k| format!("junction{k}")).collect(),
        }
    }

    /// The floor under plan point `p`: that of the first space whose footprint holds it,
    /// else of the space with the nearest footprint corner.
    fn floor_at(&self, p: Vec2) -> f32 {
        if let Some(a) = self.areas.iter().find(|a| a.footprint.iter().any(|t| crate::scene::polygon::in_triangle(p, *t))) {
            return a.floor;
        }
        let near = |a: &SpaceArea| a.footprint.iter().flatten().map(|q| q.distance_squared(p)).fold(f32::MAX, f32::min);
        self.areas.iter().min_by(|a, b| near(a).total_cmp(&near(b))).map_or(0.0, |a| a.floor)
    }

    /// Frame `index` of `set` (this space set's), drawn from `rng` until the camera is free.
    pub(super) fn frame(&self, set: &PoseSet, rng: &mut Pcg64, index: u64, collider: &Collider, classes: &[String]) -> Result<FramePose, DatasetError> {
        let k = (index / self.per_class) as usize;
        let total: f32 = self.lines.iter().map(CentreLine::length).sum();
        let draw = |rng: &mut Pcg64| {
            let (height, pitch) = (self.height.sample(rng), self.pitch_deg.sample(rng));
            let (plan, yaw, mut drawn) = match self.classes {
                SpaceClasses::Places | SpaceClasses::Orientations => {
                    let (line, s) = match self.classes {
                        SpaceClasses::Places => {
                            let (line, s0, s1) = self.places[k];
                            (line, Span(s0, s1).sample(rng))
                        }
                        _ => {
                            let mut at = Span(0.0, total).sample(rng);
                            let mut line = 0;
                            while line + 1 < self.lines.len() && at > self.lines[line].length() {
                                at -= self.lines[line].length();
                                line += 1;
                            }
                            (line, at)
                        }
                    };
                    let (lateral, swing) = (self.lateral.sample(rng), self.swing_deg.sample(rng));
                    let (at, dir) = point_at(&self.lines[line].points, s);
                    let yaw = heading_deg(dir) + self.yaws_deg.get(k).filter(|_| self.classes == SpaceClasses::Orientations).copied().unwrap_or(0.0) + swing;
                    (at + right_of(dir) * lateral, yaw, serde_json::json!({"line": line, "s": s, "lateral": lateral, "swing_deg": swing}))
                }
                SpaceClasses::Views => {
                    let area = &self.areas[k];
                    let mut pick = rng.random_range(0.0..=area.footprint.iter().map(|t| tri_area(*t)).sum::<f32>());
                    let t = area.footprint.iter().find(|t| { pick -= tri_area(**t); pick <= 0.0 }).unwrap_or(&area.footprint[area.footprint.len() - 1]);
                    let (mut u, mut v) = (rng.random::<f32>(), rng.random::<f32>());
                    if u + v > 1.0 {
                        (u, v) = (1.0 - u, 1.0 - v);
                    }
                    (t[0] + (t[1] - t[0]) * u + (t[2] - t[0]) * v, rng.random_range(0.0..360.0), serde_json::json!({"space": area.global_id}))
                }
                SpaceClasses::Junctions => {
                    let j = self.junctions[k];
                    let (r, a) = (self.radius * rng.random::<f32>().sqrt(), rng.random_range(0.0..std::f32::consts::TAU));
                    (j.at + r * Vec2::from_angle(a), rng.random_range(0.0..360.0), serde_json::json!({"junction": [j.at.x, j.at.y], "distance": r}))
                }
            };
            let floor = self.floor_at(plan);
            drawn["height"] = height.into();
            drawn["pitch_deg"] = pitch.into();
            drawn["yaw_deg"] = yaw.into();
            let eye = Vec3::new(plan.x, floor + height, plan.y);
            // Something to stand on: a surface under the camera, no lower than the floor.
            collider.drop_below(eye).filter(|d| *d <= height + FLOOR_SLACK)?;
            Some((Pose::from_ypr_deg(eye, yaw, pitch, 0.0), drawn))
        };
        let (pose, drawn, rejected) = set.draw_free(rng, index, collider, &draw)?;
        Ok(FramePose { class: classes[k].clone(), class_index: k, split_key: set.cell_key(pose.position), pose, clip: None, drawn, rejected })
    }
}

/// The upward faces of the floor elements among `products` that lie within
/// `FLOOR_SLACK` of the floor height `level` (file frame, before `placement`),
/// as plan triangles after it: where one can stand on those floors.
fn floor_faces(products: &[ifc::Product], level: f32, placement: &Mat4) -> Vec<[Vec2; 3]> {
    let mut out = Vec::new();
    for part in products.iter().filter(|p| p.class == SemanticClass::Floor).flat_map(|p| &p.parts) {
        let m = &part.mesh;
        for t in m.indices.chunks_exact(3) {
            let [a, b, c] = [t[0], t[1], t[2]].map(|i| m.positions[i as usize]);
            let up = (b - a).cross(c - a).normalize_or_zero().y > 0.7;
            if up && [a, b, c].iter().all(|p| (p.y - level).abs() <= FLOOR_SLACK) {
                out.push([a, b, c].map(|p| {
                    let w = placement.transform_point3(p);
                    Vec2::new(w.x, w.z)
                }));
            }
        }
    }
    out
}

/// Area of a plan triangle.
fn tri_area([a, b, c]: [Vec2; 3]) -> f32 {
    (b - a).perp_dot(c - a).abs() / 2.0
}

/// `v` (or `default` when absent) checked to lie in `[min, max]`, else an error naming `field`.
fn within_or(src: &Source, sp: &Range<usize>, field: &str, v: Option<f64>, default: f32, min: f64, max: f64) -> Result<f32, SceneError> {
    match v {
        None => Ok(default),
        Some(v) if v.is_finite() && v >= min && v <= max => Ok(v as f32),
        Some(v) => Err(src.err(sp, field, format!("must be a number in [{min}, {max}], got {v}"))),
    }
}
