// Forward shading of scene geometry into four targets: tone-mapped colour, camera-space
// depth (metres), camera-space normal, and packed ids (semantic | instance << 16).
// Lighting: Lambert + GGX microfacet specular from a shadow-mapped sun, up to 64 point and
// spot lights, a sky/ground hemisphere ambient and emissive surfaces; then exposure, a
// filmic (ACES fit) tone map, and exponential fog.

struct Material {
    // rgb: linear base colour; a: opacity.
    base_color: vec4<f32>,
    // rgb: emitted luminance (nits); w: texture layer, or -1 for none.
    emissive: vec4<f32>,
    // x: roughness; y: metallic; zw: UV scale.
    params: vec4<f32>,
    // xy: UV offset (repeats), added after scaling.
    uv_offset: vec4<f32>,
};

// Pipeline constants: lavapipe executes both sides of a branch under a mask, so the
// lighting configuration is compiled in and unused code is removed, not skipped.
// Whether a sun is on (shadow-mapped directional light).
override SUN: bool = false;
// Whether any lamp is a spot light (otherwise the cone term is compiled out).
override SPOTS: bool = false;

@group(0) @binding(0) var<uniform> view: View;
@group(0) @binding(1) var<uniform> lighting: Lighting;
@group(0) @binding(2) var<storage, read> materials: array<Material>;
@group(0) @binding(3) var textures: texture_2d_array<f32>;
@group(0) @binding(4) var tex_sampler: sampler;
@group(0) @binding(5) var shadow_map: texture_depth_2d;
@group(0) @binding(6) var shadow_sampler: sampler_comparison;
// Per 16×16-pixel tile, a 64-bit mask of the lamps that can reach it (from cull.wgsl).
@group(0) @binding(7) var<storage, read> tiles: array<vec2<u32>>;

struct VsIn {
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) uv: vec2<f32>,
    @location(3) material: u32,
    @location(4) ids: u32,
    @location(5) uv_density: f32,
    @location(6) color: vec4<f32>,
};

struct VsOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) uv: vec2<f32>,
    @location(3) @interpolate(flat) material: u32,
    @location(4) @interpolate(flat) ids: u32,
    @location(5) @interpolate(flat) uv_density: f32,
    @location(6) color: vec4<f32>,
};

@vertex
fn vs_main(v: VsIn) -> VsOut {
    var out: VsOut;
    out.clip = view.view_proj * vec4<f32>(v.position, 1.0);
    out.world = v.position;
    out.normal = v.normal;
    out.uv = v.uv;
    out.material = v.material;
    out.ids = v.ids;
    out.uv_density = v.uv_density;
    out.color = v.color;
    return out;
}

@vertex
fn vs_shadow(v: VsIn) -> @builtin(position) vec4<f32> {
    return lighting.sun_view_proj * vec4<f32>(v.position, 1.0);
}

const PI: f32 = 3.14159265;

// GGX microfacet specular (D · V · F) with Smith-GGX height-correlated visibility in its
// fast approximation and Schlick's Fresnel. `a` is roughness², `nv` = max(n·v, ε).
fn ggx_specular(n: vec3<f32>, l: vec3<f32>, v: vec3<f32>, nl: f32, nv: f32, a: f32, f0: vec3<f32>) -> vec3<f32> {
    let h = normalize(l + v);
    let nh = max(dot(n, h), 0.0);
    let a2 = a * a;
    let t = nh * nh * (a2 - 1.0) + 1.0;
    let d = a2 / (PI * t * t);
    let vis = 0.5 / mix(2.0 * nl * nv, nl + nv, a);
    let x = 1.0 - max(dot(h, v), 0.0);
    let x2 = x * x;
    let f = f0 + (1.0 - f0) * (x2 * x2 * x);
    return d * vis * f;
}

fn sun_visibility(world: vec3<f32>, n: vec3<f32>) -> f32 {
    let biased = world + n * 0.02;
    let p = lighting.sun_view_proj * vec4<f32>(biased, 1.0);
    let ndc = p.xyz / p.w;
    let uv = vec2<f32>(ndc.x * 0.5 + 0.5, 0.5 - ndc.y * 0.5);
    if (uv.x < 0.0 || uv.x > 1.0 || uv.y < 0.0 || uv.y > 1.0 || ndc.z > 1.0) {
        return 1.0;
    }
    let texel = view.params.z;
    var lit = 0.0;
    for (var dy = -1; dy <= 1; dy++) {
        for (var dx = -1; dx <= 1; dx++) {
            let o = vec2<f32>(f32(dx), f32(dy)) * texel;
            lit += textureSampleCompareLevel(shadow_map, shadow_sampler, uv + o, ndc.z - 0.0005);
        }
    }
    return lit / 9.0;
}

fn aces(x: vec3<f32>) -> vec3<f32> {
    return clamp(x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14), vec3<f32>(0.0), vec3<f32>(1.0));
}

@fragment
fn fs_main(in: VsOut, @builtin(front_facing) front: bool) -> FsOut {
    let m = materials[in.material];
    let layer = i32(m.emissive.w);
    // Vertex colours (glTF COLOR_0) multiply the base colour; white where a mesh has none.
    // Rounded to 1/65535: interpolating a constant white is not exactly 1 on every rasteriser,
    // and uncoloured meshes must render bit for bit as without the attribute.
    let tint = round(in.color.rgb * 65535.0) / 65535.0;
    var base = m.base_color * vec4<f32>(tint, 1.0);
    var n = normalize(in.normal);
    if (!front) {
        n = -n;
    }
    let to_eye = view.camera.xyz - in.world;
    let dist = length(to_eye);
    let v = to_eye / max(dist, 1e-6);
    // Mip level from the pixel footprint, not from screen-space derivatives: lavapipe's
    // derivatives are wrong along shared triangle edges (a dotted line of blurred texels).
    // texels per pixel = texels per UV × UV per metre × metres per pixel / cos(view angle).
    let uv_scale = m.params.zw;
    let footprint = f32(textureDimensions(textures).x) * max(abs(uv_scale.x), abs(uv_scale.y)) * in.uv_density * dist / (view.raster_k.x * max(abs(dot(n, v)), 0.05));
    let texel = textureSampleLevel(textures, tex_sampler, in.uv * uv_scale + m.uv_offset.xy, max(layer, 0), log2(max(footprint, 1e-6)));
    if (layer >= 0) {
        base = base * texel;
    }
    let roughness = clamp(m.params.x, 0.03, 1.0);
    let a = roughness * roughness;
    let nv = max(dot(n, v), 1e-4);
    let metallic = m.params.y;
    let diffuse = base.rgb * (1.0 - metallic) / PI;
    let f0 = mix(vec3<f32>(0.04), base.rgb, metallic);

    // Hemisphere ambient: Lambertian response to sky and ground illuminance.
    let hemi = mix(lighting.ground.rgb, lighting.sky.rgb, n.y * 0.5 + 0.5);
    var radiance = diffuse * hemi + f0 * hemi * 0.02 + m.emissive.rgb;

    if (SUN) {
        let l = lighting.sun_dir.xyz;
        let nl = dot(n, l);
        if (nl > 0.0) {
            let vis = sun_visibility(in.world, n);
            radiance += (diffuse + ggx_specular(n, l, v, nl, nv, a, f0)) * lighting.sun_color.rgb * (nl * vis);
        }
    }
    // Lamps of this pixel's tile: inverse-square falloff windowed to zero at the lamp's
    // range. The body is branch-free because every lane of a SIMD group runs it anyway;
    // tiles are aligned so that a group shares one mask.
    let tile = tiles[(u32(in.clip.y) / TILE) * u32(view.params.x) + u32(in.clip.x) / TILE];
    for (var word = 0u; word < 2u; word++) {
        var bits = tile[word];
        while (bits != 0u) {
            let i = word * 32u + firstTrailingBit(bits);
            bits &= bits - 1u;
            let pos_range = lighting.lamps[i].pos_range;
            let to_light = pos_range.xyz - in.world;
            let d2 = max(dot(to_light, to_light), 1e-4);
            let inv_d = inverseSqrt(d2);
            let l = to_light * inv_d;
            let nl = max(dot(n, l), 0.0);
            let ratio = d2 * pos_range.w;
            let window = clamp(1.0 - ratio * ratio, 0.0, 1.0);
            var atten = window * window * inv_d * inv_d * nl;
            if (SPOTS) {
                let dir_cos = lighting.lamps[i].dir_cos_outer;
                let cone = smoothstep(dir_cos.w, lighting.lamps[i].cos_inner.x, dot(-l, dir_cos.xyz));
                atten *= select(cone, 1.0, dir_cos.w < -1.5);
            }
            radiance += (diffuse + ggx_specular(n, l, v, max(nl, 1e-4), nv, a, f0)) * lighting.lamps[i].color.rgb * atten;
        }
    }

    var color = aces(radiance * view.camera.w);
    color = mix(color, view.fog.rgb, 1.0 - exp(-view.fog.w * dist));

    var out: FsOut;
    out.color = vec4<f32>(color, base.a);
    let cam = view.cam_from_world * vec4<f32>(in.world, 1.0);
    out.depth = -cam.z;
    let nc = (view.cam_from_world * vec4<f32>(n, 0.0)).xyz;
    out.normal = vec4<f32>(nc * 0.5 + 0.5, 1.0);
    out.ids = in.ids;
    return out;
}
