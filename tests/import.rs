//! glTF and OBJ import: a textured cube written by the test renders with its texture the
//! right way up. The texture has four coloured quadrants, so a flipped or mirrored UV
//! convention puts the wrong colour at the sampled points.

mod common;
use common::*;
use glam::Vec3;

/// Quadrant colours (top-left, top-right, bottom-left, bottom-right) as the image shows them.
const QUADRANTS: [[u8; 3]; 4] = [[220, 30, 30], [30, 200, 30], [30, 30, 220], [235, 235, 235]];

fn write_texture(path: &std::path::Path) {
    let img = image::RgbImage::from_fn(64, 64, |x, y| image::Rgb(QUADRANTS[(usize::from(y >= 32) * 2) + usize::from(x >= 32)]));
    img.save(path).unwrap();
}

/// The unit cube's +Z face (the one the camera sees) as 4 corners with image-convention
/// UVs (v down): top-left, top-right, bottom-right, bottom-left.
const FACE: [([f32; 3], [f32; 2]); 4] = [([-0.5, 0.5, 0.5], [0.0, 0.0]), ([0.5, 0.5, 0.5], [1.0, 0.0]), ([0.5, -0.5, 0.5], [1.0, 1.0]), ([-0.5, -0.5, 0.5], [0.0, 1.0])];

/// All six faces, each a rotation of the +Z face.
fn faces() -> Vec<[([f32; 3], [f32; 2]); 4]> {
    let rotations = [glam::Quat::IDENTITY, glam::Quat::from_rotation_y(std::f32::consts::PI), glam::Quat::from_rotation_y(std::f32::consts::FRAC_PI_2), glam::Quat::from_rotation_y(-std::f32::consts::FRAC_PI_2), glam::Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2), glam::Quat::from_rotation_x(std::f32::consts::FRAC_PI_2)];
    rotations.iter().map(|q| FACE.map(|(p, uv)| ((*q * Vec3::from(p)).to_array(), uv))).collect()
}

fn write_obj(dir: &std::path::Path) {
    let mut obj = String::from("mtllib cube.mtl\nusemtl checker\n");
    for f in faces() {
        for (p, _) in f {
            obj += &format!("v {} {} {}\n", p[0], p[1], p[2]);
        }
        for (_, uv) in f {
            // OBJ texture coordinates have v up.
            obj += &format!("vt {} {}\n", uv[0], 1.0 - uv[1]);
        }
    }
    for i in 0..6 {
        let b = i * 4 + 1;
        obj += &format!("f {}/{} {}/{} {}/{} {}/{}\n", b + 3, b + 3, b + 2, b + 2, b + 1, b + 1, b, b);
    }
    std::fs::write(dir.join("cube.obj"), obj).unwrap();
    std::fs::write(dir.join("cube.mtl"), "newmtl checker\nKd 1 1 1\nmap_Kd checker.png\n").unwrap();
}

fn write_gltf(dir: &std::path::Path) {
    let (mut pos, mut uvs, mut idx) = (Vec::<f32>::new(), Vec::<f32>::new(), Vec::<u16>::new());
    for (i, f) in faces().iter().enumerate() {
        for (p, uv) in f {
            pos.extend(p);
            uvs.extend(uv);
        }
        let b = (i * 4) as u16;
        // Counter-clockwise seen from outside.
        idx.extend([b + 3, b + 2, b + 1, b + 3, b + 1, b]);
    }
    let mut bin: Vec<u8> = bytemuck::cast_slice(&pos).to_vec();
    bin.extend_from_slice(bytemuck::cast_slice(&uvs));
    bin.extend_from_slice(bytemuck::cast_slice(&idx));
    std::fs::write(dir.join("cube.bin"), &bin).unwrap();
    let (pl, ul, il) = (pos.len() * 4, uvs.len() * 4, idx.len() * 2);
    // A node transform moves the mesh: the importer must apply it.
    let json = format!(
        r#"{{
  "asset": {{"version": "2.0"}},
  "scene": 0,
  "scenes": [{{"nodes": [0]}}],
  "nodes": [{{"mesh": 0, "translation": [0, 0.5, 0]}}],
  "meshes": [{{"primitives": [{{"attributes": {{"POSITION": 0, "TEXCOORD_0": 1}}, "indices": 2, "material": 0}}]}}],
  "materials": [{{"pbrMetallicRoughness": {{"baseColorTexture": {{"index": 0}}, "metallicFactor": 0, "roughnessFactor": 1}}}}],
  "textures": [{{"source": 0}}],
  "images": [{{"uri": "checker.png"}}],
  "buffers": [{{"uri": "cube.bin", "byteLength": {}}}],
  "bufferViews": [
    {{"buffer": 0, "byteOffset": 0, "byteLength": {pl}}},
    {{"buffer": 0, "byteOffset": {pl}, "byteLength": {ul}}},
    {{"buffer": 0, "byteOffset": {}, "byteLength": {il}}}
  ],
  "accessors": [
    {{"bufferView": 0, "componentType": 5126, "count": 24, "type": "VEC3", "min": [-0.5, -0.5, -0.5], "max": [0.5, 0.5, 0.5]}},
    {{"bufferView": 1, "componentType": 5126, "count": 24, "type": "VEC2"}},
    {{"bufferView": 2, "componentType": 5123, "count": 36, "type": "SCALAR"}}
  ]
}}"#,
        bin.len(),
        pl + ul
    );
    std::fs::write(dir.join("cube.gltf"), json).unwrap();
}

fn scene_for(mesh: &str, position_y: f32) -> String {
    format!(
        r#"
[scene]
name = "import"

[[lights]]
kind = "ambient"
illuminance = 4000

[[cameras]]
name = "front"
resolution = [96, 96]
hfov_deg = 40
position = [0, 0.5, 3]
exposure_ev100 = 10

[[meshes]]
path = "{mesh}"
position = [0, {position_y}, 0]
class = "object"
"#
    )
}

fn check(mesh: &str, position_y: f32) {
    let t = TempScene::new(&scene_for(mesh, position_y));
    write_texture(&t.file("checker.png"));
    write_obj(t.dir.path());
    write_gltf(t.dir.path());
    let scene = t.load();
    assert_eq!(scene.textures.len(), 1, "{mesh}: the base-colour texture was not imported");
    let mut r = renderer(&scene);
    let frame = render_camera(&mut r, &scene, "front");
    if let Ok(dir) = std::env::var("SIMGAP_TEST_DUMP") {
        frame.write_all(&std::path::Path::new(&dir).join(mesh)).unwrap();
    }
    let cam = scene.camera("front").unwrap();
    // Face centre is at (0, 0.5, 0.5) in the world for both placements.
    let at = |x: f32, y: f32| pixel_of(&cam.intrinsics, &cam.pose, Vec3::new(x, 0.5 + y, 0.5)).unwrap();
    let points = [at(-0.25, 0.25), at(0.25, 0.25), at(-0.25, -0.25), at(0.25, -0.25)];
    for (q, px) in points.iter().enumerate() {
        let c = frame.rgb_at(px.0, px.1).map(i32::from);
        let want = QUADRANTS[q].map(i32::from);
        // Dominant channel (or brightness, for white) must match the quadrant's.
        let ok = match q {
            0 => c[0] > c[1] + 60 && c[0] > c[2] + 60,
            1 => c[1] > c[0] + 60 && c[1] > c[2] + 60,
            2 => c[2] > c[0] + 60 && c[2] > c[1] + 60,
            _ => c.iter().all(|v| *v > 150) && (c[0] - c[2]).abs() < 30,
        };
        assert!(ok, "{mesh}: quadrant {q} at {px:?} is {c:?}, texture has {want:?}");
        assert_eq!(frame.semantic.as_ref().unwrap()[idx(&frame, *px)], simgap::scene::SemanticClass::Object.id());
    }
}

#[test]
fn obj_cube_renders_with_its_texture() {
    check("cube.obj", 0.5);
}

#[test]
fn gltf_cube_renders_with_its_texture_and_node_transform() {
    // The glTF node already lifts the cube by 0.5 m.
    check("cube.gltf", 0.0);
}

/// glTF `COLOR_0` multiplies the base colour: a white-material quad whose top vertices are
/// red and bottom vertices blue renders red at the top, blue at the bottom (a mesh without
/// vertex colours would be grey-white everywhere).
#[test]
fn gltf_vertex_colours_tint_the_base_colour() {
    let pos: [f32; 12] = [-0.5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.5, 1.0, 0.0, -0.5, 1.0, 0.0];
    let col: [f32; 16] = [0.05, 0.05, 1.0, 1.0, 0.05, 0.05, 1.0, 1.0, 1.0, 0.05, 0.05, 1.0, 1.0, 0.05, 0.05, 1.0];
    let idx: [u16; 6] = [0, 1, 2, 0, 2, 3];
    let t = TempScene::new(&scene_for("quad.gltf", 0.0));
    let mut bin: Vec<u8> = bytemuck::cast_slice(&pos).to_vec();
    bin.extend_from_slice(bytemuck::cast_slice(&col));
    bin.extend_from_slice(bytemuck::cast_slice(&idx));
    std::fs::write(t.file("quad.bin"), &bin).unwrap();
    let json = format!(
        r#"{{"asset": {{"version": "2.0"}}, "scene": 0, "scenes": [{{"nodes": [0]}}], "nodes": [{{"mesh": 0}}],
  "meshes": [{{"primitives": [{{"attributes": {{"POSITION": 0, "COLOR_0": 1}}, "indices": 2, "material": 0}}]}}],
  "materials": [{{"pbrMetallicRoughness": {{"baseColorFactor": [1, 1, 1, 1], "metallicFactor": 0, "roughnessFactor": 1}}}}],
  "buffers": [{{"uri": "quad.bin", "byteLength": {}}}],
  "bufferViews": [{{"buffer": 0, "byteOffset": 0, "byteLength": 48}}, {{"buffer": 0, "byteOffset": 48, "byteLength": 64}}, {{"buffer": 0, "byteOffset": 112, "byteLength": 12}}],
  "accessors": [
    {{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3", "min": [-0.5, 0, 0], "max": [0.5, 1, 0]}},
    {{"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC4"}},
    {{"bufferView": 2, "componentType": 5123, "count": 6, "type": "SCALAR"}}
  ]}}"#,
        bin.len()
    );
    std::fs::write(t.file("quad.gltf"), json).unwrap();
    let scene = t.load();
    assert_eq!(scene.elements[0].surfaces[0].1.colors.len(), 4, "COLOR_0 imported");
    let frame = render_camera(&mut renderer(&scene), &scene, "front");
    let cam = scene.camera("front").unwrap();
    let at = |y: f32| {
        let p = pixel_of(&cam.intrinsics, &cam.pose, Vec3::new(0.0, y, 0.0)).unwrap();
        frame.rgb_at(p.0, p.1).map(i32::from)
    };
    let (top, bottom) = (at(0.9), at(0.1));
    assert!(top[0] > top[2] + 60 && top[0] > top[1] + 60, "top {top:?}");
    assert!(bottom[2] > bottom[0] + 60 && bottom[2] > bottom[1] + 60, "bottom {bottom:?}");
}
