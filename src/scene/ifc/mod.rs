//! IFC building models (ISO 10303-21 STEP files, IFC2x3 and IFC4, plain or gzip): what a
//! file holds ([`Info`]: schema, storeys, product counts per class, spaces with areas,
//! material names) and its building elements as meshes with semantic classes, surface-style
//! colours, material names (`appearance.rs`) and their IFC GlobalIds, both from [`read`].
//! The whole file is validated first (every reference defined, no cycles, bounded nesting,
//! finite coordinates), so a bad file fails naming the line and entity before anything is
//! meshed; after meshing, faces that two elements share in one plane are kept by one of
//! them only (`coplanar.rs`), so renders do not z-fight.
//!
//! Entities are parsed by `ifc-lite-core` and meshed by `ifc-lite-geometry` (MPL-2.0): its
//! geometry router evaluates extruded area solids over every profile kind, faceted and
//! advanced B-reps, triangulated and polygonal face sets, shell-based surface models,
//! mapped items, half-space clippings and the openings of `IfcRelVoidsElement`, placement
//! chains and the project's length unit. Measured on the DigitalHub model (Revit IFC4,
//! 14 MB, 266 k entities): every one of its ~800 building elements meshes, ~590 k triangles
//! in under a second. IFC is Z-up; meshes come out in the scene's frame (+Y up, IFC's +Y
//! becomes −Z), in metres.

mod appearance;
pub mod coplanar;

pub use appearance::Style;
use appearance::{element_style, styles, Materials};
use super::mesh::Mesh;
use super::{SceneError, SemanticClass};
use glam::{Vec2, Vec3};
use ifc_lite_core::{DecodedEntity, EntityDecoder, EntityScanner};
use ifc_lite_geometry::GeometryRouter;
use rustc_hash::FxHashMap;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Largest IFC file accepted (bytes); the file is read whole.
pub const MAX_IFC_BYTES: u64 = 1 << 30;

/// The schemas read (`FILE_SCHEMA` of the header, upper case, prefix match).
const SCHEMAS: [&str; 2] = ["IFC2X3", "IFC4"];

/// A building storey: its name and elevation in metres.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Storey {
    /// `Name`.
    pub name: String,
    /// `Elevation`, in metres (0 where the file gives none).
    pub elevation_m: f64,
}

/// A space (a room, a corridor): names and the storey that holds it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Space {
    /// The STEP entity id (`#id`).
    pub id: u32,
    /// `GlobalId`.
    pub global_id: String,
    /// `Name` (in Revit exports the room number).
    pub name: String,
    /// `LongName` (the room's name, e.g. "Flur").
    pub long_name: String,
    /// The storey's name, where the file places the space in one.
    pub storey: Option<String>,
    /// Floor area in m² of the space's meshed footprint (its triangles facing down,
    /// projected), where its body meshes.
    pub area_m2: Option<f64>,
    /// The footprint's area-weighted centre on the space's floor, in scene coordinates
    /// (metres, +Y up), where its body meshes.
    pub floor_centre: Option<[f64; 3]>,
    /// The top of the space's body (its ceiling), scene y in metres.
    pub ceiling_m: Option<f64>,
    /// The footprint's triangles in the scene's plan, (x, z) corners.
    #[serde(skip)]
    pub footprint: Vec<[Vec2; 3]>,
}

impl Space {
    /// Lamp positions over the footprint, `below` metres under the ceiling and at least
    /// `spacing` metres apart: candidates on a 0.25 m grid inside the footprint, taken
    /// greedily by their clearance from its edge (the largest circle, up to 1.5 m, that
    /// stays inside), so lamps sit on the centre lines of narrow corridors and spread over
    /// open halls.
    pub fn lamps(&self, spacing: f32, below: f32) -> Vec<Vec3> {
        let Some(ceiling) = self.ceiling_m else { return Vec::new() };
        if self.footprint.is_empty() || spacing.is_nan() || spacing <= 0.0 {
            return Vec::new();
        }
        let (lo, hi) = self.footprint.iter().flatten().fold((Vec2::splat(f32::MAX), Vec2::splat(f32::MIN)), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
        let inside = |p: Vec2| self.footprint.iter().any(|t| super::polygon::in_triangle(p, *t));
        const STEP: f32 = 0.25;
        let (nx, nz) = (((hi.x - lo.x) / STEP).ceil().min(4000.0) as usize, ((hi.y - lo.y) / STEP).ceil().min(4000.0) as usize);
        let mut candidates: Vec<(f32, Vec2)> = Vec::new();
        for i in 0..nx {
            for j in 0..nz {
                let p = Vec2::new(lo.x + (i as f32 + 0.5) * STEP, lo.y + (j as f32 + 0.5) * STEP);
                if !inside(p) {
                    continue;
                }
                let clear = |r: f32| (0..8).all(|k| inside(p + r * Vec2::from_angle(k as f32 * std::f32::consts::FRAC_PI_4)));
                let clearance = (1..=10).map(|k| k as f32 * 0.15).take_while(|&r| clear(r)).last().unwrap_or(0.0);
                candidates.push((clearance, p));
            }
        }
        candidates.sort_by(|a, b| b.0.total_cmp(&a.0));
        let mut taken: Vec<Vec2> = Vec::new();
        for (_, p) in candidates {
            if taken.iter().all(|q| q.distance(p) >= spacing) {
                taken.push(p);
            }
        }
        taken.into_iter().map(|p| Vec3::new(p.x, ceiling as f32 - below, p.y)).collect()
    }
}

/// What an IFC file holds, as `simgap ifc info` prints it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Info {
    /// `FILE_SCHEMA` (e.g. `IFC4`).
    pub schema: String,
    /// Entity instances in the file.
    pub entities: usize,
    /// Metres per project length unit (0.001 for millimetres).
    pub unit_scale: f64,
    /// Building storeys, by elevation.
    pub storeys: Vec<Storey>,
    /// Instances per IFC class of the building elements simgap meshes (e.g. `IfcWall`).
    pub products: BTreeMap<String, usize>,
    /// Spaces.
    pub spaces: Vec<Space>,
    /// `IfcMaterial` names → the building elements whose main material each is.
    pub materials: BTreeMap<String, usize>,
}

/// One building element as a mesh.
#[derive(Debug, Clone)]
pub struct Product {
    /// The STEP entity id (`#id`).
    pub id: u32,
    /// The IFC class, e.g. `IfcWallStandardCase`.
    pub ifc_class: String,
    /// `GlobalId`, traceable back to the user's model.
    pub global_id: String,
    /// `Name`.
    pub name: String,
    /// The semantic class written to the masks.
    pub class: SemanticClass,
    /// The storey's name, where the element (or the element it is part of) is in one.
    pub storey: Option<String>,
    /// Its geometry in scene coordinates (metres, +Y up), openings cut out: one part per
    /// styled representation item (a window's frame and its glass).
    pub parts: Vec<Part>,
}

impl Product {
    /// Triangles over all parts.
    pub fn triangle_count(&self) -> usize {
        self.parts.iter().map(|p| p.mesh.triangle_count()).sum()
    }

    /// The name of the scene element this product becomes under the scene file's
    /// `prefix` (`ifc[0]`): `ifc[0].IfcWall#123 <GlobalId>`, its class, STEP id and
    /// GlobalId, so a pixel of the instance masks traces back to the user's model;
    /// [`global_id_of`] reads the GlobalId back.
    pub fn element_name(&self, prefix: &str) -> String {
        format!("{prefix}.{}#{} {}", self.ifc_class, self.id, self.global_id)
    }
}

/// The IFC GlobalId in the name of a scene element made from an IFC product
/// ([`Product::element_name`]: `ifc[k].IfcClass#id GlobalId`); `None` for any other
/// element, or where the file gave the product no GlobalId.
pub fn global_id_of(element_name: &str) -> Option<&str> {
    let rest = element_name.strip_prefix("ifc[")?;
    let (head, global_id) = rest.split_once(' ')?;
    let (_, step_id) = head.rsplit_once('#')?;
    let valid = !step_id.is_empty() && step_id.bytes().all(|b| b.is_ascii_digit()) && head.contains("].");
    (valid && !global_id.is_empty() && !global_id.contains(char::is_whitespace)).then_some(global_id)
}

/// One representation item of an element (or one material layer of it): its mesh, the
/// file's surface style for it and the name of its `IfcMaterial`.
#[derive(Debug, Clone)]
pub struct Part {
    /// The item's `IfcSurfaceStyle` colour and transparency where the file styles it, else
    /// its material's style.
    pub style: Option<Style>,
    /// The layer's material, else the element's main material (its own or its type's).
    pub material: Option<String>,
    /// The mesh, scene coordinates.
    pub mesh: Mesh,
}

/// An IFC file read for a scene: what it holds, its meshed elements, and per IFC class the
/// elements that gave no geometry and why.
#[derive(Debug, Clone)]
pub struct Model {
    /// Schema, storeys, counts, spaces.
    pub info: Info,
    /// The building elements that meshed, in file order.
    pub products: Vec<Product>,
    /// Per IFC class: elements without geometry (count, first reason).
    pub skipped: BTreeMap<String, (usize, String)>,
}

/// Which elements to read.
#[derive(Debug, Clone, Default)]
pub struct Filter {
    /// Only elements on these storeys (by name; empty: all).
    pub storeys: Vec<String>,
    /// IFC classes to leave out (e.g. `IfcFurnishingElement`; case does not matter).
    pub skip: Vec<String>,
    /// Only these IFC classes (case does not matter; empty: every class).
    pub only: Vec<String>,
}

/// The semantic class of a building element's IFC class (upper case, as STEP writes it)
/// and predefined type, or `None` for entities that are not rendered (spaces, openings,
/// everything that is not a building element).
fn semantic(class: &str, predefined: Option<&str>, in_curtain_wall: bool) -> Option<SemanticClass> {
    use SemanticClass as S;
    Some(match class {
        "IFCWALL" | "IFCWALLSTANDARDCASE" | "IFCWALLELEMENTEDCASE" => S::Wall,
        "IFCCURTAINWALL" => S::CurtainWall,
        "IFCPLATE" | "IFCMEMBER" if in_curtain_wall => S::CurtainWall,
        "IFCPLATE" => S::Wall,
        "IFCMEMBER" | "IFCBEAM" => S::Beam,
        "IFCSLAB" if predefined == Some("ROOF") => S::Roof,
        "IFCSLAB" => S::Floor,
        "IFCROOF" => S::Roof,
        "IFCCOVERING" => match predefined {
            Some("CEILING") => S::Ceiling,
            Some("FLOORING") => S::Floor,
            _ => S::Wall,
        },
        "IFCDOOR" => S::Door,
        "IFCWINDOW" => S::Window,
        "IFCCOLUMN" => S::Column,
        "IFCSTAIR" | "IFCSTAIRFLIGHT" | "IFCRAMP" | "IFCRAMPFLIGHT" => S::Stair,
        "IFCRAILING" => S::Railing,
        "IFCFURNISHINGELEMENT" | "IFCFURNITURE" => S::Furniture,
        "IFCBUILDINGELEMENTPROXY" => S::Proxy,
        "IFCLIGHTFIXTURE" => S::Light,
        "IFCFLOWTERMINAL" | "IFCSANITARYTERMINAL" | "IFCAIRTERMINAL" | "IFCFIRESUPPRESSIONTERMINAL" => S::Fixture,
        _ => return None,
    })
}

/// IFC's CamelCase name of an upper-case STEP keyword (`IFCWALLSTANDARDCASE` →
/// `IfcWallStandardCase`), from the schema's own spelling.
fn camel(keyword: &str) -> String {
    ifc_lite_core::IfcType::from_str(keyword).name().to_string()
}

/// A file's text (plain or gzip-compressed) and its schema, checked, with its framing
/// (header, data section, end) present.
fn text(path: &Path) -> Result<(String, String), SceneError> {
    let meta = std::fs::metadata(path).map_err(|e| SceneError::file(path, format!("cannot read IFC file: {e}")))?;
    if meta.len() > MAX_IFC_BYTES {
        return Err(SceneError::file(path, format!("IFC file is {} bytes, more than the {MAX_IFC_BYTES} allowed", meta.len())));
    }
    let mut bytes = std::fs::read(path).map_err(|e| SceneError::file(path, format!("cannot read IFC file: {e}")))?;
    // `.ifc.gz`: gzip-compressed, read up to the same size limit.
    if bytes.starts_with(&[0x1f, 0x8b]) {
        use std::io::Read;
        let mut raw = Vec::new();
        flate2::read::GzDecoder::new(&bytes[..]).take(MAX_IFC_BYTES + 1).read_to_end(&mut raw).map_err(|e| SceneError::file(path, format!("corrupt gzip stream: {e}")))?;
        if raw.len() as u64 > MAX_IFC_BYTES {
            return Err(SceneError::file(path, format!("IFC file is more than {MAX_IFC_BYTES} bytes uncompressed")));
        }
        bytes = raw;
    }
    // STEP is 7-bit text (non-ASCII is escaped); exporters that write raw Latin-1 bytes get
    // them replaced rather than the file refused.
    let content = String::from_utf8(bytes).unwrap_or_else(|e| String::from_utf8_lossy(e.as_bytes()).into_owned());
    if !content.trim_start().starts_with("ISO-10303-21;") {
        return Err(SceneError::file(path, "not an IFC STEP file (it does not start with `ISO-10303-21;`)"));
    }
    if !content.trim_end().ends_with("END-ISO-10303-21;") {
        return Err(SceneError::file(path, "truncated IFC file: it does not end with `END-ISO-10303-21;`"));
    }
    let schema = schema(&content).map_err(|m| SceneError::file(path, m))?;
    Ok((content, schema))
}

/// The header's `FILE_SCHEMA`, if it is one simgap reads.
fn schema(content: &str) -> Result<String, String> {
    let header = &content[..content.find("DATA;").unwrap_or(content.len())];
    let at = header.find("FILE_SCHEMA").ok_or("the header has no FILE_SCHEMA")?;
    let name: String = header[at..].split('\'').nth(1).unwrap_or("").to_ascii_uppercase();
    if SCHEMAS.iter().any(|s| name.starts_with(s)) {
        Ok(name)
    } else {
        Err(format!("schema `{name}` is not read (IFC2X3 and IFC4 are)"))
    }
}

/// Every entity of the file: (id, upper-case keyword, byte range), checked for duplicate ids.
struct Index {
    entities: Vec<(u32, String, usize, usize)>,
}

impl Index {
    fn scan(path: &Path, content: &str) -> Result<Self, SceneError> {
        let mut scanner = EntityScanner::new(content);
        let mut entities = Vec::new();
        let mut seen = std::collections::HashSet::new();
        while let Some((id, keyword, start, end)) = scanner.next_entity() {
            if !seen.insert(id) {
                return Err(SceneError::file(path, format!("entity #{id} is defined twice")));
            }
            entities.push((id, keyword.to_ascii_uppercase(), start, end));
        }
        if entities.is_empty() {
            return Err(SceneError::file(path, "the IFC file holds no entities"));
        }
        Ok(Index { entities })
    }

    /// The entities with upper-case keyword `keyword`, decoded.
    fn decode_all(&self, path: &Path, decoder: &mut EntityDecoder, keyword: &str) -> Result<Vec<DecodedEntity>, SceneError> {
        self.entities
            .iter()
            .filter(|(_, k, _, _)| k == keyword)
            .map(|(id, k, s, e)| decoder.decode_at_with_id(*id, *s, *e).map_err(|err| SceneError::file(path, format!("entity #{id} ({}): {err}", camel(k)))))
            .collect()
    }
}

/// Deepest chain of references accepted (placements, mapped items, nested profiles): real
/// models stay far below it.
pub const MAX_REFERENCE_DEPTH: usize = 512;

/// Largest coordinate magnitude accepted, in the file's length unit (a million kilometres
/// in millimetres).
const MAX_COORDINATE: f64 = 1e12;

impl Index {
    /// "line N, entity #id (Class)" for the entity at position `k`.
    fn place(&self, content: &str, k: usize) -> String {
        let (id, keyword, start, _) = &self.entities[k];
        let line = content.as_bytes()[..*start].iter().filter(|&&b| b == b'\n').count() + 1;
        format!("line {line}, entity #{id} ({})", camel(keyword))
    }

    /// Checks the whole file before anything is meshed: every entity decodes, every
    /// reference names an entity the file defines, no chain of references loops or runs
    /// deeper than [`MAX_REFERENCE_DEPTH`], and every point and direction is finite and
    /// within [`MAX_COORDINATE`]. Memory: one edge per reference (bounded by the file size).
    fn validate(&self, path: &Path, content: &str, decoder: &mut EntityDecoder) -> Result<(), SceneError> {
        let at: HashMap<u32, usize> = self.entities.iter().enumerate().map(|(k, e)| (e.0, k)).collect();
        let (mut starts, mut edges) = (Vec::with_capacity(self.entities.len() + 1), Vec::new());
        starts.push(0);
        let fail = |k: usize, what: String| SceneError::file(path, format!("{}: {what}", self.place(content, k)));
        for (k, (id, keyword, s, e)) in self.entities.iter().enumerate() {
            let entity = decoder.decode_at_with_id(*id, *s, *e).map_err(|err| fail(k, err.to_string()))?;
            let mut stack: Vec<&ifc_lite_core::AttributeValue> = entity.attributes.iter().collect();
            let point = keyword == "IFCCARTESIANPOINT" || keyword == "IFCDIRECTION";
            while let Some(a) = stack.pop() {
                use ifc_lite_core::AttributeValue as A;
                match a {
                    A::EntityRef(r) => match at.get(r) {
                        Some(&j) => edges.push(j as u32),
                        None => return Err(fail(k, format!("refers to #{r}, which the file does not define"))),
                    },
                    A::List(items) => stack.extend(items.iter()),
                    A::Typed { value, .. } => stack.push(value),
                    A::Float(v) if point && !(v.is_finite() && v.abs() <= MAX_COORDINATE) => return Err(fail(k, format!("coordinate {v} is not finite or beyond ±{MAX_COORDINATE:e}"))),
                    _ => {}
                }
            }
            starts.push(edges.len());
        }
        // Depth-first over the references: a node met again while on the path is a cycle.
        let mut state = vec![0u8; self.entities.len()]; // 0 unseen, 1 on the path, 2 done
        for root in 0..self.entities.len() {
            if state[root] != 0 {
                continue;
            }
            let mut path_stack: Vec<(usize, usize)> = vec![(root, starts[root])];
            state[root] = 1;
            while let Some((node, next)) = path_stack.last_mut() {
                if *next == starts[*node + 1] {
                    state[*node] = 2;
                    path_stack.pop();
                    continue;
                }
                let child = edges[*next] as usize;
                *next += 1;
                match state[child] {
                    1 => return Err(fail(child, format!("reference cycle: it is reached again from #{}", self.entities[*node].0))),
                    0 => {
                        if path_stack.len() >= MAX_REFERENCE_DEPTH {
                            return Err(fail(root, format!("references nest deeper than {MAX_REFERENCE_DEPTH} levels")));
                        }
                        state[child] = 1;
                        path_stack.push((child, starts[child]));
                    }
                    _ => {}
                }
            }
        }
        Ok(())
    }
}

/// A string attribute (`$` and missing as empty).
fn string(e: &DecodedEntity, i: usize) -> String {
    e.get(i).and_then(|a| a.as_string()).map(|s| ifc_lite_core::decode_ifc_string(s).into_owned()).unwrap_or_default()
}

/// What holds what: each element's container (storey or space, by id) and each part's
/// whole (`IfcRelAggregates`, e.g. a stair's flights, a curtain wall's plates).
struct Structure {
    container: HashMap<u32, u32>,
    whole: HashMap<u32, u32>,
    names: HashMap<u32, String>,
}

impl Structure {
    fn read(path: &Path, index: &Index, decoder: &mut EntityDecoder) -> Result<Self, SceneError> {
        let (mut container, mut whole, mut names) = (HashMap::new(), HashMap::new(), HashMap::new());
        for rel in index.decode_all(path, decoder, "IFCRELCONTAINEDINSPATIALSTRUCTURE")? {
            if let (Some(elements), Some(structure)) = (rel.get_refs(4), rel.get_ref(5)) {
                for e in elements {
                    container.insert(e, structure);
                }
            }
        }
        for rel in index.decode_all(path, decoder, "IFCRELAGGREGATES")? {
            if let (Some(parent), Some(parts)) = (rel.get_ref(4), rel.get_refs(5)) {
                for p in parts {
                    whole.insert(p, parent);
                }
            }
        }
        for s in index.decode_all(path, decoder, "IFCBUILDINGSTOREY")? {
            names.insert(s.id, string(&s, 2));
        }
        Ok(Structure { container, whole, names })
    }

    /// The storey of element `id`: its container's, or its whole's (bounded walk).
    fn storey(&self, mut id: u32) -> Option<String> {
        for _ in 0..64 {
            if let Some(name) = self.names.get(&id) {
                return Some(name.clone());
            }
            id = match (self.container.get(&id), self.whole.get(&id)) {
                (Some(c), _) => *c,
                (None, Some(w)) => *w,
                (None, None) => return None,
            };
        }
        None
    }
}

/// What the file holds (no meshing but the spaces' bodies, for their footprints).
fn info_of(path: &Path, schema: String, index: &Index, structure: &Structure, router: &GeometryRouter, decoder: &mut EntityDecoder, materials: &Materials) -> Result<Info, SceneError> {
    let scale = router.unit_scale();
    let mut storeys: Vec<Storey> = Vec::new();
    for s in index.decode_all(path, decoder, "IFCBUILDINGSTOREY")? {
        storeys.push(Storey { name: string(&s, 2), elevation_m: s.get(9).and_then(|a| a.as_float()).unwrap_or(0.0) * scale });
    }
    storeys.sort_by(|a, b| a.elevation_m.total_cmp(&b.elevation_m));
    let (mut products, mut used) = (BTreeMap::new(), BTreeMap::new());
    for (id, k, _, _) in &index.entities {
        if semantic(k, None, false).is_some() {
            *products.entry(camel(k)).or_insert(0) += 1;
            if let Some(m) = materials.of_element(*id) {
                *used.entry(m.name.clone()).or_insert(0) += 1;
            }
        }
    }
    let no_voids = FxHashMap::default();
    let mut spaces = Vec::new();
    for s in index.decode_all(path, decoder, "IFCSPACE")? {
        let body = router.process_element_with_voids(&s, decoder, &no_voids).ok().filter(|m| !m.indices.is_empty());
        let shape = body.as_ref().map(footprint).filter(|f| f.0 > 0.0);
        spaces.push(Space {
            id: s.id,
            global_id: string(&s, 0),
            name: string(&s, 2),
            long_name: string(&s, 7),
            storey: structure.storey(s.id),
            area_m2: shape.as_ref().map(|f| f.0),
            floor_centre: shape.as_ref().map(|f| f.1),
            ceiling_m: shape.as_ref().map(|f| f.2),
            footprint: shape.map(|f| f.3).unwrap_or_default(),
        });
    }
    Ok(Info { schema, entities: index.entities.len(), unit_scale: scale, storeys, products, spaces, materials: used })
}

/// A Z-up mesh's footprint: the area of its downward-facing triangles projected on the XY
/// plane, their area-weighted centre at the mesh's lowest point and the mesh's top (scene
/// coordinates), and those triangles in the scene's plan (x, z).
fn footprint(m: &ifc_lite_geometry::Mesh) -> (f64, [f64; 3], f64, Vec<[Vec2; 3]>) {
    let p = |i: u32| {
        let i = i as usize * 3;
        [m.positions[i] as f64 + m.origin[0], m.positions[i + 1] as f64 + m.origin[1], m.positions[i + 2] as f64 + m.origin[2]]
    };
    let (mut area, mut cx, mut cy, mut floor, mut top) = (0.0, 0.0, 0.0, f64::INFINITY, f64::NEG_INFINITY);
    let mut plan = Vec::new();
    for t in m.indices.chunks_exact(3) {
        let (a, b, c) = (p(t[0]), p(t[1]), p(t[2]));
        floor = floor.min(a[2]).min(b[2]).min(c[2]);
        top = top.max(a[2]).max(b[2]).max(c[2]);
        let z = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
        if z < 0.0 {
            let w = -z / 2.0;
            area += w;
            cx += w * (a[0] + b[0] + c[0]) / 3.0;
            cy += w * (a[1] + b[1] + c[1]) / 3.0;
            plan.push([a, b, c].map(|v| Vec2::new(v[0] as f32, -v[1] as f32)));
        }
    }
    let (x, y) = if area > 0.0 { (cx / area, cy / area) } else { (0.0, 0.0) };
    (area, [x, floor, -y], top, plan)
}

/// The building elements of `path` that pass `filter`, meshed.
pub fn read(path: &Path, filter: &Filter) -> Result<Model, SceneError> {
    let (content, schema) = text(path)?;
    let index = Index::scan(path, &content)?;
    let mut decoder = EntityDecoder::new(&content);
    index.validate(path, &content, &mut decoder)?;
    let structure = Structure::read(path, &index, &mut decoder)?;
    let router = GeometryRouter::with_units(&content, &mut decoder);
    let materials = Materials::read(path, &index, &mut decoder)?;
    let info = info_of(path, schema, &index, &structure, &router, &mut decoder, &materials)?;
    for s in &filter.storeys {
        if !info.storeys.iter().any(|t| &t.name == s) {
            let names: Vec<&str> = info.storeys.iter().map(|t| t.name.as_str()).collect();
            return Err(SceneError::file(path, format!("no storey `{s}` (the file has: {})", names.join(", "))));
        }
    }
    let skip: Vec<String> = filter.skip.iter().map(|s| s.to_ascii_uppercase()).collect();
    let only: Vec<String> = filter.only.iter().map(|s| s.to_ascii_uppercase()).collect();
    let styles = styles(path, &index, &mut decoder)?;
    let mut voids: FxHashMap<u32, Vec<u32>> = FxHashMap::default();
    for rel in index.decode_all(path, &mut decoder, "IFCRELVOIDSELEMENT")? {
        if let (Some(host), Some(opening)) = (rel.get_ref(4), rel.get_ref(5)) {
            voids.entry(host).or_default().push(opening);
        }
    }
    let curtain_walls: std::collections::HashSet<u32> = index.entities.iter().filter(|(_, k, _, _)| k == "IFCCURTAINWALL").map(|(id, ..)| *id).collect();
    let (mut products, mut skipped) = (Vec::new(), BTreeMap::new());
    for (id, keyword, start, end) in &index.entities {
        if semantic(keyword, None, false).is_none() || skip.contains(keyword) || !(only.is_empty() || only.contains(keyword)) {
            continue;
        }
        let storey = structure.storey(*id);
        if !filter.storeys.is_empty() && !storey.as_ref().is_some_and(|s| filter.storeys.contains(s)) {
            continue;
        }
        let e = decoder.decode_at_with_id(*id, *start, *end).map_err(|err| SceneError::file(path, format!("entity #{id} ({}): {err}", camel(keyword))))?;
        // PredefinedType: attribute 8 of IfcSlab and IfcCovering in both schemas.
        let predefined = e.get(8).and_then(|a| a.as_enum()).map(str::to_owned);
        let in_curtain_wall = structure.whole.get(id).is_some_and(|w| curtain_walls.contains(w));
        let class = semantic(keyword, predefined.as_deref(), in_curtain_wall).expect("a building element");
        let mut note = |reason: String| {
            let entry = skipped.entry(camel(keyword)).or_insert((0, reason));
            entry.0 += 1;
        };
        let bad = || SceneError::file(path, format!("entity #{id} ({}): non-finite or inconsistent mesh coordinates", camel(keyword)));
        // Per styled item where the router splits the element (a window's frame and glass);
        // else the whole element, styled by its first styled item.
        let own = materials.of_element(*id);
        let mut parts = Vec::new();
        if let Ok(subs) = router.process_element_with_submeshes_and_voids(&e, &mut decoder, &voids) {
            for sub in subs.sub_meshes.iter().filter(|m| !m.mesh.indices.is_empty()) {
                // Layer slices are keyed by their IfcMaterial, items by themselves.
                let material = if subs.ids_are_materials { materials.by_id.get(&sub.geometry_id) } else { own };
                let style = if subs.ids_are_materials { None } else { styles.get(&sub.geometry_id).copied() };
                parts.push(Part { style: style.or(material.and_then(|m| m.style)), material: material.map(|m| m.name.clone()), mesh: scene_mesh(&sub.mesh).ok_or_else(bad)? });
            }
        }
        if parts.is_empty() {
            match router.process_element_with_voids(&e, &mut decoder, &voids) {
                Ok(m) if m.indices.is_empty() => {
                    note("no body geometry (its parts carry it, or its representation is not a body)".into());
                    continue;
                }
                Ok(m) => parts.push(Part { style: element_style(&e, &mut decoder, &styles).or(own.and_then(|m| m.style)), material: own.map(|m| m.name.clone()), mesh: scene_mesh(&m).ok_or_else(bad)? }),
                Err(err) => {
                    note(format!("#{id}: {err}"));
                    continue;
                }
            }
        }
        products.push(Product { id: *id, ifc_class: camel(keyword), global_id: string(&e, 0), name: string(&e, 2), class, storey, parts });
    }
    let cut = coplanar::cede_shared(&mut products);
    if cut > 0 {
        tracing::debug!("{}: {cut} triangles ceded the area they share with other elements' coplanar faces", path.display());
    }
    products.retain(|p| {
        if p.parts.is_empty() {
            let entry = skipped.entry(p.ifc_class.clone()).or_insert((0, "every face covered by other elements' coplanar faces".into()));
            entry.0 += 1;
        }
        !p.parts.is_empty()
    });
    Ok(Model { info, products, skipped })
}

/// An ifc-lite mesh (Z-up, positions relative to its origin) in scene coordinates (+Y up),
/// with box-projected texture coordinates in metres; `None` if any value is not finite or
/// an index is out of range.
fn scene_mesh(m: &ifc_lite_geometry::Mesh) -> Option<Mesh> {
    let up = |x: f64, y: f64, z: f64| Vec3::new(x as f32, z as f32, -y as f32);
    let n = m.positions.len() / 3;
    if m.positions.len() != 3 * n || m.indices.iter().any(|&i| i as usize >= n) {
        return None;
    }
    let positions: Vec<Vec3> = m.positions.chunks_exact(3).map(|p| up(p[0] as f64 + m.origin[0], p[1] as f64 + m.origin[1], p[2] as f64 + m.origin[2])).collect();
    let normals: Vec<Vec3> = if m.normals.len() == m.positions.len() { m.normals.chunks_exact(3).map(|v| up(v[0] as f64, v[1] as f64, v[2] as f64).normalize_or(Vec3::Y)).collect() } else { vec![Vec3::Y; n] };
    if positions.iter().any(|p| !p.is_finite()) {
        return None;
    }
    let uvs = positions.iter().zip(&normals).map(|(p, n)| box_uv(*p, *n)).collect();
    Some(Mesh { positions, normals, uvs, indices: m.indices.clone(), colors: Vec::new() })
}

/// Box-projected texture coordinates in metres: the position on the axis plane the normal
/// faces most.
fn box_uv(p: Vec3, normal: Vec3) -> Vec2 {
    let a = normal.abs();
    if a.y >= a.x && a.y >= a.z {
        Vec2::new(p.x, p.z)
    } else if a.x >= a.z {
        Vec2::new(p.z, p.y)
    } else {
        Vec2::new(p.x, p.y)
    }
}

/// The material an IFC element of `class` gets when the scene maps none to its class:
/// plaster walls, concrete floors, white ceilings, wooden doors, clear glazing, grey steel
/// (colours linear), named `{file}#{class}`.
pub fn default_material(file: &str, class: SemanticClass) -> super::Material {
    use SemanticClass as S;
    let (rgb, roughness, metallic, opacity) = match class {
        S::Wall | S::Proxy => ([0.72, 0.70, 0.66], 0.85, 0.0, 1.0),
        S::Floor | S::Stair => ([0.35, 0.34, 0.32], 0.7, 0.0, 1.0),
        S::Ceiling => ([0.80, 0.80, 0.78], 0.9, 0.0, 1.0),
        S::Door | S::Furniture => ([0.42, 0.28, 0.16], 0.6, 0.0, 1.0),
        S::Window | S::CurtainWall => ([0.60, 0.70, 0.72], 0.05, 0.0, 0.25),
        S::Column | S::Beam | S::Roof => ([0.50, 0.50, 0.48], 0.75, 0.0, 1.0),
        S::Railing => ([0.55, 0.56, 0.58], 0.35, 1.0, 1.0),
        _ => ([0.6, 0.6, 0.6], 0.7, 0.0, 1.0),
    };
    super::Material {
        name: format!("{file}#{}", class.name()),
        base_color: Vec3::from(rgb),
        texture: None,
        roughness,
        metallic,
        emissive: Vec3::ZERO,
        uv_scale: Vec2::ONE,
        uv_offset: Vec2::ZERO,
        opacity,
        photo: false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn global_ids_read_back_from_element_names() {
        let p = Product { id: 123, ifc_class: "IfcWall".into(), global_id: "2O2Fr$t4X7Zf8NOew3FLOH".into(), name: "Wall A".into(), class: SemanticClass::Wall, storey: None, parts: Vec::new() };
        let name = p.element_name("ifc[0]");
        assert_eq!(name, "ifc[0].IfcWall#123 2O2Fr$t4X7Zf8NOew3FLOH");
        assert_eq!(global_id_of(&name), Some("2O2Fr$t4X7Zf8NOew3FLOH"));
        assert_eq!(global_id_of(&Product { global_id: String::new(), ..p }.element_name("ifc[1]")), None, "no GlobalId in the file");
        for other in ["walls[0]", "corridor[0].door[3]", "distractor0", "ifc[0].IfcWall#12x 2O2Fr", "ifc 2O2Fr"] {
            assert_eq!(global_id_of(other), None, "{other}");
        }
    }
}
