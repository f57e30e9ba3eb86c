//! MSAA: smooths colour edges while depth, normals and ids stay single-sampled and exact.

mod common;
use common::*;
use simgap::render::{Outputs, View};

/// A bright emissive box turned 20° about the view axis, on black: without MSAA every
/// pixel is either the box or the background; with it, edge pixels are in between.
const EDGE_SCENE: &str = r#"
[scene]
name = "edge"
background = [0, 0, 0]

[[materials]]
name = "glow"
base_color = [0, 0, 0]
emissive_color = [1, 1, 1]
emissive_nits = 400

[[cameras]]
name = "front"
resolution = [96, 96]
hfov_deg = 40
position = [0, 0, 4]
look_at = [0, 0, 0]
exposure_ev100 = 8

[[fixtures]]
shape = "box"
size = [1.2, 1.2, 0.2]
position = [0, -0.6, 0]
ypr_deg = [0, 0, 20]
material = "glow"
"#;

fn luma(c: [u8; 3]) -> f32 {
    0.2126 * c[0] as f32 + 0.7152 * c[1] as f32 + 0.0722 * c[2] as f32
}

/// Renders the scene's `front` camera without and then with 4x MSAA, on one renderer.
fn single_and_multi(toml: &str) -> (simgap::render::Renderer, View, simgap::render::Frame, simgap::render::Frame) {
    let scene = TempScene::new(toml).load();
    let mut r = renderer(&scene);
    let view = View::of(scene.camera("front").unwrap());
    let single = r.render(&view, Outputs::ALL).unwrap();
    r.set_msaa(4).unwrap();
    let multi = r.render(&view, Outputs::ALL).unwrap();
    (r, view, single, multi)
}

/// Pixels whose luma lies clearly between the black background and the box (`inside`).
fn between(f: &simgap::render::Frame, inside: f32) -> usize {
    (0..f.height).flat_map(|y| (0..f.width).map(move |x| (x, y))).filter(|&(x, y)| (20.0..inside - 20.0).contains(&luma(f.rgb_at(x, y)))).count()
}

#[test]
fn msaa_blends_colour_edges_and_leaves_labels_exact() {
    let (mut r, view, single, multi) = single_and_multi(EDGE_SCENE);

    let inside = luma(single.rgb_at(48, 40));
    assert!(inside > 200.0, "box interior should be bright, got {inside}");
    let (aliased, smoothed) = (between(&single, inside), between(&multi, inside));
    // The box outline is ~4 × 35 pixels long; most edge pixels are partly covered.
    assert!(aliased < 10, "single-sampled edges are hard: {aliased} intermediate pixels");
    assert!(smoothed > 60, "4x MSAA should blend edge pixels: only {smoothed} intermediate pixels");

    assert_eq!(single.semantic, multi.semantic, "semantic ids must not change with MSAA");
    assert_eq!(single.instance, multi.instance, "instance ids must not change with MSAA");
    assert_eq!(single.normals, multi.normals, "normals must not change with MSAA");
    let bits = |f: &simgap::render::Frame| f.depth.as_ref().unwrap().iter().map(|d| d.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&single), bits(&multi), "depth must not change with MSAA");

    r.set_msaa(1).unwrap();
    assert_eq!(r.render(&view, Outputs::ALL).unwrap().rgb, single.rgb, "switching MSAA off restores the single-sampled image");
    assert!(r.set_msaa(3).is_err(), "only 1 or 4 samples are accepted");
}

#[test]
fn msaa_works_through_the_fisheye_remap() {
    let (_, _, single, multi) = single_and_multi(&EDGE_SCENE.replace("hfov_deg = 40", "model = \"fisheye\"\nfov_deg = 120"));
    assert_eq!(single.instance, multi.instance);
    let (aliased, smoothed) = (between(&single, 200.0), between(&multi, 200.0));
    // Measured on lavapipe: 28 intermediate pixels (the remap's bilinear filter) vs 51.
    assert!(smoothed > aliased + 12, "MSAA should blend the cube faces' edges: {aliased} vs {smoothed} intermediate pixels");
}

#[test]
fn device_errors_come_back_as_errors_not_panics() {
    let gpu = simgap::render::device::open(None).unwrap();
    assert!(gpu.take_error().is_ok());
    // A buffer that is both mappable for reading and a vertex buffer is invalid in WebGPU.
    let _ = gpu.device.create_buffer(&wgpu::BufferDescriptor { label: Some("bad"), size: 16, usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::MAP_WRITE, mapped_at_creation: false });
    let err = gpu.take_error().expect_err("the invalid buffer must be reported");
    assert!(err.to_string().contains("GPU device reported an error"), "{err}");
    assert!(gpu.take_error().is_ok(), "an error is reported once");
}
