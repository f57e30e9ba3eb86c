//! The renderer: pipelines built once per scene, targets once per camera model, and a
//! ring of readback buffers so that up to [`RING`] frames are in flight at once.

use super::device::Gpu;
use super::frame::{CameraRecord, Frame, Outputs};
use super::gpu_scene::{Geometry, GpuScene, Lighting, ShadingKey, Vertex};
use super::lens::{face_from_camera, RayTable};
use super::RenderError;
use crate::scene::{CameraSpec, Element, Intrinsics, Lens, Material, Pose, Scene};
use bytemuck::{Pod, Zeroable};
use glam::Mat4;
use std::collections::HashMap;
use std::sync::mpsc;

/// Every WGSL source of the renderer, by file name (validated by the test suite).
/// Each is prefixed with `common.wgsl`, the declarations they share.
pub const SHADERS: [(&str, &str); 4] = [
    ("scene.wgsl", concat!(include_str!("../../shaders/common.wgsl"), include_str!("../../shaders/scene.wgsl"))),
    ("cull.wgsl", concat!(include_str!("../../shaders/common.wgsl"), include_str!("../../shaders/cull.wgsl"))),
    ("remap.wgsl", concat!(include_str!("../../shaders/common.wgsl"), include_str!("../../shaders/remap.wgsl"))),
    ("ceiling.wgsl", concat!(include_str!("../../shaders/common.wgsl"), include_str!("../../shaders/ceiling.wgsl"))),
];

/// Readback buffers in flight.
pub const RING: usize = 3;
const NEAR: f32 = 0.05;
const SHADOW_SIZE: u32 = 2048;
const SLOT: u64 = 256;
/// Side of a light-culling tile (matches `TILE` in `common.wgsl`).
const TILE: u32 = 16;
/// Largest side of any render target (the scene loader's resolution limit).
const MAX_SIDE: u32 = 8192;
const COLOR: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
const DEPTH_Z: wgpu::TextureFormat = wgpu::TextureFormat::R32Float;
const NORMAL: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const IDS: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
const DEPTH: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
const TARGET_FORMATS: [wgpu::TextureFormat; 4] = [COLOR, DEPTH_Z, NORMAL, IDS];

/// One view to render: where the camera is, its lens, and its exposure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// World-from-camera pose.
    pub pose: Pose,
    /// Lens and image size.
    pub intrinsics: Intrinsics,
    /// Exposure value at ISO 100.
    pub exposure_ev100: f32,
}

impl View {
    /// The view a scene camera takes: its pose, lens and exposure.
    pub fn of(camera: &CameraSpec) -> Self {
        View { pose: camera.pose, intrinsics: camera.intrinsics, exposure_ev100: camera.exposure_ev100 }
    }
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct ViewGpu {
    view_proj: [[f32; 4]; 4],
    cam_from_world: [[f32; 4]; 4],
    raster_from_world: [[f32; 4]; 4],
    camera: [f32; 4],
    fog: [f32; 4],
    params: [f32; 4],
    raster_k: [f32; 4],
}

/// The pinhole camera a pass rasterises: the view itself or one cube face.
#[derive(Debug, Clone, Copy)]
struct Raster {
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    width: u32,
    height: u32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct RemapGpu {
    face_from_cam: [[[f32; 4]; 4]; 6],
    size: [u32; 4],
}

/// Reverse-Z, infinite-far perspective for pinhole intrinsics (glTF camera axes).
fn projection(r: &Raster) -> Mat4 {
    let (Raster { fx, fy, cx, cy, .. }, w, h) = (*r, r.width as f32, r.height as f32);
    Mat4::from_cols(
        glam::Vec4::new(2.0 * fx / w, 0.0, 0.0, 0.0),
        glam::Vec4::new(0.0, 2.0 * fy / h, 0.0, 0.0),
        glam::Vec4::new(1.0 - 2.0 * cx / w, 2.0 * cy / h - 1.0, 0.0, -1.0),
        glam::Vec4::new(0.0, 0.0, NEAR, 0.0),
    )
}

fn texture(device: &wgpu::Device, label: &str, w: u32, h: u32, layers: u32, format: wgpu::TextureFormat, usage: wgpu::TextureUsages) -> wgpu::Texture {
    multisampled(device, label, w, h, layers, 1, format, usage)
}

#[allow(clippy::too_many_arguments)]
fn multisampled(device: &wgpu::Device, label: &str, w: u32, h: u32, layers: u32, samples: u32, format: wgpu::TextureFormat, usage: wgpu::TextureUsages) -> wgpu::Texture {
    device.create_texture(&wgpu::TextureDescriptor {
        label: Some(label),
        size: wgpu::Extent3d { width: w, height: h, depth_or_array_layers: layers },
        mip_level_count: 1,
        sample_count: samples,
        dimension: wgpu::TextureDimension::D2,
        format,
        usage,
        view_formats: &[],
    })
}

fn layer_view(t: &wgpu::Texture, layer: u32) -> wgpu::TextureView {
    t.create_view(&wgpu::TextureViewDescriptor { dimension: Some(wgpu::TextureViewDimension::D2), base_array_layer: layer, array_layer_count: Some(1), ..Default::default() })
}

/// Four colour targets and a depth buffer of one size.
struct TargetSet {
    textures: [wgpu::Texture; 4],
    views: Vec<[wgpu::TextureView; 4]>,
    depth: wgpu::TextureView,
    msaa: Option<Msaa>,
}

/// Multisampled colour and depth buffers of one raster size. The colour pass draws into
/// them and resolves into the single-sampled colour target; the label targets (depth,
/// normals, ids) come from the single-sampled pass, so they are never blended.
struct Msaa {
    color: wgpu::TextureView,
    depth: wgpu::TextureView,
    /// For layered targets (cube faces): a 2D texture to resolve into, then copied into the
    /// layer. Resolving straight into a layer view of an array texture left the layer
    /// unchanged on lavapipe (measured: byte-identical images with and without MSAA).
    staging: Option<wgpu::Texture>,
}

impl TargetSet {
    fn new(device: &wgpu::Device, w: u32, h: u32, layers: u32, samples: u32, usage: wgpu::TextureUsages) -> Self {
        let staged = samples > 1 && layers > 1;
        let copy_dst = if staged { wgpu::TextureUsages::COPY_DST } else { wgpu::TextureUsages::empty() };
        let textures = TARGET_FORMATS.map(|f| texture(device, "target", w, h, layers, f, usage | copy_dst | wgpu::TextureUsages::RENDER_ATTACHMENT));
        let views = (0..layers).map(|l| [0, 1, 2, 3].map(|i| layer_view(&textures[i], l))).collect();
        let depth = texture(device, "depth", w, h, 1, DEPTH, wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING).create_view(&Default::default());
        let msaa = (samples > 1).then(|| Msaa {
            color: multisampled(device, "msaa colour", w, h, 1, samples, COLOR, wgpu::TextureUsages::RENDER_ATTACHMENT).create_view(&Default::default()),
            depth: multisampled(device, "msaa depth", w, h, 1, samples, DEPTH, wgpu::TextureUsages::RENDER_ATTACHMENT).create_view(&Default::default()),
            staging: staged.then(|| texture(device, "msaa staging", w, h, 1, COLOR, wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC)),
        });
        TargetSet { textures, views, depth, msaa }
    }
}

/// The cube faces and remap resources of a distorting lens.
struct Cube {
    targets: TargetSet,
    faces_used: [bool; 6],
    face_size: u32,
    bind_group: wgpu::BindGroup,
}

/// Everything sized by one camera model.
struct Targets {
    key: Intrinsics,
    samples: u32,
    out: TargetSet,
    cube: Option<Cube>,
    /// (offset, bytes per row) of each output in the readback buffer; `None` when not read.
    layout: [Option<(u64, u32)>; 4],
    outputs: Outputs,
    readback_size: u64,
    /// Light culling reads the depth buffer the scene passes draw into.
    cull: wgpu::BindGroup,
}

struct Pending {
    index: usize,
    submission: wgpu::SubmissionIndex,
    done: mpsc::Receiver<Result<(), wgpu::BufferAsyncError>>,
    camera: CameraRecord,
    layout: [Option<(u64, u32)>; 4],
    /// The bytes mapped: the slot's buffer may be larger (kept from a frame with more outputs).
    mapped: u64,
    width: u32,
    height: u32,
}

struct Slot {
    buffer: Option<wgpu::Buffer>,
    size: u64,
    pending: Option<Pending>,
}

/// The shading pipelines of one lighting configuration and sample count: opaque geometry
/// with an ordinary depth test, then blended geometry (glass) over it. (Shading only where
/// the pre-pass depth is `Equal` would save overdraw, but lavapipe's depth-only pipeline
/// rasterises shared triangle edges slightly differently, which leaves cracks.) The
/// multisampled variant writes colour only.
struct Shading {
    opaque: wgpu::RenderPipeline,
    blended: wgpu::RenderPipeline,
}

impl Shading {
    fn new(device: &wgpu::Device, module: &wgpu::ShaderModule, layout: &wgpu::PipelineLayout, key: ShadingKey, samples: u32) -> Self {
        let constants = key.constants();
        let multisample = wgpu::MultisampleState { count: samples, ..Default::default() };
        let targets = |blend| {
            let mut t = targets(blend);
            if samples > 1 {
                t[1..].fill(None);
            }
            t
        };
        let pipeline = |label: &str, blend: Option<wgpu::BlendState>, depth_write: bool| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some(label),
                layout: Some(layout),
                vertex: wgpu::VertexState { module, entry_point: Some("vs_main"), compilation_options: Default::default(), buffers: &[Some(Vertex::LAYOUT)] },
                primitive: wgpu::PrimitiveState { cull_mode: Some(wgpu::Face::Back), ..Default::default() },
                depth_stencil: Some(wgpu::DepthStencilState { format: DEPTH, depth_write_enabled: Some(depth_write), depth_compare: Some(wgpu::CompareFunction::Greater), stencil: Default::default(), bias: Default::default() }),
                multisample,
                fragment: Some(wgpu::FragmentState { module, entry_point: Some("fs_main"), compilation_options: wgpu::PipelineCompilationOptions { constants: &constants, ..Default::default() }, targets: &targets(blend) }),
                multiview_mask: None,
                cache: None,
            })
        };
        Shading { opaque: pipeline("opaque", None, true), blended: pipeline("blended", Some(wgpu::BlendState::ALPHA_BLENDING), false) }
    }
}

/// A scene loaded on the GPU, ready to render views of it in batches.
pub struct Renderer {
    gpu: Gpu,
    scene: GpuScene,
    /// Elements added for the next frames only (distractors), drawn after the scene's.
    extra: Option<Geometry>,
    /// The scene's materials, used to build the extra elements' geometry.
    materials: Vec<Material>,
    scene_module: wgpu::ShaderModule,
    scene_layout: wgpu::PipelineLayout,
    prepass: wgpu::RenderPipeline,
    /// Shading pipelines by lighting configuration and sample count.
    shading: HashMap<(ShadingKey, u32), Shading>,
    key: ShadingKey,
    samples: u32,
    ceiling: wgpu::RenderPipeline,
    ceiling_on: bool,
    cull: wgpu::ComputePipeline,
    cull_layout: wgpu::BindGroupLayout,
    tiles: wgpu::Buffer,
    shadow_pipeline: wgpu::RenderPipeline,
    remap_pipeline: wgpu::RenderPipeline,
    remap_layout: wgpu::BindGroupLayout,
    bind_group: wgpu::BindGroup,
    shadow_bind_group: wgpu::BindGroup,
    shadow_view: wgpu::TextureView,
    view_buffer: wgpu::Buffer,
    lighting_buffer: wgpu::Buffer,
    linear_sampler: wgpu::Sampler,
    lighting: Lighting,
    shadow_dirty: bool,
    targets: Option<Targets>,
    ring: Vec<Slot>,
}

fn entry(binding: u32, visibility: wgpu::ShaderStages, ty: wgpu::BindingType) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry { binding, visibility, ty, count: None }
}

fn uniform(dynamic: bool) -> wgpu::BindingType {
    wgpu::BindingType::Buffer { ty: wgpu::BufferBindingType::Uniform, has_dynamic_offset: dynamic, min_binding_size: None }
}

fn storage(read_only: bool) -> wgpu::BindingType {
    wgpu::BindingType::Buffer { ty: wgpu::BufferBindingType::Storage { read_only }, has_dynamic_offset: false, min_binding_size: None }
}

/// One `ViewGpu` slot of the view buffer (the slot is picked by a dynamic offset).
fn view_binding(buffer: &wgpu::Buffer) -> wgpu::BindingResource<'_> {
    wgpu::BindingResource::Buffer(wgpu::BufferBinding { buffer, offset: 0, size: wgpu::BufferSize::new(std::mem::size_of::<ViewGpu>() as u64) })
}

fn depth_texture() -> wgpu::BindingType {
    wgpu::BindingType::Texture { sample_type: wgpu::TextureSampleType::Depth, view_dimension: wgpu::TextureViewDimension::D2, multisampled: false }
}

fn tex(sample_type: wgpu::TextureSampleType) -> wgpu::BindingType {
    wgpu::BindingType::Texture { sample_type, view_dimension: wgpu::TextureViewDimension::D2Array, multisampled: false }
}

fn targets(blend: Option<wgpu::BlendState>) -> [Option<wgpu::ColorTargetState>; 4] {
    TARGET_FORMATS.map(|format| Some(wgpu::ColorTargetState { format, blend: if format == COLOR { blend } else { None }, write_mask: wgpu::ColorWrites::ALL }))
}

impl Renderer {
    /// Uploads `scene` and builds the pipelines. Shader compilation happens here, once.
    pub fn new(gpu: Gpu, scene: &Scene) -> Result<Self, RenderError> {
        let device = &gpu.device;
        let gpu_scene = GpuScene::new(device, &gpu.queue, scene);
        let module = |name: &str, src: &str| device.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some(name), source: wgpu::ShaderSource::Wgsl(src.into()) });
        let scene_module = module("scene.wgsl", SHADERS[0].1);
        let remap_module = module("remap.wgsl", SHADERS[2].1);
        let vf = wgpu::ShaderStages::VERTEX_FRAGMENT;
        let fs = wgpu::ShaderStages::FRAGMENT;
        let scene_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("scene"),
            entries: &[
                entry(0, vf, uniform(true)),
                entry(1, vf, uniform(false)),
                entry(2, fs, storage(true)),
                entry(3, fs, tex(wgpu::TextureSampleType::Float { filterable: true })),
                entry(4, fs, wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering)),
                entry(5, fs, depth_texture()),
                entry(6, fs, wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Comparison)),
                entry(7, fs, storage(true)),
            ],
        });
        let cs = wgpu::ShaderStages::COMPUTE;
        let cull_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("cull"),
            entries: &[
                entry(0, cs, uniform(true)),
                entry(1, cs, uniform(false)),
                entry(2, cs, depth_texture()),
                entry(3, cs, storage(false)),
            ],
        });
        let shadow_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some("shadow"), entries: &[entry(1, wgpu::ShaderStages::VERTEX, uniform(false))] });
        let remap_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("remap"),
            entries: &[
                entry(0, fs, uniform(false)),
                entry(1, fs, storage(true)),
                entry(2, fs, tex(wgpu::TextureSampleType::Float { filterable: true })),
                entry(3, fs, tex(wgpu::TextureSampleType::Float { filterable: false })),
                entry(4, fs, tex(wgpu::TextureSampleType::Float { filterable: false })),
                entry(5, fs, tex(wgpu::TextureSampleType::Uint)),
                entry(6, fs, wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering)),
            ],
        });
        let layout = |bgl: &wgpu::BindGroupLayout| device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor { label: None, bind_group_layouts: &[Some(bgl)], immediate_size: 0 });
        let scene_pl = layout(&scene_layout);
        let prepass = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("depth pre-pass"),
            layout: Some(&scene_pl),
            vertex: wgpu::VertexState { module: &scene_module, entry_point: Some("vs_main"), compilation_options: Default::default(), buffers: &[Some(Vertex::LAYOUT)] },
            primitive: wgpu::PrimitiveState { cull_mode: Some(wgpu::Face::Back), ..Default::default() },
            depth_stencil: Some(wgpu::DepthStencilState { format: DEPTH, depth_write_enabled: Some(true), depth_compare: Some(wgpu::CompareFunction::Greater), stencil: Default::default(), bias: Default::default() }),
            multisample: Default::default(),
            fragment: None,
            multiview_mask: None,
            cache: None,
        });
        let cull_module = module("cull.wgsl", SHADERS[1].1);
        let cull = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor { label: Some("cull"), layout: Some(&layout(&cull_layout)), module: &cull_module, entry_point: Some("cull_lamps"), compilation_options: Default::default(), cache: None });
        let tiles_per_side = u64::from(MAX_SIDE.min(device.limits().max_texture_dimension_2d).div_ceil(TILE));
        let tiles = device.create_buffer(&wgpu::BufferDescriptor { label: Some("tiles"), size: tiles_per_side * tiles_per_side * 8, usage: wgpu::BufferUsages::STORAGE, mapped_at_creation: false });
        let ceiling_module = module("ceiling.wgsl", SHADERS[3].1);
        let ceiling = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("ceiling"),
            layout: None,
            vertex: wgpu::VertexState { module: &ceiling_module, entry_point: Some("vs_fullscreen"), compilation_options: Default::default(), buffers: &[] },
            primitive: Default::default(),
            depth_stencil: Some(wgpu::DepthStencilState { format: DEPTH, depth_write_enabled: Some(false), depth_compare: Some(wgpu::CompareFunction::Always), stencil: Default::default(), bias: Default::default() }),
            multisample: Default::default(),
            fragment: Some(wgpu::FragmentState { module: &ceiling_module, entry_point: Some("fs_flat"), compilation_options: Default::default(), targets: &targets(None) }),
            multiview_mask: None,
            cache: None,
        });
        let shadow_pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("shadow"),
            layout: Some(&layout(&shadow_layout)),
            vertex: wgpu::VertexState { module: &scene_module, entry_point: Some("vs_shadow"), compilation_options: Default::default(), buffers: &[Some(Vertex::LAYOUT)] },
            primitive: Default::default(),
            depth_stencil: Some(wgpu::DepthStencilState {
                format: DEPTH,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: Default::default(),
                bias: wgpu::DepthBiasState { constant: 2, slope_scale: 2.0, clamp: 0.0 },
            }),
            multisample: Default::default(),
            fragment: None,
            multiview_mask: None,
            cache: None,
        });
        let remap_pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("remap"),
            layout: Some(&layout(&remap_layout)),
            vertex: wgpu::VertexState { module: &remap_module, entry_point: Some("vs_fullscreen"), compilation_options: Default::default(), buffers: &[] },
            primitive: Default::default(),
            depth_stencil: None,
            multisample: Default::default(),
            fragment: Some(wgpu::FragmentState { module: &remap_module, entry_point: Some("fs_remap"), compilation_options: Default::default(), targets: &targets(None) }),
            multiview_mask: None,
            cache: None,
        });
        let view_buffer = device.create_buffer(&wgpu::BufferDescriptor { label: Some("views"), size: SLOT * 7, usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST, mapped_at_creation: false });
        let lighting_buffer = device.create_buffer(&wgpu::BufferDescriptor { label: Some("lighting"), size: std::mem::size_of::<super::gpu_scene::LightingGpu>() as u64, usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST, mapped_at_creation: false });
        let shadow_view = texture(device, "shadow", SHADOW_SIZE, SHADOW_SIZE, 1, DEPTH, wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING).create_view(&Default::default());
        let linear_sampler = device.create_sampler(&wgpu::SamplerDescriptor { mag_filter: wgpu::FilterMode::Linear, min_filter: wgpu::FilterMode::Linear, mipmap_filter: wgpu::MipmapFilterMode::Linear, ..Default::default() });
        let repeat_sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            address_mode_u: wgpu::AddressMode::Repeat,
            address_mode_v: wgpu::AddressMode::Repeat,
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            mipmap_filter: wgpu::MipmapFilterMode::Linear,
            ..Default::default()
        });
        let shadow_sampler = device.create_sampler(&wgpu::SamplerDescriptor { mag_filter: wgpu::FilterMode::Linear, min_filter: wgpu::FilterMode::Linear, compare: Some(wgpu::CompareFunction::LessEqual), ..Default::default() });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("scene"),
            layout: &scene_layout,
            entries: &[
                wgpu::BindGroupEntry { binding: 0, resource: view_binding(&view_buffer) },
                wgpu::BindGroupEntry { binding: 1, resource: lighting_buffer.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 2, resource: gpu_scene.materials.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 3, resource: wgpu::BindingResource::TextureView(&gpu_scene.texture_view) },
                wgpu::BindGroupEntry { binding: 4, resource: wgpu::BindingResource::Sampler(&repeat_sampler) },
                wgpu::BindGroupEntry { binding: 5, resource: wgpu::BindingResource::TextureView(&shadow_view) },
                wgpu::BindGroupEntry { binding: 6, resource: wgpu::BindingResource::Sampler(&shadow_sampler) },
                wgpu::BindGroupEntry { binding: 7, resource: tiles.as_entire_binding() },
            ],
        });
        let shadow_bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor { label: Some("shadow"), layout: &shadow_layout, entries: &[wgpu::BindGroupEntry { binding: 1, resource: lighting_buffer.as_entire_binding() }] });
        let mut renderer = Renderer {
            scene: gpu_scene,
            extra: None,
            materials: scene.materials.clone(),
            scene_module,
            scene_layout: scene_pl,
            prepass,
            shading: HashMap::new(),
            key: ShadingKey { sun: false, spots: false },
            samples: 1,
            ceiling,
            ceiling_on: false,
            cull,
            cull_layout,
            tiles,
            shadow_pipeline,
            remap_pipeline,
            remap_layout,
            bind_group,
            shadow_bind_group,
            shadow_view,
            view_buffer,
            lighting_buffer,
            linear_sampler,
            lighting: Lighting::of(scene),
            shadow_dirty: true,
            targets: None,
            ring: (0..RING).map(|_| Slot { buffer: None, size: 0, pending: None }).collect(),
            gpu,
        };
        renderer.set_lighting(Lighting::of(scene));
        renderer.gpu.take_error()?;
        Ok(renderer)
    }

    /// The adapter in use.
    pub fn adapter(&self) -> &wgpu::AdapterInfo {
        &self.gpu.info
    }

    /// The lighting frames are rendered with.
    pub fn lighting(&self) -> &Lighting {
        &self.lighting
    }

    /// Changes the lighting for the following frames (the sun's shadow map is redrawn
    /// once, on the next frame, when the lights changed).
    pub fn set_lighting(&mut self, lighting: Lighting) {
        let (g, key) = lighting.to_gpu(self.scene.bounds);
        self.gpu.queue.write_buffer(&self.lighting_buffer, 0, bytemuck::bytes_of(&g));
        self.key = key;
        self.ensure_shading();
        self.shadow_dirty = key.sun;
        self.lighting = lighting;
    }

    /// Replaces the material table for the following frames (material randomisation):
    /// `materials` must be as many as the scene's, in the same order, and name only the
    /// scene's textures.
    pub fn set_materials(&mut self, materials: &[Material]) -> Result<(), RenderError> {
        self.scene.write_materials(&self.gpu.queue, materials).map_err(RenderError::Limits)?;
        self.materials = materials.to_vec();
        Ok(())
    }

    /// Adds `elements` (using the scene's materials) to the following frames, replacing
    /// any added before; an empty slice removes them. They cast sun shadows, so the
    /// shadow map is redrawn.
    pub fn set_extra_elements(&mut self, elements: &[Element]) -> Result<(), RenderError> {
        if let Some(bad) = elements.iter().flat_map(|e| &e.surfaces).find(|(m, _)| *m >= self.materials.len()) {
            return Err(RenderError::Limits(format!("an extra element uses material {} of {}", bad.0, self.materials.len())));
        }
        let had = self.extra.is_some();
        self.extra = (!elements.is_empty()).then(|| Geometry::new(&self.gpu.device, elements, &self.materials));
        self.shadow_dirty |= self.key.sun && (had || self.extra.is_some());
        Ok(())
    }

    /// Multisample anti-aliasing of the colour image: `samples` is 1 (off, the default) or
    /// 4. Depth, normals and ids always come from one sample per pixel, so labels stay
    /// exact (no blended ids at object edges); colour costs one more geometry pass.
    pub fn set_msaa(&mut self, samples: u32) -> Result<(), RenderError> {
        if samples != 1 && samples != 4 {
            return Err(RenderError::Limits(format!("MSAA takes 1 or 4 samples per pixel, not {samples}")));
        }
        self.samples = samples;
        self.ensure_shading();
        Ok(())
    }

    fn ensure_shading(&mut self) {
        for samples in [1, self.samples] {
            let (device, module, layout, key) = (&self.gpu.device, &self.scene_module, &self.scene_layout, self.key);
            self.shading.entry((key, samples)).or_insert_with(|| Shading::new(device, module, layout, key, samples));
        }
    }

    /// Benchmark ceiling: while on, every view is drawn as one full-screen triangle with a
    /// trivial fragment shader into the same targets, with the same readback, so that
    /// scene/ceiling isolates the cost of the scene itself.
    pub fn set_benchmark_ceiling(&mut self, on: bool) {
        self.ceiling_on = on;
    }

    fn ensure_targets(&mut self, k: &Intrinsics, outputs: Outputs) -> Result<(), RenderError> {
        if self.targets.as_ref().is_some_and(|t| t.key == *k && t.outputs == outputs && t.samples == self.samples) {
            return Ok(());
        }
        let limit = self.gpu.device.limits().max_texture_dimension_2d;
        if k.width > limit || k.height > limit {
            return Err(RenderError::Limits(format!("{}x{} exceeds this adapter's {limit}-pixel texture limit", k.width, k.height)));
        }
        let device = &self.gpu.device;
        let needs_remap = k.needs_remap();
        let out = TargetSet::new(device, k.width, k.height, 1, if needs_remap { 1 } else { self.samples }, wgpu::TextureUsages::COPY_SRC);
        let cube = needs_remap.then(|| {
            let table = RayTable::new(k);
            let n = table.face_size.min(limit).min(MAX_SIDE);
            let targets = TargetSet::new(device, n, n, 6, self.samples, wgpu::TextureUsages::TEXTURE_BINDING);
            let rays = wgpu::util::DeviceExt::create_buffer_init(device, &wgpu::util::BufferInitDescriptor { label: Some("rays"), contents: bytemuck::cast_slice(&table.rays), usage: wgpu::BufferUsages::STORAGE });
            let remap = RemapGpu { face_from_cam: std::array::from_fn(|f| face_from_camera(f).to_cols_array_2d()), size: [k.width, k.height, n, 0] };
            let remap_buf = wgpu::util::DeviceExt::create_buffer_init(device, &wgpu::util::BufferInitDescriptor { label: Some("remap"), contents: bytemuck::bytes_of(&remap), usage: wgpu::BufferUsages::UNIFORM });
            let array_views: Vec<wgpu::TextureView> = targets.textures.iter().map(|t| t.create_view(&wgpu::TextureViewDescriptor { dimension: Some(wgpu::TextureViewDimension::D2Array), ..Default::default() })).collect();
            let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("remap"),
                layout: &self.remap_layout,
                entries: &[
                    wgpu::BindGroupEntry { binding: 0, resource: remap_buf.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 1, resource: rays.as_entire_binding() },
                    wgpu::BindGroupEntry { binding: 2, resource: wgpu::BindingResource::TextureView(&array_views[0]) },
                    wgpu::BindGroupEntry { binding: 3, resource: wgpu::BindingResource::TextureView(&array_views[1]) },
                    wgpu::BindGroupEntry { binding: 4, resource: wgpu::BindingResource::TextureView(&array_views[2]) },
                    wgpu::BindGroupEntry { binding: 5, resource: wgpu::BindingResource::TextureView(&array_views[3]) },
                    wgpu::BindGroupEntry { binding: 6, resource: wgpu::BindingResource::Sampler(&self.linear_sampler) },
                ],
            });
            Cube { targets, faces_used: table.faces_used, face_size: n, bind_group }
        });
        let wanted = [true, outputs.depth, outputs.normals, outputs.ids];
        let mut layout = [None; 4];
        let mut offset = 0u64;
        for (i, want) in wanted.iter().enumerate() {
            if *want {
                let bpr = (k.width * 4).next_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT);
                layout[i] = Some((offset, bpr));
                offset += u64::from(bpr) * u64::from(k.height);
            }
        }
        let raster_depth = cube.as_ref().map_or(&out.depth, |c| &c.targets.depth);
        let cull = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("cull"),
            layout: &self.cull_layout,
            entries: &[
                wgpu::BindGroupEntry { binding: 0, resource: view_binding(&self.view_buffer) },
                wgpu::BindGroupEntry { binding: 1, resource: self.lighting_buffer.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 2, resource: wgpu::BindingResource::TextureView(raster_depth) },
                wgpu::BindGroupEntry { binding: 3, resource: self.tiles.as_entire_binding() },
            ],
        });
        self.targets = Some(Targets { key: *k, samples: self.samples, out, cube, layout, outputs, readback_size: offset, cull });
        Ok(())
    }

    fn view_uniform(&self, view: &View, raster: &Raster, raster_from_cam: Mat4) -> ViewGpu {
        let cam_from_world = view.pose.camera_from_world();
        let raster_from_world = raster_from_cam * cam_from_world;
        let fog = self.lighting.fog.map(|f| f.color.extend(f.density)).unwrap_or(glam::Vec4::ZERO);
        let exposure = 1.0 / (1.2 * 2f32.powf(view.exposure_ev100));
        ViewGpu {
            view_proj: (projection(raster) * raster_from_world).to_cols_array_2d(),
            cam_from_world: cam_from_world.to_cols_array_2d(),
            raster_from_world: raster_from_world.to_cols_array_2d(),
            camera: view.pose.position.extend(exposure).to_array(),
            fog: fog.to_array(),
            params: [raster.width.div_ceil(TILE) as f32, raster.width as f32, 1.0 / SHADOW_SIZE as f32, raster.height as f32],
            raster_k: [raster.fx, raster.fy, raster.cx, raster.cy],
        }
    }

    fn clear_color(&self) -> wgpu::Color {
        let bg = self.lighting.fog.filter(|f| f.density > 0.0).map(|f| f.color).unwrap_or(self.lighting.background);
        wgpu::Color { r: bg.x as f64, g: bg.y as f64, b: bg.z as f64, a: 1.0 }
    }

    /// Draws layer `layer` of `set` (`size` pixels) in three steps: a depth pre-pass, tiled
    /// light culling from that depth, then shading; with MSAA, a fourth pass shades colour
    /// again at several samples per pixel and resolves it over the first.
    fn scene_pass(&self, encoder: &mut wgpu::CommandEncoder, set: &TargetSet, layer: usize, cull: &wgpu::BindGroup, size: (u32, u32), slot: u32) {
        let (views, depth) = (&set.views[layer], &set.depth);
        let offsets = [slot * SLOT as u32];
        if !self.ceiling_on {
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("depth pre-pass"),
                color_attachments: &[],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment { view: depth, depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(0.0), store: wgpu::StoreOp::Store }), stencil_ops: None }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_pipeline(&self.prepass);
            pass.set_bind_group(0, &self.bind_group, &offsets);
            self.draw(&mut pass, |g| 0..g.opaque);
            drop(pass);
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("cull"), timestamp_writes: None });
            pass.set_pipeline(&self.cull);
            pass.set_bind_group(0, cull, &offsets);
            pass.dispatch_workgroups(size.0.div_ceil(TILE), size.1.div_ceil(TILE), 1);
        }
        let clears = [self.clear_color(), wgpu::Color { r: f64::INFINITY, g: 0.0, b: 0.0, a: 0.0 }, wgpu::Color { r: 0.5, g: 0.5, b: 0.5, a: 1.0 }, wgpu::Color::TRANSPARENT];
        let attachments: Vec<Option<wgpu::RenderPassColorAttachment>> = views
            .iter()
            .zip(clears)
            .map(|(view, clear)| Some(wgpu::RenderPassColorAttachment { view, depth_slice: None, resolve_target: None, ops: wgpu::Operations { load: wgpu::LoadOp::Clear(clear), store: wgpu::StoreOp::Store } }))
            .collect();
        let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
            label: Some("scene"),
            color_attachments: &attachments,
            depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment { view: depth, depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(0.0), store: wgpu::StoreOp::Discard }), stencil_ops: None }),
            timestamp_writes: None,
            occlusion_query_set: None,
            multiview_mask: None,
        });
        if self.ceiling_on {
            pass.set_pipeline(&self.ceiling);
            pass.draw(0..3, 0..1);
            return;
        }
        self.draw_shaded(&mut pass, &self.shading[&(self.key, 1)], &offsets);
        drop(pass);
        let Some(msaa) = &set.msaa else { return };
        let staging = msaa.staging.as_ref().map(|t| t.create_view(&Default::default()));
        let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
            label: Some("scene msaa"),
            color_attachments: &[Some(wgpu::RenderPassColorAttachment { view: &msaa.color, depth_slice: None, resolve_target: Some(staging.as_ref().unwrap_or(&views[0])), ops: wgpu::Operations { load: wgpu::LoadOp::Clear(clears[0]), store: wgpu::StoreOp::Discard } }), None, None, None],
            depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment { view: &msaa.depth, depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(0.0), store: wgpu::StoreOp::Discard }), stencil_ops: None }),
            timestamp_writes: None,
            occlusion_query_set: None,
            multiview_mask: None,
        });
        self.draw_shaded(&mut pass, &self.shading[&(self.key, self.samples)], &offsets);
        drop(pass);
        if let Some(staging) = &msaa.staging {
            encoder.copy_texture_to_texture(
                staging.as_image_copy(),
                wgpu::TexelCopyTextureInfo { texture: &set.textures[0], mip_level: 0, origin: wgpu::Origin3d { x: 0, y: 0, z: layer as u32 }, aspect: wgpu::TextureAspect::All },
                wgpu::Extent3d { width: size.0, height: size.1, depth_or_array_layers: 1 },
            );
        }
    }

    fn draw_shaded(&self, pass: &mut wgpu::RenderPass<'_>, shading: &Shading, offsets: &[u32]) {
        pass.set_bind_group(0, &self.bind_group, offsets);
        pass.set_pipeline(&shading.opaque);
        self.draw(pass, |g| 0..g.opaque);
        pass.set_pipeline(&shading.blended);
        self.draw(pass, |g| g.opaque..g.total);
    }

    /// Draws the index range `range` picks of the scene's geometry and of the extra
    /// elements (distractors), skipping empty ranges.
    fn draw(&self, pass: &mut wgpu::RenderPass<'_>, range: impl Fn(&Geometry) -> std::ops::Range<u32>) {
        for g in std::iter::once(&self.scene.geometry).chain(&self.extra) {
            let r = range(g);
            if !r.is_empty() {
                pass.set_vertex_buffer(0, g.vertices.slice(..));
                pass.set_index_buffer(g.indices.slice(..), wgpu::IndexFormat::Uint32);
                pass.draw_indexed(r, 0, 0..1);
            }
        }
    }

    fn shadow_pass(&self, encoder: &mut wgpu::CommandEncoder) {
        let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
            label: Some("shadow"),
            color_attachments: &[],
            depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment { view: &self.shadow_view, depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Store }), stencil_ops: None }),
            timestamp_writes: None,
            occlusion_query_set: None,
            multiview_mask: None,
        });
        pass.set_pipeline(&self.shadow_pipeline);
        pass.set_bind_group(0, &self.shadow_bind_group, &[]);
        self.draw(&mut pass, |g| 0..g.total);
    }

    /// Renders one view and reads it back.
    pub fn render(&mut self, view: &View, outputs: Outputs) -> Result<Frame, RenderError> {
        let mut out = None;
        self.render_batch(std::slice::from_ref(view), outputs, |_, f| {
            out = Some(f);
            Ok::<(), RenderError>(())
        })?;
        out.ok_or_else(|| RenderError::Readback("no frame came back".into()))
    }

    /// Renders `views` in order, keeping up to three (`RING`) frames in flight, and hands each
    /// finished frame to `sink` with its index, in order. Pipelines, buffers and targets
    /// are reused across views (targets are rebuilt only when the camera model changes).
    pub fn render_batch<E: From<RenderError>>(&mut self, views: &[View], outputs: Outputs, sink: impl FnMut(usize, Frame) -> Result<(), E>) -> Result<(), E> {
        self.render_each(views.len(), outputs, |_, i| Ok(views[i]), sink)
    }

    /// Renders `count` frames like [`Renderer::render_batch`], asking `prepare` for each
    /// frame's view just before it is submitted. `prepare` may change the lighting,
    /// materials and extra elements: those changes apply from that frame on, while the
    /// frames already in flight keep what they were submitted with.
    pub fn render_each<E: From<RenderError>>(&mut self, count: usize, outputs: Outputs, mut prepare: impl FnMut(&mut Self, usize) -> Result<View, E>, mut sink: impl FnMut(usize, Frame) -> Result<(), E>) -> Result<(), E> {
        for index in 0..count {
            let slot = index % RING;
            if let Some(p) = self.ring[slot].pending.take() {
                let frame = self.finish(slot, p)?;
                sink(frame.0, frame.1)?;
            }
            let view = prepare(self, index)?;
            self.submit(index, slot, &view, outputs)?;
        }
        // Drain in submission order.
        for index in count.saturating_sub(RING)..count {
            let slot = index % RING;
            if let Some(p) = self.ring[slot].pending.take() {
                let frame = self.finish(slot, p)?;
                sink(frame.0, frame.1)?;
            }
        }
        Ok(())
    }

    fn submit(&mut self, index: usize, slot: usize, view: &View, outputs: Outputs) -> Result<(), RenderError> {
        let k = view.intrinsics;
        self.ensure_targets(&k, outputs)?;
        let t = self.targets.as_ref().expect("targets were just made");
        // Per-view uniforms: slot 0 is the camera itself, slots 1..=6 the cube faces.
        let mut uniforms = vec![0u8; (SLOT * 7) as usize];
        let mut put = |i: usize, u: ViewGpu| uniforms[i * SLOT as usize..i * SLOT as usize + std::mem::size_of::<ViewGpu>()].copy_from_slice(bytemuck::bytes_of(&u));
        match (k.lens, &t.cube) {
            (Lens::Pinhole { fx, fy, cx, cy }, _) => put(0, self.view_uniform(view, &Raster { fx, fy, cx, cy, width: k.width, height: k.height }, Mat4::IDENTITY)),
            (_, Some(cube)) => {
                let h = cube.face_size as f32 / 2.0;
                let face = Raster { fx: h, fy: h, cx: h, cy: h, width: cube.face_size, height: cube.face_size };
                for f in 0..6 {
                    put(1 + f, self.view_uniform(view, &face, face_from_camera(f)));
                }
            }
            _ => unreachable!("distorting lenses always have cube targets"),
        }
        let queue = &self.gpu.queue;
        queue.write_buffer(&self.view_buffer, 0, &uniforms);
        let mut encoder = self.gpu.device.create_command_encoder(&Default::default());
        if self.shadow_dirty {
            self.shadow_pass(&mut encoder);
        }
        match &t.cube {
            None => self.scene_pass(&mut encoder, &t.out, 0, &t.cull, (k.width, k.height), 0),
            Some(cube) => {
                for f in (0..6).filter(|f| cube.faces_used[*f]) {
                    self.scene_pass(&mut encoder, &cube.targets, f, &t.cull, (cube.face_size, cube.face_size), 1 + f as u32);
                }
                let attachments: Vec<Option<wgpu::RenderPassColorAttachment>> = t.out.views[0]
                    .iter()
                    .map(|view| Some(wgpu::RenderPassColorAttachment { view, depth_slice: None, resolve_target: None, ops: wgpu::Operations { load: wgpu::LoadOp::Clear(wgpu::Color::BLACK), store: wgpu::StoreOp::Store } }))
                    .collect();
                let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor { label: Some("remap"), color_attachments: &attachments, depth_stencil_attachment: None, timestamp_writes: None, occlusion_query_set: None, multiview_mask: None });
                pass.set_pipeline(&self.remap_pipeline);
                pass.set_bind_group(0, &cube.bind_group, &[]);
                pass.draw(0..3, 0..1);
            }
        }
        let s = &mut self.ring[slot];
        if s.size < t.readback_size || s.buffer.is_none() {
            s.buffer = Some(self.gpu.device.create_buffer(&wgpu::BufferDescriptor { label: Some("readback"), size: t.readback_size, usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ, mapped_at_creation: false }));
            s.size = t.readback_size;
        }
        let buffer = s.buffer.as_ref().expect("readback buffer exists");
        for (i, l) in t.layout.iter().enumerate() {
            if let Some((offset, bpr)) = l {
                encoder.copy_texture_to_buffer(
                    wgpu::TexelCopyTextureInfo { texture: &t.out.textures[i], mip_level: 0, origin: wgpu::Origin3d::ZERO, aspect: wgpu::TextureAspect::All },
                    wgpu::TexelCopyBufferInfo { buffer, layout: wgpu::TexelCopyBufferLayout { offset: *offset, bytes_per_row: Some(*bpr), rows_per_image: Some(k.height) } },
                    wgpu::Extent3d { width: k.width, height: k.height, depth_or_array_layers: 1 },
                );
            }
        }
        let submission = queue.submit([encoder.finish()]);
        self.shadow_dirty = false;
        let (tx, rx) = mpsc::channel();
        buffer.slice(..t.readback_size).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        s.pending = Some(Pending { index, submission, done: rx, camera: CameraRecord::new(k, view.pose), layout: t.layout, mapped: t.readback_size, width: k.width, height: k.height });
        Ok(())
    }

    fn finish(&mut self, slot: usize, p: Pending) -> Result<(usize, Frame), RenderError> {
        let device = &self.gpu.device;
        let result = loop {
            if let Ok(r) = p.done.try_recv() {
                break r;
            }
            device.poll(wgpu::PollType::Wait { submission_index: Some(p.submission.clone()), timeout: None }).map_err(|e| RenderError::Readback(e.to_string()))?;
        };
        result.map_err(|e| RenderError::Readback(e.to_string()))?;
        let buffer = self.ring[slot].buffer.as_ref().expect("pending slot has a buffer");
        let (w, h) = (p.width as usize, p.height as usize);
        let frame = {
            let data = buffer.slice(..p.mapped).get_mapped_range().map_err(|e| RenderError::Readback(e.to_string()))?;
            let rows = |i: usize| -> Option<Vec<u8>> {
                let (offset, bpr) = p.layout[i]?;
                let mut out = Vec::with_capacity(w * h * 4);
                for y in 0..h {
                    let start = offset as usize + y * bpr as usize;
                    out.extend_from_slice(&data[start..start + w * 4]);
                }
                Some(out)
            };
            let rgba = rows(0).expect("colour is always read");
            let rgb = rgba.chunks_exact(4).flat_map(|c| [c[0], c[1], c[2]]).collect();
            let depth = rows(1).map(|b| bytemuck::cast_slice::<u8, f32>(&b).to_vec());
            let normals = rows(2).map(|b| b.chunks_exact(4).flat_map(|c| [c[0], c[1], c[2]]).collect());
            let ids = rows(3).map(|b| bytemuck::cast_slice::<u8, u32>(&b).to_vec());
            Frame {
                width: p.width,
                height: p.height,
                rgb,
                depth,
                normals,
                semantic: ids.as_ref().map(|v| v.iter().map(|i| (i & 0xffff) as u16).collect()),
                instance: ids.as_ref().map(|v| v.iter().map(|i| (i >> 16) as u16).collect()),
                camera: p.camera,
            }
        };
        buffer.unmap();
        self.gpu.take_error()?;
        Ok((p.index, frame))
    }
}
