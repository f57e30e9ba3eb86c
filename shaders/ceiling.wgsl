// The benchmark ceiling: a full-screen triangle with a trivial fragment shader writing the
// same four targets as the scene shader, so scene/ceiling isolates the cost of shading.

@fragment
fn fs_flat(@builtin(position) pos: vec4<f32>) -> FsOut {
    var out: FsOut;
    out.color = vec4<f32>(pos.x / 512.0, pos.y / 512.0, 0.5, 1.0);
    out.depth = pos.x;
    out.normal = vec4<f32>(0.5, 0.5, 1.0, 1.0);
    out.ids = u32(pos.y);
    return out;
}
