//! Feature distillation (`simgap distill`, `train::distill`): the student comes to
//! reproduce the teacher's grid descriptor, on the frames it learnt from and on frames it
//! did not see, and a stopped or killed run resumes to the same weights bit for bit.

mod common;

use simgap::train::distill::{agreement, distill, DistillRecipe};
use std::path::{Path, PathBuf};

/// A teacher: an EfficientNet-Lite0 at random weights (seed 5), saved as a checkpoint.
/// Random convolutional features still have the structure a student must learn to copy.
fn teacher(dir: &Path) -> PathBuf {
    let m = simgap::model::build("efficientnet-lite0", 1000, simgap::model::InputSize { width: 64, height: 48 }, 5, &candle_core::Device::Cpu).unwrap();
    let path = dir.join("teacher.safetensors");
    m.params().save(&path).unwrap();
    path
}

fn recipe(images: Vec<PathBuf>, teacher: PathBuf, epochs: u64) -> DistillRecipe {
    DistillRecipe {
        student: "vil-micro".into(),
        size: simgap::model::InputSize::square(32),
        teacher,
        teacher_block: 12,
        teacher_size: simgap::model::InputSize { width: 64, height: 48 },
        images,
        epochs,
        batch: 8,
        lr: 2e-3,
        warmup_epochs: 1,
        seed: 3,
    }
}

fn cosines(run: &Path) -> Vec<f64> {
    std::fs::read_to_string(run.join("distill.jsonl")).unwrap().lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["cosine"].as_f64().unwrap()).collect()
}

#[test]
fn the_student_comes_to_reproduce_the_teacher_and_a_stopped_run_resumes_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let data = common::rendered_orientations(6, 32);
    let set = simgap::train::data::ImageSet::open(&data).unwrap();
    let (seen, unseen): (Vec<PathBuf>, Vec<PathBuf>) = (set.split("train").into_iter().map(|s| s.path).collect(), set.split("test").into_iter().chain(set.split("val")).map(|s| s.path).collect());
    assert!(seen.len() >= 12 && !unseen.is_empty(), "{} / {}", seen.len(), unseen.len());
    let r = recipe(seen.clone(), teacher(tmp.path()), 12);
    let whole = tmp.path().join("whole");
    let state = distill(&r, &whole, false, |_| {}).unwrap();
    assert_eq!((state.epoch, state.step), (12, 12 * seen.len().div_ceil(8) as u64));
    // The mean cell cosine with the teacher climbs, on the frames it learnt from…
    let c = cosines(&whole);
    assert_eq!(c.len(), 12);
    assert!(c[11] > c[0] + 0.2 && c[11] > 0.6, "cell cosine by epoch: {c:?}");
    // …and on frames it never saw, far above a student at its initial weights.
    let learnt = agreement(&r, &whole, &unseen).unwrap();
    let untrained = tmp.path().join("untrained");
    let zero = recipe(seen.clone(), r.teacher.clone(), 1);
    distill(&DistillRecipe { lr: 1e-12, ..zero.clone() }, &untrained, false, |_| {}).unwrap();
    let initial = agreement(&DistillRecipe { lr: 1e-12, ..zero }, &untrained, &unseen).unwrap();
    assert!(learnt > initial + 0.2, "unseen frames: {initial:.3} at the start, {learnt:.3} distilled");
    // Stopped after epoch 5's checkpoint (a panic unwinds like a kill), then resumed.
    let stopped = tmp.path().join("stopped");
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| distill(&r, &stopped, false, |e| assert!(e.epoch != 5, "stopped")).unwrap()));
    assert!(outcome.is_err());
    assert_eq!(cosines(&stopped).len(), 5);
    // Without --resume the run refuses to start over on top of the one it finds.
    let err = distill(&r, &stopped, false, |_| {}).unwrap_err().to_string();
    assert!(err.contains("already holds a distillation"), "{err}");
    let mut epochs = Vec::new();
    distill(&r, &stopped, true, |e| epochs.push(e.epoch)).unwrap();
    assert_eq!(epochs, (6..=12).collect::<Vec<_>>());
    assert_eq!(std::fs::read(whole.join("student.safetensors")).unwrap(), std::fs::read(stopped.join("student.safetensors")).unwrap(), "resumed weights equal the uninterrupted run's");
    assert_eq!(cosines(&whole), cosines(&stopped));
    // Another recipe does not resume this run.
    let err = distill(&DistillRecipe { lr: 1e-3, ..r.clone() }, &stopped, true, |_| {}).unwrap_err().to_string();
    assert!(err.contains("different recipe"), "{err}");
}

#[test]
fn a_killed_distillation_resumes_to_the_same_weights_and_bad_input_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let data = common::rendered_orientations(6, 32);
    let teacher = teacher(tmp.path());
    let run = |out: &Path| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_simgap"));
        c.args(["distill", "--renders", data.to_str().unwrap(), "--teacher", teacher.to_str().unwrap(), "--teacher-size", "64x48", "--size", "32", "--epochs", "60", "--batch", "8", "--seed", "3", "--resume", "--out", out.to_str().unwrap()]);
        c
    };
    let whole = tmp.path().join("whole");
    assert!(run(&whole).output().unwrap().status.success());
    let killed = tmp.path().join("killed");
    let kills = common::sigkill_at_random_moments(6, 30..900, 11, |_| run(&killed));
    assert!(kills >= 1, "no run was killed; the moments are too late");
    let o = run(&killed).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read(whole.join("student.safetensors")).unwrap(), std::fs::read(killed.join("student.safetensors")).unwrap(), "after {kills} kills");
    // Bad input: no images, a teacher that is not a checkpoint, a block the teacher lacks.
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let err = |args: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_simgap")).arg("distill").args(args).args(["--out", tmp.path().join("bad").to_str().unwrap()]).output().unwrap();
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let e = err(&["--real", empty.to_str().unwrap(), "--teacher", teacher.to_str().unwrap()]);
    assert!(e.contains("no image frames") || e.contains("needs images"), "{e}");
    let junk = tmp.path().join("junk.safetensors");
    std::fs::write(&junk, b"not a checkpoint").unwrap();
    let e = err(&["--renders", data.to_str().unwrap(), "--teacher", junk.to_str().unwrap()]);
    assert!(e.contains("junk.safetensors"), "{e}");
    let e = err(&["--renders", data.to_str().unwrap(), "--teacher-block", "16"]);
    assert!(e.contains("--teacher-block 16"), "{e}");
}
