//! Uploading a [`Scene`] to the GPU: one merged vertex/index buffer (opaque triangles
//! first, then blended ones), the material table, a mipmapped sRGB texture array, and the
//! lighting uniform.

use crate::scene::color::{linear_to_srgb, srgb_to_linear};
use crate::scene::{Ambient, Element, Fog, Light, Material, Scene};
use bytemuck::{Pod, Zeroable};
use glam::{Mat4, Vec3};
use image::RgbaImage;
use wgpu::util::DeviceExt;

/// Side of every layer of the texture array.
pub const TEXTURE_SIZE: u32 = 512;
/// Capacity of the lamp array in the lighting uniform (matches `scene.wgsl`).
pub const MAX_LAMPS: usize = 64;

/// A vertex as the shaders read it.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct Vertex {
    position: [f32; 3],
    normal: [f32; 3],
    uv: [f32; 2],
    material: u32,
    /// Semantic class in the low 16 bits, instance id in the high 16.
    ids: u32,
    /// UV units per metre of this vertex's surface (picks the mip level).
    uv_density: f32,
    /// Linear RGBA vertex colour (white where the mesh has none).
    color: [f32; 4],
}

impl Vertex {
    /// The vertex buffer layout matching `VsIn` in `scene.wgsl`.
    pub const LAYOUT: wgpu::VertexBufferLayout<'static> = wgpu::VertexBufferLayout {
        array_stride: std::mem::size_of::<Vertex>() as u64,
        step_mode: wgpu::VertexStepMode::Vertex,
        attributes: &wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x2, 3 => Uint32, 4 => Uint32, 5 => Float32, 6 => Float32x4],
    };
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct MaterialGpu {
    base_color: [f32; 4],
    emissive: [f32; 4],
    params: [f32; 4],
    uv_offset: [f32; 4],
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct LampGpu {
    pos_range: [f32; 4],
    color: [f32; 4],
    dir_cos_outer: [f32; 4],
    cos_inner: [f32; 4],
}

/// The lighting uniform (matches `Lighting` in `scene.wgsl`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct LightingGpu {
    sun_dir: [f32; 4],
    sun_color: [f32; 4],
    sun_view_proj: [[f32; 4]; 4],
    sky: [f32; 4],
    ground: [f32; 4],
    lamps: [LampGpu; MAX_LAMPS],
}

/// The lights a frame is rendered with; starts as the scene's and may be changed
/// between frames (lighting randomisation) without re-uploading geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct Lighting {
    /// Sun, point and spot lights (at most one sun is used; at most 64 lamps).
    pub lights: Vec<Light>,
    /// Hemisphere ambient.
    pub ambient: Ambient,
    /// Fog.
    pub fog: Option<Fog>,
    /// What shows where nothing is hit (the sky), as output colour: the scene's
    /// `background`, dimmed and tinted by a dusk or night lighting draw. Fog's colour
    /// replaces it when there is fog.
    pub background: Vec3,
}

impl Lighting {
    /// The scene's own lighting.
    pub fn of(scene: &Scene) -> Self {
        Lighting { lights: scene.lights.clone(), ambient: scene.ambient, fog: scene.fog, background: scene.background }
    }

    /// The uniform for these lights, with the sun's shadow frustum fitted to `bounds`,
    /// and the shader configuration it needs.
    pub fn to_gpu(&self, bounds: (Vec3, Vec3)) -> (LightingGpu, ShadingKey) {
        let mut g = LightingGpu::zeroed();
        let mut count = 0usize;
        let mut sun = false;
        let mut spots = false;
        for light in &self.lights {
            match *light {
                Light::Sun { direction, illuminance, color } if !sun => {
                    sun = true;
                    g.sun_dir = direction.normalize().extend(0.0).to_array();
                    g.sun_color = (color * illuminance).extend(0.0).to_array();
                    g.sun_view_proj = sun_matrix(direction, bounds).to_cols_array_2d();
                }
                Light::Sun { .. } => {}
                Light::Point { position, intensity, color, range } if count < MAX_LAMPS => {
                    g.lamps[count] = LampGpu { pos_range: position.extend(inv_square(range)).to_array(), color: (color * intensity).extend(0.0).to_array(), dir_cos_outer: [0.0, -1.0, 0.0, -2.0], cos_inner: [1.0; 4] };
                    count += 1;
                }
                Light::Spot { position, direction, intensity, color, range, inner_deg, outer_deg } if count < MAX_LAMPS => {
                    spots = true;
                    g.lamps[count] = LampGpu {
                        pos_range: position.extend(inv_square(range)).to_array(),
                        color: (color * intensity).extend(0.0).to_array(),
                        dir_cos_outer: direction.normalize().extend(outer_deg.to_radians().cos()).to_array(),
                        cos_inner: [inner_deg.to_radians().cos(), 0.0, 0.0, 0.0],
                    };
                    count += 1;
                }
                _ => {}
            }
        }
        g.sun_dir[3] = count as f32;
        g.sky = self.ambient.sky.extend(0.0).to_array();
        g.ground = self.ambient.ground.extend(0.0).to_array();
        (g, ShadingKey { sun, spots })
    }
}

/// 1 / r², the form the shader's range window uses (a zero range switches a lamp off).
fn inv_square(range: f32) -> f32 {
    if range > 0.0 {
        1.0 / (range * range)
    } else {
        f32::INFINITY
    }
}

/// The lighting configuration compiled into a shading pipeline (WGSL override constants):
/// on lavapipe both sides of a branch run under a mask, so unused lighting code must be
/// compiled out rather than skipped at run time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ShadingKey {
    /// A shadow-mapped sun is on.
    pub sun: bool,
    /// Some lamp is a spot light.
    pub spots: bool,
}

impl ShadingKey {
    /// The override constants of `scene.wgsl` for this configuration.
    pub fn constants(&self) -> [(&'static str, f64); 2] {
        [("SUN", f64::from(u8::from(self.sun))), ("SPOTS", f64::from(u8::from(self.spots)))]
    }
}

/// An orthographic clip-from-world matrix looking along −`direction` that covers `bounds`.
fn sun_matrix(direction: Vec3, (lo, hi): (Vec3, Vec3)) -> Mat4 {
    let centre = (lo + hi) / 2.0;
    let radius = ((hi - lo).length() / 2.0).max(0.5);
    let d = direction.normalize();
    let up = if d.y.abs() > 0.99 { Vec3::Z } else { Vec3::Y };
    let view = Mat4::look_at_rh(centre + d * radius * 2.0, centre, up);
    Mat4::orthographic_rh(-radius, radius, -radius, radius, 0.0, radius * 4.0) * view
}

/// A vertex and index buffer pair: opaque triangles occupy indices `0..opaque`, blended
/// ones `opaque..total`.
pub struct Geometry {
    /// Vertices.
    pub vertices: wgpu::Buffer,
    /// Indices.
    pub indices: wgpu::Buffer,
    /// Number of opaque indices.
    pub opaque: u32,
    /// Number of indices in all.
    pub total: u32,
}

impl Geometry {
    /// Builds the merged buffers of `elements` (materials decide which are blended).
    pub fn new(device: &wgpu::Device, elements: &[Element], materials: &[Material]) -> Self {
        let (mut vertices, mut opaque_idx, mut blend_idx) = (Vec::<Vertex>::new(), Vec::<u32>::new(), Vec::<u32>::new());
        for e in elements {
            let ids = u32::from(e.class.id()) | (u32::from(e.instance) << 16);
            for (material, mesh) in &e.surfaces {
                let base = vertices.len() as u32;
                let uv_density = uv_density(mesh);
                for i in 0..mesh.positions.len() {
                    let color = mesh.colors.get(i).map_or([1.0; 4], |c| c.to_array());
                    vertices.push(Vertex { position: mesh.positions[i].to_array(), normal: mesh.normals[i].to_array(), uv: mesh.uvs[i].to_array(), material: *material as u32, ids, uv_density, color });
                }
                let blended = materials.get(*material).is_some_and(|m| m.opacity < 1.0);
                let target = if blended { &mut blend_idx } else { &mut opaque_idx };
                target.extend(mesh.indices.iter().map(|i| i + base));
            }
        }
        if vertices.is_empty() {
            vertices.push(Vertex::zeroed());
        }
        let opaque = opaque_idx.len() as u32;
        opaque_idx.extend(blend_idx);
        let total = opaque_idx.len() as u32;
        if opaque_idx.is_empty() {
            opaque_idx.extend([0, 0, 0]);
        }
        let init = |label: &str, contents: &[u8], usage| device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some(label), contents, usage });
        Geometry { vertices: init("vertices", bytemuck::cast_slice(&vertices), wgpu::BufferUsages::VERTEX), indices: init("indices", bytemuck::cast_slice(&opaque_idx), wgpu::BufferUsages::INDEX), opaque, total }
    }
}

/// Geometry and materials resident on the GPU.
pub struct GpuScene {
    /// The scene's own geometry.
    pub geometry: Geometry,
    /// The material table.
    pub materials: wgpu::Buffer,
    /// Number of materials in the table.
    pub material_count: usize,
    /// Number of texture layers.
    pub texture_count: usize,
    /// The texture array (at least one white layer).
    pub texture_view: wgpu::TextureView,
    /// World bounds of the geometry.
    pub bounds: (Vec3, Vec3),
}

fn material_table(materials: &[Material]) -> Vec<MaterialGpu> {
    let mut table: Vec<MaterialGpu> = materials
        .iter()
        .map(|m| MaterialGpu {
            base_color: m.base_color.extend(m.opacity).to_array(),
            emissive: m.emissive.extend(m.texture.map(|t| t as f32).unwrap_or(-1.0)).to_array(),
            params: [m.roughness, m.metallic, m.uv_scale.x, m.uv_scale.y],
            uv_offset: [m.uv_offset.x, m.uv_offset.y, 0.0, 0.0],
        })
        .collect();
    if table.is_empty() {
        table.push(MaterialGpu::zeroed());
    }
    table
}

/// UV units per metre of a surface: √(UV area / world area) over its triangles (1 when
/// it has no area).
fn uv_density(mesh: &crate::scene::Mesh) -> f32 {
    let (mut uv_area, mut area) = (0.0f64, 0.0f64);
    for t in mesh.indices.chunks_exact(3) {
        let [a, b, c] = [t[0], t[1], t[2]].map(|i| i as usize);
        area += f64::from((mesh.positions[b] - mesh.positions[a]).cross(mesh.positions[c] - mesh.positions[a]).length());
        uv_area += f64::from((mesh.uvs[b] - mesh.uvs[a]).perp_dot(mesh.uvs[c] - mesh.uvs[a]).abs());
    }
    if area > 1e-12 && uv_area > 0.0 {
        (uv_area / area).sqrt() as f32
    } else {
        1.0
    }
}

/// Halves an sRGB image, averaging in linear light.
fn downsample(img: &RgbaImage) -> RgbaImage {
    let (w, h) = ((img.width() / 2).max(1), (img.height() / 2).max(1));
    RgbaImage::from_fn(w, h, |x, y| {
        let mut acc = [0.0f32; 4];
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let p = img.get_pixel((2 * x + dx).min(img.width() - 1), (2 * y + dy).min(img.height() - 1));
            for c in 0..3 {
                acc[c] += srgb_to_linear(p[c] as f32 / 255.0) / 4.0;
            }
            acc[3] += p[3] as f32 / 255.0 / 4.0;
        }
        let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        image::Rgba([q(linear_to_srgb(acc[0])), q(linear_to_srgb(acc[1])), q(linear_to_srgb(acc[2])), q(acc[3])])
    })
}

impl GpuScene {
    /// Uploads `scene`.
    pub fn new(device: &wgpu::Device, queue: &wgpu::Queue, scene: &Scene) -> Self {
        let geometry = Geometry::new(device, &scene.elements, &scene.materials);
        let table = material_table(&scene.materials);
        let materials = device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some("materials"), contents: bytemuck::cast_slice(&table), usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST });
        let layers = scene.textures.len().max(1) as u32;
        let mips = TEXTURE_SIZE.ilog2() + 1;
        let texture = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("textures"),
            size: wgpu::Extent3d { width: TEXTURE_SIZE, height: TEXTURE_SIZE, depth_or_array_layers: layers },
            mip_level_count: mips,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Rgba8UnormSrgb,
            usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
            view_formats: &[],
        });
        for layer in 0..layers {
            let mut level = match scene.textures.get(layer as usize) {
                Some(t) => image::imageops::resize(&t.image, TEXTURE_SIZE, TEXTURE_SIZE, image::imageops::FilterType::Triangle),
                None => RgbaImage::from_pixel(TEXTURE_SIZE, TEXTURE_SIZE, image::Rgba([255; 4])),
            };
            for mip in 0..mips {
                queue.write_texture(
                    wgpu::TexelCopyTextureInfo { texture: &texture, mip_level: mip, origin: wgpu::Origin3d { x: 0, y: 0, z: layer }, aspect: wgpu::TextureAspect::All },
                    level.as_raw(),
                    wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(4 * level.width()), rows_per_image: Some(level.height()) },
                    wgpu::Extent3d { width: level.width(), height: level.height(), depth_or_array_layers: 1 },
                );
                level = downsample(&level);
            }
        }
        let texture_view = texture.create_view(&wgpu::TextureViewDescriptor { dimension: Some(wgpu::TextureViewDimension::D2Array), ..Default::default() });
        let bounds = scene.bounds().unwrap_or((Vec3::splat(-1.0), Vec3::splat(1.0)));
        GpuScene { geometry, materials, material_count: scene.materials.len(), texture_count: scene.textures.len(), texture_view, bounds }
    }

    /// Rewrites the material table (same number of materials as the scene's; texture
    /// indices must name existing layers). Used by material randomisation.
    pub fn write_materials(&self, queue: &wgpu::Queue, materials: &[Material]) -> Result<(), String> {
        if materials.len() != self.material_count {
            return Err(format!("{} materials given, the scene has {}", materials.len(), self.material_count));
        }
        if let Some(m) = materials.iter().find(|m| m.texture.is_some_and(|t| t >= self.texture_count)) {
            return Err(format!("material `{}` names texture {} of {}", m.name, m.texture.unwrap_or(0), self.texture_count));
        }
        queue.write_buffer(&self.materials, 0, bytemuck::cast_slice(&material_table(materials)));
        Ok(())
    }
}
