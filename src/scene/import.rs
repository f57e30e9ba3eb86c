//! Importing meshes: glTF 2.0 (.gltf/.glb, node transforms, materials, base-colour
//! textures, `COLOR_0` vertex colours) and Wavefront OBJ + MTL. Imported materials join the scene's material table
//! as `file#name`.

use super::color::srgb_to_linear;
use super::load::Ctx;
use super::mesh::Mesh;
use super::{bim::Surface, texture, Material, SceneError, Texture};
use glam::{Mat4, Vec2, Vec3};
use image::RgbaImage;
use std::collections::HashMap;
use std::path::Path;

/// Largest mesh file accepted (bytes).
pub const MAX_MESH_BYTES: u64 = 512 << 20;

/// Loads a .gltf/.glb/.obj file into surfaces (one per material), registering its
/// materials and textures in `ctx`.
pub fn load_mesh(path: &Path, ctx: &mut Ctx) -> Result<Vec<Surface>, SceneError> {
    let meta = std::fs::metadata(path).map_err(|e| SceneError::file(path, format!("cannot read mesh file: {e}")))?;
    if meta.len() > MAX_MESH_BYTES {
        return Err(SceneError::file(path, format!("mesh file is {} bytes, more than the {MAX_MESH_BYTES} allowed", meta.len())));
    }
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let surfaces = match ext.as_str() {
        "gltf" | "glb" => load_gltf(path, ctx)?,
        "obj" => load_obj(path, ctx)?,
        _ => return Err(SceneError::file(path, "unsupported mesh format (use .gltf, .glb or .obj)")),
    };
    if surfaces.iter().all(|(_, m)| m.indices.is_empty()) {
        return Err(SceneError::file(path, "the mesh file holds no triangles"));
    }
    Ok(surfaces)
}

/// Fills in smooth normals from face normals where a mesh has none.
fn smooth_normals(m: &mut Mesh) {
    m.normals = vec![Vec3::ZERO; m.positions.len()];
    for t in m.indices.chunks_exact(3) {
        let (a, b, c) = (m.positions[t[0] as usize], m.positions[t[1] as usize], m.positions[t[2] as usize]);
        let n = (b - a).cross(c - a);
        for &i in t {
            m.normals[i as usize] += n;
        }
    }
    for n in &mut m.normals {
        *n = n.normalize_or(Vec3::Y);
    }
}

/// Checks indices are in range; corrupt files must not panic later.
fn check_indices(path: &Path, m: &Mesh) -> Result<(), SceneError> {
    let n = m.positions.len() as u32;
    if !m.indices.len().is_multiple_of(3) || m.indices.iter().any(|i| *i >= n) {
        return Err(SceneError::file(path, "corrupt mesh: triangle indices out of range"));
    }
    if m.positions.iter().any(|p| !p.is_finite()) {
        return Err(SceneError::file(path, "corrupt mesh: non-finite vertex positions"));
    }
    Ok(())
}

fn gltf_image(path: &Path, index: usize, data: &gltf::image::Data) -> Result<Texture, SceneError> {
    use gltf::image::Format;
    let px = &data.pixels;
    let rgba: Vec<u8> = match data.format {
        Format::R8G8B8A8 => px.clone(),
        Format::R8G8B8 => px.chunks_exact(3).flat_map(|c| [c[0], c[1], c[2], 255]).collect(),
        Format::R8G8 => px.chunks_exact(2).flat_map(|c| [c[0], c[0], c[0], c[1]]).collect(),
        Format::R8 => px.iter().flat_map(|&c| [c, c, c, 255]).collect(),
        other => return Err(SceneError::file(path, format!("image {index}: unsupported pixel format {other:?}"))),
    };
    let image = RgbaImage::from_raw(data.width, data.height, rgba).ok_or_else(|| SceneError::file(path, format!("image {index}: corrupt pixel data")))?;
    Ok(Texture { path: path.with_file_name(format!("{}#image{index}", path.file_name().unwrap_or_default().to_string_lossy())), image })
}

/// gltf-json 1.4's validation indexes the accessors with a primitive's `POSITION` before it
/// checks that index, and panics on one out of range (found by `tests/fuzz.rs`): checked
/// here first, on the JSON of a `.gltf` or of a `.glb`'s first chunk (`bytes`: the file).
fn check_attribute_indices(path: &Path, bytes: &[u8]) -> Result<(), SceneError> {
    if bytes.starts_with(b"glTF") {
        let glb = gltf::binary::Glb::from_slice(bytes).map_err(|e| SceneError::file(path, format!("not a valid glTF 2.0 file: {e}")))?;
        return check_json(path, &glb.json);
    }
    check_json(path, bytes)
}

fn check_json(path: &Path, json: &[u8]) -> Result<(), SceneError> {
    let Ok(v) = serde_json::from_slice::<serde_json::Value>(json) else { return Ok(()) }; // gltf names the syntax error
    let accessors = v.get("accessors").and_then(|a| a.as_array()).map_or(0, Vec::len);
    for (m, mesh) in v.get("meshes").and_then(|m| m.as_array()).into_iter().flatten().enumerate() {
        for (k, prim) in mesh.get("primitives").and_then(|p| p.as_array()).into_iter().flatten().enumerate() {
            for (name, index) in prim.get("attributes").and_then(|a| a.as_object()).into_iter().flatten() {
                if index.as_u64().is_some_and(|i| i >= accessors as u64) {
                    return Err(SceneError::file(path, format!("not a valid glTF 2.0 file: meshes[{m}].primitives[{k}].attributes.{name} is accessor {index}, but the file has {accessors}")));
                }
            }
        }
    }
    Ok(())
}

fn load_gltf(path: &Path, ctx: &mut Ctx) -> Result<Vec<Surface>, SceneError> {
    // The file read once: checked, parsed, then its buffers and images resolved beside it
    // (what `gltf::import` does from the path).
    let bytes = std::fs::read(path).map_err(|e| SceneError::file(path, format!("cannot read: {e}")))?;
    check_attribute_indices(path, &bytes)?;
    let invalid = |e: gltf::Error| SceneError::file(path, format!("not a valid glTF 2.0 file: {e}"));
    let gltf::Gltf { document: doc, blob } = gltf::Gltf::from_slice(&bytes).map_err(invalid)?;
    let base = path.parent().unwrap_or(Path::new("./"));
    let buffers = gltf::import_buffers(&doc, Some(base), blob).map_err(invalid)?;
    let images = gltf::import_images(&doc, Some(base), &buffers).map_err(invalid)?;
    let file_name = path.file_name().unwrap_or_default().to_string_lossy().to_string();
    let mut material_ids: HashMap<Option<usize>, usize> = HashMap::new();
    let mut surfaces: Vec<Surface> = Vec::new();
    let scene = doc.default_scene().or_else(|| doc.scenes().next()).ok_or_else(|| SceneError::file(path, "the glTF file has no scene"))?;
    let mut stack: Vec<(gltf::Node, Mat4)> = scene.nodes().map(|n| (n, Mat4::IDENTITY)).collect();
    let mut visited = 0usize;
    while let Some((node, parent)) = stack.pop() {
        visited += 1;
        if visited > 1_000_000 {
            return Err(SceneError::file(path, "too many glTF nodes"));
        }
        let world = parent * Mat4::from_cols_array_2d(&node.transform().matrix());
        stack.extend(node.children().map(|c| (c, world)));
        let Some(mesh) = node.mesh() else { continue };
        for prim in mesh.primitives() {
            if prim.mode() != gltf::mesh::Mode::Triangles {
                continue;
            }
            let reader = prim.reader(|b| buffers.get(b.index()).map(|d| &d.0[..]));
            let positions: Vec<Vec3> = reader.read_positions().ok_or_else(|| SceneError::file(path, "a primitive has no positions"))?.map(Vec3::from).collect();
            let mut m = Mesh { uvs: vec![Vec2::ZERO; positions.len()], positions, ..Default::default() };
            if let Some(uv) = reader.read_tex_coords(0) {
                m.uvs = uv.into_f32().map(Vec2::from).collect();
            }
            if let Some(colors) = reader.read_colors(0) {
                m.colors = colors.into_rgba_f32().map(glam::Vec4::from).collect();
                if m.colors.len() != m.positions.len() || m.colors.iter().any(|c| !c.is_finite()) {
                    return Err(SceneError::file(path, "corrupt mesh: COLOR_0 count or values"));
                }
            }
            m.indices = match reader.read_indices() {
                Some(i) => i.into_u32().collect(),
                None => (0..m.positions.len() as u32).collect(),
            };
            match reader.read_normals() {
                Some(n) => m.normals = n.map(Vec3::from).collect(),
                None => {
                    check_indices(path, &m)?;
                    smooth_normals(&mut m)
                }
            }
            if m.normals.len() != m.positions.len() || m.uvs.len() != m.positions.len() {
                return Err(SceneError::file(path, "corrupt mesh: attribute counts differ"));
            }
            check_indices(path, &m)?;
            let mat = prim.material();
            if mat.double_sided() {
                let back: Vec<u32> = m.indices.chunks_exact(3).flat_map(|t| [t[0], t[2], t[1]]).collect();
                let mut flipped = m.clone();
                flipped.indices = back;
                flipped.normals.iter_mut().for_each(|n| *n = -*n);
                m.append(&flipped);
            }
            m.transform(world);
            let id = match material_ids.get(&mat.index()) {
                Some(id) => *id,
                None => {
                    let pbr = mat.pbr_metallic_roughness();
                    let [r, g, b, a] = pbr.base_color_factor();
                    let tex = match pbr.base_color_texture() {
                        Some(info) => {
                            let index = info.texture().source().index();
                            let data = images.get(index).ok_or_else(|| SceneError::file(path, format!("image {index} is missing")))?;
                            Some(gltf_image(path, index, data)?)
                        }
                        None => None,
                    };
                    let material = Material {
                        uv_offset: glam::Vec2::ZERO,
                        name: format!("{file_name}#{}", mat.name().map(str::to_owned).unwrap_or_else(|| format!("material{}", mat.index().unwrap_or(0)))),
                        base_color: Vec3::new(r, g, b),
                        texture: None,
                        roughness: pbr.roughness_factor().clamp(0.03, 1.0),
                        metallic: pbr.metallic_factor().clamp(0.0, 1.0),
                        emissive: Vec3::from(mat.emissive_factor()) * 1000.0,
                        uv_scale: Vec2::ONE,
                        opacity: if mat.alpha_mode() == gltf::material::AlphaMode::Blend { a.clamp(0.01, 1.0) } else { 1.0 },
                        photo: false,
                    };
                    let id = ctx.add_material(material, tex);
                    material_ids.insert(mat.index(), id);
                    id
                }
            };
            match surfaces.iter_mut().find(|(mid, _)| *mid == id) {
                Some((_, existing)) => existing.append(&m),
                None => surfaces.push((id, m)),
            }
        }
    }
    Ok(surfaces)
}

fn load_obj(path: &Path, ctx: &mut Ctx) -> Result<Vec<Surface>, SceneError> {
    let options = tobj::LoadOptions { triangulate: true, single_index: true, ..Default::default() };
    let (models, materials) = tobj::load_obj(path, &options).map_err(|e| SceneError::file(path, format!("not a valid OBJ file: {e}")))?;
    let materials = materials.map_err(|e| SceneError::file(path, format!("its MTL file cannot be read: {e}")))?;
    let file_name = path.file_name().unwrap_or_default().to_string_lossy().to_string();
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut ids: HashMap<Option<usize>, usize> = HashMap::new();
    let mut surfaces: Vec<Surface> = Vec::new();
    for model in models {
        let mesh = &model.mesh;
        let positions: Vec<Vec3> = mesh.positions.chunks_exact(3).map(|p| Vec3::new(p[0], p[1], p[2])).collect();
        let mut m = Mesh {
            uvs: if mesh.texcoords.len() / 2 == positions.len() { mesh.texcoords.chunks_exact(2).map(|t| Vec2::new(t[0], 1.0 - t[1])).collect() } else { vec![Vec2::ZERO; positions.len()] },
            positions,
            indices: mesh.indices.clone(),
            normals: Vec::new(),
            colors: Vec::new(),
        };
        check_indices(path, &m)?;
        if mesh.normals.len() == mesh.positions.len() {
            m.normals = mesh.normals.chunks_exact(3).map(|n| Vec3::new(n[0], n[1], n[2]).normalize_or(Vec3::Y)).collect();
        } else {
            smooth_normals(&mut m);
        }
        let id = match ids.get(&mesh.material_id) {
            Some(id) => *id,
            None => {
                let src = mesh.material_id.and_then(|i| materials.get(i));
                let tex = match src.and_then(|s| s.diffuse_texture.as_ref()) {
                    Some(t) => Some(texture::load(&dir.join(t))?),
                    None => None,
                };
                let d = src.and_then(|s| s.diffuse).unwrap_or([0.8, 0.8, 0.8]);
                let material = Material {
                    uv_offset: glam::Vec2::ZERO,
                    name: format!("{file_name}#{}", src.map(|s| s.name.clone()).unwrap_or_else(|| "default".into())),
                    // MTL colours are conventionally sRGB-encoded.
                    base_color: Vec3::new(srgb_to_linear(d[0]), srgb_to_linear(d[1]), srgb_to_linear(d[2])),
                    texture: None,
                    roughness: src.and_then(|s| s.shininess).map(|s| (2.0 / (s + 2.0)).sqrt().clamp(0.03, 1.0)).unwrap_or(0.7),
                    metallic: 0.0,
                    emissive: Vec3::ZERO,
                    uv_scale: Vec2::ONE,
                    opacity: src.and_then(|s| s.dissolve).unwrap_or(1.0).clamp(0.01, 1.0),
                    photo: false,
                };
                let id = ctx.add_material(material, tex);
                ids.insert(mesh.material_id, id);
                id
            }
        };
        match surfaces.iter_mut().find(|(mid, _)| *mid == id) {
            Some((_, existing)) => existing.append(&m),
            None => surfaces.push((id, m)),
        }
    }
    Ok(surfaces)
}
