//! End-to-end training-set rendering: frames/s of `simgap render` for the corridor at
//! 256² (pose planning, randomisation, rendering, sensor model, PNG encoding, atomic
//! writes, manifest), as a ratio to the renderer alone on the same poses in the same run;
//! the speed-up from `--jobs 2`; and peak memory for 1,000 vs 10,000 frames.
//!
//! `cargo bench --bench dataset` (figures recorded in BENCHMARKS.md).

use simgap::dataset::{self, config, Extras, Format, Job, Shard};
use simgap::render::{Outputs, Renderer, View};
use std::path::{Path, PathBuf};
use std::time::Instant;

const FRAMES: u64 = 60;

fn scene_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/office_corridor.toml")
}

fn job<'a>(text: &'a str, out: &Path, per_class: u64, size: u32, jobs: usize, randomised: bool) -> Job<'a> {
    let path = scene_path();
    let scene = simgap::scene::load(&path).expect("scene");
    let cfg = config::load(&path).expect("config");
    let pose_set = cfg.pose_sets.iter().find(|s| s.name == "orientations").expect("orientations").clone().with_per_class(per_class).expect("per class");
    Job {
        scene,
        scene_text: text,
        pose_set,
        profile: randomised.then(|| cfg.profiles[0].clone()),
        seed: 1,
        size: Some((size, size)),
        extras: Extras::default(),
        format: Format::Folder,
        splits: [0.8, 0.1, 0.1],
        shard: Shard::ALL,
        resume: false,
        jobs,
        msaa: 1,
        max_tar_bytes: dataset::run::DEFAULT_TAR_BYTES,
        adapter: None,
        out: out.to_path_buf(),
    }
}

/// Frames/s of a full `render` run into a fresh folder.
fn end_to_end(text: &str, jobs: usize, randomised: bool) -> f64 {
    let dir = tempfile::tempdir().expect("temp dir");
    let t = Instant::now();
    let outcome = dataset::render(job(text, &dir.path().join("ds"), FRAMES / 5, 256, jobs, randomised), |_, _| {}).expect("render");
    outcome.rendered as f64 / t.elapsed().as_secs_f64()
}

/// Frames/s of the renderer alone on the same poses (no randomisation, no writing).
fn renderer_only(text: &str) -> f64 {
    let j = job(text, Path::new("/nonexistent"), FRAMES / 5, 256, 1, false);
    let collider = dataset::collide::Collider::new(&j.scene);
    let cam = j.scene.camera("pinhole").expect("pinhole camera");
    let views: Vec<View> = (0..FRAMES).map(|i| View { pose: j.pose_set.frame(1, i, &collider).expect("pose").pose, intrinsics: cam.intrinsics.resized(256, 256), exposure_ev100: cam.exposure_ev100 }).collect();
    let mut renderer = Renderer::new(simgap::render::device::open(None).expect("adapter"), &j.scene).expect("renderer");
    renderer.render(&views[0], Outputs::RGB).expect("warm-up");
    let t = Instant::now();
    renderer.render_batch(&views, Outputs::RGB, |_, f| {
        let _: () = drop(f);
        Ok::<_, simgap::render::RenderError>(())
    }).expect("batch");
    FRAMES as f64 / t.elapsed().as_secs_f64()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Peak resident memory (MiB) of `simgap render` for `frames` frames at 64², sampled from
/// /proc while it runs.
fn peak_rss_mib(frames: u64) -> f64 {
    let dir = tempfile::tempdir().expect("temp dir");
    let exe = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/release/simgap");
    let mut child = std::process::Command::new(exe)
        .args(["render", scene_path().to_str().unwrap(), "--poses", "orientations", "--per-class", &(frames / 5).to_string(), "--size", "64x64", "--out"])
        .arg(dir.path().join("ds"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("run target/release/simgap (cargo build --release first)");
    let status = format!("/proc/{}/status", child.id());
    let mut peak = 0u64;
    while child.try_wait().expect("wait").is_none() {
        if let Ok(s) = std::fs::read_to_string(&status) {
            if let Some(kb) = s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<u64>().ok()) {
                peak = peak.max(kb);
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(25));
    }
    peak as f64 / 1024.0
}

fn main() {
    let text = std::fs::read_to_string(scene_path()).expect("scene text");
    println!("office_corridor, pose set `orientations`, pinhole 256², {FRAMES} frames per run, medians of 3 alternating runs");
    let (mut r, mut e0, mut e1, mut e2) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..3 {
        r.push(renderer_only(&text));
        e0.push(end_to_end(&text, 1, false));
        e1.push(end_to_end(&text, 1, true));
        e2.push(end_to_end(&text, 2, true));
    }
    let (r, e0, e1, e2) = (median(r), median(e0), median(e1), median(e2));
    println!("{:<48} {:>8.1} frames/s", "renderer only (RGB, no writing)", r);
    println!("{:<48} {:>8.1} frames/s  ratio {:.3}", "simgap render, no randomisation, --jobs 1", e0, e0 / r);
    println!("{:<48} {:>8.1} frames/s  ratio {:.3}", "simgap render, default profile, --jobs 1", e1, e1 / r);
    println!("{:<48} {:>8.1} frames/s  ratio {:.3}  speed-up from --jobs 2: {:.2}x", "simgap render, default profile, --jobs 2", e2, e2 / r, e2 / e1);
    let (small, large) = (peak_rss_mib(1_000), peak_rss_mib(10_000));
    println!("peak RSS, 64², 1,000 frames: {small:.1} MiB; 10,000 frames: {large:.1} MiB (ratio {:.3})", large / small);
}
