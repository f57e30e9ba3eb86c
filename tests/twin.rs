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

/// `n` black 160×120 frames in `dir/seed`: any frames will do to render a twin's walk
/// once (`simgap twin score` writes its renders), which then serve as a "real" walk.
fn black_frames(dir: &Path, n: usize) -> std::path::PathBuf {
    let seed = dir.join("seed");
    std::fs::create_dir_all(&seed).unwrap();
    for i in 0..n {
        image::RgbImage::new(160, 120).save(seed.join(format!("{i:04}.png"))).unwrap();
    }
    seed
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
    let seed_frames = black_frames(tmp.path(), 111);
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

/// The corridor twin with its `fisheye` camera mounted at `mount` on the rig and its
/// image circle centred at `centre`, written by `scene::rewrite` beside `dir`'s files.
fn moved_camera(dir: &Path, mount: simgap::scene::Pose, centre: (f32, f32)) -> std::path::PathBuf {
    let original = std::path::PathBuf::from(scene());
    let twin = simgap::scene::load(&original).unwrap();
    let mut camera = twin.camera("fisheye").unwrap().clone();
    camera.mount = mount;
    if let simgap::scene::Lens::Fisheye { cx, cy, .. } = &mut camera.intrinsics.lens {
        (*cx, *cy) = centre;
    }
    let path = dir.join("moved.toml");
    let text = simgap::scene::rewrite::rewrite(&std::fs::read_to_string(&original).unwrap(), &original, &path, &simgap::scene::rewrite::camera_edits(&camera), "a test's twin").unwrap();
    assert!(text.starts_with("# a test's twin\n") && text.contains("# A synthetic twin of the office corridor"), "the header first, the rest kept");
    std::fs::write(&path, text).unwrap();
    path
}

/// A synthetic ground truth fitted back: the walk of the scene `moved` (a perturbed copy
/// of the twin) rendered once as the "real" walk (`dir/real/renders`), and the twin fitted
/// to it with HOG and `args` into `dir/fit`. Returns the walk's folder, the fit's folder and
/// its `fit.json`.
fn fitted_back(dir: &Path, moved: &Path, args: &[&str]) -> (std::path::PathBuf, std::path::PathBuf, serde_json::Value) {
    let seed_frames = black_frames(dir, 111);
    let o = simgap(&["twin", "score", moved.to_str().unwrap(), "--real", seed_frames.to_str().unwrap(), "--out", dir.join("real").to_str().unwrap(), "--hog-only"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (real, out) = (dir.join("real").join("renders"), dir.join("fit"));
    let mut all = vec!["twin", "fit", &scene(), "--real", real.to_str().unwrap(), "--out", out.to_str().unwrap(), "--hog"].into_iter().map(str::to_string).collect::<Vec<_>>();
    all.extend(args.iter().map(|a| a.to_string()));
    let o = simgap(&all.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let fit = serde_json::from_str(&std::fs::read_to_string(out.join("fit.json")).unwrap()).unwrap();
    (real, out, fit)
}

/// The mean similarity of the frames of `real` to their own-pose renders of `scene_file`
/// (HOG), scored into `out`.
fn own_similarity(scene_file: &str, real: &Path, out: &Path) -> f64 {
    let o = simgap(&["twin", "score", scene_file, "--real", real.to_str().unwrap(), "--out", out.to_str().unwrap(), "--hog-only"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    fidelity(out, "hog")["mean_own_similarity"].as_f64().unwrap()
}

#[test]
fn a_mounted_camera_renders_from_the_rig_pose_followed_by_its_mount() {
    // The same pose set rendered through the twin's camera and through a copy mounted 0.2 m
    // right, 0.1 m up and 0.3 m ahead, turned (4°, −2°, 1°): every frame's camera pose is
    // the rig's pose followed by the mount, and the rewritten camera loads as written.
    let tmp = tempfile::tempdir().unwrap();
    let mount = simgap::scene::Pose::from_ypr_deg(glam::Vec3::new(0.2, 0.1, -0.3), 4.0, -2.0, 1.0);
    let moved = moved_camera(tmp.path(), mount, (74.0, 57.0));
    let loaded = simgap::scene::load(&moved).unwrap();
    let cam = loaded.camera("fisheye").unwrap();
    assert!((cam.mount.position - mount.position).length() < 1e-3 && cam.mount.rotation.dot(mount.rotation).abs() > 1.0 - 1e-6, "{:?}", cam.mount);
    let twin = simgap::scene::load(Path::new(&scene())).unwrap();
    match (cam.intrinsics.lens, twin.camera("fisheye").unwrap().intrinsics.lens) {
        (simgap::scene::Lens::Fisheye { f, cx, cy, fov_deg }, simgap::scene::Lens::Fisheye { f: f0, fov_deg: fov0, .. }) => {
            assert!((f - f0).abs() < 1e-2 && (fov_deg - fov0).abs() < 1e-3 && (cx, cy) == (74.0, 57.0), "{f} {cx} {cy} {fov_deg}");
        }
        other => panic!("{other:?}"),
    }
    let render = |scene: &str, out: &Path| {
        let o = simgap(&["render", scene, "--poses", "places", "--per-class", "1", "--size", "40x30", "--profile", "none", "--seed", "3", "--out", out.to_str().unwrap()]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::read_to_string(out.join("manifest.jsonl")).unwrap().lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()).collect::<Vec<_>>()
    };
    let (a, b) = (render(&scene(), &tmp.path().join("a")), render(moved.to_str().unwrap(), &tmp.path().join("b")));
    assert_eq!(a.len(), 12);
    let pose = |r: &serde_json::Value| {
        let v = |k: &str| r["pose"][k].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect::<Vec<_>>();
        simgap::scene::Pose { position: glam::Vec3::from_slice(&v("position")), rotation: glam::Quat::from_slice(&v("quaternion_xyzw")) }
    };
    for (ra, rb) in a.iter().zip(&b) {
        let (rig, got) = (pose(ra), pose(rb));
        let want = rig.then(&mount);
        assert!((got.position - want.position).length() < 1e-4 && got.rotation.dot(want.rotation).abs() > 1.0 - 1e-6, "{got:?} for {want:?}");
    }
}

#[test]
fn a_camera_fit_recovers_a_known_perturbation_and_writes_it_into_the_scene() {
    // A synthetic ground truth: the twin's walk rendered through its camera mounted 0.3 m to
    // the right and turned 5° left serves as the "real" walk; fitted from the twin's own
    // camera (HOG objective, every 6th frame), the offsets come back, and the fitted scene
    // (the mount and lens written into its camera) matches the walk better than the twin.
    let tmp = tempfile::tempdir().unwrap();
    let moved = moved_camera(tmp.path(), simgap::scene::Pose::from_ypr_deg(glam::Vec3::new(0.3, 0.0, 0.0), 5.0, 0.0, 0.0), (80.0, 60.0));
    let (real, out, fit) = fitted_back(tmp.path(), &moved, &["--every", "6", "--rounds", "4", "--parts", "camera"]);
    assert!(fit["appearance"].is_null(), "{fit}");
    let c = &fit["camera"]["camera"];
    let got = |k: &str| c[k].as_f64().unwrap() as f32;
    assert!((got("lateral_m") - 0.3).abs() <= 0.1 && (got("yaw_deg") - 5.0).abs() <= 2.5, "{c}");
    assert!(got("height_m").abs() <= 0.1 && got("pitch_deg").abs() <= 3.0 && (got("cx") - 80.0).abs() <= 3.0, "{c}");
    let objective = fit["camera"]["objective"].as_array().unwrap();
    assert!(objective[1].as_f64().unwrap() > objective[0].as_f64().unwrap(), "{fit}");
    // The fitted scene carries the fit: its camera's mount is the fitted offsets.
    let fitted = simgap::scene::load(&out.join("fitted.toml")).unwrap();
    let mount = fitted.camera("fisheye").unwrap().mount;
    let want = simgap::scene::Pose::from_ypr_deg(glam::Vec3::new(got("lateral_m"), got("height_m"), -got("forward_m")), got("yaw_deg"), got("pitch_deg"), got("roll_deg"));
    assert!((mount.position - want.position).length() < 1e-3 && mount.rotation.dot(want.rotation).abs() > 1.0 - 1e-6, "{mount:?}");
    assert!(std::fs::read_to_string(out.join("fitted.toml")).unwrap().starts_with("# `"), "a header says what made the file");
    // Scored as a plain scene, the fitted twin matches the walk better than the twin.
    let (before, after) = (own_similarity(&scene(), &real, &tmp.path().join("twin-score")), own_similarity(out.join("fitted.toml").to_str().unwrap(), &real, &tmp.path().join("fitted-score")));
    assert!(after > before + 0.02, "own similarity {before} → {after}");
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
    let edits = simgap::scene::rewrite::material_edits(&text, &[panel.clone(), plaster.clone()]);
    let new = simgap::scene::rewrite::rewrite(&text, &original, &perturbed, &edits, "").unwrap();
    assert!(new.contains("# A synthetic twin of the office corridor") && new.contains("branch_at = 24.0"), "the rest of the file is kept");
    std::fs::write(&perturbed, &new).unwrap();
    let loaded = simgap::scene::load(&perturbed).unwrap();
    let near = |a: glam::Vec3, b: glam::Vec3, tol: f32| (a - b).abs().max_element() <= tol * b.max_element();
    assert!(near(loaded.materials.iter().find(|m| m.name == "panel").unwrap().base_color, panel.base_color, 0.01));
    assert_eq!(loaded.textures.len(), twin.textures.len());
    let seed_frames = black_frames(tmp.path(), 111);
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

#[test]
fn the_twin_commands_work_on_an_ifc_scene() {
    // A user's BIM model and a walk of photos: the DigitalHub IFC model's walk rendered
    // through its fisheye mounted 0.25 m right and turned 4° left, with the walls' colour
    // (a material the IFC import makes, not one the file defines) turned orange, serves as
    // the "real" walk; the camera and the appearance fitted from the model come back.
    let tmp = tempfile::tempdir().unwrap();
    let original = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/digitalhub.toml");
    let text = std::fs::read_to_string(&original).unwrap();
    let model = simgap::scene::load(&original).unwrap();
    let mut uses = std::collections::HashMap::new();
    for e in model.elements.iter().filter(|e| e.class == simgap::scene::SemanticClass::Wall) {
        for (m, _) in &e.surfaces {
            *uses.entry(*m).or_insert(0usize) += 1;
        }
    }
    let (&wall, _) = uses.iter().max_by_key(|(m, n)| (**n, std::cmp::Reverse(**m))).unwrap();
    let mut orange = model.materials[wall].clone();
    orange.base_color = glam::Vec3::new(0.60, 0.25, 0.05);
    let mut camera = model.camera("fisheye").unwrap().clone();
    camera.mount = simgap::scene::Pose::from_ypr_deg(glam::Vec3::new(0.25, 0.0, 0.0), 4.0, 0.0, 0.0);
    let moved = tmp.path().join("moved.toml");
    let mut edits = simgap::scene::rewrite::camera_edits(&camera);
    edits.extend(simgap::scene::rewrite::material_edits(&text, std::slice::from_ref(&orange)));
    std::fs::write(&moved, simgap::scene::rewrite::rewrite(&text, &original, &moved, &edits, "").unwrap()).unwrap();
    let perturbed = simgap::scene::load(&moved).unwrap();
    let got = perturbed.materials.iter().find(|m| m.name == orange.name).unwrap().base_color;
    assert!((got - orange.base_color).abs().max_element() < 0.01, "the appended material replaces the one the import makes: {got}");
    assert_eq!(perturbed.materials.len(), model.materials.len(), "replaced, not added beside it");
    let seed_frames = black_frames(tmp.path(), 18);
    let real = tmp.path().join("real");
    let o = simgap(&["twin", "score", moved.to_str().unwrap(), "--real", seed_frames.to_str().unwrap(), "--out", real.to_str().unwrap(), "--hog-only"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = tmp.path().join("fit");
    let o = simgap(&["twin", "fit", original.to_str().unwrap(), "--real", real.join("renders").to_str().unwrap(), "--out", out.to_str().unwrap(), "--hog", "--every", "3", "--rounds", "3", "--updates", "5"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let fit: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("fit.json")).unwrap()).unwrap();
    let c = &fit["camera"]["camera"];
    let param = |k: &str| c[k].as_f64().unwrap();
    assert!((param("lateral_m") - 0.25).abs() <= 0.1 && (param("yaw_deg") - 4.0).abs() <= 2.5, "{c}");
    let fitted = simgap::scene::load(&out.join("fitted.toml")).unwrap();
    let wall_colour = fitted.materials.iter().find(|m| m.name == orange.name).unwrap().base_color;
    assert!((wall_colour - orange.base_color).abs().max_element() <= 0.05 * orange.base_color.max_element(), "walls {wall_colour} for {}", orange.base_color);
    assert!((fitted.camera("fisheye").unwrap().mount.position.x - param("lateral_m") as f32).abs() < 1e-3);
}

/// Mean |a − b| (8-bit, over channels) of two walks' frames `0000000.png` …, over the
/// pixels where both show something (inside the image circle); `frames` picks which.
fn pixel_error(a: &Path, b: &Path, frames: impl Iterator<Item = usize>) -> f64 {
    let (mut sum, mut count) = (0.0f64, 0usize);
    for i in frames {
        let (x, y) = (image::open(a.join(format!("{i:07}.png"))).unwrap().to_rgb8(), image::open(b.join(format!("{i:07}.png"))).unwrap().to_rgb8());
        let (s, c) = abs_difference(&x, &y);
        (sum, count) = (sum + s, count + c);
    }
    sum / count.max(1) as f64
}

/// The sum of |a − b| (8-bit, mean over channels) of two frames over the pixels where both
/// show something (inside the image circle), and how many pixels that is.
fn abs_difference(a: &image::RgbImage, b: &image::RgbImage) -> (f64, usize) {
    let (mut sum, mut count) = (0.0f64, 0usize);
    for (p, q) in a.pixels().zip(b.pixels()) {
        if p.0.iter().all(|&c| c < 10) || q.0.iter().all(|&c| c < 10) {
            continue;
        }
        sum += p.0.iter().zip(q.0).map(|(&u, v)| f64::from(u.abs_diff(v))).sum::<f64>() / 3.0;
        count += 1;
    }
    (sum, count)
}

/// A copy of the corridor twin whose walls are wood and whose panels are orange, as
/// `dir/perturbed.toml`: the place a synthetic "real" walk is rendered in.
fn wooden_twin(dir: &Path) -> std::path::PathBuf {
    let original = std::path::PathBuf::from(scene());
    let text = std::fs::read_to_string(&original).unwrap();
    let twin = simgap::scene::load(&original).unwrap();
    let mut panel = twin.materials.iter().find(|m| m.name == "panel").unwrap().clone();
    panel.base_color = glam::Vec3::new(0.60, 0.25, 0.05);
    let edits = simgap::scene::rewrite::material_edits(&text, &[panel]);
    let wooden = text.replace("\"../textures/plaster.png\"", "\"../textures/wood.png\"");
    assert_ne!(wooden, text);
    let perturbed = dir.join("perturbed.toml");
    let new = simgap::scene::rewrite::rewrite(&wooden, &original, &perturbed, &edits, "").unwrap();
    std::fs::write(&perturbed, new).unwrap();
    perturbed
}

#[test]
fn a_texture_fit_bakes_the_walks_photos_onto_the_twin_and_renders_them_at_unseen_poses() {
    // A synthetic ground truth: a copy of the twin whose walls are wood and whose panels
    // are orange renders the "real" walk; photo textures baked from every other frame onto
    // the plain twin must bring its renders close to the real frames, at the poses baked
    // from and at the ones between them.
    let tmp = tempfile::tempdir().unwrap();
    let perturbed = wooden_twin(tmp.path());
    let seed_frames = black_frames(tmp.path(), 111);
    let score = |scene: &str, real: &Path, out: &Path| {
        let o = simgap(&["twin", "score", scene, "--real", real.to_str().unwrap(), "--out", out.to_str().unwrap(), "--hog-only"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    let (real, plain) = (tmp.path().join("real"), tmp.path().join("plain"));
    score(perturbed.to_str().unwrap(), &seed_frames, &real);
    score(&scene(), &real.join("renders"), &plain);
    // The reference walk: every other frame (frame i of 56 sits at walk frame 2i).
    let reference = tmp.path().join("reference");
    std::fs::create_dir_all(&reference).unwrap();
    for i in 0..56 {
        std::fs::copy(real.join("renders").join(format!("{:07}.png", 2 * i)), reference.join(format!("{i:07}.png"))).unwrap();
    }
    let out = tmp.path().join("fit");
    let o = simgap(&["twin", "fit", &scene(), "--real", reference.to_str().unwrap(), "--out", out.to_str().unwrap(), "--hog", "--parts", "texture", "--tile-m", "4"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let fitted_scene = out.join("fitted.toml");
    let fitted = simgap::scene::load(&fitted_scene).unwrap();
    assert!(fitted.materials.iter().filter(|m| m.photo).count() >= 20, "photo materials in the fitted scene");
    let fit: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("fit.json")).unwrap()).unwrap();
    let t = &fit["texture"];
    assert_eq!(t["frames"], 56, "{t}");
    assert!(t["tiles"][1].as_u64().unwrap() > 20 && t["seen"].as_f64().unwrap() > 0.2, "{t}");
    let baked = tmp.path().join("baked");
    score(fitted_scene.to_str().unwrap(), &real.join("renders"), &baked);
    let (real_renders, plain_renders, baked_renders) = (real.join("renders"), plain.join("renders"), baked.join("renders"));
    for (name, frames) in [("baked-from poses", (0..111).step_by(2).collect::<Vec<_>>()), ("poses between them", (1..111).step_by(2).collect())] {
        let (before, after) = (pixel_error(&real_renders, &plain_renders, frames.iter().copied()), pixel_error(&real_renders, &baked_renders, frames.iter().copied()));
        assert!(after < 0.4 * before, "{name}: mean |real − render| {before:.2} with the plain twin, {after:.2} with photo textures");
    }
    // The scene guards its atlas: a changed atlas or page is refused, naming it.
    let atlas = out.join("photo-texture/atlas.json");
    let good = std::fs::read_to_string(&atlas).unwrap();
    std::fs::write(&atlas, good.replace("\"tile_m\": 4.0", "\"tile_m\": 4.5")).unwrap();
    let e = simgap::scene::load(&fitted_scene).unwrap_err().to_string();
    assert!(e.contains("photo_texture.sha256") && e.contains("atlas.json"), "{e}");
    std::fs::write(&atlas, &good).unwrap();
    let page = out.join("photo-texture/page000.png");
    image::RgbaImage::new(512, 512).save(&page).unwrap();
    let e = simgap::scene::load(&fitted_scene).unwrap_err().to_string();
    assert!(e.contains("page000.png") && e.contains("changed"), "{e}");
    // Baking onto a scene that has photo textures is refused.
    let o = simgap(&["twin", "fit", perturbed.to_str().unwrap(), "--real", reference.to_str().unwrap(), "--out", tmp.path().join("again").to_str().unwrap(), "--hog", "--parts", "texture"]);
    assert!(o.status.success(), "a scene without photo textures bakes: {}", String::from_utf8_lossy(&o.stderr));
    let o = simgap(&["twin", "fit", tmp.path().join("again/fitted.toml").to_str().unwrap(), "--real", reference.to_str().unwrap(), "--out", tmp.path().join("twice").to_str().unwrap(), "--hog", "--parts", "texture"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("already has photo textures"), "{}", String::from_utf8_lossy(&o.stderr));
}

/// Renders `scene` at `views` into `dir/0000000.png` …
fn render_walk(scene: &Path, views: &[simgap::render::View], dir: &Path) -> Vec<image::RgbImage> {
    let loaded = simgap::scene::load(scene).unwrap();
    let mut renderer = simgap::render::Renderer::new(simgap::render::device::open(None).unwrap(), &loaded).unwrap();
    std::fs::create_dir_all(dir).unwrap();
    views
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let f = renderer.render(v, simgap::render::Outputs::RGB).unwrap();
            let img = image::RgbImage::from_raw(f.width, f.height, f.rgb).unwrap();
            img.save(dir.join(format!("{i:07}.png"))).unwrap();
            img
        })
        .collect()
}

/// Mean |a − b| (8-bit, over channels) of two frames, inside both image circles.
fn frame_error(a: &image::RgbImage, b: &image::RgbImage) -> f64 {
    let (sum, count) = abs_difference(a, b);
    sum / count.max(1) as f64
}

#[test]
fn a_trajectory_fit_recovers_each_frames_pose_and_bakes_sharper_textures() {
    // A synthetic ground truth: the wooden copy of the twin renders a "real" walk whose
    // camera turns and sways off the nominal poses, frame by frame, by known amounts. Fitted
    // onto the plain twin, the trajectory must find those turns, and the textures baked from
    // the fitted poses must reproduce the frames better than those baked from the nominal
    // poses.
    let tmp = tempfile::tempdir().unwrap();
    let perturbed = wooden_twin(tmp.path());
    let plain = std::path::PathBuf::from(scene());
    let twin = simgap::scene::load(&plain).unwrap();
    let walk = simgap::twin::run::walk_of(&plain, &twin, None, None).unwrap();
    let base = simgap::render::View::of(walk.camera);
    let start = simgap::twin::fit::CameraFit::of(&base).unwrap();
    // 23 frames along the walk (every fifth walk frame, 1.75 m apart), yawed by up to ±8° and
    // moved sideways by up to ±0.2 m.
    let n = 23;
    let truth: Vec<simgap::twin::fit::CameraFit> = (0..n).map(|i| simgap::twin::fit::CameraFit { yaw_deg: 8.0 * (0.9 * i as f32).sin(), lateral_m: 0.2 * (0.55 * i as f32 + 1.0).sin(), ..start }).collect();
    let views: Vec<simgap::render::View> = truth.iter().enumerate().map(|(i, c)| c.view(&base, &walk.frames[simgap::twin::run::walk_index(i, n, walk.frames.len())].0)).collect();
    let reference = tmp.path().join("reference");
    let real = render_walk(&perturbed, &views, &reference);
    let fit = |parts: &str| {
        let out = tmp.path().join(parts);
        let o = simgap(&["twin", "fit", &scene(), "--real", reference.to_str().unwrap(), "--out", out.to_str().unwrap(), "--hog", "--parts", parts]);
        assert!(o.status.success(), "{parts}: {}", String::from_utf8_lossy(&o.stderr));
        out
    };
    let (texture, trajectory) = (fit("texture"), fit("texture,trajectory"));
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(trajectory.join("fit.json")).unwrap()).unwrap();
    let t = &json["trajectory"];
    let fitted: Vec<f64> = t["frames"].as_array().unwrap().iter().map(|c| c["yaw_deg"].as_f64().unwrap()).collect();
    assert_eq!(fitted.len(), n, "{t}");
    let true_yaw: Vec<f64> = truth.iter().map(|c| f64::from(c.yaw_deg)).collect();
    let error = fitted.iter().zip(&true_yaw).map(|(f, y)| (f - y).abs()).sum::<f64>() / n as f64;
    let size = true_yaw.iter().map(|y| y.abs()).sum::<f64>() / n as f64;
    eprintln!("yaw: mean |fitted − true| {error:.2}° against turns of {size:.2}° on average");
    assert!(error < 0.5 * size, "yaw recovered to within {error:.2}° on average, the turns average {size:.2}°: {fitted:?}");
    // Every pass raises the similarity of frames and renders.
    let passes = t["similarity"].as_array().unwrap();
    assert_eq!(passes.len(), simgap::twin::trajectory::PASSES, "{t}");
    for p in passes {
        assert!(p[1].as_f64().unwrap() > p[0].as_f64().unwrap(), "similarity {p}");
    }
    // Both bakes rendered at the true poses, against the real frames.
    let mean_error = |out: &Path| {
        let renders = render_walk(&out.join("fitted.toml"), &views, &out.join("at-truth"));
        renders.iter().zip(&real).map(|(r, q)| frame_error(r, q)).sum::<f64>() / n as f64
    };
    let (nominal, fitted_poses) = (mean_error(&texture), mean_error(&trajectory));
    eprintln!("mean |real − render| at the true poses: {nominal:.2} baked from the nominal poses, {fitted_poses:.2} from the fitted ones");
    assert!(fitted_poses < 0.9 * nominal, "mean |real − render| at the true poses: {nominal:.2} baked from the nominal poses, {fitted_poses:.2} from the fitted ones");
    // The trajectory alone is refused: it is fitted against photo textures.
    let o = simgap(&["twin", "fit", &scene(), "--real", reference.to_str().unwrap(), "--out", tmp.path().join("alone").to_str().unwrap(), "--hog", "--parts", "trajectory"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("fit `texture` with it"), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn a_layout_renderer_renders_what_a_renderer_built_for_the_layout_renders() {
    // The layout fit renders each candidate by setting its elements and lights on one
    // renderer built without geometry; that must give the pixels of a renderer built for
    // the candidate (here 0.3 m narrower, 0.2 m lower, most of its left wall's items 0.5 m
    // on).
    let path = std::path::PathBuf::from(scene());
    let moved = simgap::scene::load_str(&twin_layout_moved(-0.3, -0.2), &path).unwrap();
    let twin = simgap::scene::load(&path).unwrap();
    let camera = twin.camera("fisheye").unwrap();
    let views: Vec<simgap::render::View> = [2.0f32, 11.0, 27.0].iter().map(|&z| simgap::render::View { pose: simgap::scene::Pose::from_ypr_deg(glam::Vec3::new(0.2, 1.1, -z), 8.0, 0.0, 0.0), ..simgap::render::View::of(camera) }).collect();
    let gpu = simgap::render::device::open(None).unwrap();
    let adapter = gpu.info.name.clone();
    let mut fresh = simgap::render::Renderer::new(gpu, &moved).unwrap();
    let mut layouts = simgap::twin::layout::LayoutRenderer::new(&adapter, &twin).unwrap();
    // The twin first, so the moved layout replaces geometry the renderer holds.
    let own = layouts.render(&twin, &views).unwrap();
    let got = layouts.render(&moved, &views).unwrap();
    for (k, v) in views.iter().enumerate() {
        let f = fresh.render(v, simgap::render::Outputs::RGB).unwrap();
        let want = image::RgbImage::from_raw(f.width, f.height, f.rgb).unwrap();
        let (sum, n) = abs_difference(&want, &got[k]);
        assert!(sum / n as f64 <= 0.05, "frame {k}: mean |difference| {}", sum / n as f64);
        let (moved_by, _) = abs_difference(&want, &own[k]);
        assert!(moved_by / n as f64 > 2.0, "frame {k}: the moved layout renders differently from the twin ({})", moved_by / n as f64);
    }
}

/// The corridor's items on the left wall past its roller shutter (which stands at 2.9 m:
/// the first door cannot move on), by index.
fn beyond_the_shutter(numbers: &[simgap::scene::rewrite::CorridorNumber]) -> Vec<usize> {
    numbers.iter().filter(|n| n.side.as_deref() == Some("left") && n.key == "from" && n.value > 4.0).map(|n| n.item.unwrap()).collect()
}

/// The corridor twin's text with its width and height changed by `width` and `height`
/// (m) and its left wall's items past the shutter 0.5 m further along.
fn twin_layout_moved(width: f32, height: f32) -> String {
    let original = std::path::PathBuf::from(scene());
    let text = std::fs::read_to_string(&original).unwrap();
    let (_, numbers) = simgap::scene::rewrite::corridor_numbers(&text, &original).unwrap();
    let after_shutter = beyond_the_shutter(&numbers);
    let values: Vec<f32> = numbers
        .iter()
        .map(|n| match n.key {
            "width" => n.value + width,
            "height" => n.value + height,
            _ if n.item.is_some_and(|k| after_shutter.contains(&k)) => n.value + 0.5,
            _ => n.value,
        })
        .collect();
    simgap::scene::rewrite::with_corridor_numbers(&text, &numbers, &values)
}

/// The corridor twin 0.2 m narrower with its left wall's items past the shutter 0.5 m
/// further along, as `dir/moved-layout.toml`.
fn moved_layout(dir: &Path) -> std::path::PathBuf {
    let original = std::path::PathBuf::from(scene());
    let path = dir.join("moved-layout.toml");
    let new = simgap::scene::rewrite::rewrite(&twin_layout_moved(-0.2, 0.0), &original, &path, &[], "").unwrap();
    std::fs::write(&path, new).unwrap();
    path
}

#[test]
fn a_layout_fit_recovers_a_narrower_corridor_and_moved_items_and_writes_them_into_the_scene() {
    // A synthetic ground truth: the twin 0.2 m narrower with its left wall's doors, panels
    // and lockers past the shutter 0.5 m further along renders the "real" walk; fitted from
    // the twin (HOG, every 4th frame), the width and the items' shift come back and the
    // other items stay where they are; the fitted scene carries the numbers and matches the walk
    // better than the twin.
    let tmp = tempfile::tempdir().unwrap();
    let moved = moved_layout(tmp.path());
    let (real, out, fit) = fitted_back(tmp.path(), &moved, &["--every", "4", "--rounds", "4", "--parts", "layout"]);
    assert!(fit["camera"].is_null() && fit["appearance"].is_null(), "{fit}");
    let layout = &fit["layout"];
    let objective = layout["objective"].as_array().unwrap();
    assert!(objective[1].as_f64().unwrap() > objective[0].as_f64().unwrap() + 0.01, "{objective:?}");
    let values = layout["values"].as_array().unwrap();
    let value = |name: &str| values.iter().find(|v| v["name"] == name).unwrap_or_else(|| panic!("no {name}"))["fitted"].as_f64().unwrap() as f32;
    assert!((value("corridor[0].width") - 1.8).abs() <= 0.1, "width {}", value("corridor[0].width"));
    // The mean move of each wall's items' edges.
    let twin_text = std::fs::read_to_string(scene()).unwrap();
    let (_, numbers) = simgap::scene::rewrite::corridor_numbers(&twin_text, Path::new(&scene())).unwrap();
    let after_shutter = beyond_the_shutter(&numbers);
    let shift = |moved: bool| {
        let moves: Vec<f32> = numbers.iter().filter(|n| n.item.is_some_and(|k| after_shutter.contains(&k) == moved)).map(|n| value(&format!("corridor[0].items[{}].{}", n.item.unwrap(), n.key)) - n.value).collect();
        moves.iter().sum::<f32>() / moves.len() as f32
    };
    assert!((shift(true) - 0.5).abs() <= 0.15, "the moved items moved by {} on average", shift(true));
    assert!(shift(false).abs() <= 0.15, "the others moved by {} on average", shift(false));
    // The fitted scene carries the fitted numbers.
    let fitted = std::fs::read_to_string(out.join("fitted.toml")).unwrap();
    let (_, written) = simgap::scene::rewrite::corridor_numbers(&fitted, &out.join("fitted.toml")).unwrap();
    assert!(written.iter().zip(&numbers).all(|(w, n)| (w.value - value(&match n.item {
        Some(k) => format!("corridor[0].items[{k}].{}", n.key),
        None => format!("corridor[0].{}", n.key),
    }))
    .abs()
        < 1e-3));
    assert!(fitted.starts_with("# `") && fitted.contains("the corridor's layout"), "a header says what made the file");
    // Scored as a plain scene, the fitted twin matches the walk better than the twin.
    let (before, after) = (own_similarity(&scene(), &real, &tmp.path().join("twin-score")), own_similarity(out.join("fitted.toml").to_str().unwrap(), &real, &tmp.path().join("fitted-score")));
    assert!(after > before + 0.02, "own similarity {before} → {after}");
    // A scene without a corridor, and one with photo textures, are refused by name, before
    // the camera is fitted (nothing is written).
    let plain = tmp.path().join("plain.toml");
    std::fs::write(&plain, "[scene]\nname = \"plain\"\n[[cameras]]\nname = \"fisheye\"\nmodel = \"fisheye\"\nresolution = [160, 120]\nfov_deg = 185\ncircle_px = 150\nposition = [0, 1.1, 0]\n[[materials]]\nname = \"white\"\n[[walls]]\npoints = [[1, 0], [1, -10]]\nheight = 2.5\nmaterial = \"white\"\n[[pose_sets]]\nname = \"walk\"\nkind = \"walk\"\npath = [[0, -0.5], [0, -9]]\nstep = 0.5\nheight = 1.1\n").unwrap();
    let refused = |scene_file: &Path| {
        let o = simgap(&["twin", "fit", scene_file.to_str().unwrap(), "--real", real.to_str().unwrap(), "--out", tmp.path().join("refused").to_str().unwrap(), "--hog", "--parts", "camera,layout"]);
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let e = refused(&plain);
    assert!(e.contains("plain.toml") && e.contains("no `[[corridor]]`") && !e.contains("camera evaluation"), "{e}");
    assert!(!tmp.path().join("refused").join("fit.json").exists());
    let o = simgap(&["twin", "fit", &scene(), "--real", real.to_str().unwrap(), "--out", tmp.path().join("photo").to_str().unwrap(), "--parts", "texture", "--hog"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e = refused(&tmp.path().join("photo/fitted.toml"));
    assert!(e.contains("fitted.toml") && e.contains("photo textures") && e.contains("fit the layout first"), "{e}");
}
