// Lens remap: every output pixel looks up its camera-space ray (precomputed from the lens
// model on the CPU), finds the cube face that ray leaves through, and reads that face's
// colour (bilinear) and depth, normal and ids (nearest). Pixels the lens does not cover
// (outside a fisheye's circle) are black with infinite depth and id 0.

struct Remap {
    // Face-from-camera rotations of the six cube faces (+X, -X, +Y, -Y, +Z, -Z).
    face_from_cam: array<mat4x4<f32>, 6>,
    // x: output width; y: output height; z: face size in pixels.
    size: vec4<u32>,
};

@group(0) @binding(0) var<uniform> remap: Remap;
@group(0) @binding(1) var<storage, read> rays: array<vec4<f32>>;
@group(0) @binding(2) var cube_color: texture_2d_array<f32>;
@group(0) @binding(3) var cube_depth: texture_2d_array<f32>;
@group(0) @binding(4) var cube_normal: texture_2d_array<f32>;
@group(0) @binding(5) var cube_ids: texture_2d_array<u32>;
@group(0) @binding(6) var linear_sampler: sampler;

@fragment
fn fs_remap(@builtin(position) pos: vec4<f32>) -> FsOut {
    let px = vec2<u32>(pos.xy);
    let ray = rays[px.y * remap.size.x + px.x];
    var out: FsOut;
    if (ray.w < 0.5) {
        out.color = vec4<f32>(0.0, 0.0, 0.0, 1.0);
        out.depth = bitcast<f32>(0x7f800000u);
        out.normal = vec4<f32>(0.5, 0.5, 0.5, 1.0);
        out.ids = 0u;
        return out;
    }
    // The face whose forward axis (-Z in face space) is closest to the ray.
    var face = 0u;
    var best = -2.0;
    var fp = vec3<f32>(0.0);
    for (var f = 0u; f < 6u; f++) {
        let p = (remap.face_from_cam[f] * vec4<f32>(ray.xyz, 0.0)).xyz;
        if (-p.z > best) {
            best = -p.z;
            face = f;
            fp = p;
        }
    }
    let uv = vec2<f32>(0.5 + 0.5 * fp.x / -fp.z, 0.5 - 0.5 * fp.y / -fp.z);
    let n = f32(remap.size.z);
    let texel = vec2<i32>(clamp(uv * n, vec2<f32>(0.0), vec2<f32>(n - 1.0)));
    out.color = textureSampleLevel(cube_color, linear_sampler, uv, i32(face), 0.0);
    out.depth = textureLoad(cube_depth, texel, i32(face), 0).r;
    out.normal = textureLoad(cube_normal, texel, i32(face), 0);
    out.ids = textureLoad(cube_ids, texel, i32(face), 0).r;
    return out;
}
