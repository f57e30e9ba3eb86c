//! Training: a micro ViL learns the corridor's orientation classes from a rendered set;
//! a killed run resumes bit for bit (SIGKILL at random points included), a damaged last
//! checkpoint is found by its hashes and the one before it resumes; fine-tuning leaves frozen layers bit-identical.

mod common;
use common::{micro_recipe as recipe, rendered_orientations as rendered, sigkill_after_progress, train_stopped_in_epoch};
use simgap::model::Params;
use simgap::train::{self, data::ImageSet};
use std::path::Path;
use std::process::Command;

#[test]
fn a_micro_vil_learns_orientations_well_above_chance() {
    let data = rendered(40, 64);
    let run = tempfile::tempdir().unwrap();
    let r = recipe(&data, 64, 14);
    let state = train::train(&r, run.path(), false, |_, _, _| {}, |_| {}).unwrap();
    assert_eq!(state.epoch, 14);
    let set = ImageSet::open(&data).unwrap();
    let mut held_out = set.split("val");
    held_out.extend(set.split("test"));
    assert!(held_out.len() >= 15, "held-out split too small: {}", held_out.len());
    let (_, m) = train::load_run(run.path(), "best", &candle_core::Device::Cpu).unwrap();
    let acc = train::accuracy(m.as_ref(), held_out.clone(), 16).unwrap();
    // Five classes: chance is 0.2. Measured here: about 0.7.
    assert!(acc >= 0.45, "held-out accuracy {acc:.3} on {} images", held_out.len());
    let lines = std::fs::read_to_string(run.path().join("metrics.jsonl")).unwrap();
    let metrics: Vec<train::EpochMetrics> = lines.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(metrics.len(), 14);
    assert!(metrics.last().unwrap().train_loss < metrics[0].train_loss, "training loss must fall");
    assert!(metrics[0].lr > metrics.last().unwrap().lr, "cosine decay");
}

fn bytes(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn a_killed_run_resumes_bit_for_bit() {
    let data = rendered(8, 32);
    let r = recipe(&data, 32, 3);
    let (straight, killed) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    train::train(&r, straight.path(), false, |_, _, _| {}, |_| {}).unwrap();
    // Stop in the middle of epoch 2 (a panic unwinds like a kill after epoch 1's checkpoint).
    train_stopped_in_epoch(&r, killed.path(), 2);
    let state: train::State = serde_json::from_str(&std::fs::read_to_string(killed.path().join("checkpoint/state.json")).unwrap()).unwrap();
    assert_eq!(state.epoch, 1);
    assert!(train::train(&r, killed.path(), false, |_, _, _| {}, |_| {}).is_err(), "a run folder is not reused without --resume");
    train::train(&r, killed.path(), true, |_, _, _| {}, |_| {}).unwrap();
    assert!(bytes(&straight.path().join("last.safetensors")) == bytes(&killed.path().join("last.safetensors")), "resumed weights must be bit-identical");
    assert!(bytes(&straight.path().join("checkpoint/optimizer.safetensors")) == bytes(&killed.path().join("checkpoint/optimizer.safetensors")));
    assert_eq!(metrics_without_timings(straight.path()), metrics_without_timings(killed.path()));
}

/// The metrics of a run without its timings.
fn metrics_without_timings(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().lines().map(|l| {
        let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
        v.as_object_mut().unwrap().remove("images_per_s");
        v.as_object_mut().unwrap().remove("seconds");
        v
    }).collect()
}

#[test]
fn sigkill_at_random_points_then_resume_ends_bit_for_bit() {
    // `simgap train` killed with SIGKILL at seeded random moments (mid-epoch, mid-checkpoint
    // write when the draw falls there), resumed each time, ends with the weights, optimiser
    // and metrics of an uninterrupted run.
    let data = rendered(8, 32);
    let args = |out: &Path| -> Vec<String> {
        ["train", "--data", data.to_str().unwrap(), "--model", "vil-micro", "--epochs", "5", "--size", "32", "--lr", "2e-3", "--warmup", "1", "--no-flip", "--seed", "1", "--out", out.to_str().unwrap()].into_iter().map(String::from).collect()
    };
    let (straight, killed) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let started = std::time::Instant::now();
    let o = Command::new(env!("CARGO_BIN_EXE_simgap")).args(args(straight.path())).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let full = started.elapsed().as_millis() as u64;
    // Each run is killed within an epoch's time of finishing one more epoch (mid-epoch, or
    // mid-checkpoint write when the draw falls there): five epochs give room for four kills.
    let epochs_logged = || std::fs::read_to_string(killed.path().join("metrics.jsonl")).map_or(0, |t| t.lines().count());
    let kills = sigkill_after_progress(6, 0..(full / 5).max(5), 7, Some(&epochs_logged), |attempt| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_simgap"));
        c.args(args(killed.path()));
        if attempt > 0 {
            c.arg("--resume");
        }
        c
    });
    assert!(kills >= 3, "only {kills} of 6 runs were still running when killed");
    let o = Command::new(env!("CARGO_BIN_EXE_simgap")).args(args(killed.path())).arg("--resume").output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for file in ["last.safetensors", "best.safetensors", "checkpoint/optimizer.safetensors", "checkpoint/weights.safetensors"] {
        assert!(bytes(&straight.path().join(file)) == bytes(&killed.path().join(file)), "{file} after {kills} kills must be bit-identical");
    }
    assert_eq!(metrics_without_timings(straight.path()), metrics_without_timings(killed.path()));
}

#[test]
fn a_damaged_last_checkpoint_is_found_and_the_one_before_resumes() {
    let data = rendered(8, 32);
    let r = recipe(&data, 32, 4);
    let (straight, killed) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    train::train(&r, straight.path(), false, |_, _, _| {}, |_| {}).unwrap();
    // Stopped in epoch 4: checkpoints after epochs 3 (checkpoint/) and 2 (checkpoint.prev/).
    let stop = |run: &Path| train_stopped_in_epoch(&r, run, 4);
    stop(killed.path());
    let weights = killed.path().join("checkpoint/weights.safetensors");
    let mut b = bytes(&weights);
    let at = b.len() - 5;
    b[at] ^= 0x10; // one bit of a weight: still a readable safetensors file
    std::fs::write(&weights, &b).unwrap();
    train::train(&r, killed.path(), true, |_, _, _| {}, |_| {}).unwrap();
    assert!(bytes(&straight.path().join("last.safetensors")) == bytes(&killed.path().join("last.safetensors")), "resumed from epoch 2, bit-identical");
    assert_eq!(metrics_without_timings(straight.path()), metrics_without_timings(killed.path()));
    // Both damaged: a clear error naming the files.
    let again = tempfile::tempdir().unwrap();
    stop(again.path());
    for dir in ["checkpoint", "checkpoint.prev"] {
        let p = again.path().join(dir).join("optimizer.safetensors");
        let mut b = bytes(&p);
        b.truncate(b.len() / 2);
        std::fs::write(&p, &b).unwrap();
    }
    let e = train::train(&r, again.path(), true, |_, _, _| {}, |_| {}).unwrap_err().to_string();
    assert!(e.contains("no complete checkpoint") && e.contains("checkpoint.prev/optimizer.safetensors") && e.contains("SHA-256"), "{e}");
}

/// A folder of unlabelled "target" frames unlike the renders (warm gradients).
fn target_folder() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for i in 0..6u32 {
        image::RgbImage::from_fn(40, 30, |x, y| image::Rgb([(120 + 3 * x + i * 10).min(255) as u8, (60 + 2 * y) as u8, (20 + i * 5) as u8])).save(dir.path().join(format!("{i}.png"))).unwrap();
    }
    dir
}

fn align(method: train::adapt::align::AlignMethod, target: &Path) -> Option<train::adapt::align::AlignConfig> {
    Some(train::adapt::align::AlignConfig { method, target: target.to_path_buf(), weight: 1.0, on: train::metric::Descriptor::Embedding, max_frames: 64 })
}

#[test]
fn feature_level_terms_join_the_loss_and_a_dann_run_resumes_bit_for_bit() {
    use train::adapt::align::AlignMethod;
    let data = rendered(8, 32);
    let target = target_folder();
    let first_loss = |method: Option<AlignMethod>| {
        let run = tempfile::tempdir().unwrap();
        let mut r = recipe(&data, 32, 1);
        r.align = method.and_then(|m| align(m, target.path()));
        train::train(&r, run.path(), false, |_, _, _| {}, |_| {}).unwrap();
        let line = std::fs::read_to_string(run.path().join("metrics.jsonl")).unwrap();
        serde_json::from_str::<train::EpochMetrics>(line.lines().next().unwrap()).unwrap().train_loss
    };
    let plain = first_loss(None);
    // Each term is positive (a covariance distance, a logistic loss near ln 2, an entropy
    // near ln 5 for an untrained head), so the first epoch's loss rises by it.
    for (method, least) in [(AlignMethod::Coral, 1e-6), (AlignMethod::Dann, 0.3), (AlignMethod::Entropy, 0.3)] {
        let with = first_loss(Some(method));
        assert!(with > plain + least, "{method:?}: classification {plain}, with the term {with}");
    }
    // DANN's classifier is checkpointed with the model: a killed run resumes bit for bit.
    let mut r = recipe(&data, 32, 3);
    r.align = align(AlignMethod::Dann, target.path());
    let (straight, killed) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    train::train(&r, straight.path(), false, |_, _, _| {}, |_| {}).unwrap();
    train_stopped_in_epoch(&r, killed.path(), 2);
    assert!(killed.path().join("checkpoint/align.safetensors").exists());
    train::train(&r, killed.path(), true, |_, _, _| {}, |_| {}).unwrap();
    assert!(bytes(&straight.path().join("last.safetensors")) == bytes(&killed.path().join("last.safetensors")), "resumed weights must be bit-identical");
    assert!(bytes(&straight.path().join("checkpoint/align.safetensors")) == bytes(&killed.path().join("checkpoint/align.safetensors")));
    // A target folder without images is an error naming it.
    let empty = tempfile::tempdir().unwrap();
    r.align = align(AlignMethod::Coral, empty.path());
    let err = train::train(&r, tempfile::tempdir().unwrap().path(), false, |_, _, _| {}, |_| {}).unwrap_err().to_string();
    assert!(err.contains("no images") && err.contains(&empty.path().display().to_string()), "{err}");
}

#[test]
fn adabn_changes_only_the_batch_norm_statistics_of_a_trained_resnet() {
    let data = rendered(8, 32);
    let target = target_folder();
    let run_with = |method: Option<train::adapt::align::AlignMethod>| {
        let run = tempfile::tempdir().unwrap();
        let mut r = recipe(&data, 32, 1);
        r.model = "resnet-micro".into();
        r.align = method.and_then(|m| align(m, target.path()));
        train::train(&r, run.path(), false, |_, _, _| {}, |_| {}).unwrap();
        let tensors = |name: &str| Params::read_safetensors(&run.path().join(name), &candle_core::Device::Cpu).unwrap();
        (tensors("best.safetensors"), tensors("last.safetensors"))
    };
    let (plain, _) = run_with(None);
    let (adapted_best, adapted_last) = run_with(Some(train::adapt::align::AlignMethod::Adabn));
    let same = |a: &candle_core::Tensor, b: &candle_core::Tensor| a.flatten_all().unwrap().to_vec1::<f32>().unwrap() == b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let mut statistics = 0;
    for (name, t) in &plain {
        if simgap::model::params::is_buffer(name) {
            statistics += 1;
            assert!(!same(t, &adapted_best[name]), "{name}: re-estimated on the target");
            assert!(same(&adapted_best[name], &adapted_last[name]), "{name}: best and last re-estimated alike");
        } else {
            assert!(same(t, &adapted_best[name]), "{name}: AdaBN trains nothing");
        }
    }
    assert!(statistics >= 10, "{statistics}");
}

#[test]
fn fine_tuning_leaves_frozen_layers_bit_identical() {
    let data = rendered(8, 32);
    let base = tempfile::tempdir().unwrap();
    train::train(&recipe(&data, 32, 1), base.path(), false, |_, _, _| {}, |_| {}).unwrap();
    let mut ft = train::finetune_recipe(base.path(), &data, "1", 2, 5e-3).unwrap();
    ft.warmup_epochs = 0;
    assert!(ft.frozen.contains(&"blocks.0.".to_string()) && ft.frozen.contains(&"patch_embed.".to_string()));
    let tuned = tempfile::tempdir().unwrap();
    train::train(&ft, tuned.path(), false, |_, _, _| {}, |_| {}).unwrap();
    let before = Params::read_safetensors(&base.path().join("best.safetensors"), &candle_core::Device::Cpu).unwrap();
    let after = Params::read_safetensors(&tuned.path().join("last.safetensors"), &candle_core::Device::Cpu).unwrap();
    let optimizer = Params::read_safetensors(&tuned.path().join("checkpoint/optimizer.safetensors"), &candle_core::Device::Cpu).unwrap();
    let (mut frozen, mut changed) = (0, 0);
    for (name, t) in &before {
        let same = t.flatten_all().unwrap().to_vec1::<f32>().unwrap() == after[name].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        if ft.frozen.iter().any(|p| name.starts_with(p.as_str())) {
            assert!(same, "frozen {name} changed");
            assert!(!optimizer.contains_key(&format!("m.{name}")), "frozen {name} has optimiser state");
            frozen += 1;
        } else if same {
            panic!("trainable {name} did not change");
        } else {
            changed += 1;
        }
    }
    assert!(frozen > 10 && changed > 10, "{frozen} frozen, {changed} changed");
}

#[test]
fn train_init_starts_from_a_checkpoint_with_a_new_head() {
    let data = rendered(8, 32);
    let dir = tempfile::tempdir().unwrap();
    // Pretrained for 3 classes; the data has 5.
    let pretrained = simgap::model::build("vil-micro", 3, 32, 8, &candle_core::Device::Cpu).unwrap();
    let ckpt = dir.path().join("pre.safetensors");
    pretrained.params().save(&ckpt).unwrap();
    let run = dir.path().join("run");
    let out = Command::new(env!("CARGO_BIN_EXE_simgap"))
        .args(["train", "--data", data.to_str().unwrap(), "--model", "vil-micro", "--size", "32", "--epochs", "1", "--lr", "1e-20", "--warmup", "0", "--init", ckpt.to_str().unwrap(), "--out", run.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("initialised from") && stdout.contains("head `head` has 3 classes, the model 5: head re-initialised"), "{stdout}");
    let record = train::InitRecord::read(&run).unwrap().unwrap();
    assert_eq!((record.path, record.new_head), (ckpt.clone(), Some((Some(3), 5))));
    assert_eq!(train::read_recipe(&run).unwrap().init, Some(ckpt));
    // With a vanishing learning rate the body is the checkpoint's.
    let (_, m) = train::load_run(&run, "last", &candle_core::Device::Cpu).unwrap();
    let name = "blocks.1.rowwise_from_bot_right.layer.proj_up.weight";
    let diff = (m.params().all()[name].as_tensor() - pretrained.params().all()[name].as_tensor()).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(diff < 1e-6, "{name} differs by {diff}");
}

#[test]
fn eval_writes_classification_and_retrieval_figures() {
    let data = rendered(8, 32);
    let run = tempfile::tempdir().unwrap();
    train::train(&recipe(&data, 32, 1), run.path(), false, |_, _, _| {}, |_| {}).unwrap();
    let out = run.path().join("eval.json");
    let status = Command::new(env!("CARGO_BIN_EXE_simgap"))
        .args(["eval", "--run", run.path().to_str().unwrap(), "--data", data.to_str().unwrap(), "--split", "all", "--references", data.to_str().unwrap(), "--reference-split", "all", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let c = &v["classification"];
    assert_eq!(c["samples"], 40);
    let confusion: Vec<Vec<u64>> = serde_json::from_value(c["confusion"].clone()).unwrap();
    assert_eq!(confusion.len(), 5);
    assert_eq!(confusion.iter().flatten().sum::<u64>(), 40);
    let diagonal: u64 = (0..5).map(|i| confusion[i][i]).sum();
    assert!((c["top1"].as_f64().unwrap() - diagonal as f64 / 40.0).abs() < 1e-12, "top-1 is the confusion diagonal");
    let r = &v["retrieval"]["figures"];
    let recall: Vec<f64> = serde_json::from_value(r["recall_at"].clone()).unwrap();
    assert!(recall[0] <= recall[1] && recall[1] <= recall[2] && recall[2] <= 1.0);
    // Querying the references themselves: each image's nearest reference is itself.
    assert_eq!(recall[0], 1.0);
    assert!(r["median_position_error_m"].as_f64().unwrap() < 1e-6);
}

#[test]
fn the_contrastive_term_joins_the_loss_and_needs_poses() {
    let data = rendered(8, 32);
    let first_loss = |metric: Option<train::metric::MetricLoss>| {
        let run = tempfile::tempdir().unwrap();
        let mut r = recipe(&data, 32, 1);
        r.metric = metric;
        train::train(&r, run.path(), false, |_, _, _| {}, |_| {}).unwrap();
        let line = std::fs::read_to_string(run.path().join("metrics.jsonl")).unwrap();
        serde_json::from_str::<train::EpochMetrics>(line.lines().next().unwrap()).unwrap().train_loss
    };
    let plain = first_loss(None);
    let with = first_loss(Some(train::metric::MetricLoss { weight: 1.0, temperature: 0.1, radius_m: 5.0, on: train::metric::Descriptor::Embedding }));
    // Same seed, same batches: the difference is the (positive) contrastive term.
    assert!(with > plain + 0.1, "classification {plain}, with the contrastive term {with}");
    // On the grid descriptor instead: another term, also added.
    let on_grid = first_loss(Some(train::metric::MetricLoss { weight: 1.0, temperature: 0.1, radius_m: 5.0, on: train::metric::Descriptor::Grid }));
    assert!(on_grid > plain + 0.1 && (on_grid - with).abs() > 1e-4, "classification {plain}, pooled term {with}, grid term {on_grid}");

    // An ImageFolder has no poses: the term cannot be used, and the error says why.
    let folder = tempfile::tempdir().unwrap();
    for c in ["a", "b"] {
        std::fs::create_dir_all(folder.path().join(c)).unwrap();
        image::RgbImage::new(8, 8).save(folder.path().join(c).join("0.png")).unwrap();
    }
    let mut r = recipe(folder.path(), 32, 1);
    r.metric = Some(train::metric::MetricLoss { weight: 1.0, temperature: 0.1, radius_m: 1.0, on: train::metric::Descriptor::Grid });
    let run = tempfile::tempdir().unwrap();
    let err = train::train(&r, run.path(), false, |_, _, _| {}, |_| {}).unwrap_err().to_string();
    assert!(err.contains("needs a pose"), "{err}");
}

#[test]
fn interpolation_to_the_start_blends_the_body_and_keeps_the_trained_head() {
    // A vil-micro trained one epoch from a saved start, then measured at α 1, 0.5 and 0
    // of the way from that start: every body tensor is the hand blend of the two, the head
    // the trained one.
    let data = rendered(2, 32);
    let tmp = tempfile::tempdir().unwrap();
    let set = ImageSet::open(&data).unwrap();
    let start = simgap::model::build("vil-micro", set.classes.len(), 32, 9, &simgap::model::device()).unwrap();
    let ckpt = tmp.path().join("start.safetensors");
    start.params().save(&ckpt).unwrap();
    let mut r = recipe(&data, 32, 1);
    r.init = Some(ckpt.clone());
    train::train(&r, &tmp.path().join("run"), false, |_, _, _| {}, |_| {}).unwrap();
    let load = || train::load_run(&tmp.path().join("run"), "last", &simgap::model::device()).unwrap().1;
    let values = |m: &dyn simgap::model::ImageModel| -> std::collections::BTreeMap<String, Vec<f32>> { m.params().all().iter().map(|(n, v)| (n.clone(), v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())).collect() };
    let (trained, begun) = (values(load().as_ref()), values(start.as_ref()));
    let head = load().head_prefix();
    let moved = trained.keys().filter(|n| !n.starts_with(head) && trained[*n] != begun[*n]).count();
    assert!(moved > 0, "one epoch moved the body");
    for alpha in [1.0f32, 0.5, 0.0] {
        let m = load();
        train::interpolate_to_start(m.as_ref(), &r, alpha as f64).unwrap();
        for (name, got) in values(m.as_ref()) {
            let want: Vec<f32> = if name.starts_with(head) { trained[&name].clone() } else { trained[&name].iter().zip(&begun[&name]).map(|(t, s)| (1.0 - alpha) * s + alpha * t).collect() };
            assert!(got.iter().zip(&want).all(|(g, w)| (g - w).abs() <= 1e-6 * (1.0 + w.abs())), "α {alpha}: {name}");
        }
    }
    // A random start has nothing to go back to.
    let e = train::interpolate_to_start(load().as_ref(), &recipe(&data, 32, 1), 0.5).unwrap_err().to_string();
    assert!(e.contains("needs pretrained start weights"), "{e}");
    // `simgap model interpolate` writes the same blend as one safetensors file.
    let cli = |args: &[&str]| Command::new(env!("CARGO_BIN_EXE_simgap")).arg("model").arg("interpolate").arg(tmp.path().join("run")).args(args).output().unwrap();
    let out = tmp.path().join("half.safetensors");
    let o = cli(&["--alpha", "0.5", "--weights", "last", "--to", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let written = Params::read_safetensors(&out, &simgap::model::device()).unwrap();
    let m = load();
    train::interpolate_to_start(m.as_ref(), &r, 0.5).unwrap();
    for (name, want) in values(m.as_ref()) {
        assert_eq!(written[&name].flatten_all().unwrap().to_vec1::<f32>().unwrap(), want, "{name}");
    }
    // Bad input: a weight outside [0, 1], an output that is not safetensors — an error
    // naming it and no file.
    for (args, expect, file) in [(["--alpha", "1.5"], "interpolation weight 1.5 is not in [0, 1]", "bad.safetensors"), (["--alpha", "0.5"], "the output must be a .safetensors file", "bad.bin")] {
        let to = tmp.path().join(file);
        let o = cli(&[args[0], args[1], "--to", to.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(expect), "{err}");
        assert!(!to.exists());
    }
}
