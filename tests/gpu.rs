//! The GPU path (built only with `--features cuda`, run by `deploy/gpu/check.sh` on a
//! machine with an NVIDIA GPU): a few ViL-T training steps on the GPU from the same
//! initial weights and batch as on the CPU give the same losses and weights, up to the
//! difference of the two backends' float arithmetic.
#![cfg(feature = "cuda")]

use candle_core::{Device, Tensor};
use simgap::model;
use simgap::train::optim::{AdamW, AdamWConfig};

/// Losses of `steps` AdamW steps on one fixed batch, and one weight afterwards.
fn train_steps(device: &Device, steps: usize) -> (Vec<f32>, Vec<f32>) {
    let m = model::build("vil-t", 10, 224, 7, device).unwrap();
    let x: Vec<f32> = (0..4 * 3 * 224 * 224).map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0).collect();
    let x = Tensor::from_vec(x, (4, 3, 224, 224), device).unwrap();
    let y = Tensor::new(&[1u32, 3, 5, 7], device).unwrap();
    let mut opt = AdamW::new(m.params().trainable(), AdamWConfig::default()).unwrap();
    let mut losses = Vec::new();
    for _ in 0..steps {
        let loss = candle_nn::loss::cross_entropy(&m.forward(&x).unwrap().logits, &y).unwrap();
        losses.push(loss.to_device(&Device::Cpu).unwrap().to_scalar::<f32>().unwrap());
        opt.step(&loss.backward().unwrap(), 1e-4, Some(1.0)).unwrap();
    }
    let w = m.params().all()["blocks.5.rowwise_from_bot_right.layer.proj_up.weight"].as_tensor().to_device(&Device::Cpu).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    (losses, w)
}

#[test]
fn the_product_picks_the_gpu() {
    // What `simgap train` and the workbench run on: the GPU when its libraries load (the
    // CUDA build opens them at run time; a missing one sends the product to the CPU).
    assert!(simgap::model::device().is_cuda(), "simgap::model::device() chose the CPU on a GPU machine (stderr says why)");
}

#[test]
fn vil_t_training_steps_on_the_gpu_match_the_cpu() {
    let gpu = Device::new_cuda(0).expect("a CUDA GPU (this test is built only with --features cuda)");
    let (cpu_losses, cpu_w) = train_steps(&Device::Cpu, 3);
    let (gpu_losses, gpu_w) = train_steps(&gpu, 3);
    eprintln!("losses: CPU {cpu_losses:?}, GPU {gpu_losses:?}");
    for (c, g) in cpu_losses.iter().zip(&gpu_losses) {
        assert!((c - g).abs() <= 1e-3 * c.abs().max(1.0), "loss CPU {c} vs GPU {g}");
    }
    let worst = cpu_w.iter().zip(&gpu_w).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    let scale = cpu_w.iter().map(|v| v.abs()).fold(0f32, f32::max);
    eprintln!("max |w_cpu − w_gpu| / max |w| = {:.2e}", worst / scale);
    assert!(worst <= 1e-3 * scale, "weights after 3 steps differ by {worst} (scale {scale})");
}
