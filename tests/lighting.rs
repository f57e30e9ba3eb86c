//! Lighting properties: sun shadows darken, switching a light off darkens, fog pulls
//! distant pixels toward the fog colour.

mod common;
use common::*;
use glam::Vec3;
use simgap::render::{Lighting, Outputs, View};
use simgap::scene::{Fog, Light, SemanticClass};

const SUN_SCENE: &str = r#"
[scene]
name = "sun"

[[materials]]
name = "ground"
base_color = [0.6, 0.6, 0.6]
roughness = 0.9

[[lights]]
kind = "sun"
azimuth_deg = 0
elevation_deg = 45
illuminance = 60000

[[lights]]
kind = "ambient"
illuminance = 8000

[[cameras]]
name = "above"
resolution = [128, 128]
hfov_deg = 60
position = [0, 8, 6]
look_at = [0, 0, 0.5]
exposure_ev100 = 14

[[slabs]]
polygon = [[-10, -10], [10, -10], [10, 10], [-10, 10]]
elevation = 0
material = "ground"

[[fixtures]]
shape = "box"
size = [1, 2, 1]
position = [0, 0, 0]
material = "ground"
"#;

#[test]
fn sun_shadow_is_darker_than_the_same_floor_lit() {
    let t = TempScene::new(SUN_SCENE);
    let scene = t.load();
    let mut r = renderer(&scene);
    let frame = render_camera(&mut r, &scene, "above");
    let cam = scene.camera("above").unwrap();
    // Sun in the north (−Z) at 45°: the 2 m box throws its shadow 2 m toward +Z.
    let shadowed = pixel_of(&cam.intrinsics, &cam.pose, Vec3::new(0.0, 0.0, 1.3)).unwrap();
    let lit = pixel_of(&cam.intrinsics, &cam.pose, Vec3::new(2.5, 0.0, 1.3)).unwrap();
    let semantic = frame.semantic.as_ref().unwrap();
    assert_eq!(semantic[idx(&frame, shadowed)], SemanticClass::Floor.id());
    assert_eq!(semantic[idx(&frame, lit)], SemanticClass::Floor.id());
    let (s, l) = (patch_luma(&frame, shadowed, 1), patch_luma(&frame, lit, 1));
    assert!(s < 0.6 * l, "shadowed luma {s} vs lit {l}");
    // Without the sun the two floor points look alike (the difference is the shadow).
    let mut no_sun = Lighting::of(&scene);
    no_sun.lights.retain(|l| !matches!(l, Light::Sun { .. }));
    r.set_lighting(no_sun);
    let frame = render_camera(&mut r, &scene, "above");
    let (s2, l2) = (patch_luma(&frame, shadowed, 1), patch_luma(&frame, lit, 1));
    assert!((s2 - l2).abs() < 0.1 * l2, "ambient only: {s2} vs {l2}");
}

#[test]
fn switching_a_light_off_darkens_the_image() {
    let scene = simgap::scene::load(&scenes_dir().join("office_corridor.toml")).unwrap();
    let mut r = renderer(&scene);
    let on = render_camera(&mut r, &scene, "pinhole");
    // Switch off every lamp.
    let mut off = Lighting::of(&scene);
    off.lights.retain(|l| matches!(l, Light::Sun { .. }));
    r.set_lighting(off);
    let dark = render_camera(&mut r, &scene, "pinhole");
    let (a, b) = (mean_luma(&on), mean_luma(&dark));
    assert!(b < 0.5 * a, "lamps off: mean luma {b}, on: {a}");
    // Switching a single lamp off darkens at least the floor under it.
    let mut one_off = Lighting::of(&scene);
    let cam = scene.camera("pinhole").unwrap();
    let (i, p) = one_off
        .lights
        .iter()
        .enumerate()
        .filter_map(|(i, l)| match l {
            Light::Point { position, .. } => Some((i, *position)),
            _ => None,
        })
        .find(|(_, p)| (p.z - cam.pose.position.z) < -3.0)
        .expect("a lamp ahead of the camera");
    one_off.lights.remove(i);
    r.set_lighting(one_off);
    let less = render_camera(&mut r, &scene, "pinhole");
    let under = pixel_of(&cam.intrinsics, &cam.pose, Vec3::new(p.x, 0.0, p.z)).unwrap();
    assert!(patch_luma(&less, under, 1) < patch_luma(&on, under, 1) - 3.0, "floor under the lamp did not darken");
}

#[test]
fn fog_moves_distant_pixels_toward_the_fog_colour() {
    let t = TempScene::new(
        r#"
[scene]
name = "fog"

[[materials]]
name = "red"
base_color = [0.8, 0.05, 0.05]

[[lights]]
kind = "ambient"
illuminance = 3000

[[cameras]]
name = "cam"
resolution = [96, 64]
hfov_deg = 60
position = [0, 1, 0]
exposure_ev100 = 10

[[fixtures]]
shape = "box"
size = [0.6, 0.6, 0.6]
position = [-0.5, 0.7, -3]
material = "red"

[[walls]]
points = [[-200, -60], [200, -60]]
height = 80
base = -40
material = "red"

[fog]
density = 0.06
color = [0.6, 0.7, 0.8]
"#,
    );
    let scene = t.load();
    let mut r = renderer(&scene);
    let cam = scene.camera("cam").unwrap().clone();
    let view = View::of(&cam);
    let foggy = r.render(&view, Outputs::RGB).unwrap();
    let mut clear = Lighting::of(&scene);
    clear.fog = None;
    r.set_lighting(clear);
    let sharp = r.render(&view, Outputs::ALL).unwrap();
    let fog: Fog = scene.fog.expect("the scene has fog");
    // In linear light the shader computes mix(c, fog, 1 − e^(−density·d)), so the
    // distance to the fog colour shrinks by exactly e^(−density·d).
    let lin = |c: [u8; 3]| Vec3::from(c.map(|v| simgap::scene::color::srgb_to_linear(f32::from(v) / 255.0)));
    let dist = |c: [u8; 3]| (lin(c) - fog.color).length();
    let near_point = Vec3::new(-0.5, 1.0, -2.7);
    let near = pixel_of(&cam.intrinsics, &cam.pose, near_point).unwrap();
    let far = pixel_of(&cam.intrinsics, &cam.pose, Vec3::new(1.5, 1.0, -59.9)).unwrap();
    let ids = sharp.instance.as_ref().unwrap();
    assert_ne!(ids[idx(&sharp, near)], ids[idx(&sharp, far)], "near box and far wall are different elements");
    let (near_f, near_s) = (dist(foggy.rgb_at(near.0, near.1)), dist(sharp.rgb_at(near.0, near.1)));
    let (far_f, far_s) = (dist(foggy.rgb_at(far.0, far.1)), dist(sharp.rgb_at(far.0, far.1)));
    // At 2.7 m: e^(−0.06·2.7) ≈ 0.85 of the clear distance remains (±0.05 for 8-bit steps).
    let expected = (-fog.density * (near_point - cam.pose.position).length()).exp();
    assert!((near_f / near_s - expected).abs() < 0.05, "near: {near_f} / {near_s} vs e^(−kd) = {expected}");
    // At 60 m: e^(−3.6) ≈ 0.03 remains: the far wall is all but the fog colour.
    assert!(far_f < 0.06 * far_s, "far: {far_f} (clear {far_s})");
}
