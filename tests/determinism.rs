//! Determinism: the same scene and pose render byte-identical twice in one process and
//! across two processes on the same machine.

mod common;
use common::*;
use simgap::render::{Outputs, View};
use simgap::scene::Intrinsics;
use std::process::Command;

#[test]
fn same_view_twice_in_one_process_is_byte_identical() {
    let scene = simgap::scene::load(&scenes_dir().join("office_corridor.toml")).unwrap();
    let mut r = renderer(&scene);
    let cam = scene.camera("pinhole").unwrap();
    let view = View { intrinsics: Intrinsics::pinhole_hfov(96, 96, 80.0), ..View::of(cam) };
    let other = View { pose: scene.camera("junction").unwrap().pose, ..view };
    let a = r.render(&view, Outputs::ALL).unwrap();
    // Something else in between, in a batch, must not leak into the next frame.
    let mut batch = Vec::new();
    r.render_batch(&[other, view, other], Outputs::ALL, |i, f| {
        let _: () = batch.push((i, f));
        Ok::<_, simgap::render::RenderError>(())
    }).unwrap();
    assert_eq!(batch.iter().map(|(i, _)| *i).collect::<Vec<_>>(), [0, 1, 2], "frames come back in order");
    assert_eq!(a, batch[1].1);
    assert_ne!(a.rgb, batch[0].1.rgb);
    // Depth compared by bits (+∞ background included).
    let bits = |f: &simgap::render::Frame| f.depth.as_ref().unwrap().iter().map(|d| d.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a), bits(&batch[1].1));
}

#[test]
fn fewer_outputs_after_more_read_back_the_same_pixels() {
    // A readback buffer sized for every output is kept for a later RGB-only frame; only
    // the bytes that frame maps may be read (this failed with a wgpu validation error).
    let scene = simgap::scene::load(&scenes_dir().join("office_corridor.toml")).unwrap();
    let mut r = renderer(&scene);
    let view = View { intrinsics: Intrinsics::pinhole_hfov(64, 48, 80.0), ..View::of(scene.camera("pinhole").unwrap()) };
    let all = r.render(&view, Outputs::ALL).unwrap();
    let rgb = r.render(&view, Outputs::RGB).unwrap();
    assert_eq!(rgb.rgb, all.rgb);
    assert!(rgb.depth.is_none() && rgb.instance.is_none());
}

#[test]
fn same_view_in_two_processes_writes_identical_files() {
    let dir = tempfile::tempdir().unwrap();
    let scene = scenes_dir().join("office_corridor.toml");
    for run in ["a", "b"] {
        let status = Command::new(env!("CARGO_BIN_EXE_simgap"))
            .args(["preview"])
            .arg(&scene)
            .args(["--camera", "fisheye", "--out"])
            .arg(dir.path().join(run).join("view.png"))
            .env("XDG_RUNTIME_DIR", dir.path())
            .status()
            .unwrap();
        assert!(status.success());
    }
    for file in ["view.png", "view.depth.exr", "view.normals.png", "view.semantic.png", "view.instance.png", "view.camera.json"] {
        let a = std::fs::read(dir.path().join("a").join(file)).unwrap();
        let b = std::fs::read(dir.path().join("b").join(file)).unwrap();
        assert!(a == b, "{file} differs between processes");
    }
}
