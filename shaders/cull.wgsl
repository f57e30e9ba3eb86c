// Tiled light culling (forward+): after the depth pre-pass, each 16×16 workgroup finds the
// depth range of its tile, bounds the tile in view space, and marks in a 64-bit mask the
// lamps whose range sphere touches that box. A mask (not a list) keeps the lamp order, and
// so the shaded result, independent of thread timing.

@group(0) @binding(0) var<uniform> view: View;
@group(0) @binding(1) var<uniform> lighting: Lighting;
@group(0) @binding(2) var depth: texture_depth_2d;
@group(0) @binding(3) var<storage, read_write> tiles: array<vec2<u32>>;

var<workgroup> near_bits: atomic<u32>;
var<workgroup> far_bits: atomic<u32>;
var<workgroup> mask: array<atomic<u32>, 2>;

@compute @workgroup_size(16, 16)
fn cull_lamps(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    if (li == 0u) {
        atomicStore(&near_bits, 0x7f7fffffu);
        atomicStore(&far_bits, 0u);
        atomicStore(&mask[0], 0u);
        atomicStore(&mask[1], 0u);
    }
    workgroupBarrier();
    let size = vec2<u32>(u32(view.params.y), u32(view.params.w));
    let p = wg.xy * TILE + lid.xy;
    if (p.x < size.x && p.y < size.y) {
        let d = textureLoad(depth, vec2<i32>(p), 0);
        if (d > 0.0) {
            // Positive floats order like their bit patterns.
            let z = NEAR / d;
            atomicMin(&near_bits, bitcast<u32>(z));
            atomicMax(&far_bits, bitcast<u32>(z));
        }
    }
    workgroupBarrier();
    let z0 = bitcast<f32>(atomicLoad(&near_bits));
    let z1 = bitcast<f32>(atomicLoad(&far_bits));
    if (li < u32(lighting.sun_dir.w) && z1 >= z0) {
        let k = view.raster_k;
        let lo_px = vec2<f32>(wg.xy * TILE);
        let hi_px = min(lo_px + f32(TILE), vec2<f32>(size));
        // Slopes x/z and y/z of the tile's edges (camera looks down −Z, +Y up).
        let sx = vec2<f32>((lo_px.x - k.z) / k.x, (hi_px.x - k.z) / k.x);
        let sy = vec2<f32>((k.w - hi_px.y) / k.y, (k.w - lo_px.y) / k.y);
        let lo = vec3<f32>(min(sx.x * z0, sx.x * z1), min(sy.x * z0, sy.x * z1), -z1);
        let hi = vec3<f32>(max(sx.y * z0, sx.y * z1), max(sy.y * z0, sy.y * z1), -z0);
        let lamp = lighting.lamps[li].pos_range;
        let c = (view.raster_from_world * vec4<f32>(lamp.xyz, 1.0)).xyz;
        let e = c - clamp(c, lo, hi);
        if (dot(e, e) * lamp.w < 1.0) {
            atomicOr(&mask[li / 32u], 1u << (li % 32u));
        }
    }
    workgroupBarrier();
    if (li == 0u) {
        tiles[wg.y * u32(view.params.x) + wg.x] = vec2<u32>(atomicLoad(&mask[0]), atomicLoad(&mask[1]));
    }
}
