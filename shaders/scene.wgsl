// Forward shading of scene geometry into four targets: tone-mapped colour, camera-space
// depth (metres), camera-space normal, and packed ids (semantic | instance << 16).
// Lighting: Lambert + GGX microfacet specular from a shadow-mapped sun, up to 64 point and
// spot lights, a sky/ground hemisphere ambient and emissive surfaces; then exposure, a
// filmic (ACES fit) tone map, and exponential fog.

struct View {
    // Clip-from-world of the rasterised view (the camera, or one cube face).
    view_proj: mat4x4<f32>,
    // Camera-from-world of the camera whose depth and normals are written.
    cam_from_world: mat4x4<f32>,
    // xyz: camera position; w: exposure multiplier.
    camera: vec4<f32>,
    // rgb: fog colour (linear, display-referred); w: fog density per metre.
    fog: vec4<f32>,
    // x: lamp count; y: 1 when the sun is on; z: shadow-map texel size.
    params: vec4<f32>,
};

struct Lamp {
    // xyz: position; w: range.
    pos_range: vec4<f32>,
    // rgb: colour × intensity (cd).
    color: vec4<f32>,
    // xyz: spot direction; w: cos(outer angle), or -2 for a point light.
    dir_cos_outer: vec4<f32>,
    // x: cos(inner angle).
    cos_inner: vec4<f32>,
};

struct Lighting {
    // xyz: unit vector towards the sun.
    sun_dir: vec4<f32>,
    // rgb: colour × illuminance (lux).
    sun_color: vec4<f32>,
    sun_view_proj: mat4x4<f32>,
    // Hemisphere illuminance from above and below (lux).
    sky: vec4<f32>,
    ground: vec4<f32>,
    lamps: array<Lamp, 64>,
};

struct Material {
    // rgb: linear base colour; a: opacity.
    base_color: vec4<f32>,
    // rgb: emitted luminance (nits); w: texture layer, or -1 for none.
    emissive: vec4<f32>,
    // x: roughness; y: metallic; zw: UV scale.
    params: vec4<f32>,
};

@group(0) @binding(0) var<uniform> view: View;
@group(0) @binding(1) var<uniform> lighting: Lighting;
@group(0) @binding(2) var<storage, read> materials: array<Material>;
@group(0) @binding(3) var textures: texture_2d_array<f32>;
@group(0) @binding(4) var tex_sampler: sampler;
@group(0) @binding(5) var shadow_map: texture_depth_2d;
@group(0) @binding(6) var shadow_sampler: sampler_comparison;

struct VsIn {
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) uv: vec2<f32>,
    @location(3) material: u32,
    @location(4) ids: u32,
};

struct VsOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) uv: vec2<f32>,
    @location(3) @interpolate(flat) material: u32,
    @location(4) @interpolate(flat) ids: u32,
};

struct FsOut {
    @location(0) color: vec4<f32>,
    @location(1) depth: f32,
    @location(2) normal: vec4<f32>,
    @location(3) ids: u32,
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
    return out;
}

@vertex
fn vs_shadow(v: VsIn) -> @builtin(position) vec4<f32> {
    return lighting.sun_view_proj * vec4<f32>(v.position, 1.0);
}

const PI: f32 = 3.14159265;

fn ggx_specular(n: vec3<f32>, l: vec3<f32>, v: vec3<f32>, roughness: f32, f0: vec3<f32>) -> vec3<f32> {
    let h = normalize(l + v);
    let nh = max(dot(n, h), 0.0);
    let nv = max(dot(n, v), 1e-4);
    let nl = max(dot(n, l), 1e-4);
    let a = roughness * roughness;
    let a2 = a * a;
    let d = a2 / (PI * pow(nh * nh * (a2 - 1.0) + 1.0, 2.0));
    let k = (roughness + 1.0) * (roughness + 1.0) / 8.0;
    let g = (nv / (nv * (1.0 - k) + k)) * (nl / (nl * (1.0 - k) + k));
    let f = f0 + (1.0 - f0) * pow(1.0 - max(dot(h, v), 0.0), 5.0);
    return d * g * f / (4.0 * nv * nl);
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
    var base = m.base_color;
    let texel = textureSample(textures, tex_sampler, in.uv * m.params.zw, max(layer, 0));
    if (layer >= 0) {
        base = base * texel;
    }
    var n = normalize(in.normal);
    if (!front) {
        n = -n;
    }
    let v = normalize(view.camera.xyz - in.world);
    let roughness = clamp(m.params.x, 0.03, 1.0);
    let metallic = m.params.y;
    let diffuse = base.rgb * (1.0 - metallic) / PI;
    let f0 = mix(vec3<f32>(0.04), base.rgb, metallic);

    // Hemisphere ambient: Lambertian response to sky and ground illuminance.
    let hemi = mix(lighting.ground.rgb, lighting.sky.rgb, n.y * 0.5 + 0.5);
    var radiance = diffuse * hemi + f0 * hemi * 0.02 + m.emissive.rgb;

    if (view.params.y > 0.5) {
        let l = lighting.sun_dir.xyz;
        let nl = dot(n, l);
        if (nl > 0.0) {
            let vis = sun_visibility(in.world, n);
            radiance += (diffuse + ggx_specular(n, l, v, roughness, f0)) * lighting.sun_color.rgb * nl * vis;
        }
    }
    let count = u32(view.params.x);
    for (var i = 0u; i < count; i++) {
        let lamp = lighting.lamps[i];
        let to_light = lamp.pos_range.xyz - in.world;
        let d2 = max(dot(to_light, to_light), 1e-4);
        let range = lamp.pos_range.w;
        if (d2 >= range * range) {
            continue;
        }
        let l = to_light * inverseSqrt(d2);
        let nl = dot(n, l);
        if (nl <= 0.0) {
            continue;
        }
        let ratio = d2 / (range * range);
        var e = lamp.color.rgb / d2 * pow(clamp(1.0 - ratio * ratio, 0.0, 1.0), 2.0);
        let cos_outer = lamp.dir_cos_outer.w;
        if (cos_outer > -1.5) {
            e *= smoothstep(cos_outer, lamp.cos_inner.x, dot(-l, lamp.dir_cos_outer.xyz));
        }
        radiance += (diffuse + ggx_specular(n, l, v, roughness, f0)) * e * nl;
    }

    var color = aces(radiance * view.camera.w);
    let dist = length(view.camera.xyz - in.world);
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
