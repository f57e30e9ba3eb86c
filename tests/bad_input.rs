//! Every kind of bad input returns a clear error naming the file, the line and the field,
//! and the command line exits non-zero without writing anything.

mod common;
use common::TempScene;
use std::process::Command;

const GOOD: &str = r#"[scene]
name = "bad"

[[materials]]
name = "grey"
base_color = [0.5, 0.5, 0.5]

[[cameras]]
name = "cam"
resolution = [64, 64]
hfov_deg = 60
position = [0, 1, 3]
"#;

/// Loads the scene and returns its error text, asserting it names the scene file.
fn load_error(t: &TempScene) -> String {
    let e = simgap::scene::load(&t.path).err().unwrap_or_else(|| panic!("accepted:\n{}", std::fs::read_to_string(&t.path).unwrap())).to_string();
    assert!(e.contains("scene.toml"), "no file name in: {e}");
    e
}

/// The error of `GOOD` + `extra`.
fn error_of(extra: &str) -> String {
    load_error(&TempScene::new(&format!("{GOOD}{extra}")))
}

/// Asserts `e` points at `line` (1-based, of GOOD + extra) and mentions every `words`.
fn assert_names(e: &str, line: usize, words: &[&str]) {
    assert!(e.contains(&format!("scene.toml:{line}:")), "expected line {line} in: {e}");
    for w in words {
        assert!(e.contains(w), "expected `{w}` in: {e}");
    }
}

fn line_of(extra: &str, needle: &str) -> usize {
    let text = format!("{GOOD}{extra}");
    text.lines().position(|l| l.contains(needle)).expect("needle") + 1
}

#[test]
fn typo_in_a_key() {
    let extra = "\n[[walls]]\npoints = [[0, 0], [4, 0]]\nheigth = 3\nmaterial = \"grey\"\n";
    let e = error_of(extra);
    assert_names(&e, line_of(extra, "heigth"), &["heigth", "unknown field"]);
}

#[test]
fn unknown_material_lists_the_known_ones() {
    let extra = "\n[[walls]]\npoints = [[0, 0], [4, 0]]\nheight = 3\nmaterial = \"gray\"\n";
    let e = error_of(extra);
    assert_names(&e, line_of(extra, "material = \"gray\""), &["`walls[0].material`", "gray", "grey"]);
}

#[test]
fn missing_texture_names_the_texture_path() {
    let extra = "\n[[materials]]\nname = \"carpet\"\ntexture = \"nowhere/carpet.png\"\n";
    let e = error_of(extra);
    assert_names(&e, line_of(extra, "texture ="), &["materials[1].texture", "nowhere/carpet.png", "does not exist"]);
}

#[test]
fn corrupt_texture_is_reported() {
    let t = TempScene::new(&format!("{GOOD}\n[[materials]]\nname = \"carpet\"\ntexture = \"carpet.png\"\n"));
    std::fs::write(t.file("carpet.png"), b"\x89PNG\r\n\x1a\nthis is not a png").unwrap();
    let e = load_error(&t);
    assert!(e.contains("carpet.png"), "{e}");
}

#[test]
fn corrupt_meshes_are_reported() {
    for (name, bytes) in [("broken.obj", &b"v 1 2\nf 1 2 9\n"[..]), ("broken.glb", &b"glTF\x02\x00\x00\x00garbage"[..]), ("broken.gltf", &b"{ not json"[..])] {
        let t = TempScene::new(&format!("{GOOD}\n[[meshes]]\npath = \"{name}\"\n"));
        std::fs::write(t.file(name), bytes).unwrap();
        let e = load_error(&t);
        assert!(e.contains(name), "{name}: {e}");
    }
}

#[test]
fn a_gltf_attribute_naming_a_missing_accessor_is_an_error_not_a_panic() {
    // Found by tests/fuzz.rs: gltf-json 1.4 panics validating a POSITION accessor index out
    // of range (here the file has no `accessors` at all).
    let gltf = br#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[0]}],"nodes":[{"mesh":0}],"meshes":[{"primitives":[{"attributes":{"POSITION":0}}]}]}"#;
    let t = TempScene::new(&format!("{GOOD}\n[[meshes]]\npath = \"square.gltf\"\n"));
    std::fs::write(t.file("square.gltf"), gltf).unwrap();
    let e = load_error(&t);
    assert!(e.contains("square.gltf") && e.contains("attributes.POSITION is accessor 0, but the file has 0"), "{e}");
}

#[test]
fn self_intersecting_polygon() {
    let extra = "\n[[slabs]]\npolygon = [[0, 0], [4, 4], [4, 0], [0, 4]]\nelevation = 0\nmaterial = \"grey\"\n";
    let e = error_of(extra);
    assert_names(&e, line_of(extra, "polygon ="), &["slabs[0].polygon", "intersect"]);
}

#[test]
fn degenerate_polygon() {
    let extra = "\n[[slabs]]\npolygon = [[0, 0], [2, 0], [4, 0]]\nelevation = 0\nmaterial = \"grey\"\n";
    let e = error_of(extra);
    assert_names(&e, line_of(extra, "polygon ="), &["slabs[0].polygon"]);
}

#[test]
fn non_finite_number() {
    let extra = "\n[[walls]]\npoints = [[0, 0], [4, 0]]\nheight = nan\nmaterial = \"grey\"\n";
    let e = error_of(extra);
    assert_names(&e, line_of(extra, "height = nan"), &["height", "finite"]);
    let extra = "\n[[walls]]\npoints = [[0, 0], [inf, 0]]\nheight = 3\nmaterial = \"grey\"\n";
    let e = error_of(extra);
    assert_names(&e, line_of(extra, "inf"), &["finite"]);
}

#[test]
fn resolution_too_large_to_allocate() {
    let text = GOOD.replace("resolution = [64, 64]", "resolution = [100000, 100000]");
    let e = load_error(&TempScene::new(&text));
    assert_names(&e, line_of("", "resolution"), &["cameras.cam.resolution", "8192"]);
}

#[test]
fn too_many_elements_or_lights() {
    // 4000 ceiling lights: more lamps than the renderer supports.
    let materials = ["plaster", "carpet", "ceiling", "door", "glass", "locker", "panel", "light_panel", "sign", "extinguisher", "shutter"].map(|m| format!("\n[[materials]]\nname = \"{m}\"\n")).concat();
    let extra = format!("{materials}\n[[corridor]]\nshape = \"straight\"\nlength = 2000\nlight_spacing = 0.5\n");
    let e = error_of(&extra);
    assert!(e.contains("lights") && e.contains("64"), "{e}");
}

#[test]
fn command_line_fails_cleanly_and_writes_nothing() {
    let t = TempScene::new(&format!("{GOOD}\n[[walls]]\npoints = [[0, 0], [4, 0]]\nheigth = 3\nmaterial = \"grey\"\n"));
    let out = t.file("out/preview.png");
    let run = Command::new(env!("CARGO_BIN_EXE_simgap")).args(["preview"]).arg(&t.path).arg("--out").arg(&out).env("XDG_RUNTIME_DIR", t.dir.path()).output().unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("scene.toml:") && stderr.contains("heigth"), "stderr: {stderr}");
    assert!(!t.file("out").exists(), "output folder was created");
    // A bad flag is refused by the parser, also non-zero.
    let run = Command::new(env!("CARGO_BIN_EXE_simgap")).args(["preview", "--pose", "1,2"]).arg(&t.path).arg("--out").arg(&out).output().unwrap();
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("pose"));
}

#[test]
fn truncated_or_hostile_files_do_not_panic() {
    // Every prefix of a valid scene either loads or returns an error; none panics.
    let text = std::fs::read_to_string(common::scenes_dir().join("office_corridor.toml")).unwrap();
    let t = TempScene::new("");
    for cut in (0..text.len()).step_by(37) {
        if text.is_char_boundary(cut) {
            let _ = simgap::scene::load_str(&text[..cut], &t.path);
        }
    }
}

#[test]
fn sensor_fit_refuses_empty_folders_and_corrupt_images_and_writes_nothing() {
    let t = TempScene::new("");
    let (frames, out, report) = (t.file("frames"), t.file("profile.toml"), t.file("report"));
    std::fs::create_dir_all(frames.join("walk")).unwrap();
    let fit = || Command::new(env!("CARGO_BIN_EXE_simgap")).args(["sensor", "fit"]).arg(&frames).arg("--out").arg(&out).arg("--report").arg(&report).output().unwrap();
    let run = fit();
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("no images found"), "stderr: {}", String::from_utf8_lossy(&run.stderr));
    for i in 0..4u32 {
        let img = image::RgbImage::from_fn(48, 32, |x, y| image::Rgb([(x * 5 + i * 20) as u8, (y * 7) as u8, if (x / 8 + y / 8) % 2 == 0 { 40 } else { 200 }]));
        img.save(frames.join("walk").join(format!("{i:03}.jpg"))).unwrap();
    }
    std::fs::write(frames.join("walk").join("broken.jpg"), b"\xFF\xD8 not really a jpeg").unwrap();
    let run = fit();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("broken.jpg") && stderr.contains("cannot decode image"), "stderr: {stderr}");
    assert!(!out.exists() && !report.exists(), "output written on failure");
    // Without the corrupt file the fit succeeds and the profile reads back as one.
    std::fs::remove_file(frames.join("walk").join("broken.jpg")).unwrap();
    let run = fit();
    assert!(run.status.success(), "stderr: {}", String::from_utf8_lossy(&run.stderr));
    let config = simgap::dataset::config::load(&out).unwrap();
    let sensor = config.profiles[0].sensor.as_ref().expect("a sensor table");
    assert_eq!((sensor.jpeg, sensor.jpeg_quality), (1.0, simgap::dataset::config::Span(75.0, 75.0)), "the image crate's default quality");
    assert!(report.join("report.md").is_file() && report.join("report.json").is_file() && report.join("spectrum.svg").is_file());
    // The frames themselves as the renders: the report compares before and after the fit.
    let run = Command::new(env!("CARGO_BIN_EXE_simgap")).args(["sensor", "fit"]).arg(&frames).arg("--out").arg(&out).arg("--report").arg(&report).arg("--renders").arg(&frames).output().unwrap();
    assert!(run.status.success(), "stderr: {}", String::from_utf8_lossy(&run.stderr));
    assert!(std::fs::read_to_string(report.join("report.md")).unwrap().contains("| renders + fit |"));
    let leftovers: Vec<_> = std::fs::read_dir(t.dir.path()).unwrap().filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().ends_with(".tmp")).collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}
