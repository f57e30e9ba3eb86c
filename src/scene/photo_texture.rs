//! Photo textures: a scene's surfaces coloured by what a real walk's photos showed there
//! (baked by `simgap twin fit --parts texture`, `crate::twin::texture`).
//!
//! Every axis-aligned face of an element (lamps and glass excepted) lies in a [`Chart`]:
//! the plane it faces along one world axis, cut into square tiles of `tile_m` metres. A
//! tile the walk saw has a slot in a page of the [`Atlas`] (a PNG of 4 × 4 slots) holding
//! its texels' albedo, with a one-texel margin so filtering never reads the next slot.
//! Loading a scene with `[photo_texture]` ([`apply`]) cuts the faces at the tile borders
//! and gives each piece in a baked tile a copy of its material that reads the slot (white
//! base colour, [`Material::photo`]: never re-UV'd or swapped by randomisation). Faces
//! that are not axis-aligned, and pieces in tiles the walk did not see, keep their
//! materials.

use super::{Element, Material, MaterialId, Mesh};
use glam::{Vec2, Vec3, Vec4};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeSet, HashMap};

/// Side of an atlas page in pixels.
pub const PAGE_PX: u32 = 512;
/// Slots along a page's side.
pub const SLOTS: u32 = 4;
/// Side of a slot in pixels (the tile plus a one-texel margin on each side).
pub const SLOT_PX: u32 = PAGE_PX / SLOTS;
/// Texels along a tile's side, inside its slot's margin.
pub const TILE_TEXELS: u32 = SLOT_PX - 2;

/// A face's normal may lean off its world axis by at most this (its cosine to the axis).
const AXIS_COS: f32 = 0.999;

/// The plane of a chart: faces whose normal points along world axis `axis` (0 = x, 1 = y,
/// 2 = z) in direction `facing` (±1), at `offset_cm` centimetres along that axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Chart {
    /// The world axis the faces' normal points along.
    pub axis: u8,
    /// +1 or −1: which way along it.
    pub facing: i8,
    /// The plane's place along the axis, in whole centimetres.
    pub offset_cm: i32,
}

impl Chart {
    /// The chart of triangle (a, b, c) (counter-clockwise seen from the front); None when
    /// it is degenerate or not axis-aligned.
    pub fn of_triangle(a: Vec3, b: Vec3, c: Vec3) -> Option<Chart> {
        let n = (b - a).cross(c - a);
        let len = n.length();
        if len <= 1e-10 || !len.is_finite() {
            return None;
        }
        let n = n / len;
        let axis = (0..3).max_by(|&i, &j| n[i].abs().total_cmp(&n[j].abs())).expect("three axes");
        if n[axis].abs() < AXIS_COS {
            return None;
        }
        let offset = (a[axis] + b[axis] + c[axis]) / 3.0;
        Some(Chart { axis: axis as u8, facing: if n[axis] > 0.0 { 1 } else { -1 }, offset_cm: (offset * 100.0).round() as i32 })
    }

    /// A world point's coordinates in the plane: along axes (axis + 1) % 3 and (axis + 2) % 3.
    pub fn uv(self, p: Vec3) -> Vec2 {
        let a = usize::from(self.axis);
        Vec2::new(p[(a + 1) % 3], p[(a + 2) % 3])
    }

    /// The world point of plane coordinates `uv`.
    pub fn point(self, uv: Vec2) -> Vec3 {
        let a = usize::from(self.axis);
        let mut p = Vec3::ZERO;
        p[a] = self.offset_cm as f32 / 100.0;
        p[(a + 1) % 3] = uv.x;
        p[(a + 2) % 3] = uv.y;
        p
    }

    /// The unit normal its faces share.
    pub fn normal(self) -> Vec3 {
        let mut n = Vec3::ZERO;
        n[usize::from(self.axis)] = f32::from(self.facing);
        n
    }
}

/// One tile of a chart: the square [i, i + 1) × [j, j + 1) · `tile_m` of its plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct TileKey {
    /// The chart.
    pub chart: Chart,
    /// Tile column (plane u / tile_m, rounded down).
    pub i: i32,
    /// Tile row (plane v / tile_m, rounded down).
    pub j: i32,
}

impl TileKey {
    /// The plane coordinates of texel (x, y) of the tile's slot (0 ≤ x, y < [`SLOT_PX`],
    /// margins included): its centre.
    pub fn texel_uv(self, tile_m: f32, x: u32, y: u32) -> Vec2 {
        let at = |k: i32, t: u32| (k as f32 + (t as f32 - 0.5) / TILE_TEXELS as f32) * tile_m;
        Vec2::new(at(self.i, x), at(self.j, y))
    }
}

/// A baked tile: where its texels are in the atlas.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Tile {
    /// Which tile.
    pub key: TileKey,
    /// The page (index into [`Atlas::pages`]).
    pub page: usize,
    /// The slot on the page, row-major (0 ≤ slot < [`SLOTS`]²).
    pub slot: u32,
}

impl Tile {
    /// Page texture coordinates (0–1, origin top-left) of plane coordinates `uv` inside
    /// the tile.
    pub fn page_uv(&self, tile_m: f32, uv: Vec2) -> Vec2 {
        let local = (uv - Vec2::new(self.key.i as f32, self.key.j as f32) * tile_m) / tile_m;
        let origin = Vec2::new((self.slot % SLOTS) as f32, (self.slot / SLOTS) as f32) * SLOT_PX as f32;
        (origin + Vec2::ONE + local * TILE_TEXELS as f32) / PAGE_PX as f32
    }
}

/// One page of the atlas: a PNG beside the atlas file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Page {
    /// The file, relative to the atlas file's folder.
    pub file: String,
    /// Its SHA-256 (hex): a page that changed is refused.
    pub sha256: String,
}

/// The atlas file (`atlas.json`): tile size, pages and baked tiles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Atlas {
    /// Side of a tile in metres.
    pub tile_m: f32,
    /// The pages, [`PAGE_PX`] square.
    pub pages: Vec<Page>,
    /// The baked tiles.
    pub tiles: Vec<Tile>,
}

impl Atlas {
    /// Checks its numbers: an error says which.
    pub fn validate(&self) -> Result<(), String> {
        check_tile_m(self.tile_m)?;
        let mut seen = std::collections::HashSet::new();
        for (k, t) in self.tiles.iter().enumerate() {
            if t.key.chart.axis > 2 || t.key.chart.facing.abs() != 1 {
                return Err(format!("tiles[{k}]: axis must be 0–2 and facing ±1"));
            }
            if t.page >= self.pages.len() || t.slot >= SLOTS * SLOTS {
                return Err(format!("tiles[{k}]: page {} slot {} is not in the atlas ({} pages of {} slots)", t.page, t.slot, self.pages.len(), SLOTS * SLOTS));
            }
            if !seen.insert(t.key) {
                return Err(format!("tiles[{k}]: the same tile twice"));
            }
        }
        Ok(())
    }
}

/// Checks a tile side: finite, 0.05 to 100 metres.
pub fn check_tile_m(tile_m: f32) -> Result<(), String> {
    if !(tile_m.is_finite() && (0.05..=100.0).contains(&tile_m)) {
        return Err(format!("tile_m = {tile_m} must be in [0.05, 100] metres"));
    }
    Ok(())
}

/// Hex SHA-256 of `bytes` (what the atlas records of its pages, and the scene of its atlas).
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// Whether the faces of `material` take photo textures: opaque and emitting nothing.
pub fn takes_photo(material: &Material) -> bool {
    material.opacity >= 1.0 && material.emissive.max_element() <= 0.0 && !material.photo
}

/// The tiles that faces of `elements` (of materials that [`takes_photo`]) reach, sorted.
pub fn tiles_of(elements: &[Element], materials: &[Material], tile_m: f32) -> BTreeSet<TileKey> {
    let mut out = BTreeSet::new();
    for (material, mesh) in elements.iter().flat_map(|e| &e.surfaces) {
        if !materials.get(*material).is_some_and(takes_photo) {
            continue;
        }
        for t in mesh.indices.chunks_exact(3) {
            let p = [t[0], t[1], t[2]].map(|i| mesh.positions[i as usize]);
            let Some(chart) = Chart::of_triangle(p[0], p[1], p[2]) else { continue };
            let (lo, hi) = bounds(p.map(|q| chart.uv(q)));
            for i in cells(lo.x, hi.x, tile_m) {
                for j in cells(lo.y, hi.y, tile_m) {
                    out.insert(TileKey { chart, i, j });
                }
            }
        }
    }
    out
}

/// The tile index of plane coordinate `v`.
fn cell(v: f32, tile_m: f32) -> i32 {
    (v / tile_m).floor() as i32
}

/// The tiles an extent from `lo` to `hi` reaches (one ending on a border does not reach
/// the next tile).
fn cells(lo: f32, hi: f32, tile_m: f32) -> std::ops::RangeInclusive<i32> {
    let first = cell(lo, tile_m);
    first..=((hi / tile_m).ceil() as i32 - 1).max(first)
}

fn bounds(p: [Vec2; 3]) -> (Vec2, Vec2) {
    (p[0].min(p[1]).min(p[2]), p[0].max(p[1]).max(p[2]))
}

/// A vertex being clipped: everything a mesh vertex carries.
#[derive(Debug, Clone, Copy)]
struct Corner {
    position: Vec3,
    normal: Vec3,
    uv: Vec2,
    color: Vec4,
}

impl Corner {
    fn lerp(self, o: Corner, t: f32) -> Corner {
        Corner { position: self.position.lerp(o.position, t), normal: self.normal.lerp(o.normal, t).normalize_or_zero(), uv: self.uv.lerp(o.uv, t), color: self.color.lerp(o.color, t) }
    }
}

/// `poly` clipped to the half-plane where `side(corner) ≥ 0` (Sutherland–Hodgman; keeps
/// the winding).
fn clip(poly: &[Corner], side: impl Fn(&Corner) -> f32) -> Vec<Corner> {
    let mut out = Vec::with_capacity(poly.len() + 2);
    for (k, &a) in poly.iter().enumerate() {
        let b = poly[(k + 1) % poly.len()];
        let (sa, sb) = (side(&a), side(&b));
        if sa >= 0.0 {
            out.push(a);
        }
        if (sa >= 0.0) != (sb >= 0.0) {
            out.push(a.lerp(b, sa / (sa - sb)));
        }
    }
    out
}

/// Appends polygon `poly` (a convex fan) to `mesh` (white vertex colours filled in first
/// where the mesh had none, as [`Mesh::append`] does).
fn push_fan(mesh: &mut Mesh, poly: &[Corner]) {
    mesh.colors.resize(mesh.positions.len(), Vec4::ONE);
    let base = mesh.positions.len() as u32;
    for c in poly {
        mesh.positions.push(c.position);
        mesh.normals.push(c.normal);
        mesh.uvs.push(c.uv);
        mesh.colors.push(c.color);
    }
    for k in 1..poly.len().saturating_sub(1) as u32 {
        mesh.indices.extend([base, base + k, base + k + 1]);
    }
}

/// Applies `atlas` to `elements`: every face of a material that [`takes_photo`] is cut at
/// the tile borders of its chart, and the pieces in baked tiles go to a copy of the
/// material reading the tile's slot of page texture `page_textures[tile.page]` (indices
/// into the scene's textures), appended to `materials` once per (tile, material). Returns
/// how many faces were cut.
pub fn apply(atlas: &Atlas, page_textures: &[usize], elements: &mut [Element], materials: &mut Vec<Material>) -> usize {
    let tiles: HashMap<TileKey, &Tile> = atlas.tiles.iter().map(|t| (t.key, t)).collect();
    let charts: BTreeSet<Chart> = atlas.tiles.iter().map(|t| t.key.chart).collect();
    let mut photo_materials: HashMap<(TileKey, MaterialId), MaterialId> = HashMap::new();
    let tile_m = atlas.tile_m;
    let mut cut = 0;
    for element in elements.iter_mut() {
        let mut surfaces: Vec<(MaterialId, Mesh)> = Vec::new();
        let mut slot_of: HashMap<MaterialId, usize> = HashMap::new();
        let mut target = |surfaces: &mut Vec<(MaterialId, Mesh)>, m: MaterialId| -> usize {
            *slot_of.entry(m).or_insert_with(|| {
                surfaces.push((m, Mesh::default()));
                surfaces.len() - 1
            })
        };
        for (material, mesh) in std::mem::take(&mut element.surfaces) {
            if !takes_photo(&materials[material]) {
                let k = target(&mut surfaces, material);
                surfaces[k].1.append(&mesh);
                continue;
            }
            for t in mesh.indices.chunks_exact(3) {
                let corners: Vec<Corner> = t.iter().map(|&i| corner(&mesh, i as usize)).collect();
                let chart = Chart::of_triangle(corners[0].position, corners[1].position, corners[2].position).filter(|c| charts.contains(c));
                let Some(chart) = chart else {
                    let k = target(&mut surfaces, material);
                    push_fan(&mut surfaces[k].1, &corners);
                    continue;
                };
                cut += 1;
                let (lo, hi) = bounds([0, 1, 2].map(|k| chart.uv(corners[k].position)));
                for i in cells(lo.x, hi.x, tile_m) {
                    for j in cells(lo.y, hi.y, tile_m) {
                        let (u0, v0) = (i as f32 * tile_m, j as f32 * tile_m);
                        let mut poly = corners.clone();
                        poly = clip(&poly, |c| chart.uv(c.position).x - u0);
                        poly = clip(&poly, |c| u0 + tile_m - chart.uv(c.position).x);
                        poly = clip(&poly, |c| chart.uv(c.position).y - v0);
                        poly = clip(&poly, |c| v0 + tile_m - chart.uv(c.position).y);
                        if poly.len() < 3 || area(&poly) <= 1e-9 {
                            continue;
                        }
                        let key = TileKey { chart, i, j };
                        let m = match tiles.get(&key) {
                            Some(tile) => {
                                poly.iter_mut().for_each(|c| c.uv = tile.page_uv(tile_m, chart.uv(c.position)));
                                *photo_materials.entry((key, material)).or_insert_with(|| {
                                    let base = &materials[material];
                                    let m = Material { name: format!("{}@photo{}", base.name, tile.page * (SLOTS * SLOTS) as usize + tile.slot as usize), base_color: Vec3::ONE, texture: Some(page_textures[tile.page]), uv_scale: Vec2::ONE, uv_offset: Vec2::ZERO, photo: true, ..base.clone() };
                                    materials.push(m);
                                    materials.len() - 1
                                })
                            }
                            None => material,
                        };
                        let k = target(&mut surfaces, m);
                        push_fan(&mut surfaces[k].1, &poly);
                    }
                }
            }
        }
        surfaces.retain(|(_, m)| !m.indices.is_empty());
        element.surfaces = surfaces;
    }
    cut
}

fn corner(mesh: &Mesh, i: usize) -> Corner {
    Corner { position: mesh.positions[i], normal: mesh.normals[i], uv: mesh.uvs[i], color: mesh.colors.get(i).copied().unwrap_or(Vec4::ONE) }
}

/// Twice the area of a planar polygon.
fn area(poly: &[Corner]) -> f32 {
    let mut n = Vec3::ZERO;
    for k in 1..poly.len() - 1 {
        n += (poly[k].position - poly[0].position).cross(poly[k + 1].position - poly[0].position);
    }
    n.length()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quad(x0: f32, x1: f32, y0: f32, y1: f32) -> Mesh {
        // A face at z = 2 facing +z, counter-clockwise seen from +z.
        let positions = vec![Vec3::new(x0, y0, 2.0), Vec3::new(x1, y0, 2.0), Vec3::new(x1, y1, 2.0), Vec3::new(x0, y1, 2.0)];
        Mesh { normals: vec![Vec3::Z; 4], uvs: positions.iter().map(|p| Vec2::new(p.x, p.y)).collect(), positions, indices: vec![0, 1, 2, 0, 2, 3], colors: Vec::new() }
    }

    fn material(name: &str) -> Material {
        Material { name: name.into(), base_color: Vec3::splat(0.5), texture: None, roughness: 0.7, metallic: 0.0, emissive: Vec3::ZERO, uv_scale: Vec2::ONE, uv_offset: Vec2::ZERO, opacity: 1.0, photo: false }
    }

    #[test]
    fn charts_name_the_plane_and_map_points_back() {
        let c = Chart::of_triangle(Vec3::new(0.0, 0.0, 2.0), Vec3::new(1.0, 0.0, 2.0), Vec3::new(0.0, 1.0, 2.0)).unwrap();
        assert_eq!(c, Chart { axis: 2, facing: 1, offset_cm: 200 });
        assert_eq!(c.normal(), Vec3::Z);
        let p = Vec3::new(0.3, -1.7, 2.0);
        assert!((c.point(c.uv(p)) - p).length() < 1e-6);
        // The back face of the same plane is another chart; a slanted face has none.
        assert_eq!(Chart::of_triangle(Vec3::new(0.0, 0.0, 2.0), Vec3::new(0.0, 1.0, 2.0), Vec3::new(1.0, 0.0, 2.0)).unwrap().facing, -1);
        assert!(Chart::of_triangle(Vec3::ZERO, Vec3::new(1.0, 0.0, 0.3), Vec3::Y).is_none());
    }

    #[test]
    fn texel_centres_land_on_their_pixels_of_the_page() {
        let key = TileKey { chart: Chart { axis: 0, facing: 1, offset_cm: 0 }, i: -2, j: 3 };
        let tile = Tile { key, page: 0, slot: 6 };
        for (x, y) in [(1, 1), (5, 90), (SLOT_PX - 2, SLOT_PX - 2), (0, 0)] {
            let px = tile.page_uv(2.0, key.texel_uv(2.0, x, y)) * PAGE_PX as f32;
            let want = Vec2::new((6 % SLOTS * SLOT_PX + x) as f32 + 0.5, (6 / SLOTS * SLOT_PX + y) as f32 + 0.5);
            assert!((px - want).length() < 1e-3, "texel ({x}, {y}) at {px}, want {want}");
        }
        // The tile's own square is the slot less its margin.
        let corner = tile.page_uv(2.0, Vec2::new(-4.0, 6.0)) * PAGE_PX as f32;
        assert!((corner - Vec2::new(2.0 * SLOT_PX as f32 + 1.0, SLOT_PX as f32 + 1.0)).length() < 1e-3, "{corner}");
    }

    #[test]
    fn faces_are_cut_at_tile_borders_and_baked_pieces_read_their_slot() {
        // A 3 m × 1 m face across tiles 0, 1 of 2 m; only tile 1 is baked.
        let mut materials = vec![material("wall")];
        let mut elements = vec![Element { name: "w".into(), class: crate::scene::SemanticClass::Wall, instance: 1, surfaces: vec![(0, quad(0.0, 3.0, 0.0, 1.0))] }];
        assert_eq!(tiles_of(&elements, &materials, 2.0).len(), 2);
        let chart = Chart { axis: 2, facing: 1, offset_cm: 200 };
        let atlas = Atlas { tile_m: 2.0, pages: vec![Page { file: "p.png".into(), sha256: String::new() }], tiles: vec![Tile { key: TileKey { chart, i: 1, j: 0 }, page: 0, slot: 3 }] };
        atlas.validate().unwrap();
        let cut = apply(&atlas, &[7], &mut elements, &mut materials);
        assert_eq!(cut, 2);
        assert_eq!(materials.len(), 2);
        assert!(materials[1].photo && materials[1].texture == Some(7) && materials[1].base_color == Vec3::ONE);
        let surfaces = &elements[0].surfaces;
        assert_eq!(surfaces.len(), 2);
        let area_of = |m: &Mesh| m.indices.chunks_exact(3).map(|t| 0.5 * (m.positions[t[1] as usize] - m.positions[t[0] as usize]).cross(m.positions[t[2] as usize] - m.positions[t[0] as usize]).z).sum::<f32>();
        let (plain, photo) = (&surfaces.iter().find(|s| s.0 == 0).unwrap().1, &surfaces.iter().find(|s| s.0 == 1).unwrap().1);
        // Areas add up, windings stay counter-clockwise (positive z), the pieces meet at x = 2.
        assert!((area_of(plain) - 2.0).abs() < 1e-5 && (area_of(photo) - 1.0).abs() < 1e-5, "{} {}", area_of(plain), area_of(photo));
        assert!(plain.positions.iter().all(|p| p.x <= 2.0 + 1e-6) && photo.positions.iter().all(|p| p.x >= 2.0 - 1e-6));
        // The plain piece keeps its metre UVs; the photo piece's UVs sit inside slot 3.
        assert!(plain.uvs.iter().zip(&plain.positions).all(|(uv, p)| (*uv - Vec2::new(p.x, p.y)).length() < 1e-5));
        let slot = (3.0 * SLOT_PX as f32 / PAGE_PX as f32, (3.0 + 1.0) * SLOT_PX as f32 / PAGE_PX as f32);
        assert!(photo.uvs.iter().all(|uv| uv.x >= slot.0 && uv.x <= slot.1 && uv.y >= 0.0 && uv.y <= 0.25), "{:?}", photo.uvs);
    }

    #[test]
    fn atlases_with_bad_numbers_are_refused() {
        let chart = Chart { axis: 3, facing: 1, offset_cm: 0 };
        let a = Atlas { tile_m: 2.0, pages: vec![], tiles: vec![Tile { key: TileKey { chart, i: 0, j: 0 }, page: 0, slot: 0 }] };
        assert!(a.validate().unwrap_err().contains("axis"));
        let b = Atlas { tile_m: f32::NAN, pages: vec![], tiles: vec![] };
        assert!(b.validate().unwrap_err().contains("tile_m"));
        let chart = Chart { axis: 1, facing: -1, offset_cm: 0 };
        let c = Atlas { tile_m: 2.0, pages: vec![], tiles: vec![Tile { key: TileKey { chart, i: 0, j: 0 }, page: 0, slot: 0 }] };
        assert!(c.validate().unwrap_err().contains("not in the atlas"));
    }
}
