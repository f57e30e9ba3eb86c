//! ResNet (He et al.) with basic blocks: ResNet-18 as in torchvision (names included), and
//! a narrow `resnet-micro` for CPU tests. Convolutions, batch norm, ReLU and the stem's max
//! pooling are the fused ops of [`super::fused`]; batch norm uses the batch's statistics while
//! training (updating the running statistics), the running statistics otherwise.

use super::fused::{self, activation::relu};
use super::norms::{make as bn, BatchNorms};
use super::ops::linear;
use super::params::{Init, Params};
use super::{ImageModel, InputSize, ModelError, Output};
use candle_core::{Device, Tensor};
use serde::Serialize;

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
    norms: BatchNorms,
}

const BN_EPS: f64 = 1e-5;
const BN_MOMENTUM: f64 = 0.1;

fn conv(p: &mut Params, name: &str, out: usize, inp: usize, k: usize) -> Result<(), ModelError> {
    // Kaiming normal, fan_out, ReLU gain (torchvision's ResNet init).
    p.make(&format!("{name}.weight"), &[out, inp, k, k], Init::Normal((2.0 / (out * k * k) as f32).sqrt()))?;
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
        Ok(ResNet { config, params: p, norms: BatchNorms::new(BN_EPS, BN_MOMENTUM) })
    }

    fn bn(&self, x: &Tensor, name: &str) -> Result<Tensor, ModelError> {
        self.norms.apply(&self.params, x, name)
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
        self.norms.set_training(training);
    }

    fn reestimate_norms(&mut self, batches: &[Tensor]) -> Result<usize, ModelError> {
        self.norms.reestimate(&self.params, batches, |b| self.forward(b))
    }
}
