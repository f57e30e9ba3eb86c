//! Projection consistency: for known 3D points, the pixel each camera model predicts holds
//! the expected instance id, and its depth equals the camera-space z of the surface seen
//! through that pixel's centre.
//!
//! Tolerances: pinhole 2 mm (depth is interpolated at the pixel centre, exact up to f32);
//! fisheye 1 % of the distance along the ray (the remap takes the nearest texel of the
//! cube face, whose ray differs from the fisheye pixel's by up to half a cube texel).

mod common;
use common::*;
use glam::{Quat, Vec3};
use simgap::scene::{Intrinsics, Scene};

/// Boxes of 0.8 m placed at (azimuth°, elevation°, distance m) around a camera at the
/// origin that looks down −Z, each yawed/pitched so that its +Z face looks back at it.
const TARGETS: [(f32, f32, f32); 6] = [(0.0, 0.0, 6.0), (25.0, 10.0, 5.0), (-30.0, -15.0, 7.0), (50.0, 0.0, 4.0), (-75.0, 5.0, 4.5), (80.0, -20.0, 3.5)];

fn direction(az: f32, el: f32) -> Vec3 {
    let (az, el) = (az.to_radians(), el.to_radians());
    Vec3::new(az.sin() * el.cos(), el.sin(), -az.cos() * el.cos())
}

fn scene_text() -> String {
    let mut s = String::from(
        r#"
[scene]
name = "projection"

[[materials]]
name = "grey"
base_color = [0.5, 0.5, 0.5]

[[lights]]
kind = "ambient"
sky = [1.0, 1.0, 1.0]
ground = [1.0, 1.0, 1.0]
illuminance = 2000

[[cameras]]
name = "pinhole"
model = "pinhole"
resolution = [160, 120]
focal_px = [90, 95]
principal_px = [83.5, 57.25]
position = [0, 0, 0]

[[cameras]]
name = "fisheye"
model = "fisheye"
resolution = [200, 200]
fov_deg = 190
circle_px = 196
position = [0, 0, 0]
"#,
    );
    for (az, el, d) in TARGETS {
        // The box's +Z face must face the camera: rotate +Z onto −direction.
        let c = direction(az, el) * d;
        let q = Quat::from_rotation_arc(Vec3::Z, -direction(az, el));
        let (yaw, pitch, roll) = q.to_euler(glam::EulerRot::YXZ);
        // Boxes stand on their base: lower the centre by half the height along the box's up.
        let base = c - q * Vec3::new(0.0, 0.4, 0.0) - q * Vec3::new(0.0, 0.0, 0.4);
        s += &format!(
            "\n[[fixtures]]\nshape = \"box\"\nsize = [0.8, 0.8, 0.8]\nposition = [{}, {}, {}]\nypr_deg = [{}, {}, {}]\nclass = \"object\"\nmaterial = \"grey\"\n",
            base.x,
            base.y,
            base.z,
            yaw.to_degrees(),
            pitch.to_degrees(),
            roll.to_degrees()
        );
    }
    s
}

/// Face centre and face normal of target `i`.
fn face(i: usize) -> (Vec3, Vec3) {
    let (az, el, d) = TARGETS[i];
    (direction(az, el) * d, -direction(az, el))
}

/// Checks every target the camera sees; `tolerance` maps the distance along the pixel's
/// ray to the allowed depth error. Returns how many targets were in view.
fn check(scene: &Scene, camera: &str, tolerance: impl Fn(f32) -> f32) -> usize {
    let mut renderer = renderer(scene);
    let frame = render_camera(&mut renderer, scene, camera);
    let cam = scene.camera(camera).unwrap();
    let k: Intrinsics = cam.intrinsics;
    let (depth, instance, semantic) = (frame.depth.as_ref().unwrap(), frame.instance.as_ref().unwrap(), frame.semantic.as_ref().unwrap());
    let mut seen = 0;
    for (i, element) in scene.elements.iter().enumerate() {
        let (centre, normal) = face(i);
        let Some(px) = pixel_of(&k, &cam.pose, centre) else { continue };
        seen += 1;
        let j = idx(&frame, px);
        assert_eq!(instance[j], element.instance, "{camera}: target {i} at pixel {px:?}");
        assert_eq!(semantic[j], simgap::scene::SemanticClass::Object.id(), "{camera}: target {i} class");
        // Ray through the pixel centre, intersected with the face plane (camera at origin,
        // identity rotation, so camera space is world space).
        let ray = k.unproject(glam::Vec2::new(px.0 as f32 + 0.5, px.1 as f32 + 0.5)).expect("pixel inside the lens");
        let t = normal.dot(centre) / normal.dot(ray);
        let expected_z = -(ray * t).z;
        let got = depth[j];
        assert!((got - expected_z).abs() <= tolerance((ray * t).length()), "{camera}: target {i} depth {got} vs expected {expected_z}");
    }
    // Background pixels: the top-left corner sees nothing.
    assert_eq!(instance[0], 0);
    assert!(depth[0].is_infinite());
    seen
}

#[test]
fn pinhole_pixels_hold_the_projected_instance_and_depth() {
    let t = TempScene::new(&scene_text());
    let scene = t.load();
    assert_eq!(scene.elements.len(), TARGETS.len());
    let seen = check(&scene, "pinhole", |_| 0.002);
    assert!(seen >= 3, "only {seen} targets inside the pinhole view");
}

#[test]
fn fisheye_pixels_hold_the_projected_instance_and_depth() {
    let t = TempScene::new(&scene_text());
    let scene = t.load();
    // Every target, up to 80° off axis, is inside a 190° fisheye.
    let seen = check(&scene, "fisheye", |distance| 0.01 * distance);
    assert_eq!(seen, TARGETS.len());
    // Outside the image circle the fisheye writes no scene: black, no id, infinite depth.
    let mut renderer = renderer(&scene);
    let frame = render_camera(&mut renderer, &scene, "fisheye");
    let corner = idx(&frame, (2, 197));
    assert_eq!(frame.rgb_at(2, 197), [0, 0, 0]);
    assert_eq!(frame.instance.as_ref().unwrap()[corner], 0);
    assert!(frame.depth.as_ref().unwrap()[corner].is_infinite());
}

#[test]
fn pinhole_depth_is_camera_space_z_not_ray_length() {
    // A wall perpendicular to the optical axis at z = -5: every pixel that sees it holds 5,
    // including off-axis pixels whose ray is longer.
    let t = TempScene::new(
        r#"
[scene]
name = "wall"

[[materials]]
name = "grey"
base_color = [0.5, 0.5, 0.5]

[[cameras]]
name = "cam"
resolution = [64, 48]
hfov_deg = 90
position = [0, 1.5, 0]

[[walls]]
points = [[-20, -5], [20, -5]]
height = 10
thickness = 0.2
base = -5
material = "grey"
"#,
    );
    let scene = t.load();
    let mut r = renderer(&scene);
    let frame = render_camera(&mut r, &scene, "cam");
    let depth = frame.depth.unwrap();
    let semantic = frame.semantic.unwrap();
    let wall = simgap::scene::SemanticClass::Wall.id();
    let mut n = 0;
    for (d, s) in depth.iter().zip(&semantic) {
        if *s == wall {
            // The wall's near face is at z = -5 + 0.1 (half the thickness).
            assert!((d - 4.9).abs() < 0.002, "depth {d}");
            n += 1;
        }
    }
    assert!(n > 64 * 40, "only {n} wall pixels");
}
