//! Twin fidelity (`simgap twin score`): a "real" walk that is the twin itself scores
//! perfectly, a walk through another lens scores lower, and bad input is named.

use std::path::Path;
use std::process::Command;

fn simgap(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_simgap")).args(args).env("XDG_RUNTIME_DIR", std::env::temp_dir()).output().unwrap()
}

fn scene() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/office_corridor.toml").display().to_string()
}

fn fidelity(out: &Path, descriptor: &str) -> serde_json::Value {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("twin.json")).unwrap()).unwrap();
    v["descriptors"].as_array().unwrap().iter().find(|d| d[0] == descriptor).unwrap_or_else(|| panic!("no {descriptor} in {v}"))[1].clone()
}

#[test]
fn the_twin_as_its_own_real_walk_scores_perfectly_and_another_lens_does_not() {
    let tmp = tempfile::tempdir().unwrap();
    let (first, second, third) = (tmp.path().join("a"), tmp.path().join("b"), tmp.path().join("c"));
    // Any frames will do to render the twin's walk once: its renders then serve as the real walk.
    let seed_frames = tmp.path().join("seed");
    std::fs::create_dir_all(&seed_frames).unwrap();
    for i in 0..111 {
        image::RgbImage::new(160, 120).save(seed_frames.join(format!("{i:04}.png"))).unwrap();
    }
    let run = |real: &Path, out: &Path, extra: &[&str]| {
        let mut args = vec!["twin", "score", &scene(), "--real", real.to_str().unwrap(), "--out", out.to_str().unwrap(), "--hog-only"].into_iter().map(String::from).collect::<Vec<_>>();
        args.extend(extra.iter().map(|s| s.to_string()));
        let o = Command::new(env!("CARGO_BIN_EXE_simgap")).args(&args).env("XDG_RUNTIME_DIR", std::env::temp_dir()).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    run(&seed_frames, &first, &[]);
    let f = fidelity(&first, "hog");
    assert_eq!(f["frames"], 111);
    // Black frames against the corridor: no structure to match.
    assert!(f["own_render_first"].as_f64().unwrap() < 0.5, "{f}");
    // The twin's own renders as the real walk: every frame finds its own render.
    run(&first.join("renders"), &second, &[]);
    let f = fidelity(&second, "hog");
    assert_eq!((f["place_top1"].as_f64(), f["own_render_first"].as_f64(), f["median_error_m"].as_f64()), (Some(1.0), Some(1.0), Some(0.0)), "{f}");
    assert!((f["mean_own_similarity"].as_f64().unwrap() - 1.0).abs() < 1e-6, "{f}");
    // The same walk rendered through a narrower lens scores lower but still well above chance.
    run(&first.join("renders"), &third, &["--camera", "pinhole_wide"]);
    let f = fidelity(&third, "hog");
    let top1 = f["place_top1"].as_f64().unwrap();
    assert!(top1 < 1.0 && f["mean_own_similarity"].as_f64().unwrap() < 0.99, "{f}");
    for file in ["twin.md", "sheet.png", "renders/0000110.png"] {
        assert!(second.join(file).is_file(), "{file}");
    }
    let sheet = image::open(second.join("sheet.png")).unwrap();
    assert_eq!((sheet.width(), sheet.height()), (3 * 160, 12 * 120));
}

#[test]
fn bad_input_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let err = |real: &Path, extra: &[&str]| {
        let mut args = vec!["twin".to_string(), "score".into(), scene(), "--real".into(), real.display().to_string(), "--out".into(), out.display().to_string(), "--hog-only".into()];
        args.extend(extra.iter().map(|s| s.to_string()));
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = simgap(&a);
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = err(&empty, &[]);
    assert!(e.contains("empty") && e.contains("no image frames"), "{e}");
    let mixed = tmp.path().join("mixed");
    std::fs::create_dir_all(&mixed).unwrap();
    image::RgbImage::new(160, 120).save(mixed.join("0.png")).unwrap();
    image::RgbImage::new(80, 60).save(mixed.join("1.png")).unwrap();
    let e = err(&mixed, &[]);
    assert!(e.contains("1.png") && e.contains("80×60") && e.contains("one size"), "{e}");
    let e = err(&empty.join("missing"), &[]);
    assert!(e.contains("missing") && e.contains("cannot read"), "{e}");
    let good = tmp.path().join("good");
    std::fs::create_dir_all(&good).unwrap();
    for i in 0..2 {
        image::RgbImage::new(160, 120).save(good.join(format!("{i}.png"))).unwrap();
    }
    let e = err(&good, &["--poses", "places"]);
    assert!(e.contains("`places` is not a walk"), "{e}");
    let e = err(&good, &["--camera", "nope"]);
    assert!(e.contains("no camera named `nope`"), "{e}");
}

#[test]
fn a_camera_fit_recovers_a_known_perturbation() {
    // A synthetic ground truth: the twin's walk rendered through a camera moved 0.3 m to the
    // right and turned 5° left serves as the "real" walk; fitted from the twin's own camera
    // (HOG objective, every 6th frame), the offsets come back.
    let tmp = tempfile::tempdir().unwrap();
    let seed_frames = tmp.path().join("seed");
    std::fs::create_dir_all(&seed_frames).unwrap();
    for i in 0..111 {
        image::RgbImage::new(160, 120).save(seed_frames.join(format!("{i:04}.png"))).unwrap();
    }
    let lens = "\"focal_px\": 46.456036, \"cx\": 80.0, \"cy\": 60.0, \"fov_deg\": 185.0";
    let zero = format!("{{\"lateral_m\": 0.0, \"height_m\": 0.0, \"forward_m\": 0.0, \"yaw_deg\": 0.0, \"pitch_deg\": 0.0, \"roll_deg\": 0.0, {lens}}}");
    let moved = format!("{{\"lateral_m\": 0.3, \"height_m\": 0.0, \"forward_m\": 0.0, \"yaw_deg\": 5.0, \"pitch_deg\": 0.0, \"roll_deg\": 0.0, {lens}}}");
    let truth = tmp.path().join("truth.json");
    std::fs::write(&truth, format!("{{\"scene\": \"\", \"real\": \"\", \"frames\": [], \"camera\": {{\"start\": {zero}, \"camera\": {moved}, \"objective\": [0.0, 0.0], \"steps\": [], \"evaluations\": 0}}, \"appearance\": null}}")).unwrap();
    let real = tmp.path().join("real");
    let o = simgap(&["twin", "score", &scene(), "--real", seed_frames.to_str().unwrap(), "--out", real.to_str().unwrap(), "--hog-only", "--fit", truth.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = tmp.path().join("fit");
    let o = simgap(&["twin", "fit", &scene(), "--real", real.join("renders").to_str().unwrap(), "--out", out.to_str().unwrap(), "--hog", "--every", "6", "--rounds", "4", "--parts", "camera"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let fit: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("fit.json")).unwrap()).unwrap();
    assert!(fit["appearance"].is_null() && !out.join("fitted.toml").exists(), "{fit}");
    let c = &fit["camera"]["camera"];
    let got = |k: &str| c[k].as_f64().unwrap();
    assert!((got("lateral_m") - 0.3).abs() <= 0.1 && (got("yaw_deg") - 5.0).abs() <= 2.5, "{c}");
    assert!(got("height_m").abs() <= 0.1 && got("pitch_deg").abs() <= 3.0 && (got("cx") - 80.0).abs() <= 3.0, "{c}");
    let objective = fit["camera"]["objective"].as_array().unwrap();
    assert!(objective[1].as_f64().unwrap() > objective[0].as_f64().unwrap(), "{fit}");
}

#[test]
fn an_appearance_fit_recovers_known_colours_and_writes_a_scene_that_loads() {
    // A synthetic ground truth: a copy of the twin with an orange panel colour and darker
    // plaster, written by `scene::rewrite` (comments kept, texture paths rebased), renders
    // the "real" walk; the appearance fit from the twin recovers the two colours.
    let tmp = tempfile::tempdir().unwrap();
    let original = std::path::PathBuf::from(scene());
    let text = std::fs::read_to_string(&original).unwrap();
    let twin = simgap::scene::load(&original).unwrap();
    let by_name = |name: &str| twin.materials.iter().find(|m| m.name == name).unwrap().clone();
    let (mut panel, mut plaster) = (by_name("panel"), by_name("plaster"));
    panel.base_color = glam::Vec3::new(0.60, 0.25, 0.05);
    plaster.base_color *= 0.6;
    let perturbed = tmp.path().join("perturbed.toml");
    let new = simgap::scene::rewrite::with_materials(&text, &original, &perturbed, &[panel.clone(), plaster.clone()]).unwrap();
    assert!(new.contains("# A synthetic twin of the office corridor") && new.contains("branch_at = 24.0"), "the rest of the file is kept");
    std::fs::write(&perturbed, &new).unwrap();
    let loaded = simgap::scene::load(&perturbed).unwrap();
    let near = |a: glam::Vec3, b: glam::Vec3, tol: f32| (a - b).abs().max_element() <= tol * b.max_element();
    assert!(near(loaded.materials.iter().find(|m| m.name == "panel").unwrap().base_color, panel.base_color, 0.01));
    assert_eq!(loaded.textures.len(), twin.textures.len());
    let seed_frames = tmp.path().join("seed");
    std::fs::create_dir_all(&seed_frames).unwrap();
    for i in 0..111 {
        image::RgbImage::new(160, 120).save(seed_frames.join(format!("{i:04}.png"))).unwrap();
    }
    let real = tmp.path().join("real");
    let o = simgap(&["twin", "score", perturbed.to_str().unwrap(), "--real", seed_frames.to_str().unwrap(), "--out", real.to_str().unwrap(), "--hog-only"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = tmp.path().join("fit");
    let o = simgap(&["twin", "fit", &scene(), "--real", real.join("renders").to_str().unwrap(), "--out", out.to_str().unwrap(), "--hog", "--every", "4", "--parts", "appearance", "--updates", "6"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let fitted = simgap::scene::load(&out.join("fitted.toml")).unwrap();
    let got = |name: &str| fitted.materials.iter().find(|m| m.name == name).unwrap().base_color;
    assert!(near(got("panel"), panel.base_color, 0.03), "panel {:?} for {:?}", got("panel"), panel.base_color);
    assert!(near(got("plaster"), plaster.base_color, 0.03), "plaster {:?} for {:?}", got("plaster"), plaster.base_color);
    assert!(near(got("carpet"), by_name("carpet").base_color, 0.05), "an unchanged material stays");
    let fit: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("fit.json")).unwrap()).unwrap();
    let e = &fit["appearance"]["colour_error"];
    assert!(e[1].as_f64().unwrap() < 0.05 * e[0].as_f64().unwrap(), "{e}");
}
