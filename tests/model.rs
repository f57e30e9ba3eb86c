//! Models: exact parameter counts, gradients reach every trainable tensor, a
//! finite-difference check of ViL's gradient, weights round-trip and official names load.

use candle_core::{DType, Device, Tensor};
use simgap::model::{self, ImageModel};
use std::process::Command;

fn input(b: usize, size: usize, seed: u64) -> Tensor {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let v: Vec<f32> = (0..b * 3 * size * size).map(|_| rng.random_range(-1.0..1.0)).collect();
    Tensor::from_vec(v, (b, 3, size, size), &Device::Cpu).unwrap()
}

#[test]
fn parameter_counts_are_exact() {
    for (preset, size, want) in [
        ("vil-t", 224, 6_391_528),
        ("vil-t", 192, 6_381_544),
        ("vil-s", 224, 23_398_696),
        ("vil-s", 192, 23_378_728),
        ("vit-tiny", 224, 5_717_416),
        ("resnet18", 224, 11_689_512),
        ("convnext-atto", 224, 3_708_400),
        // efficientnet_lite_pytorch's counts (the input size changes none of them).
        ("efficientnet-lite0", 224, 4_652_008),
        ("efficientnet-lite0", 160, 4_652_008),
        ("efficientnet-lite1", 240, 5_416_680),
        ("efficientnet-lite2", 260, 6_092_072),
        ("efficientnet-lite3", 280, 8_197_096),
        ("efficientnet-lite4", 300, 13_006_568),
    ] {
        let m = model::build(preset, 1000, size, 0, &Device::Cpu).unwrap();
        assert_eq!(m.params().count(), want, "{preset} at {size}²");
    }
    let vil = model::build("vil-t", 1000, 224, 0, &Device::Cpu).unwrap();
    let one_sub_block: usize = vil.params().all().iter().filter(|(n, _)| n.starts_with("blocks.0.rowwise_from_top_left.")).map(|(_, v)| v.elem_count()).sum();
    assert_eq!(one_sub_block, 242_504);
}

#[test]
fn vil_b_parameter_count_is_exact() {
    let m = model::build("vil-b", 1000, 224, 0, &Device::Cpu).unwrap();
    assert_eq!(m.params().count(), 89_263_528);
}

/// Cross-entropy of the model on a fixed batch.
fn loss(m: &dyn ImageModel, x: &Tensor, labels: &Tensor) -> Tensor {
    let out = m.forward(x).unwrap();
    candle_nn::loss::cross_entropy(&out.logits, labels).unwrap()
}

#[test]
fn every_trainable_tensor_of_every_model_gets_a_gradient() {
    for (preset, size) in [("vil-micro", 32), ("vit-micro", 32), ("resnet-micro", 32), ("convnext-micro", 32), ("efficientnet-micro", 32)] {
        let m = model::build(preset, 3, size, 1, &Device::Cpu).unwrap();
        m.set_training(true);
        let x = input(4, size, 2);
        let labels = Tensor::new(&[0u32, 1, 2, 1], &Device::Cpu).unwrap();
        let grads = loss(m.as_ref(), &x, &labels).backward().unwrap();
        let trainable = m.params().trainable();
        assert!(!trainable.is_empty());
        for (name, var) in trainable {
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{preset}: no gradient for {name}"));
            let norm = g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(norm > 0.0 && norm.is_finite(), "{preset}: gradient of {name} is {norm}");
        }
    }
}

#[test]
fn vil_gradient_matches_finite_differences() {
    let m = model::build("vil-micro", 3, 16, 3, &Device::Cpu).unwrap();
    let x = input(2, 16, 4);
    let labels = Tensor::new(&[2u32, 0], &Device::Cpu).unwrap();
    // A larger head so the loss is sensitive to every layer.
    let head = m.params().all()["head.weight"].clone();
    let values = input(1, 16, 77).flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let n: usize = head.dims().iter().product();
    head.set(&Tensor::from_vec(values[..n].to_vec(), head.dims(), &Device::Cpu).unwrap()).unwrap(); // uniform(−1, 1), seeded
    let grads = loss(m.as_ref(), &x, &labels).backward().unwrap();
    let names = [
        ("blocks.0.rowwise_from_top_left.layer.q_proj.weight", 5),
        ("blocks.0.rowwise_from_bot_right.layer.mlstm_cell.fgate.bias", 1),
        ("blocks.1.rowwise_from_top_left.layer.mlstm_cell.igate.weight", 17),
        ("blocks.1.rowwise_from_bot_right.layer.proj_down.weight", 40),
        ("blocks.0.rowwise_from_top_left.layer.conv.weight", 3),
        ("pos_embed.embed", 11),
        ("patch_embed.proj.weight", 100),
        ("norm.weight", 7),
    ];
    for (name, index) in names {
        let var = m.params().all()[name].clone();
        let analytic = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()[index];
        let base = var.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let h = 1e-2f32;
        let at = |delta: f32| {
            let mut v = base.clone();
            v[index] += delta;
            var.set(&Tensor::from_vec(v, var.dims(), &Device::Cpu).unwrap()).unwrap();
            loss(m.as_ref(), &x, &labels).to_scalar::<f32>().unwrap()
        };
        let numeric = (at(h) - at(-h)) / (2.0 * h);
        var.set(&Tensor::from_vec(base, var.dims(), &Device::Cpu).unwrap()).unwrap();
        let tol = 2e-3f32.max(0.05 * analytic.abs().max(numeric.abs()));
        assert!((analytic - numeric).abs() <= tol, "{name}[{index}]: analytic {analytic:e}, numeric {numeric:e}");
    }
}

/// A model's parameters under the raw training-checkpoint names of the official ViL
/// release (the inverse of `checkpoint::vil_released_name`).
fn raw_training_names(m: &dyn ImageModel) -> Vec<(String, Tensor)> {
    m.params()
        .all()
        .iter()
        .map(|(n, v)| {
            let mut raw = n.replace(".rowwise_from_top_left.", ".FWD.").replace(".rowwise_from_bot_right.", ".BWD.");
            if let Some(rest) = raw.strip_prefix("blocks.") {
                let (i, tail) = rest.split_once('.').unwrap();
                let i: usize = i.parse().unwrap();
                let (j, tail) = if let Some(t) = tail.strip_prefix("FWD.") { (2 * i, t) } else { (2 * i + 1, tail.strip_prefix("BWD.").unwrap()) };
                let tail = match tail.strip_prefix("layer.") {
                    Some(t) => format!("xlstm.{}", t.replacen("conv.", "conv1d.", usize::from(t.starts_with("conv.")))),
                    None => tail.replacen("norm.", "xlstm_norm.", 1),
                };
                raw = format!("xlstm.blocks.{j}.{tail}");
            }
            raw = raw.replacen("legacy_norm.", "head.0.", 1);
            if raw.starts_with("head.") && !raw.starts_with("head.0.") {
                raw = raw.replacen("head.", "head.1.", 1);
            }
            if raw.starts_with("norm.") {
                raw = raw.replacen("norm.", "post_blocks_norm.", 1);
            }
            (raw, v.as_tensor().clone())
        })
                .collect()
}

#[test]
fn official_pytorch_checkpoints_load() {
    let have_python = Command::new("python3").arg("--version").output().is_ok_and(|o| o.status.success());
    assert!(have_python, "python3 is needed to write a PyTorch-format checkpoint (no torch required)");
    let dir = tempfile::tempdir().unwrap();
    let a = model::build("vil-micro", 4, 32, 5, &Device::Cpu).unwrap();
    // Dump name, shape and little-endian f32 data; the script zips it like torch.save.
    let mut dump = Vec::new();
    for (name, t) in raw_training_names(a.as_ref()) {
        let shape: Vec<String> = t.dims().iter().map(|d| d.to_string()).collect();
        dump.extend(format!("{name}\t{}\n", shape.join(",")).bytes());
        for v in t.flatten_all().unwrap().to_vec1::<f32>().unwrap() {
            dump.extend(v.to_le_bytes());
        }
    }
    std::fs::write(dir.path().join("dump.bin"), dump).unwrap();
    let pth = dir.path().join("vil.pth");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/assets/make_pth.py");
    let out = Command::new("python3").arg(script).arg(dir.path().join("dump.bin")).arg(&pth).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mut b = model::build("vil-micro", 4, 32, 11, &Device::Cpu).unwrap();
    model::weights::load(b.as_mut(), &pth, model::weights::HeadFit::Exact).unwrap();
    let x = input(2, 32, 6);
    assert_eq!(a.forward(&x).unwrap().logits.to_vec2::<f32>().unwrap(), b.forward(&x).unwrap().logits.to_vec2::<f32>().unwrap());
}

#[test]
fn saved_weights_reload_to_identical_logits_and_official_names_load() {
    let dir = tempfile::tempdir().unwrap();
    let a = model::build("vil-micro", 4, 32, 5, &Device::Cpu).unwrap();
    let x = input(2, 32, 6);
    let path = dir.path().join("w.safetensors");
    a.params().save(&path).unwrap();
    let mut b = model::build("vil-micro", 4, 32, 99, &Device::Cpu).unwrap();
    model::weights::load(b.as_mut(), &path, model::weights::HeadFit::Exact).unwrap();
    let (la, lb) = (a.forward(&x).unwrap().logits, b.forward(&x).unwrap().logits);
    assert_eq!(la.to_vec2::<f32>().unwrap(), lb.to_vec2::<f32>().unwrap(), "logits must be bit-identical");

    // The same weights under the raw training names of the official release.
    let raw: std::collections::HashMap<String, Tensor> = raw_training_names(a.as_ref()).into_iter().collect();
    assert!(raw.keys().any(|k| k.contains(".xlstm.conv1d.")));
    let raw_path = dir.path().join("raw.safetensors");
    candle_core::safetensors::save(&raw, &raw_path).unwrap();
    let mut c = model::build("vil-micro", 4, 32, 7, &Device::Cpu).unwrap();
    model::weights::load(c.as_mut(), &raw_path, model::weights::HeadFit::Exact).unwrap();
    assert_eq!(c.forward(&x).unwrap().logits.to_vec2::<f32>().unwrap(), la.to_vec2::<f32>().unwrap());

    // Another resolution: the position embedding is interpolated; another head is
    // re-initialised when asked to.
    let mut d = model::build("vil-micro", 7, 48, 8, &Device::Cpu).unwrap();
    let loaded = model::weights::load(d.as_mut(), &path, model::weights::HeadFit::Reinitialise).unwrap();
    assert_eq!(loaded.new_head.map(|h| (h.from, h.to)), Some((Some(4), 7)));
    assert_eq!(loaded.resized, [("pos_embed.embed".to_string(), vec![1, 4, 4, 32])]);
    assert_eq!(d.forward(&input(1, 48, 9)).unwrap().logits.dims(), [1, 7]);
    // With `HeadFit::Exact`, a mismatched head is an error naming the tensor.
    let err = model::weights::load(d.as_mut(), &path, model::weights::HeadFit::Exact).unwrap_err().to_string();
    assert!(err.contains("head"), "{err}");
}

#[test]
fn every_model_round_trips_through_safetensors() {
    let dir = tempfile::tempdir().unwrap();
    for (preset, size) in [("vil-micro", 32), ("vit-micro", 32), ("resnet-micro", 32), ("convnext-micro", 32), ("efficientnet-micro", 32)] {
        let a = model::build(preset, 3, size, 1, &Device::Cpu).unwrap();
        let path = dir.path().join(format!("{preset}.safetensors"));
        a.params().save(&path).unwrap();
        let mut b = model::build(preset, 3, size, 2, &Device::Cpu).unwrap();
        model::weights::load(b.as_mut(), &path, model::weights::HeadFit::Exact).unwrap_or_else(|e| panic!("{preset}: {e}"));
        let x = input(2, size, 3);
        assert_eq!(a.forward(&x).unwrap().logits.to_vec2::<f32>().unwrap(), b.forward(&x).unwrap().logits.to_vec2::<f32>().unwrap(), "{preset}");
    }
}

#[test]
fn forward_shapes_and_embeddings() {
    for (preset, size, features) in [("vil-micro", 32, 64), ("vit-micro", 32, 32), ("resnet-micro", 64, 64), ("convnext-micro", 64, 64), ("efficientnet-micro", 64, 320)] {
        let m = model::build(preset, 5, size, 0, &Device::Cpu).unwrap();
        let out = m.forward(&input(3, size, 1)).unwrap();
        assert_eq!(out.logits.dims(), [3, 5], "{preset}");
        assert_eq!(out.embedding.dims(), [3, features], "{preset}");
        assert_eq!(out.logits.dtype(), DType::F32);
        let (b, _, rows, cols) = out.features.dims4().unwrap();
        assert!(b == 3 && rows > 0 && rows == cols, "{preset}: features {:?}", out.features.dims());
        let flat = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let close = |a: &[f32], e: &[f32]| a.len() == e.len() && a.iter().zip(e).all(|(x, y)| (x - y).abs() < 1e-4);
        match preset {
            // ResNet's embedding is the spatial mean of its last feature map.
            "resnet-micro" => assert!(close(&flat(&out.features.mean(3).unwrap().mean(2).unwrap()), &flat(&out.embedding)), "{preset}"),
            // ViL's is the layer-normed concatenation of the first and last patch tokens, in
            // row-major order on the grid.
            "vil-micro" => {
                let token = |r: usize, c: usize| out.features.narrow(2, r, 1).unwrap().narrow(3, c, 1).unwrap().squeeze(3).unwrap().squeeze(2).unwrap();
                let pooled = candle_core::Tensor::cat(&[token(0, 0), token(rows - 1, cols - 1)], 1).unwrap();
                let p = m.params();
                let want = simgap::model::ops::layer_norm(&pooled, &p.get("legacy_norm.weight").unwrap(), &p.get("legacy_norm.bias").unwrap(), 1e-5).unwrap();
                assert!(close(&flat(&want), &flat(&out.embedding)), "{preset}");
            }
            _ => {}
        }
    }
    assert!(model::build("vil-micro", 5, 30, 0, &Device::Cpu).is_err(), "30 is not a multiple of the patch");
    assert!(model::build("nope", 5, 32, 0, &Device::Cpu).is_err());
}

#[test]
fn non_square_inputs_keep_their_aspect() {
    use simgap::model::InputSize;
    let rect = |b: usize, w: usize, h: usize| {
        let v: Vec<f32> = (0..b * 3 * w * h).map(|i| ((i * 7919) % 200) as f32 / 100.0 - 1.0).collect();
        Tensor::from_vec(v, (b, 3, h, w), &Device::Cpu).unwrap()
    };
    // (preset, width, height, feature rows, feature columns): patch 8 for ViL and ViT, a
    // 1/32 stride for the CNNs.
    for (preset, w, h, rows, cols) in [("vil-micro", 48, 32, 4, 6), ("vit-micro", 48, 32, 4, 6), ("resnet-micro", 96, 64, 2, 3), ("convnext-micro", 96, 64, 2, 3), ("efficientnet-micro", 96, 64, 2, 3)] {
        let size = InputSize { width: w, height: h };
        let m = model::build(preset, 5, size, 0, &Device::Cpu).unwrap();
        assert_eq!(m.input_size(), size);
        let out = m.forward(&rect(2, w, h)).unwrap();
        assert_eq!(out.logits.dims(), [2, 5], "{preset}");
        let (_, _, r, c) = out.features.dims4().unwrap();
        assert_eq!((r, c), (rows, cols), "{preset}: the feature map keeps the image's aspect");
        let err = m.forward(&rect(1, h, w)).err().map(|e| e.to_string()).unwrap_or_default();
        if preset.starts_with("vi") {
            assert!(err.contains(&format!("{h}")) && err.contains(&format!("{w}")), "{preset}: a transposed image is refused, naming the size: {err}");
        }
    }
    // ViL's position embedding is one vector per patch: rows × columns.
    let m = model::build("vil-micro", 5, InputSize { width: 48, height: 32 }, 0, &Device::Cpu).unwrap();
    assert_eq!(m.params().get("pos_embed.embed").unwrap().dims(), [1, 4, 6, 32]);
    assert!(model::build("vil-micro", 5, InputSize { width: 48, height: 36 }, 0, &Device::Cpu).is_err(), "36 is not a multiple of the patch");
}

#[test]
fn input_sizes_parse_and_serialise_as_a_side_or_width_height() {
    use simgap::model::InputSize;
    assert_eq!("64".parse::<InputSize>(), Ok(InputSize::square(64)));
    assert_eq!("96x72".parse::<InputSize>(), Ok(InputSize { width: 96, height: 72 }));
    for bad in ["0", "96x", "x72", "96x0", "big"] {
        assert!(bad.parse::<InputSize>().is_err(), "{bad}");
    }
    // A square is a number, as run records have always held it; a rectangle [w, h].
    assert_eq!(serde_json::to_string(&InputSize::square(64)).unwrap(), "64");
    assert_eq!(serde_json::to_string(&InputSize { width: 96, height: 72 }).unwrap(), "[96,72]");
    assert_eq!(serde_json::from_str::<InputSize>("64").unwrap(), InputSize::square(64));
    assert_eq!(serde_json::from_str::<InputSize>("[96, 72]").unwrap(), InputSize { width: 96, height: 72 });
    assert!(serde_json::from_str::<InputSize>("[0, 72]").is_err() && serde_json::from_str::<InputSize>("\"64\"").is_err());
    assert_eq!(InputSize { width: 96, height: 72 }.to_string(), "96×72");
    assert_eq!(InputSize::square(64).to_string(), "64²");
}

/// The official VisionLSTM2 (../shared/ref/vision-lstm, PyTorch) at vil-micro's settings with
/// every parameter random: simgap's ViL (fused mLSTM cell, LayerNorms, biases, depthwise
/// convolution) gives the same logits and the same gradient for every parameter. Skipped
/// with a message where torch, einops or safetensors is missing.
#[test]
fn vil_logits_and_gradients_match_the_official_code_where_torch_is_installed() {
    let have = Command::new("python3").args(["-c", "import torch, einops, safetensors"]).output().is_ok_and(|o| o.status.success());
    if !have {
        eprintln!("skipped: torch, einops or safetensors not installed (pip install torch einops safetensors)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let root = env!("CARGO_MANIFEST_DIR");
    let out = Command::new("python3")
        .arg(format!("{root}/tests/assets/vil_reference.py"))
        .arg(dir.path())
        .env("PYTHONPATH", format!("{root}/../shared/ref/vision-lstm"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let io = model::weights::read(&dir.path().join("vil.io.safetensors"), &Device::Cpu).unwrap();
    let mut m = model::build("vil-micro", 10, 32, 0, &Device::Cpu).unwrap();
    model::weights::load(m.as_mut(), &dir.path().join("vil.pth"), model::weights::HeadFit::Exact).unwrap();
    let rel = |a: &Tensor, b: &Tensor| {
        let max = |t: &Tensor| t.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        max(&(a - b).unwrap()) / max(b).max(1e-6)
    };
    let logits = m.forward(&io["input"]).unwrap().logits;
    let e = rel(&logits, &io["logits"]);
    assert!(e <= 1e-4, "logits differ from the official code's by {e:e} (relative)");
    let grads = (logits * &io["weight"]).unwrap().sum_all().unwrap().backward().unwrap();
    let (mut checked, mut worst) = (0, 0f32);
    for (name, var) in m.params().all() {
        let want = &io[&format!("grad.{name}")];
        let got = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}")).reshape(want.shape()).unwrap();
        let e = rel(&got, want);
        assert!(e <= 1e-3, "∂{name} differs from the official code's by {e:e} (relative)");
        worst = worst.max(e);
        checked += 1;
    }
    eprintln!("official VisionLSTM2: logits relative error {:.1e}, worst parameter gradient {worst:.1e}", rel(&m.forward(&io["input"]).unwrap().logits, &io["logits"]));
    assert_eq!(checked, io.keys().filter(|k| k.starts_with("grad.")).count(), "every official parameter has a simgap gradient");
}
