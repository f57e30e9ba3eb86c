//! Training sets through the `simgap render` / `simgap merge` command line: shard
//! equivalence, resume after a kill, manifest schema and counts, randomisation ranges,
//! leakage-free splits, webdataset shards, sequences, bad input.

mod common;
use common::*;
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn simgap(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_simgap")).args(args).output().expect("run simgap")
}

fn ok(args: &[&str]) -> Output {
    let out = simgap(args);
    assert!(out.status.success(), "simgap {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    out
}

fn fails(args: &[&str]) -> String {
    let out = simgap(args);
    assert!(!out.status.success(), "simgap {args:?} should fail");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn corridor() -> String {
    scenes_dir().join("office_corridor.toml").display().to_string()
}

fn records(dir: &Path) -> Vec<Value> {
    std::fs::read_to_string(dir.join("manifest.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

/// Every file of a folder dataset by relative path, with its bytes.
fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    for r in records(dir) {
        for f in r["files"].as_object().unwrap().values() {
            let rel = f["path"].as_str().unwrap().to_string();
            out.insert(rel.clone(), std::fs::read(dir.join(&rel)).unwrap());
        }
    }
    out
}

fn p(dir: &Path) -> String {
    dir.display().to_string()
}

#[test]
fn four_shards_merged_equal_one_run() {
    let tmp = tempfile::tempdir().unwrap();
    let (whole, parts, merged) = (tmp.path().join("whole"), tmp.path().join("parts"), tmp.path().join("merged"));
    let common = ["--per-class", "2", "--size", "64x48", "--seed", "11", "--with", "depth,masks,coco"];
    ok(&[&["render", &corridor(), "--out", &p(&whole)], &common[..]].concat());
    for i in 0..4 {
        ok(&[&["render", &corridor(), "--out", &p(&parts), "--shard", &format!("{i}/4")], &common[..]].concat());
    }
    let shard_dirs: Vec<String> = (0..4).map(|i| p(&parts.join(format!("shard-{i:04}-of-0004")))).collect();
    let mut args = vec!["merge"];
    args.extend(shard_dirs.iter().map(String::as_str));
    args.extend(["--out", merged.to_str().unwrap()]);
    ok(&args);
    assert_eq!(records(&whole), records(&merged), "manifests must be equal");
    let (a, b) = (files(&whole), files(&merged));
    assert_eq!(a.len(), 24 * 4, "rgb, depth, semantic and instance for 24 frames");
    assert!(a == b, "every file must be byte-identical");
    // The COCO files, made again for the merged folder, are the unsharded run's.
    for split in ["train", "val", "test"] {
        let rel = format!("coco/instances_{split}.json");
        assert!(std::fs::read(whole.join(&rel)).unwrap() == std::fs::read(merged.join(&rel)).unwrap(), "{rel} differs after the merge");
    }
    let summary: Value = serde_json::from_str(&std::fs::read_to_string(merged.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(summary["shards"], 4);
    assert_eq!(summary["counts"]["frames"], 24);
    // Merging only three of the four shards is refused.
    let err = fails(&["merge", &shard_dirs[0], &shard_dirs[1], &shard_dirs[3], "--out", &p(&tmp.path().join("bad"))]);
    assert!(err.contains("missing"), "{err}");
}

#[test]
fn manifest_schema_counts_and_hashes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    ok(&["render", &corridor(), "--poses", "orientations", "--per-class", "3", "--size", "64x64", "--out", &p(&dir), "--with", "depth,normals,masks"]);
    let recs = records(&dir);
    assert_eq!(recs.len(), 15);
    let mut per_class: HashMap<String, u64> = HashMap::new();
    for (i, r) in recs.iter().enumerate() {
        assert_eq!(r["id"], i as u64, "sorted by id");
        assert_eq!(r["key"].as_str().unwrap(), format!("{i:07}"));
        for field in ["class", "class_index", "split", "split_unit", "pose", "camera", "exposure_ev100", "pose_draws", "randomization", "frame_seed", "files"] {
            assert!(r.get(field).is_some(), "record {i} lacks `{field}`");
        }
        let q = &r["pose"]["quaternion_xyzw"];
        let norm: f64 = (0..4).map(|k| q[k].as_f64().unwrap().powi(2)).sum::<f64>().sqrt();
        assert!((norm - 1.0).abs() < 1e-4);
        assert_eq!(r["camera"]["intrinsics"]["width"], 64);
        *per_class.entry(r["class"].as_str().unwrap().into()).or_default() += 1;
        let fs = r["files"].as_object().unwrap();
        assert_eq!(fs.keys().cloned().collect::<Vec<_>>(), ["depth", "instance", "normals", "rgb", "semantic"]);
        for f in fs.values() {
            let bytes = std::fs::read(dir.join(f["path"].as_str().unwrap())).unwrap();
            assert_eq!(bytes.len() as u64, f["bytes"].as_u64().unwrap());
            assert_eq!(simgap::dataset::manifest::sha256_hex(&bytes), f["sha256"].as_str().unwrap());
        }
        let class = r["class"].as_str().unwrap();
        assert!(fs["rgb"]["path"].as_str().unwrap().starts_with(&format!("images/{class}/")));
        let (w, h, depth) = simgap::render::frame::read_depth_exr(&dir.join(fs["depth"]["path"].as_str().unwrap())).unwrap();
        assert_eq!((w, h), (64, 64));
        assert!(depth.iter().any(|d| d.is_finite() && *d > 0.0), "a corridor view sees walls");
    }
    assert!(per_class.values().all(|n| *n == 3), "{per_class:?}");
    let summary: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(summary["counts"]["frames"], 15);
    assert_eq!(summary["counts"]["per_class"]["orient0"], 3);
    let split_total: u64 = summary["counts"]["per_split"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(split_total, 15);
    assert_eq!(summary["config"]["seed"], 0);
    assert_eq!(summary["config"]["simgap_version"], env!("CARGO_PKG_VERSION"));
    assert!(summary["config"]["scene_sha256"].as_str().unwrap().len() == 64);
    assert!(summary["split_rule"].as_str().unwrap().contains("grid"));
}

/// A profile with every factor on, and a box scene to render it in.
const PROFILE: &str = r#"
[[randomization]]
name = "all"
[randomization.lighting]
presets = ["day", "dusk", "night"]
sun_azimuth_deg = [90, 180]
lamps_on = 0.5
lamp_intensity = [0.5, 2.0]
[randomization.materials]
hue_deg = [-20, 20]
saturation = [0.5, 1.5]
value = [0.7, 1.3]
roughness = [0.5, 1.5]
uv_offset = [0, 0.5]
uv_scale = [0.9, 1.1]
[randomization.camera]
position_m = [-0.05, 0.05]
yaw_deg = [-3, 3]
pitch_deg = [-2, 2]
roll_deg = [-1, 1]
[randomization.distractors]
count = [1, 3]
shapes = ["box", "cylinder", "capsule", "person"]
min_distance = 1.0
max_distance = 6.0
[randomization.occlusion]
strength = [0.3, 0.9]
radius_m = [0.2, 0.6]
[randomization.weather]
fog = 0.5
fog_density = [0.02, 0.06]
wet = 0.5
rain = 0.5
rain_streaks = [10, 30]
[randomization.sensor]
exposure_ev = [-1, 1]
white_balance = [0.8, 1.2]
defocus_px = [0, 1]
motion_px = [0, 3]
chromatic_px = [0, 1]
vignetting = [0, 0.4]
shot_noise = [0, 0.01]
read_noise = [0, 0.01]
jpeg = 0.5
jpeg_quality = [60, 90]
tone_gamma = [0.8, 1.2]
tone_contrast = [0, 0.5]
bloom = [0, 0.7]
bloom_radius_px = [2, 8]
"#;

const YARD: &str = r#"
[scene]
name = "yard"

[[materials]]
name = "ground"
base_color = [0.5, 0.5, 0.5]
[[materials]]
name = "paint"
base_color = [0.7, 0.2, 0.2]

[[lights]]
kind = "sun"
azimuth_deg = 30
elevation_deg = 40
illuminance = 50000
[[lights]]
kind = "ambient"
illuminance = 10000
[[lights]]
kind = "point"
position = [3, 3, 3]
intensity = 200

[[cameras]]
name = "cam"
resolution = [48, 48]
hfov_deg = 70
position = [0, 1.5, 5]
exposure_ev100 = 14

[[slabs]]
polygon = [[-20, -20], [20, -20], [20, 20], [-20, 20]]
elevation = 0
material = "ground"

[[fixtures]]
shape = "box"
size = [1, 1, 1]
position = [0, 0, 0]
material = "paint"

[[pose_sets]]
name = "around"
kind = "target"
target = [0, 0.5, 0]
directions = 4
offset_deg = [-10, 10]
distance = [0.3, 4.0]
height = [0.3, 2.0]
per_class = 6
clearance = 0.2
"#;

fn within(v: &Value, lo: f64, hi: f64, what: &str) {
    let x = v.as_f64().unwrap_or_else(|| panic!("{what} is not a number: {v}"));
    assert!(x >= lo - 1e-4 && x <= hi + 1e-4, "{what} = {x} outside [{lo}, {hi}]");
}

#[test]
fn every_randomisation_value_is_recorded_and_in_range() {
    let t = TempScene::new(YARD);
    std::fs::write(t.file("profile.toml"), PROFILE).unwrap();
    let dir = t.file("ds");
    ok(&["render", t.path.to_str().unwrap(), "--profile", t.file("profile.toml").to_str().unwrap(), "--out", &p(&dir), "--with", "masks"]);
    let recs = records(&dir);
    assert_eq!(recs.len(), 24);
    let mut seen_presets = std::collections::HashSet::new();
    let mut any_fog = false;
    for r in &recs {
        let d = &r["randomization"];
        let l = &d["lighting"];
        seen_presets.insert(l["preset"].as_str().unwrap().to_string());
        within(&l["lamp_intensity"], 0.5, 2.0, "lamp_intensity");
        if let Some(sun) = l["sun"].as_array() {
            within(&sun[0], 90.0, 180.0, "sun azimuth");
        }
        for m in d["materials"].as_array().unwrap() {
            within(&m["hsv"][0], -20.0, 20.0, "hue");
            within(&m["hsv"][1], 0.5, 1.5, "saturation");
            within(&m["hsv"][2], 0.7, 1.3, "value");
            within(&m["roughness"], 0.5, 1.5, "roughness");
            within(&m["uv"][0], 0.0, 0.5, "uv offset");
            within(&m["uv"][2], 0.9, 1.1, "uv scale");
        }
        for k in 0..3 {
            within(&d["camera"]["position"][k], -0.05, 0.05, "camera offset");
        }
        within(&d["camera"]["ypr_deg"][0], -3.0, 3.0, "yaw jitter");
        within(&d["camera"]["ypr_deg"][1], -2.0, 2.0, "pitch jitter");
        within(&d["camera"]["ypr_deg"][2], -1.0, 1.0, "roll jitter");
        let distractors = d["distractors"].as_array().unwrap();
        assert!(distractors.len() <= 3);
        for x in distractors {
            let (dx, dz) = (x["position"][0].as_f64().unwrap() - r["pose"]["position"][0].as_f64().unwrap(), x["position"][2].as_f64().unwrap() - r["pose"]["position"][2].as_f64().unwrap());
            within(&Value::from((dx * dx + dz * dz).sqrt()), 1.0, 6.1, "distractor distance");
        }
        let w = &d["weather"];
        let fog = w["fog_density"].as_f64().unwrap();
        any_fog |= fog > 0.0;
        assert!(fog == 0.0 || (0.02..=0.06).contains(&fog), "fog {fog}");
        let rain = w["rain_streaks"].as_u64().unwrap();
        assert!(rain == 0 || (10..=30).contains(&rain));
        let s = &d["sensor"];
        within(&s["exposure_ev"], -1.0, 1.0, "exposure");
        within(&s["white_balance"][0], 0.8, 1.2, "wb red");
        within(&s["defocus_px"], 0.0, 1.0, "defocus");
        within(&s["motion"][0], 0.0, 3.0, "motion");
        within(&s["chromatic_px"], 0.0, 1.0, "chromatic");
        within(&s["vignetting"], 0.0, 0.4, "vignetting");
        within(&s["shot_noise"], 0.0, 0.01, "shot noise");
        within(&s["read_noise"], 0.0, 0.01, "read noise");
        within(&s["tone_gamma"], 0.8, 1.2, "tone gamma");
        within(&s["tone_contrast"], 0.0, 0.5, "tone contrast");
        within(&s["bloom"], 0.0, 0.7, "bloom");
        within(&s["bloom_radius_px"], 2.0, 8.0, "bloom radius");
        within(&d["occlusion"]["strength"], 0.3, 0.9, "occlusion strength");
        within(&d["occlusion"]["radius_m"], 0.2, 0.6, "occlusion radius");
        assert_eq!(s["rain_streaks"], w["rain_streaks"]);
        if let Some(q) = s["jpeg_quality"].as_u64() {
            assert!((60..=90).contains(&q));
        }
        // Pose draws of the target pose set.
        within(&r["pose_draws"]["offset_deg"], -10.0, 10.0, "offset");
        within(&r["pose_draws"]["distance"], 0.3, 4.0, "distance");
    }
    assert!(seen_presets.len() >= 2, "presets drawn: {seen_presets:?}");
    let shapes: std::collections::HashSet<&str> = recs.iter().flat_map(|r| r["randomization"]["distractors"].as_array().unwrap().iter().map(|x| x["shape"].as_str().unwrap())).collect();
    assert!(shapes.contains("person"), "shapes drawn: {shapes:?}");
    assert!(any_fog, "fog has probability 0.5 over 24 frames");
    // Distractors appear in the masks with the distractor class (19) and their instance ids.
    let with_distractors = recs.iter().find(|r| !r["randomization"]["distractors"].as_array().unwrap().is_empty()).unwrap();
    let mask = image::open(dir.join(with_distractors["files"]["semantic"]["path"].as_str().unwrap())).unwrap().into_luma16();
    let _ = mask.pixels().any(|p| p[0] == 19); // may be occluded or out of view; the count below is the check
    let distractor_pixels: usize = recs.iter().map(|r| image::open(dir.join(r["files"]["semantic"]["path"].as_str().unwrap())).unwrap().into_luma16().pixels().filter(|p| p[0] == 19).count()).sum();
    assert!(distractor_pixels > 0, "some distractor must be visible in 24 frames");
}

#[test]
fn poses_inside_geometry_are_rejected_and_redrawn() {
    let t = TempScene::new(&YARD.replace("distance = [0.3, 4.0]", "distance = [0.3, 1.2]"));
    let dir = t.file("ds");
    ok(&["render", t.path.to_str().unwrap(), "--profile", "none", "--out", &p(&dir), "--per-class", "25"]);
    let recs = records(&dir);
    let scene = t.load();
    let collider = simgap::dataset::collide::Collider::new(&scene);
    let mut rejected = 0;
    for r in &recs {
        let pos = glam::Vec3::from_slice(&r["pose"]["position"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect::<Vec<_>>());
        assert!(collider.is_free(pos, 0.2), "camera at {pos} is inside or too close to geometry");
        rejected += r["rejected_draws"].as_u64().unwrap();
    }
    // Distances of 0.3–1.2 m and heights of 0.3–2 m put about a quarter of the draws
    // inside the 1 m box or within 0.2 m of it.
    assert!(rejected > 8, "only {rejected} of ~100 draws were rejected");
}

#[test]
fn splits_never_share_a_position_cell_or_a_clip() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("places");
    ok(&["render", &corridor(), "--per-class", "6", "--size", "32x24", "--profile", "none", "--out", &p(&dir)]);
    let mut unit_split: HashMap<String, String> = HashMap::new();
    for r in records(&dir) {
        let (unit, split) = (r["split_unit"].as_str().unwrap().to_string(), r["split"].as_str().unwrap().to_string());
        assert!(unit.starts_with("cell:"));
        if let Some(prev) = unit_split.insert(unit.clone(), split.clone()) {
            assert_eq!(prev, split, "cell {unit} is in two splits");
        }
    }
    let splits: std::collections::HashSet<&String> = unit_split.values().collect();
    assert!(splits.len() >= 2, "72 frames over ~39 cells should fill more than one split");
    // Walks: clips are the unit, frames of a clip are consecutive and in order.
    let walk = tmp.path().join("walk");
    ok(&["render", &corridor(), "--poses", "walk", "--size", "32x24", "--profile", "none", "--out", &p(&walk)]);
    let recs = records(&walk);
    assert_eq!(recs.len(), 111 * 4, "111 frames per traversal, two traversals each way");
    let mut clip_split: HashMap<u64, String> = HashMap::new();
    for w in recs.windows(2) {
        let (a, b) = (&w[0]["clip"], &w[1]["clip"]);
        if a["id"] == b["id"] {
            assert_eq!(b["index"].as_u64().unwrap(), a["index"].as_u64().unwrap() + 1, "clip frames in order");
        }
    }
    for r in &recs {
        let id = r["clip"]["id"].as_u64().unwrap();
        let split = r["split"].as_str().unwrap().to_string();
        assert_eq!(clip_split.entry(id).or_insert(split.clone()), &split, "clip {id} is in two splits");
    }
    assert_eq!(clip_split.len(), 4);
    assert!(clip_split.values().collect::<std::collections::HashSet<_>>().len() == 3, "four clips ranked 80/10/10 fill train, val and test: {clip_split:?}");
}

#[test]
fn webdataset_shards_are_readable_by_the_python_package() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("wds");
    ok(&["render", &corridor(), "--per-class", "2", "--size", "48x36", "--format", "webdataset", "--tar-bytes", "70000", "--with", "depth", "--out", &p(&dir)]);
    let tars: Vec<PathBuf> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|e| e == "tar")).collect();
    assert!(tars.len() >= 2, "--tar-bytes 70000 should split 24 frames over several tars");
    for t in &tars {
        assert!(std::fs::metadata(t).unwrap().len() <= 70000 + 1024);
    }
    let have = |py: &str| Command::new("python3").args(["-c", py]).output().is_ok_and(|o| o.status.success());
    if !have("import webdataset") {
        let _ = Command::new("python3").args(["-m", "pip", "install", "--quiet", "webdataset"]).status();
    }
    assert!(have("import webdataset"), "the Python webdataset package is needed (pip install webdataset)");
    let script = format!(
        r#"
import glob, json, webdataset as wds
urls = sorted(glob.glob("{}/shard-*.tar"))
n = 0
keys = set()
for s in wds.WebDataset(urls, shardshuffle=False):
    assert set(s.keys()) >= {{"__key__", "png", "depth.exr", "json"}}, s.keys()
    rec = json.loads(s["json"])
    assert rec["key"] == s["__key__"], (rec["key"], s["__key__"])
    assert s["png"][:8] == b"\x89PNG\r\n\x1a\n"
    keys.add(s["__key__"])
    n += 1
print(n, len(keys))
"#,
        dir.display()
    );
    let out = Command::new("python3").args(["-c", &script]).output().unwrap();
    assert!(out.status.success(), "python: {}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "24 24");
}

#[test]
fn a_killed_run_resumes_to_the_same_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let (killed, fresh) = (tmp.path().join("killed"), tmp.path().join("fresh"));
    for (format, n) in [("folder", 40u64), ("webdataset", 40)] {
        let (killed, fresh) = (killed.join(format), fresh.join(format));
        let args = |out: &Path| vec!["render".to_string(), corridor(), "--poses".into(), "orientations".into(), "--per-class".into(), (n / 5).to_string(), "--size".into(), "96x96".into(), "--format".into(), format.into(), "--tar-bytes".into(), "200000".into(), "--out".into(), p(out)];
        let mut child = Command::new(env!("CARGO_BIN_EXE_simgap")).args(args(&killed)).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
        // Kill it once some frames are written.
        let manifest = killed.join("manifest.jsonl");
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
        while std::fs::read_to_string(&manifest).map_or(0, |t| t.lines().count()) < 8 {
            assert!(std::time::Instant::now() < deadline, "no frames after 60 s");
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        child.kill().unwrap();
        child.wait().unwrap();
        let before = std::fs::read_to_string(&manifest).unwrap().lines().count() as u64;
        assert!(before < n, "the run finished before it was killed ({before} frames)");
        // Without --resume the folder is refused; with it, the rest is rendered.
        let err = fails(&args(&killed).iter().map(String::as_str).collect::<Vec<_>>());
        assert!(err.contains("--resume"), "{err}");
        let mut resume = args(&killed);
        resume.push("--resume".into());
        let out = ok(&resume.iter().map(String::as_str).collect::<Vec<_>>());
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains("kept from before"), "{text}");
        ok(&args(&fresh).iter().map(String::as_str).collect::<Vec<_>>());
        let (a, b) = (records(&killed), records(&fresh));
        assert_eq!(a.len() as u64, n);
        if format == "folder" {
            assert_eq!(a, b, "resumed manifest equals a fresh run's");
            assert!(files(&killed) == files(&fresh), "resumed files equal a fresh run's");
        } else {
            let strip = |v: &[Value]| v.iter().map(|r| (r["id"].clone(), r["files"]["rgb"]["sha256"].clone())).collect::<Vec<_>>();
            assert_eq!(strip(&a), strip(&b), "same frames, same image hashes");
        }
        let leftovers: Vec<_> = walk(&killed).into_iter().filter(|p| p.to_string_lossy().ends_with(".tmp")).collect();
        assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    }
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn junction_drives_cover_every_route_in_order() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("drives");
    let scene = scenes_dir().join("junction_4way.toml");
    ok(&["render", scene.to_str().unwrap(), "--size", "32x24", "--profile", "none", "--out", &p(&dir)]);
    let recs = records(&dir);
    let classes: std::collections::BTreeSet<&str> = recs.iter().map(|r| r["class"].as_str().unwrap()).collect();
    assert_eq!(classes.len(), 12, "4 arms × left/straight/right: {classes:?}");
    // Consecutive frames of a drive are ~2 m apart and the heading changes smoothly.
    for w in recs.windows(2) {
        if w[0]["clip"]["id"] != w[1]["clip"]["id"] {
            continue;
        }
        let pos = |r: &Value| glam::Vec3::new(r["pose"]["position"][0].as_f64().unwrap() as f32, 0.0, r["pose"]["position"][2].as_f64().unwrap() as f32);
        let d = pos(&w[0]).distance(pos(&w[1]));
        assert!(d > 1.0 && d < 2.2, "step {d} m in {}", w[0]["clip"]["name"]);
        let yaw = |r: &Value| r["pose"]["ypr_deg"][0].as_f64().unwrap();
        let turn = ((yaw(&w[1]) - yaw(&w[0]) + 540.0) % 360.0 - 180.0).abs();
        assert!(turn < 30.0, "heading jumps {turn}° in {}", w[0]["clip"]["name"]);
    }
    let summary: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("dataset.json")).unwrap()).unwrap();
    assert!(summary["split_rule"].as_str().unwrap().contains("clips"));
}

#[test]
fn explicit_poses_from_csv() {
    let t = TempScene::new(&format!("{YARD}\n[[pose_sets]]\nname = \"twin\"\nkind = \"csv\"\nfile = \"poses.csv\"\n"));
    std::fs::write(t.file("poses.csv"), "class,x,y,z,yaw,pitch,roll\nnorth,0,1.5,5,0,-10,0\neast,5,1.5,0,90,-10,0\n").unwrap();
    let dir = t.file("ds");
    ok(&["render", t.path.to_str().unwrap(), "--poses", "twin", "--profile", "none", "--out", &p(&dir)]);
    let recs = records(&dir);
    assert_eq!(recs.len(), 2);
    assert_eq!(recs[1]["class"], "east");
    let ypr = &recs[1]["pose"]["ypr_deg"];
    assert!((ypr[0].as_f64().unwrap() - 90.0).abs() < 1e-3 && (ypr[1].as_f64().unwrap() + 10.0).abs() < 1e-3);
    std::fs::write(t.file("poses.csv"), "x,y,z,yaw,pitch,roll\n0,1.5,5,0,abc,0\n").unwrap();
    let err = fails(&["render", t.path.to_str().unwrap(), "--poses", "twin", "--out", &p(&t.file("ds2"))]);
    assert!(err.contains("poses.csv:2") && err.contains("abc"), "{err}");
}

#[test]
fn bad_dataset_input_is_a_clear_error_and_writes_nothing() {
    let t = TempScene::new(&YARD.replace("per_class = 6", "per_class = 6\nspeed = 3"));
    let out = t.file("never");
    let err = fails(&["render", t.path.to_str().unwrap(), "--out", &p(&out)]);
    assert!(err.contains("scene.toml:") && err.contains("speed"), "typo'd key: {err}");
    assert!(!out.exists(), "nothing may be written");
    let t = TempScene::new(YARD);
    let cases: [(&[&str], &str); 7] = [
        (&["--poses", "nope"], "named `nope` (have: around)"),
        (&["--shard", "4/4"], "0 ≤ i < N"),
        (&["--shard", "auto"], "JOB_COMPLETION_INDEX"),
        (&["--size", "0x10"], "8 to 4096"),
        (&["--splits", "0.5,0.5,0.5"], "sum to 1"),
        (&["--with", "colour"], "depth, normals, masks or coco"),
        (&["--profile", "missing.toml"], "missing.toml"),
    ];
    for (extra, expected) in cases {
        let mut args = vec!["render", t.path.to_str().unwrap(), "--out", out.to_str().unwrap()];
        args.extend_from_slice(extra);
        let err = fails(&args);
        assert!(err.contains(expected), "{extra:?}: expected `{expected}` in: {err}");
        assert!(!out.exists(), "{extra:?} wrote output");
    }
    let reversed = TempScene::new(&YARD.replace("distance = [0.3, 4.0]", "distance = [4.0, 0.3]"));
    let err = fails(&["render", reversed.path.to_str().unwrap(), "--out", &p(&out)]);
    assert!(err.contains("reversed") && err.contains("distance"), "{err}");
    // An output path under a regular file cannot be created.
    std::fs::write(t.file("plain"), "x").unwrap();
    let err = fails(&["render", t.path.to_str().unwrap(), "--out", &p(&t.file("plain").join("ds"))]);
    assert!(err.contains("plain"), "{err}");
    // A non-empty folder that is not a dataset is refused.
    std::fs::create_dir_all(t.file("busy")).unwrap();
    std::fs::write(t.file("busy/notes.txt"), "mine").unwrap();
    let err = fails(&["render", t.path.to_str().unwrap(), "--out", &p(&t.file("busy"))]);
    assert!(err.contains("not empty"), "{err}");
    // Resuming with another configuration is refused.
    let ds = t.file("ds");
    ok(&["render", t.path.to_str().unwrap(), "--out", &p(&ds), "--per-class", "1", "--profile", "none"]);
    let err = fails(&["render", t.path.to_str().unwrap(), "--out", &p(&ds), "--per-class", "1", "--profile", "none", "--seed", "5", "--resume"]);
    assert!(err.contains("different configuration"), "{err}");
}

#[test]
fn a_full_disk_is_a_clear_error_and_leaves_only_complete_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let mnt = tmp.path().join("tiny");
    std::fs::create_dir(&mnt).unwrap();
    // A 400 KiB filesystem; needs root (CI runs as root). Elsewhere there is nothing to test.
    let mounted = Command::new("mount").args(["-t", "tmpfs", "-o", "size=400k", "tmpfs"]).arg(&mnt).status().is_ok_and(|s| s.success());
    if !mounted {
        eprintln!("skipped: cannot mount a small tmpfs here (needs root)");
        return;
    }
    let dir = mnt.join("ds");
    let out = simgap(&["render", &corridor(), "--per-class", "10", "--size", "160x120", "--with", "depth,masks", "--profile", "none", "--out", &p(&dir)]);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let leftovers: Vec<PathBuf> = walk(&dir).into_iter().filter(|p| p.to_string_lossy().ends_with(".tmp")).collect();
    let recs: Vec<Value> = std::fs::read_to_string(dir.join("manifest.jsonl")).unwrap_or_default().lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let complete = recs.iter().all(|r| r["files"].as_object().unwrap().values().all(|f| std::fs::metadata(dir.join(f["path"].as_str().unwrap())).is_ok_and(|m| m.len() == f["bytes"].as_u64().unwrap())));
    let _ = Command::new("umount").arg(&mnt).status();
    assert!(!out.status.success(), "120 frames with depth and masks cannot fit in 400 KiB");
    assert!(stderr.contains("No space left on device") && stderr.contains(dir.to_str().unwrap()), "{stderr}");
    assert!(leftovers.is_empty(), "half-written files left: {leftovers:?}");
    assert!(complete, "every manifest line must point at complete files");
}

/// Profiles of the closer-twin effects over a plain one, on the yard scene.
const TWIN_PROFILES: &str = r#"
[[randomization]]
name = "plain"
[randomization.camera]
yaw_deg = [-1, 1]

[[randomization]]
name = "occluded"
extends = "plain"
[randomization.occlusion]
strength = 1.0
radius_m = 0.6

[[randomization]]
name = "tiled"
extends = "plain"
[[randomization.retexture]]
material = "ground"
texture = "ceiling_tiles.png"
uv_scale = [0.8333, 0.8333]

[[randomization]]
name = "missing"
extends = "plain"
[[randomization.retexture]]
material = "marble"
texture = "ceiling_tiles.png"
"#;

#[test]
fn twin_profiles_darken_creases_and_retexture_materials() {
    let t = TempScene::new(YARD);
    std::fs::write(t.file("twin.toml"), TWIN_PROFILES).unwrap();
    std::fs::copy(Path::new(env!("CARGO_MANIFEST_DIR")).join("textures/ceiling_tiles.png"), t.file("ceiling_tiles.png")).unwrap();
    let render = |profile: &str| {
        let dir = t.file(profile);
        ok(&["render", t.path.to_str().unwrap(), "--profile", &format!("{}#{profile}", t.file("twin.toml").display()), "--out", &p(&dir)]);
        let mut images: Vec<(String, Vec<u8>)> = records(&dir).iter().map(|r| (r["id"].to_string(), image::open(dir.join(r["files"]["rgb"]["path"].as_str().unwrap())).unwrap().into_rgb8().into_raw())).collect();
        images.sort();
        (images, records(&dir))
    };
    let (plain, plain_recs) = render("plain");
    let (occluded, occluded_recs) = render("occluded");
    // The same poses and draws; occlusion only darkens, and darkens the box's foot somewhere.
    assert_eq!(plain_recs.iter().map(|r| r["pose"].clone()).collect::<Vec<_>>(), occluded_recs.iter().map(|r| r["pose"].clone()).collect::<Vec<_>>());
    let (mut darker, mut total) = (0usize, 0usize);
    for ((_, a), (_, b)) in plain.iter().zip(&occluded) {
        assert!(a.iter().zip(b).all(|(x, y)| y <= x), "occlusion brightened a pixel");
        darker += a.iter().zip(b).filter(|(x, y)| **y + 2 < **x).count();
        total += a.len();
    }
    assert!(darker > 0 && darker < total / 4, "{darker} of {total} channel values darkened by more than 2 codes");
    assert!(occluded_recs.iter().all(|r| r["randomization"]["occlusion"]["strength"] == 1.0));
    // Retexturing the ground with ceiling tiles changes the ground's pixels.
    let (tiled, _) = render("tiled");
    let changed = plain.iter().zip(&tiled).filter(|((_, a), (_, b))| a != b).count();
    assert_eq!(changed, plain.len(), "every frame sees the ground");
    // A material the scene lacks is an error naming it, and writes no dataset.
    let e = fails(&["render", t.path.to_str().unwrap(), "--profile", &format!("{}#missing", t.file("twin.toml").display()), "--out", &p(&t.file("missing"))]);
    assert!(e.contains("marble") && e.contains("missing") && e.contains("ground, paint"), "{e}");
    assert!(!t.file("missing").join("manifest.jsonl").exists());
}
