// Declarations shared by every shader (the renderer prepends this file to each; WGSL has
// no include). Matches `ViewGpu` and `LightingGpu` in src/render.

// The reverse-Z near plane (metres); depth-buffer value d means camera distance NEAR / d.
const NEAR: f32 = 0.05;
// Side of a light-culling tile in pixels.
const TILE: u32 = 16u;

struct View {
    // Clip-from-world of the rasterised view (the camera, or one cube face).
    view_proj: mat4x4<f32>,
    // Camera-from-world of the camera whose depth and normals are written.
    cam_from_world: mat4x4<f32>,
    // View-from-world of the rasterised view (equal to cam_from_world for a pinhole).
    raster_from_world: mat4x4<f32>,
    // xyz: camera position; w: exposure multiplier.
    camera: vec4<f32>,
    // rgb: fog colour (linear, display-referred); w: fog density per metre.
    fog: vec4<f32>,
    // x: tiles per row; y: raster width; z: shadow-map texel size; w: raster height.
    params: vec4<f32>,
    // Pinhole intrinsics of the rasterised view: fx, fy, cx, cy (pixels).
    raster_k: vec4<f32>,
};

struct Lamp {
    // xyz: position; w: 1 / range².
    pos_range: vec4<f32>,
    // rgb: colour × intensity (cd).
    color: vec4<f32>,
    // xyz: spot direction; w: cos(outer angle), or -2 for a point light.
    dir_cos_outer: vec4<f32>,
    // x: cos(inner angle).
    cos_inner: vec4<f32>,
};

struct Lighting {
    // xyz: unit vector towards the sun; w: number of lamps in use.
    sun_dir: vec4<f32>,
    // rgb: colour × illuminance (lux).
    sun_color: vec4<f32>,
    sun_view_proj: mat4x4<f32>,
    // Hemisphere illuminance from above and below (lux).
    sky: vec4<f32>,
    ground: vec4<f32>,
    lamps: array<Lamp, 64>,
};

// The four render targets every colour pass writes: tone-mapped colour, camera-space
// depth (m), camera-space normal encoded as (n + 1) / 2, and ids (semantic | instance << 16).
struct FsOut {
    @location(0) color: vec4<f32>,
    @location(1) depth: f32,
    @location(2) normal: vec4<f32>,
    @location(3) ids: u32,
};

// A triangle covering the whole target (for the remap and ceiling passes).
@vertex
fn vs_fullscreen(@builtin(vertex_index) i: u32) -> @builtin(position) vec4<f32> {
    let xy = vec2<f32>(f32((i << 1u) & 2u), f32(i & 2u));
    return vec4<f32>(xy * 2.0 - 1.0, 0.0, 1.0);
}
