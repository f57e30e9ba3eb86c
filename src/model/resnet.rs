//! ResNet (He et al.) with basic blocks: ResNet-18 as in torchvision (names included), and
//! a narrow `resnet-micro` for CPU tests. Convolutions, batch norm, ReLU and the stem's max
//! pooling are the fused ops of [`super::fused`]; batch norm uses the batch's statistics while
//! training (updating the running statistics), the running statistics otherwise.

use super::fused::{self, activation::relu};
use super::ops::linear;
use super::params::{Init, Params};
use super::{ImageModel, InputSize, ModelError, Output};
use candle_core::{Device, Tensor};
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

/// A ResNet configuration.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ResNetConfig {
    /// Widths of the four stages.
    pub widths: [usize; 4],
    /// Basic blocks per stage.
    pub blocks: [usize; 4],
    /// Input image size.
    pub input: InputSize,
    /// Classes.
    pub classes: usize,
}

impl ResNetConfig {
    /// `resnet18` or `resnet-micro` (widths 8–64, one block per stage).
    pub fn preset(name: &str, classes: usize, input: InputSize) -> Option<Self> {
        match name {
            "resnet18" => Some(ResNetConfig { widths: [64, 128, 256, 512], blocks: [2, 2, 2, 2], input, classes }),
            "resnet-micro" => Some(ResNetConfig { widths: [8, 16, 32, 64], blocks: [1, 1, 1, 1], input, classes }),
            _ => None,
        }
    }
}

/// A ResNet over its parameters.
pub struct ResNet {
    /// The configuration.
    pub config: ResNetConfig,
    /// Parameters and BatchNorm buffers (torchvision names).
    pub params: Params,
    training: AtomicBool,
    /// While AdaBN re-estimates: per batch-norm layer, the sums of its batch means and
    /// unbiased variances and the number of batches.
    restat: Mutex<Option<BTreeMap<String, BatchSums>>>,
}

/// One batch-norm layer's sums while AdaBN re-estimates: batch means, unbiased batch
/// variances, batches.
type BatchSums = (Tensor, Tensor, usize);

const BN_EPS: f64 = 1e-5;
const BN_MOMENTUM: f64 = 0.1;

fn conv(p: &mut Params, name: &str, out: usize, inp: usize, k: usize) -> Result<(), ModelError> {
    // Kaiming normal, fan_out, ReLU gain (torchvision's ResNet init).
    p.make(&format!("{name}.weight"), &[out, inp, k, k], Init::Normal((2.0 / (out * k * k) as f32).sqrt()))?;
    Ok(())
}

fn bn(p: &mut Params, name: &str, c: usize, zero_gamma: bool) -> Result<(), ModelError> {
    p.make(&format!("{name}.weight"), &[c], if zero_gamma { Init::Zeros } else { Init::Ones })?;
    p.make(&format!("{name}.bias"), &[c], Init::Zeros)?;
    p.make(&format!("{name}.running_mean"), &[c], Init::Zeros)?;
    p.make(&format!("{name}.running_var"), &[c], Init::Ones)?;
    Ok(())
}

impl ResNet {
    /// A freshly initialised model.
    pub fn new(config: ResNetConfig, seed: u64, device: &Device) -> Result<Self, ModelError> {
        if config.input.width.min(config.input.height) < 32 || config.classes == 0 {
            return Err(ModelError::Config(format!("ResNet needs images of at least 32² (got {}) and a class", config.input)));
        }
        let mut p = Params::new(seed, device);
        let w = config.widths;
        conv(&mut p, "conv1", w[0], 3, 7)?;
        bn(&mut p, "bn1", w[0], false)?;
        let mut inp = w[0];
        for (s, (&width, &n)) in w.iter().zip(&config.blocks).enumerate() {
            for b in 0..n {
                let pre = format!("layer{}.{b}", s + 1);
                conv(&mut p, &format!("{pre}.conv1"), width, inp, 3)?;
                bn(&mut p, &format!("{pre}.bn1"), width, false)?;
                conv(&mut p, &format!("{pre}.conv2"), width, width, 3)?;
                bn(&mut p, &format!("{pre}.bn2"), width, false)?;
                if b == 0 && (s > 0 || inp != width) {
                    conv(&mut p, &format!("{pre}.downsample.0"), width, inp, 1)?;
                    bn(&mut p, &format!("{pre}.downsample.1"), width, false)?;
                }
                inp = width;
            }
        }
        p.make("fc.weight", &[config.classes, w[3]], Init::Uniform(1.0 / (w[3] as f32).sqrt()))?;
        p.make("fc.bias", &[config.classes], Init::Uniform(1.0 / (w[3] as f32).sqrt()))?;
        Ok(ResNet { config, params: p, training: AtomicBool::new(false), restat: Mutex::new(None) })
    }

    fn bn(&self, x: &Tensor, name: &str) -> Result<Tensor, ModelError> {
        let g = |s: &str| self.params.get(&format!("{name}.{s}"));
        let c = x.dim(1)?;
        let mut restat = self.restat.lock().expect("statistics lock");
        // Batch statistics while re-estimating (AdaBN) or training an unfrozen layer; frozen
        // layers (fine-tuning) keep their running statistics.
        if restat.is_some() || (self.training.load(Ordering::Relaxed) && !self.params.is_frozen(&format!("{name}.weight"))) {
            let (y, batch_mean, batch_var) = fused::batch_norm::batch_norm(x, &g("weight")?, &g("bias")?, BN_EPS)?;
            let n = (x.elem_count() / c) as f64;
            match restat.as_mut() {
                // Re-estimation: summed per layer (unbiased variances), the running statistics untouched.
                Some(acc) => {
                    let unbiased = (batch_var * (n / (n - 1.0).max(1.0)))?;
                    let entry = acc.entry(name.to_string()).or_insert((batch_mean.zeros_like()?, unbiased.zeros_like()?, 0));
                    *entry = ((&entry.0 + batch_mean)?, (&entry.1 + unbiased)?, entry.2 + 1);
                }
                None => {
                    let rm = ((g("running_mean")? * (1.0 - BN_MOMENTUM))? + (batch_mean * BN_MOMENTUM)?)?;
                    let rv = ((g("running_var")? * (1.0 - BN_MOMENTUM))? + (batch_var * (BN_MOMENTUM * n / (n - 1.0).max(1.0)))?)?;
                    self.params.set(&format!("{name}.running_mean"), &rm)?;
                    self.params.set(&format!("{name}.running_var"), &rv)?;
                }
            }
            return Ok(y);
        }
        Ok(fused::batch_norm::with_statistics(x, &g("running_mean")?, &g("running_var")?, &g("weight")?, &g("bias")?, BN_EPS)?)
    }

    fn conv(&self, x: &Tensor, name: &str, stride: usize, padding: usize) -> Result<Tensor, ModelError> {
        Ok(fused::conv::conv2d(x, &self.params.get(&format!("{name}.weight"))?, stride, padding)?)
    }
}

impl ImageModel for ResNet {
    fn forward(&self, images: &Tensor) -> Result<Output, ModelError> {
        let x = relu(&self.bn(&self.conv(images, "conv1", 2, 3)?, "bn1")?)?;
        let mut x = fused::pool::max_pool2d(&x, 3, 2, 1)?;
        for (s, &n) in self.config.blocks.iter().enumerate() {
            for b in 0..n {
                let pre = format!("layer{}.{b}", s + 1);
                let stride = if b == 0 && s > 0 { 2 } else { 1 };
                let y = relu(&self.bn(&self.conv(&x, &format!("{pre}.conv1"), stride, 1)?, &format!("{pre}.bn1"))?)?;
                let y = self.bn(&self.conv(&y, &format!("{pre}.conv2"), 1, 1)?, &format!("{pre}.bn2"))?;
                let shortcut = if self.params.all().contains_key(&format!("{pre}.downsample.0.weight")) {
                    self.bn(&self.conv(&x, &format!("{pre}.downsample.0"), stride, 0)?, &format!("{pre}.downsample.1"))?
                } else {
                    x.clone()
                };
                x = relu(&(y + shortcut)?)?;
            }
        }
        let embedding = x.mean(3)?.mean(2)?;
        let logits = linear(&embedding, &self.params.get("fc.weight")?, Some(&self.params.get("fc.bias")?))?;
        Ok(Output { logits, embedding, features: x })
    }

    super::model_accessors!();

    fn name(&self) -> String {
        format!("resnet(widths {:?}, blocks {:?}, {}, {} classes)", self.config.widths, self.config.blocks, self.config.input, self.config.classes)
    }

    fn head_prefix(&self) -> &'static str {
        "fc."
    }

    fn freeze_prefixes(&self, layers: usize) -> Vec<String> {
        let mut out = vec!["conv1.".to_string(), "bn1.".to_string()];
        out.extend((0..layers.min(4)).map(|i| format!("layer{}.", i + 1)));
        out
    }

    fn set_training(&self, training: bool) {
        self.training.store(training, Ordering::Relaxed);
    }

    fn reestimate_norms(&mut self, batches: &[Tensor]) -> Result<usize, ModelError> {
        *self.restat.lock().expect("statistics lock") = Some(BTreeMap::new());
        let passes: Result<Vec<_>, _> = batches.iter().map(|b| self.forward(b)).collect();
        let sums = self.restat.lock().expect("statistics lock").take().unwrap_or_default();
        passes?;
        for (name, (mean, var, n)) in &sums {
            self.params.set(&format!("{name}.running_mean"), &(mean / *n as f64)?)?;
            self.params.set(&format!("{name}.running_var"), &(var / *n as f64)?)?;
        }
        Ok(sums.len())
    }
}
