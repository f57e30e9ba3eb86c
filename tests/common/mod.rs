//! Helpers shared by the integration tests: scenes written to temporary folders, one
//! lavapipe device per test, and pixel lookups by projected 3D point.
#![allow(dead_code)] // each test binary uses its own subset

use glam::Vec3;
use simgap::render::{Frame, Outputs, Renderer, View};
use simgap::scene::{Intrinsics, Pose, Scene};
use std::path::{Path, PathBuf};

/// A scene file written into its own temporary folder (assets can be put beside it).
pub struct TempScene {
    /// Keeps the folder alive.
    pub dir: tempfile::TempDir,
    /// The scene file.
    pub path: PathBuf,
}

impl TempScene {
    /// Writes `toml` as `scene.toml` in a new folder.
    pub fn new(toml: &str) -> Self {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("scene.toml");
        std::fs::write(&path, toml).expect("write scene");
        TempScene { dir, path }
    }

    /// A path beside the scene file.
    pub fn file(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// Loads the scene, panicking with its error.
    pub fn load(&self) -> Scene {
        simgap::scene::load(&self.path).unwrap_or_else(|e| panic!("{e}"))
    }
}

/// A renderer for `scene` on the default adapter.
pub fn renderer(scene: &Scene) -> Renderer {
    let gpu = simgap::render::device::open(None).expect("a Vulkan adapter (install mesa-vulkan-drivers)");
    Renderer::new(gpu, scene).expect("renderer")
}

/// Renders every output of `camera` (by name).
pub fn render_camera(renderer: &mut Renderer, scene: &Scene, camera: &str) -> Frame {
    let cam = scene.camera(camera).unwrap_or_else(|| panic!("no camera {camera}"));
    renderer.render(&View::of(cam), Outputs::ALL).expect("render")
}

/// The pixel (column, row) that world point `p` projects to, if inside the image.
pub fn pixel_of(k: &Intrinsics, pose: &Pose, p: Vec3) -> Option<(u32, u32)> {
    let uv = k.project(pose.to_camera(p))?;
    (uv.x >= 0.0 && uv.y >= 0.0 && uv.x < k.width as f32 && uv.y < k.height as f32).then_some((uv.x as u32, uv.y as u32))
}

/// Row-major index of a pixel.
pub fn idx(frame: &Frame, (x, y): (u32, u32)) -> usize {
    (y * frame.width + x) as usize
}

/// Mean Rec. 709 luma (0..255) of the (2r+1)² patch around a pixel.
pub fn patch_luma(frame: &Frame, (x, y): (u32, u32), r: i32) -> f32 {
    let mut sum = 0.0;
    let mut n = 0.0;
    for dy in -r..=r {
        for dx in -r..=r {
            let (px, py) = (x as i32 + dx, y as i32 + dy);
            if px >= 0 && py >= 0 && (px as u32) < frame.width && (py as u32) < frame.height {
                let c = frame.rgb_at(px as u32, py as u32);
                sum += 0.2126 * c[0] as f32 + 0.7152 * c[1] as f32 + 0.0722 * c[2] as f32;
                n += 1.0;
            }
        }
    }
    sum / n
}

/// Mean luma of a whole frame.
pub fn mean_luma(frame: &Frame) -> f32 {
    let n = (frame.width * frame.height) as f32;
    frame.rgb.chunks_exact(3).map(|c| 0.2126 * c[0] as f32 + 0.7152 * c[1] as f32 + 0.0722 * c[2] as f32).sum::<f32>() / n
}

/// The shipped scenes folder.
pub fn scenes_dir() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes"))
}

/// Renders the corridor's `orientations` pose set once (5 classes) at `size`².
pub fn rendered_orientations(per_class: u32, size: u32) -> PathBuf {
    use std::process::Command;
    use std::sync::OnceLock;
    static DIRS: OnceLock<std::sync::Mutex<std::collections::HashMap<(u32, u32), PathBuf>>> = OnceLock::new();
    let dirs = DIRS.get_or_init(Default::default);
    let mut map = dirs.lock().unwrap();
    map.entry((per_class, size))
        .or_insert_with(|| {
            let dir = std::env::temp_dir().join(format!("simgap-train-test-{}-{per_class}-{size}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/office_corridor.toml");
            let out = Command::new(env!("CARGO_BIN_EXE_simgap"))
                .args(["render", scene.to_str().unwrap(), "--poses", "orientations", "--per-class", &per_class.to_string(), "--size", &format!("{size}x{size}"), "--seed", "3", "--out"])
                .arg(&dir)
                .output()
                .unwrap();
            assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
            dir
        })
        .clone()
}

/// The micro-ViL recipe the training tests share: `epochs` epochs at `size`², lr 2e-3, no
/// flips (they would swap left and right orientations), seed 1.
pub fn micro_recipe(data: &Path, size: usize, epochs: u64) -> simgap::train::Recipe {
    let set = simgap::train::data::ImageSet::open(data).unwrap();
    let mut r = simgap::train::Recipe::paper("vil-micro", set.classes, size, data.to_path_buf());
    r.epochs = epochs;
    r.warmup_epochs = 1;
    r.lr = 2e-3;
    r.augment.flip = false; // flips would swap left and right orientations
    r.seed = 1;
    r
}

/// Trains `recipe` into `run` and stops it in the middle of epoch `epoch`: a panic from the
/// step callback unwinds like a kill after epoch `epoch − 1`'s checkpoint.
pub fn train_stopped_in_epoch(recipe: &simgap::train::Recipe, run: &Path, epoch: u64) {
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        simgap::train::train(recipe, run, false, |e, done, _| assert!(!(e == epoch && done == 1), "stopped"), |_| {}).unwrap();
    }));
    assert!(outcome.is_err(), "the run ended before epoch {epoch}");
}

/// Runs `runs` commands made by `command` (given the attempt number) one after the other,
/// each killed with SIGKILL after a delay drawn from `delay_ms` by a generator seeded with
/// `seed` unless it has ended by then; returns how many were killed.
pub fn sigkill_at_random_moments(runs: usize, delay_ms: std::ops::Range<u64>, seed: u64, command: impl FnMut(usize) -> std::process::Command) -> usize {
    sigkill_after_progress(runs, delay_ms, seed, None, command)
}

/// [`sigkill_at_random_moments`], the delay counted from when `progress` (a count of
/// finished work the run writes, e.g. epochs logged) has risen since the command started, or
/// from the start with None: a killed run then always has made progress, and the kill does
/// not depend on how fast this machine is at the moment.
pub fn sigkill_after_progress(runs: usize, delay_ms: std::ops::Range<u64>, seed: u64, progress: Option<&dyn Fn() -> usize>, mut command: impl FnMut(usize) -> std::process::Command) -> usize {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let mut kills = 0;
    for attempt in 0..runs {
        let before = progress.map(|p| p());
        let mut child = command(attempt).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
        if let (Some(p), Some(before)) = (progress, before) {
            while p() <= before && child.try_wait().unwrap().is_none() {
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(rng.random_range(delay_ms.clone())));
        if child.try_wait().unwrap().is_none() {
            child.kill().unwrap(); // SIGKILL
            kills += 1;
        }
        child.wait().unwrap();
    }
    kills
}
