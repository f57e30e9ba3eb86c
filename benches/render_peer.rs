//! simgap's renderer against a rendering peer on the same CPU, the same geometry, size and
//! outputs: pyrender (PyPI) on Mesa's EGL (llvmpipe) and simgap on lavapipe render a
//! procedural corridor (768 triangles: floor, ceiling, walls, 60 door boxes; written as GLB
//! by `benches/peers/pyrender_corridor.py`, which also times pyrender) at 256², RGB and
//! depth read back, from 100 poses along it; three alternating rounds, medians. The
//! workloads are not identical: simgap shades with its physically based model, a sun with
//! a shadow map and tone mapping, pyrender with its default Phong-style shader and one
//! directional light without shadows.
//!
//!     PYTHON=/path/to/python-with-pyrender cargo bench --bench render_peer
//!
//! Skipped, saying why, when the Python peer cannot run. Not a test: nothing is asserted.

use simgap::render::{Outputs, View};
use simgap::scene::Pose;
use std::process::Command;

const FRAMES: usize = 100;

fn main() {
    let tmp = tempfile::tempdir().unwrap();
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/peers/pyrender_corridor.py");
    let peer = || -> Option<f64> {
        let o = Command::new(&python).arg(script).arg(tmp.path()).arg(FRAMES.to_string()).env("PYOPENGL_PLATFORM", "egl").env("EGL_PLATFORM", "surfaceless").output().ok()?;
        if !o.status.success() {
            eprintln!("skipped: the pyrender peer failed: {}", String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or(""));
            return None;
        }
        let v: serde_json::Value = serde_json::from_slice(o.stdout.split(|&b| b == b'\n').rev().find(|l| !l.is_empty())?).ok()?;
        v["fps"].as_f64()
    };
    let Some(first) = peer() else { return };
    let scene_path = tmp.path().join("corridor.toml");
    std::fs::write(&scene_path, "[scene]\nname = \"peer corridor\"\n\n[[materials]]\nname = \"grey\"\nbase_color = [0.7, 0.7, 0.7]\n\n[[cameras]]\nname = \"cam\"\nresolution = [256, 256]\nhfov_deg = 80\nposition = [0, 1.1, 0]\n\n[[lights]]\nkind = \"sun\"\nazimuth_deg = 0\nelevation_deg = 45\nilluminance = 20000\n\n[[meshes]]\npath = \"corridor.glb\"\nmaterial = \"grey\"\n").unwrap();
    let scene = simgap::scene::load(&scene_path).unwrap();
    let gpu = simgap::render::device::open(None).unwrap();
    let mut renderer = simgap::render::Renderer::new(gpu, &scene).unwrap();
    let base = View::of(scene.camera("cam").unwrap());
    let views: Vec<View> = (0..FRAMES).map(|i| View { pose: Pose::from_ypr_deg(glam::Vec3::new(0.0, 1.1, -0.3 * i as f32), 0.0, 0.0, 0.0), ..base }).collect();
    let outputs = Outputs { depth: true, ..Outputs::RGB };
    // The corridor is in view: the first frame is not one colour and nearly all of it is geometry
    // (the far end is open).
    let f = renderer.render(&views[0], outputs).unwrap();
    assert!(f.rgb.chunks(3).any(|p| p != &f.rgb[..3]), "simgap's frame is uniform: the mesh is not in view");
    let depth = f.depth.as_ref().unwrap();
    assert!(depth.iter().filter(|d| d.is_finite()).count() * 10 > depth.len() * 9, "simgap's frame sees mostly background: the camera is outside the corridor");
    let mut ours = Vec::new();
    let mut theirs = vec![first];
    for round in 0..3 {
        let started = std::time::Instant::now();
        renderer.render_batch(&views, outputs, |_, _| Ok::<_, simgap::render::RenderError>(())).unwrap();
        ours.push(FRAMES as f64 / started.elapsed().as_secs_f64());
        if round < 2 {
            theirs.extend(peer());
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (a, b) = (median(&mut ours.clone()), median(&mut theirs.clone()));
    println!("adapter: {}", renderer.adapter().name);
    println!("| renderer | fps per round | median fps |\n|---|---|---:|");
    println!("| simgap (lavapipe) | {} | {a:.1} |", ours.iter().map(|f| format!("{f:.1}")).collect::<Vec<_>>().join(", "));
    println!("| pyrender (EGL, llvmpipe) | {} | {b:.1} |", theirs.iter().map(|f| format!("{f:.1}")).collect::<Vec<_>>().join(", "));
    println!("simgap / pyrender: {:.2}", a / b);
}
