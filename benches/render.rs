//! Frames per second for `scenes/office_corridor.toml` at 128², 256² and 512², RGB only
//! and RGB + depth + ids, against a ceiling measured in the same run: a trivial
//! full-screen shader writing the same targets with the same readback.
//!
//! `cargo bench --bench render` prints divan's table (one item = one frame; divan shows
//! items/s), then a scene/ceiling summary measured by alternating the two so that machine
//! noise hits both alike. Figures and the machine are recorded in BENCHMARKS.md.

use divan::counter::ItemsCount;
use divan::Bencher;
use simgap::render::{Outputs, Renderer, View};
use simgap::scene::{Intrinsics, Scene};
use std::path::Path;
use std::time::Instant;

/// Frames per measured batch (several readbacks in flight, as in dataset rendering).
const BATCH: usize = 24;
const SIZES: [u32; 3] = [128, 256, 512];

fn setup() -> (Scene, Renderer) {
    // From the working directory where it has the scene (cargo runs benches in the crate's
    // root; deploy/gpu/check.sh runs a carried build in a checkout elsewhere), else from
    // where the crate was built.
    let shipped = Path::new("scenes/office_corridor.toml");
    let path = if shipped.exists() { shipped.to_path_buf() } else { Path::new(env!("CARGO_MANIFEST_DIR")).join(shipped) };
    let scene = simgap::scene::load(&path).expect("the shipped scene loads");
    let gpu = simgap::render::device::open(None).expect("a Vulkan adapter (see README)");
    let renderer = Renderer::new(gpu, &scene).expect("renderer");
    (scene, renderer)
}

fn views(scene: &Scene, size: u32) -> Vec<View> {
    let cam = scene.camera("pinhole").expect("the corridor has a pinhole camera");
    vec![View { intrinsics: Intrinsics::pinhole_hfov(size, size, 80.0), ..View::of(cam) }; BATCH]
}

fn run(bencher: Bencher, size: u32, outputs: Outputs, ceiling: bool) {
    let (scene, mut renderer) = setup();
    renderer.set_benchmark_ceiling(ceiling);
    let views = views(&scene, size);
    renderer.render(&views[0], outputs).expect("warm-up frame");
    bencher.counter(ItemsCount::new(BATCH)).bench_local(|| {
        renderer.render_batch(&views, outputs, |_, f| {
            let _: () = drop(divan::black_box(f));
            Ok::<_, simgap::render::RenderError>(())
        }).expect("batch");
    });
}

/// Scene, RGB only.
#[divan::bench(args = SIZES, sample_count = 10)]
fn scene_rgb(bencher: Bencher, size: u32) {
    run(bencher, size, Outputs::RGB, false);
}

/// Scene, RGB + depth + semantic/instance ids.
#[divan::bench(args = SIZES, sample_count = 10)]
fn scene_rgb_depth_ids(bencher: Bencher, size: u32) {
    run(bencher, size, Outputs { depth: true, normals: false, ids: true }, false);
}

/// Ceiling, RGB + depth + ids readback.
#[divan::bench(args = SIZES, sample_count = 10)]
fn ceiling_rgb_depth_ids(bencher: Bencher, size: u32) {
    run(bencher, size, Outputs { depth: true, normals: false, ids: true }, true);
}

fn fps(renderer: &mut Renderer, views: &[View], outputs: Outputs) -> f64 {
    let t = Instant::now();
    renderer.render_batch(views, outputs, |_, f| {
        let _: () = drop(f);
        Ok::<_, simgap::render::RenderError>(())
    }).expect("batch");
    views.len() as f64 / t.elapsed().as_secs_f64()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    divan::main();
    let (scene, mut renderer) = setup();
    println!("\nscene/ceiling (median of 7 alternating batches of {BATCH} frames; adapter {})", renderer.adapter().name);
    println!("{:>6} {:>16} {:>12} {:>12} {:>7}", "size", "outputs", "scene fps", "ceiling fps", "ratio");
    for size in SIZES {
        let views = views(&scene, size);
        for (name, outputs) in [("rgb", Outputs::RGB), ("rgb+depth+ids", Outputs { depth: true, normals: false, ids: true })] {
            let (mut s, mut c) = (Vec::new(), Vec::new());
            for ceiling in [false, true] {
                renderer.set_benchmark_ceiling(ceiling);
                renderer.render(&views[0], outputs).expect("warm-up frame");
            }
            for _ in 0..7 {
                renderer.set_benchmark_ceiling(false);
                s.push(fps(&mut renderer, &views, outputs));
                renderer.set_benchmark_ceiling(true);
                c.push(fps(&mut renderer, &views, outputs));
            }
            let (s, c) = (median(s), median(c));
            println!("{:>6} {:>16} {:>12.1} {:>12.1} {:>7.3}", format!("{size}²"), name, s, c, s / c);
        }
    }
}
