// The benchmark ceiling: a full-screen triangle with a trivial fragment shader writing the
// same four targets as the scene shader, so scene/ceiling isolates the cost of shading.

struct FsOut {
    @location(0) color: vec4<f32>,
    @location(1) depth: f32,
    @location(2) normal: vec4<f32>,
    @location(3) ids: u32,
};

@vertex
fn vs_fullscreen(@builtin(vertex_index) i: u32) -> @builtin(position) vec4<f32> {
    let xy = vec2<f32>(f32((i << 1u) & 2u), f32(i & 2u));
    return vec4<f32>(xy * 2.0 - 1.0, 0.0, 1.0);
}

@fragment
fn fs_flat(@builtin(position) pos: vec4<f32>) -> FsOut {
    var out: FsOut;
    out.color = vec4<f32>(pos.x / 512.0, pos.y / 512.0, 0.5, 1.0);
    out.depth = pos.x;
    out.normal = vec4<f32>(0.5, 0.5, 1.0, 1.0);
    out.ids = u32(pos.y);
    return out;
}
