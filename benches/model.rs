//! Training and inference speed of the models at 224², batch 16, on the CPU: images/s,
//! achieved FLOP/s as a ratio to candle's matmul FLOP/s measured in the same run, the time
//! of ViL's mLSTM cell (unfused and fused, forward and forward + backward) and its share of
//! a forward pass, and peak memory per model (each model is measured in its own child
//! process so peaks do not mix).
//!
//! `cargo bench --bench model` (figures recorded in BENCHMARKS.md). `SIMGAP_BENCH_MODELS`
//! (comma-separated presets) limits the models. Where python3 has torch, timm and einops,
//! each model's PyTorch peer (`benches/peers/torch_models.py`: the official VisionLSTM2
//! from ../shared/ref/vision-lstm, timm's ViT-Tiny, ResNet-18, ConvNeXt V2-Atto and
//! `tf_efficientnet_lite0`, TensorFlow's "same" padding as simgap's) runs in
//! its own process right after it, and the simgap / PyTorch ratios are printed;
//! `SIMGAP_BENCH_ROUNDS=N` repeats each (simgap, PyTorch) pair N times and prints the
//! median ratios with every round's (the figure to quote on a shared machine). First, the
//! FLOP/s of candle's, simgap's own (`fused::linear`) and PyTorch's matrix products on the
//! shapes the models spend their time in (the ceiling each model's training can reach
//! through the library).

use candle_core::{Device, Tensor, Var};
use simgap::model::{self, fused};
use simgap::train::optim::{AdamW, AdamWConfig};
use std::time::Instant;

const BATCH: usize = 16;
const SIZE: usize = 224;
/// Timed passes and training steps per model (after one warm-up each), here and in the
/// PyTorch peers.
const REPS: usize = 2;

/// Forward multiply-accumulates per 224² image (published figures; FLOPs = 2 × MACs):
/// ViL-T 1.5 G (vil.md), ViT-Ti 1.26 G, ResNet-18 1.82 G, ConvNeXt V2-Atto 0.55 G,
/// EfficientNet-Lite0 0.40 G (the TF release's 407 M).
fn gmacs(preset: &str) -> f64 {
    match preset {
        "vil-t" => 1.5,
        "vit-tiny" => 1.26,
        "resnet18" => 1.82,
        "convnext-atto" => 0.55,
        "efficientnet-lite0" => 0.407,
        _ => f64::NAN,
    }
}

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status").ok().and_then(|s| s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())).unwrap_or(0.0) / 1024.0
}

fn matmul_gflops() -> f64 {
    gemm_gflops(1024, 1024, 1024)
}

/// GFLOP/s of `product` (one (m × k) · (k × n) product a call), ten calls after a warm-up.
fn product_gflops(m: usize, k: usize, n: usize, product: impl Fn() -> Tensor) -> f64 {
    let _ = product();
    let reps = 10;
    let t = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(product());
    }
    2.0 * (m * k * n) as f64 * reps as f64 / t.elapsed().as_secs_f64() / 1e9
}

/// candle's FLOP/s for (m × k) · (k × n), f32.
fn gemm_gflops(m: usize, k: usize, n: usize) -> f64 {
    let dev = Device::Cpu;
    let a = Tensor::randn(0f32, 1.0, (m, k), &dev).unwrap();
    let b = Tensor::randn(0f32, 1.0, (k, n), &dev).unwrap();
    product_gflops(m, k, n, || a.matmul(&b).unwrap())
}

/// simgap's FLOP/s for the same product through its own layer path, `fused::linear` (x (m ×
/// k) · Wᵀ, W (n × k)): the product cut into one block per thread, each a single-threaded
/// `gemm` call, where candle hands `gemm` the whole product on rayon's threads.
fn linear_gflops(m: usize, k: usize, n: usize) -> f64 {
    let dev = Device::Cpu;
    let x = Tensor::randn(0f32, 1.0, (m, k), &dev).unwrap();
    let w = Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap();
    product_gflops(m, k, n, || fused::linear::linear(&x, &w, None).unwrap())
}

/// The matrix products the models spend their time in, (name, m, k, n): the library's
/// ceiling for each model, timed against `torch.matmul` on the same shapes when PyTorch is
/// installed.
const GEMM_SHAPES: [(&str, usize, usize, usize); 6] = [
    ("square 1024", 1024, 1024, 1024),
    ("vit-tiny qkv (B·N × D · D × 3D)", 3152, 192, 576),
    ("vit-tiny mlp fc2 (B·N × 4D · 4D × D)", 3152, 768, 192),
    ("resnet18 layer1 conv, one image (O × C·9 · C·9 × H·W)", 64, 576, 3136),
    ("resnet18 layer4 conv, one image", 512, 4608, 49),
    ("resnet18 layer4 conv, batch 16", 512, 4608, 784),
];

/// Prints candle's, simgap's layer path's and (where installed) PyTorch's FLOP/s on
/// [`GEMM_SHAPES`].
fn gemm_table(peers: bool) {
    let torch: Vec<Option<f64>> = if peers {
        let shapes: Vec<String> = GEMM_SHAPES.iter().map(|(_, m, k, n)| format!("{m}x{k}x{n}")).collect();
        let out = std::process::Command::new("python3").arg(concat!(env!("CARGO_MANIFEST_DIR"), "/benches/peers/torch_models.py")).arg("gemm").args(&shapes).env("OMP_NUM_THREADS", "2").output().unwrap();
        String::from_utf8_lossy(&out.stdout).split_whitespace().map(|v| v.parse().ok()).collect()
    } else {
        vec![]
    };
    for (i, (name, m, k, n)) in GEMM_SHAPES.iter().enumerate() {
        let (ours, split) = (gemm_gflops(*m, *k, *n), linear_gflops(*m, *k, *n));
        let theirs = torch.get(i).copied().flatten().map_or("null".into(), |t| format!("{t:.1}"));
        println!("{{\"gemm\":\"{name}\",\"m\":{m},\"k\":{k},\"n\":{n},\"candle_gflops\":{ours:.1},\"simgap_gflops\":{split:.1},\"torch_gflops\":{theirs}}}");
    }
}

fn one(preset: &str) {
    let dev = Device::Cpu;
    let m = model::build(preset, 1000, SIZE, 0, &dev).unwrap();
    let x = Tensor::randn(0f32, 1.0, (BATCH, 3, SIZE, SIZE), &dev).unwrap();
    let y = Tensor::from_vec((0..BATCH as u32).collect::<Vec<_>>(), BATCH, &dev).unwrap();
    let before = peak_rss_mib();
    // Inference.
    let _ = m.forward(&x).unwrap();
    let reps = REPS;
    let t = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(m.forward(&x).unwrap().logits.sum_all().unwrap().to_scalar::<f32>().unwrap());
    }
    let infer = (reps * BATCH) as f64 / t.elapsed().as_secs_f64();
    // Training: forward, backward, AdamW step.
    m.set_training(true);
    let mut opt = AdamW::new(m.params().trainable(), AdamWConfig::default()).unwrap();
    let step = |m: &dyn model::ImageModel, opt: &mut AdamW| {
        let out = m.forward(&x).unwrap();
        let loss = candle_nn::loss::cross_entropy(&out.logits, &y).unwrap();
        let grads = loss.backward().unwrap();
        opt.step(&grads, 1e-4, Some(1.0)).unwrap();
    };
    step(m.as_ref(), &mut opt);
    let t = Instant::now();
    for _ in 0..reps {
        step(m.as_ref(), &mut opt);
    }
    let train = (reps * BATCH) as f64 / t.elapsed().as_secs_f64();
    let peak = peak_rss_mib();
    let mm = matmul_gflops();
    let flops = 2.0 * gmacs(preset) * 1e9;
    println!(
        "{{\"model\":\"{preset}\",\"params\":{},\"infer_img_s\":{infer:.2},\"train_img_s\":{train:.2},\"infer_gflops\":{:.1},\"train_gflops\":{:.1},\"matmul_gflops\":{mm:.1},\"peak_rss_mib\":{peak:.0},\"rss_before_mib\":{before:.0}}}",
        m.params().count(),
        infer * flops / 1e9,
        train * 3.0 * flops / 1e9
    );
    if preset == "vil-t" {
        // The mLSTM cell alone at ViL-T's shapes, 24 sub-blocks of 196 tokens, 4 heads of 96,
        // on ViL's packed [q, k, v] layout: forward, and forward + backward, unfused (heads
        // copied out for `mlstm::parallel`) and fused, timed one after the other here.
        let qkv = Var::from_tensor(&Tensor::randn(0f32, 1.0, (BATCH, 196, 3, 4, 96), &dev).unwrap()).unwrap();
        let gates = Var::from_tensor(&Tensor::randn(0f32, 1.0, (BATCH, 196, 2, 4), &dev).unwrap()).unwrap();
        let (qkv, gates) = (qkv.as_tensor(), gates.as_tensor());
        let time = |fused: bool, backward: bool| {
            let run = || {
                let h = if fused { fused::mlstm::chunkwise_packed(qkv, gates, fused::mlstm::CHUNK) } else { fused::mlstm::unfused_packed(qkv, gates) };
                let total = h.unwrap().sum_all().unwrap();
                if backward {
                    std::hint::black_box(total.backward().unwrap());
                } else {
                    std::hint::black_box(total.to_scalar::<f32>().unwrap());
                }
            };
            run();
            let t = Instant::now();
            for _ in 0..24 {
                run();
            }
            t.elapsed().as_secs_f64()
        };
        let (cell, fused_cell) = (time(false, false), time(true, false));
        let (cell_train, fused_train) = (time(false, true), time(true, true));
        let forward = BATCH as f64 / infer;
        println!(
            "{{\"model\":\"vil-t\",\"mlstm_cell_s_per_forward\":{cell:.3},\"fused_cell_s_per_forward\":{fused_cell:.3},\"fused_forward_speedup\":{:.2},\"mlstm_cell_s_per_train\":{cell_train:.3},\"fused_cell_s_per_train\":{fused_train:.3},\"fused_train_speedup\":{:.2},\"forward_s\":{forward:.3},\"mlstm_share\":{:.3},\"fused_share\":{:.3}}}",
            cell / fused_cell,
            cell_train / fused_train,
            cell / forward,
            fused_cell / forward
        );
    }
}

fn main() {
    model::tune_allocator();
    if let Ok(preset) = std::env::var("SIMGAP_BENCH_ONE") {
        one(&preset);
        return;
    }
    let models = std::env::var("SIMGAP_BENCH_MODELS").unwrap_or_else(|_| "vil-t,vit-tiny,resnet18,convnext-atto,efficientnet-lite0".into());
    println!("batch {BATCH}, {SIZE}², 1000 classes, CPU ({} threads)", std::thread::available_parallelism().map_or(1, |n| n.get()));
    let peers = have_torch();
    if !peers {
        println!("PyTorch peers skipped: python3 with torch, timm and einops not found (pip install torch timm einops)");
    }
    gemm_table(peers);
    // Rounds of (simgap, PyTorch) one after the other per model: on a shared machine one
    // pair's ratio mixes two load levels; the median over rounds is the figure to quote.
    let rounds: usize = std::env::var("SIMGAP_BENCH_ROUNDS").ok().and_then(|r| r.parse().ok()).filter(|&r| r > 0).unwrap_or(1);
    for preset in models.split(',') {
        let mut ratios = Vec::new();
        for _ in 0..rounds {
            let out = std::process::Command::new(std::env::current_exe().unwrap()).env("SIMGAP_BENCH_ONE", preset).output().unwrap();
            let ours = String::from_utf8_lossy(&out.stdout).to_string();
            print!("{ours}");
            if !out.status.success() {
                eprintln!("{preset}: {}", String::from_utf8_lossy(&out.stderr));
                break;
            }
            if peers {
                ratios.extend(peer(preset, &ours));
            }
        }
        if rounds > 1 && !ratios.is_empty() {
            let median = |k: usize| simgap::eval::retrieval::median(ratios.iter().map(|r: &[f64; 3]| r[k]).collect()).unwrap_or(f64::NAN);
            let list = |k: usize| ratios.iter().map(|r| format!("{:.2}", r[k])).collect::<Vec<_>>().join(",");
            println!("{{\"model\":\"{preset}\",\"rounds\":{},\"median_simgap_over_pytorch\":{{\"infer\":{:.2},\"train\":{:.2},\"peak_rss\":{:.2}}},\"infer\":[{}],\"train\":[{}]}}", ratios.len(), median(0), median(1), median(2), list(0), list(1));
        }
    }
}

/// Whether the PyTorch peers can run (`benches/peers/torch_models.py`).
fn have_torch() -> bool {
    std::process::Command::new("python3").args(["-c", "import torch, timm, einops"]).output().is_ok_and(|o| o.status.success())
}

/// Times the PyTorch peer of `preset` in its own process right after simgap's run
/// (`ours`: that run's JSON line) and prints its line and simgap / PyTorch ratios; returns
/// the ratios (inference, training, peak) where both runs gave them.
fn peer(preset: &str, ours: &str) -> Option<[f64; 3]> {
    let root = env!("CARGO_MANIFEST_DIR");
    let out = std::process::Command::new("python3")
        .arg(format!("{root}/benches/peers/torch_models.py"))
        .args([preset, &BATCH.to_string(), &SIZE.to_string(), &REPS.to_string()])
        .env("PYTHONPATH", format!("{root}/../shared/ref/vision-lstm"))
        .env("OMP_NUM_THREADS", "2")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    print!("{text}");
    if !out.status.success() {
        eprintln!("{preset} (PyTorch): {}", String::from_utf8_lossy(&out.stderr));
        return None;
    }
    let field = |line: &str, key: &str| line.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()).find(|v| v.get(key).is_some()).and_then(|v| v[key].as_f64());
    let ratio = |key: &str| match (field(ours, key), field(&text, key)) {
        (Some(a), Some(b)) if b > 0.0 => Some(a / b),
        _ => None,
    };
    let shown = |r: Option<f64>| r.map_or("null".into(), |r| format!("{r:.2}"));
    let (infer, train, peak) = (ratio("infer_img_s"), ratio("train_img_s"), ratio("peak_rss_mib"));
    println!("{{\"model\":\"{preset}\",\"simgap_over_pytorch\":{{\"infer\":{},\"train\":{},\"peak_rss\":{}}}}}", shown(infer), shown(train), shown(peak));
    Some([infer?, train?, peak?])
}
