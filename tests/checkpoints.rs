//! Checkpoints from the ecosystem: timm and torchvision state dicts (names and shapes from
//! the committed lists in tests/assets/checkpoints, values drawn here) load tensor by
//! tensor into the presets, as .pth (bare, under `state_dict` or `model`, with a
//! `module.` prefix) and .safetensors; a head for other classes is re-initialised; a
//! position embedding is resized; errors name the tensor. Where `torch` and `timm` are
//! installed, logits are compared with timm's and torchvision's on the same weights.

use candle_core::{DType, Device, Tensor};
use simgap::model::{self, checkpoint::Naming, weights, weights::HeadFit};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// One row of a committed list: stored name, shape, i64 or f32, the simgap parameter.
struct Row {
    name: String,
    shape: Vec<usize>,
    int: bool,
    simgap: Option<String>,
}

fn rows(list: &str) -> Vec<Row> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/assets/checkpoints").join(format!("{list}.tsv"));
    std::fs::read_to_string(&path)
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let f: Vec<&str> = l.split('\t').collect();
            let shape = if f[1].is_empty() { vec![] } else { f[1].split(',').map(|d| d.parse().unwrap()).collect() };
            Row { name: f[0].to_string(), shape, int: f[2] == "i64", simgap: (f[3] != "-").then(|| f[3].to_string()) }
        })
        .collect()
}

/// Seeded values for every row (f32 uniform in [−1, 1]; i64 buffers hold 7).
fn values(rows: &[Row], seed: u64) -> Vec<Vec<f32>> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    rows.iter().map(|r| (0..r.shape.iter().product::<usize>()).map(|_| if r.int { 7.0 } else { rng.random_range(-1.0..1.0) }).collect()).collect()
}

/// How the test writes a checkpoint.
#[derive(Clone, Copy)]
enum Format {
    /// torch.save zip layout with the state dict under this key, or bare ("none").
    Pth(&'static str),
    Safetensors,
}

fn write(rows: &[Row], vals: &[Vec<f32>], prefix: &str, format: Format, path: &Path) {
    match format {
        Format::Safetensors => {
            let map: std::collections::HashMap<String, Tensor> = rows
                .iter()
                .zip(vals)
                .map(|(r, v)| {
                    let t = Tensor::from_vec(v.clone(), r.shape.as_slice(), &Device::Cpu).unwrap();
                    (format!("{prefix}{}", r.name), if r.int { t.to_dtype(DType::I64).unwrap() } else { t })
                })
                .collect();
            candle_core::safetensors::save(&map, path).unwrap();
        }
        Format::Pth(wrap) => {
            let mut dump = Vec::new();
            for (r, v) in rows.iter().zip(vals) {
                let shape: Vec<String> = r.shape.iter().map(|d| d.to_string()).collect();
                dump.extend(format!("{prefix}{}\t{}\t{}\n", r.name, shape.join(","), if r.int { "i64" } else { "f32" }).bytes());
                for x in v {
                    if r.int {
                        dump.extend((*x as i64).to_le_bytes());
                    } else {
                        dump.extend(x.to_le_bytes());
                    }
                }
            }
            let dump_path = path.with_extension("dump");
            std::fs::write(&dump_path, dump).unwrap();
            let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/assets/make_pth.py");
            let out = Command::new("python3").arg(script).arg(&dump_path).arg(path).arg(wrap).output().expect("python3 writes the PyTorch-format checkpoint (no torch needed)");
            assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        }
    }
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// The foreign lists, the preset each loads into, how the test stores it, the naming
/// simgap must recognise and how many weightless buffers it drops.
const SOURCES: [(&str, &str, Format, &str, Naming, usize); 6] = [
    ("timm-resnet18", "resnet18", Format::Pth("state_dict"), "", Naming::Native, 20),
    ("torchvision-resnet18", "resnet18", Format::Pth("none"), "", Naming::Native, 20),
    ("timm-convnextv2_atto", "convnext-atto", Format::Pth("model"), "", Naming::TimmConvNext, 0),
    ("timm-vit_tiny_patch16_224", "vit-tiny", Format::Safetensors, "", Naming::Native, 0),
    ("torchvision-vit_tiny", "vit-tiny", Format::Pth("none"), "module.", Naming::TorchvisionVit, 0),
    ("timm-tf_efficientnet_lite0", "efficientnet-lite0", Format::Pth("state_dict"), "", Naming::TimmEfficientNet, 49),
];

#[test]
fn timm_and_torchvision_checkpoints_load_tensor_by_tensor() {
    let dir = tempfile::tempdir().unwrap();
    for (i, (list, preset, format, prefix, naming, dropped)) in SOURCES.into_iter().enumerate() {
        let rows = rows(list);
        let vals = values(&rows, i as u64);
        let path = dir.path().join(format!("{list}.{}", if matches!(format, Format::Safetensors) { "safetensors" } else { "pth" }));
        write(&rows, &vals, prefix, format, &path);
        let mut m = model::build(preset, 1000, 224, 3, &Device::Cpu).unwrap();
        let loaded = weights::load(m.as_mut(), &path, HeadFit::Exact).unwrap_or_else(|e| panic!("{list}: {e}"));
        assert_eq!((loaded.naming, loaded.dropped.len(), loaded.new_head.clone(), loaded.resized.len()), (naming, dropped, None, 0), "{list}: {loaded}");
        let params = m.params().all();
        let mut covered = 0;
        for (r, v) in rows.iter().zip(&vals) {
            let Some(name) = &r.simgap else { continue };
            let p = params.get(name).unwrap_or_else(|| panic!("{list}: `{}` should land on `{name}`, which {preset} lacks", r.name));
            assert_eq!(p.elem_count(), v.len(), "{list}: {name}");
            assert!(flat(p.as_tensor()) == *v, "{list}: `{}` did not land on `{name}`", r.name);
            covered += 1;
        }
        assert_eq!(covered, params.len(), "{list}: every parameter of {preset} comes from the checkpoint");
    }
}

#[test]
fn another_class_count_reinitialises_only_the_head() {
    let dir = tempfile::tempdir().unwrap();
    let rows = rows("timm-resnet18");
    let vals = values(&rows, 9);
    let path = dir.path().join("r.pth");
    write(&rows, &vals, "", Format::Pth("state_dict"), &path);
    let fresh = model::build("resnet18", 12, 64, 5, &Device::Cpu).unwrap();
    let mut m = model::build("resnet18", 12, 64, 5, &Device::Cpu).unwrap();
    // A run's own weights must fit exactly: the error names the tensor and both shapes.
    let err = weights::load(m.as_mut(), &path, HeadFit::Exact).unwrap_err().to_string();
    assert!(err.contains("`fc.weight`") && err.contains("[1000, 512]") && err.contains("[12, 512]"), "{err}");
    let mut m = model::build("resnet18", 12, 64, 5, &Device::Cpu).unwrap();
    let loaded = weights::load(m.as_mut(), &path, HeadFit::Reinitialise).unwrap();
    let h = loaded.new_head.clone().unwrap();
    assert_eq!((h.prefix.as_str(), h.from, h.to), ("fc.", Some(1000), 12));
    assert!(loaded.to_string().contains("head `fc` has 1000 classes, the model 12: head re-initialised"), "{loaded}");
    for name in ["fc.weight", "fc.bias"] {
        assert_eq!(flat(m.params().all()[name].as_tensor()), flat(fresh.params().all()[name].as_tensor()), "{name} keeps its seeded initial values");
    }
    let conv = rows.iter().position(|r| r.name == "layer3.1.conv2.weight").unwrap();
    assert_eq!(flat(m.params().all()["layer3.1.conv2.weight"].as_tensor()), vals[conv]);
    assert_eq!(m.forward(&Tensor::zeros((1, 3, 64, 64), DType::F32, &Device::Cpu).unwrap()).unwrap().logits.dims(), [1, 12]);

    // A checkpoint without a head (timm's num_classes=0 export) initialises one.
    let headless: Vec<usize> = (0..rows.len()).filter(|&i| !rows[i].name.starts_with("fc.")).collect();
    let (hr, hv): (Vec<Row>, Vec<Vec<f32>>) = headless.iter().map(|&i| (Row { name: rows[i].name.clone(), shape: rows[i].shape.clone(), int: rows[i].int, simgap: None }, vals[i].clone())).unzip();
    let path2 = dir.path().join("headless.safetensors");
    write(&hr, &hv, "", Format::Safetensors, &path2);
    let mut m = model::build("resnet18", 12, 64, 5, &Device::Cpu).unwrap();
    let loaded = weights::load(m.as_mut(), &path2, HeadFit::Reinitialise).unwrap();
    assert_eq!(loaded.new_head.unwrap().from, None);
    // ... but the body must be complete.
    let (br, bv): (Vec<Row>, Vec<Vec<f32>>) = hr.into_iter().zip(hv).filter(|(r, _)| r.name != "layer2.0.bn1.running_var").unzip();
    let path3 = dir.path().join("holey.safetensors");
    write(&br, &bv, "", Format::Safetensors, &path3);
    let mut m = model::build("resnet18", 12, 64, 5, &Device::Cpu).unwrap();
    let err = weights::load(m.as_mut(), &path3, HeadFit::Reinitialise).unwrap_err().to_string();
    assert!(err.contains("holey.safetensors") && err.contains("no tensor for parameter `layer2.0.bn1.running_var`"), "{err}");
}

#[test]
fn vit_position_embedding_is_resized_keeping_the_class_token() {
    let dir = tempfile::tempdir().unwrap();
    let rows = rows("timm-vit_tiny_patch16_224");
    let mut vals = values(&rows, 4);
    let pos = rows.iter().position(|r| r.name == "pos_embed").unwrap();
    // A grid constant per channel stays constant when resized; the class entry is kept.
    let d = 192;
    for (k, v) in vals[pos].iter_mut().enumerate() {
        let (token, c) = (k / d, k % d);
        *v = if token == 0 { 100.0 + c as f32 } else { c as f32 * 0.5 };
    }
    let path = dir.path().join("vit.safetensors");
    write(&rows, &vals, "", Format::Safetensors, &path);
    let mut m = model::build("vit-tiny", 1000, 64, 0, &Device::Cpu).unwrap();
    let loaded = weights::load(m.as_mut(), &path, HeadFit::Exact).unwrap();
    assert_eq!(loaded.resized, [("pos_embed".to_string(), vec![1, 197, 192])]);
    let p = m.params().all()["pos_embed"].as_tensor().clone();
    assert_eq!(p.dims(), [1, 17, 192]);
    let v = flat(&p);
    for (k, x) in v.iter().enumerate() {
        let (token, c) = (k / d, k % d);
        let want = if token == 0 { 100.0 + c as f32 } else { c as f32 * 0.5 };
        assert!((x - want).abs() < 1e-4, "pos_embed[{token}, {c}] = {x}, want {want}");
    }
}

#[test]
fn mismatches_name_the_tensor_the_file_and_the_family() {
    let dir = tempfile::tempdir().unwrap();
    let mut rows = rows("timm-convnextv2_atto");
    let vals = values(&rows, 2);
    // A checkpoint of another family: the error says what it holds.
    let path = dir.path().join("cnx.pth");
    write(&rows, &vals, "", Format::Pth("model"), &path);
    let mut vit = model::build("vit-tiny", 1000, 224, 0, &Device::Cpu).unwrap();
    let err = weights::load(vit.as_mut(), &path, HeadFit::Reinitialise).unwrap_err().to_string();
    assert!(err.contains("cnx.pth") && err.contains("unexpected tensor") && err.contains("holds a ConvNeXt V2"), "{err}");
    // A wrong shape inside the body.
    let at = rows.iter().position(|r| r.name == "stages.2.blocks.1.conv_dw.weight").unwrap();
    rows[at].shape = vec![160, 1, 5, 5];
    let mut vals = vals;
    vals[at].truncate(160 * 25);
    let path = dir.path().join("bad.safetensors");
    write(&rows, &vals, "", Format::Safetensors, &path);
    let mut cnx = model::build("convnext-atto", 1000, 224, 0, &Device::Cpu).unwrap();
    let err = weights::load(cnx.as_mut(), &path, HeadFit::Reinitialise).unwrap_err().to_string();
    assert!(err.contains("bad.safetensors") && err.contains("`stages.2.1.dwconv.weight` has shape [160, 1, 5, 5], the model expects [160, 1, 7, 7]"), "{err}");
    // Not a checkpoint at all.
    let junk = dir.path().join("junk.pth");
    std::fs::write(&junk, b"not a zip").unwrap();
    let err = weights::load(cnx.as_mut(), &junk, HeadFit::Exact).unwrap_err().to_string();
    assert!(err.contains("junk.pth") && err.contains("torch.save"), "{err}");
    let err = weights::load(cnx.as_mut(), &dir.path().join("missing.pth"), HeadFit::Exact).unwrap_err().to_string();
    assert!(err.contains("missing.pth: no such file"), "{err}");
}

fn simgap(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_simgap")).args(args).output().unwrap()
}

#[test]
fn convert_writes_simgap_names_that_load_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let rows = rows("torchvision-vit_tiny");
    let vals = values(&rows, 6);
    let pth = dir.path().join("tv.pth");
    write(&rows, &vals, "module.", Format::Pth("none"), &pth);
    let out = dir.path().join("tv.safetensors");
    let o = simgap(&["model", "convert", pth.to_str().unwrap(), "--to", out.to_str().unwrap(), "--preset", "vit-tiny"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("torchvision ViT names") && stdout.contains("head for 1000 classes"), "{stdout}");
    let stored = weights::read(&out, &Device::Cpu).unwrap();
    assert!(stored.contains_key("blocks.11.attn.qkv.weight") && stored.contains_key("cls_token"), "{:?}", stored.keys().take(5).collect::<Vec<_>>());
    let x = Tensor::from_vec((0..3 * 224 * 224).map(|i| ((i % 17) as f32 - 8.0) / 8.0).collect::<Vec<_>>(), (1, 3, 224, 224), &Device::Cpu).unwrap();
    let logits = |p: &Path| {
        let mut m = model::build("vit-tiny", 1000, 224, 1, &Device::Cpu).unwrap();
        let l = weights::load(m.as_mut(), p, HeadFit::Exact).unwrap();
        (l.naming, flat(&m.forward(&x).unwrap().logits))
    };
    let (from_pth, from_converted) = (logits(&pth), logits(&out));
    assert_eq!((from_pth.0, from_converted.0), (Naming::TorchvisionVit, Naming::Native));
    assert!(from_pth.1 == from_converted.1, "converted weights give the same logits");
    // Refusals: another family for the preset, and a non-safetensors output.
    let o = simgap(&["model", "convert", pth.to_str().unwrap(), "--to", dir.path().join("x.safetensors").to_str().unwrap(), "--preset", "resnet18"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("holds a ViT") && !dir.path().join("x.safetensors").exists(), "{err}");
    let o = simgap(&["model", "convert", pth.to_str().unwrap(), "--to", dir.path().join("x.bin").to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("must be a .safetensors file"));
}

/// The reference logits script's folder output: `<name>.pth` (torch.save of the model's
/// state dict) and `<name>.io.safetensors` (`input`, `logits`).
fn torch_reference(dir: &Path) -> Option<Vec<(String, PathBuf)>> {
    let have = Command::new("python3").args(["-c", "import torch, timm, torchvision, safetensors"]).output().is_ok_and(|o| o.status.success());
    if !have {
        eprintln!("skipped: torch, timm, torchvision or safetensors not installed (pip install torch timm torchvision)");
        return None;
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/assets/checkpoints/reference_logits.py");
    let out = Command::new("python3").arg(script).arg(dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    Some(String::from_utf8_lossy(&out.stdout).lines().map(|l| (l.to_string(), dir.join(format!("{l}.pth")))).collect())
}

#[test]
fn logits_match_timm_and_torchvision_where_torch_is_installed() {
    let dir = tempfile::tempdir().unwrap();
    let Some(models) = torch_reference(dir.path()) else { return };
    let preset_of = BTreeMap::from([("timm-resnet18", "resnet18"), ("torchvision-resnet18", "resnet18"), ("timm-convnextv2_atto", "convnext-atto"), ("timm-vit_tiny", "vit-tiny"), ("torchvision-vit_tiny", "vit-tiny"), ("timm-tf_efficientnet_lite0", "efficientnet-lite0")]);
    assert_eq!(models.len(), preset_of.len());
    for (name, pth) in models {
        let io = weights::read(&dir.path().join(format!("{name}.io.safetensors")), &Device::Cpu).unwrap();
        let (x, want) = (&io["input"], &io["logits"]);
        let (classes, size) = (want.dim(1).unwrap(), x.dim(2).unwrap());
        let mut m = model::build(preset_of[name.as_str()], classes, size, 0, &Device::Cpu).unwrap();
        weights::load(m.as_mut(), &pth, HeadFit::Exact).unwrap_or_else(|e| panic!("{name}: {e}"));
        let got = m.forward(x).unwrap().logits;
        let scale = want.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        let diff = (got - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() / scale;
        eprintln!("{name}: max |simgap − torch| / max |logit| = {diff:.2e}");
        assert!(diff <= 1e-4, "{name}: relative logit error {diff}");
    }
}
