//! ConvNeXt V2 (Woo et al. 2023): a 4×4 patchify stem, four stages of blocks (depthwise
//! 7×7 convolution, LayerNorm, pointwise MLP with GELU and global response normalisation,
//! residual), LayerNorm + 2×2 convolutions between stages, global average pooling, a final
//! LayerNorm and the head. `convnext-atto` (dims 40–320, depths 2-2-6-2) has 3,708,400
//! parameters with 1000 classes; names follow the official release.

use super::fused::{self, depthwise::depthwise};
use super::ops::{layer_norm, linear, linear_gelu};
use super::params::{Init, Params};
use super::{ImageModel, InputSize, ModelError, Output};
use candle_core::{Device, Tensor};
use serde::Serialize;

/// A ConvNeXt V2 configuration.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ConvNextConfig {
    /// Widths of the four stages.
    pub dims: [usize; 4],
    /// Blocks per stage.
    pub depths: [usize; 4],
    /// Input image size.
    pub input: InputSize,
    /// Classes.
    pub classes: usize,
}

impl ConvNextConfig {
    /// `convnext-atto` or `convnext-micro` (dims 8–64, one block per stage).
    pub fn preset(name: &str, classes: usize, input: InputSize) -> Option<Self> {
        match name {
            "convnext-atto" => Some(ConvNextConfig { dims: [40, 80, 160, 320], depths: [2, 2, 6, 2], input, classes }),
            "convnext-micro" => Some(ConvNextConfig { dims: [8, 16, 32, 64], depths: [1, 1, 1, 1], input, classes }),
            _ => None,
        }
    }
}

/// A ConvNeXt V2 over its parameters.
pub struct ConvNext {
    /// The configuration.
    pub config: ConvNextConfig,
    /// Parameters (official names).
    pub params: Params,
}

const EPS: f64 = 1e-6;

impl ConvNext {
    /// A freshly initialised model (truncated normal 0.02 weights, zero biases).
    pub fn new(config: ConvNextConfig, seed: u64, device: &Device) -> Result<Self, ModelError> {
        if !config.input.width.is_multiple_of(32) || !config.input.height.is_multiple_of(32) || config.classes == 0 {
            return Err(ModelError::Config(format!("ConvNeXt needs image sides that are multiples of 32 (got {}) and a class", config.input)));
        }
        let mut p = Params::new(seed, device);
        let d = config.dims;
        let norm = |p: &mut Params, name: &str, c: usize| -> Result<(), ModelError> {
            p.make(&format!("{name}.weight"), &[c], Init::Ones)?;
            p.make(&format!("{name}.bias"), &[c], Init::Zeros)?;
            Ok(())
        };
        p.make("downsample_layers.0.0.weight", &[d[0], 3, 4, 4], Init::TruncNormal(0.02))?;
        p.make("downsample_layers.0.0.bias", &[d[0]], Init::Zeros)?;
        norm(&mut p, "downsample_layers.0.1", d[0])?;
        for i in 1..4 {
            norm(&mut p, &format!("downsample_layers.{i}.0"), d[i - 1])?;
            p.make(&format!("downsample_layers.{i}.1.weight"), &[d[i], d[i - 1], 2, 2], Init::TruncNormal(0.02))?;
            p.make(&format!("downsample_layers.{i}.1.bias"), &[d[i]], Init::Zeros)?;
        }
        for (i, (&c, &n)) in d.iter().zip(&config.depths).enumerate() {
            for j in 0..n {
                let b = |s: &str| format!("stages.{i}.{j}.{s}");
                p.make(&b("dwconv.weight"), &[c, 1, 7, 7], Init::TruncNormal(0.02))?;
                p.make(&b("dwconv.bias"), &[c], Init::Zeros)?;
                norm(&mut p, &b("norm"), c)?;
                p.make(&b("pwconv1.weight"), &[4 * c, c], Init::TruncNormal(0.02))?;
                p.make(&b("pwconv1.bias"), &[4 * c], Init::Zeros)?;
                p.make(&b("grn.gamma"), &[1, 1, 1, 4 * c], Init::Zeros)?;
                p.make(&b("grn.beta"), &[1, 1, 1, 4 * c], Init::Zeros)?;
                p.make(&b("pwconv2.weight"), &[c, 4 * c], Init::TruncNormal(0.02))?;
                p.make(&b("pwconv2.bias"), &[c], Init::Zeros)?;
            }
        }
        norm(&mut p, "norm", d[3])?;
        p.make("head.weight", &[config.classes, d[3]], Init::TruncNormal(0.02))?;
        p.make("head.bias", &[config.classes], Init::Zeros)?;
        Ok(ConvNext { config, params: p })
    }

    fn ln(&self, x: &Tensor, name: &str) -> Result<Tensor, ModelError> {
        Ok(layer_norm(x, &self.params.get(&format!("{name}.weight"))?, &self.params.get(&format!("{name}.bias"))?, EPS)?)
    }

    /// A strided convolution on channels-last x, returning channels-last.
    fn conv(&self, x: &Tensor, name: &str, stride: usize) -> Result<Tensor, ModelError> {
        let w = self.params.get(&format!("{name}.weight"))?;
        let y = fused::conv::conv2d(&x.permute((0, 3, 1, 2))?, &w, stride, 0)?.permute((0, 2, 3, 1))?;
        Ok(fused::channel::add_bias(&y, &self.params.get(&format!("{name}.bias"))?)?)
    }
}

impl ImageModel for ConvNext {
    fn forward(&self, images: &Tensor) -> Result<Output, ModelError> {
        let mut x = images.permute((0, 2, 3, 1))?.contiguous()?; // channels-last
        for (i, &n) in self.config.depths.iter().enumerate() {
            x = if i == 0 {
                let y = self.conv(&x, "downsample_layers.0.0", 4)?;
                self.ln(&y, "downsample_layers.0.1")?
            } else {
                let y = self.ln(&x, &format!("downsample_layers.{i}.0"))?;
                self.conv(&y, &format!("downsample_layers.{i}.1"), 2)?
            };
            for j in 0..n {
                let p = |s: &str| self.params.get(&format!("stages.{i}.{j}.{s}"));
                let y = depthwise(&x, &p("dwconv.weight")?, &p("dwconv.bias")?, 7)?;
                let y = self.ln(&y, &format!("stages.{i}.{j}.norm"))?;
                let y = linear_gelu(&y, &p("pwconv1.weight")?, Some(&p("pwconv1.bias")?))?;
                let y = fused::grn::grn(&y, &p("grn.gamma")?, &p("grn.beta")?)?;
                let y = linear(&y, &p("pwconv2.weight")?, Some(&p("pwconv2.bias")?))?;
                x = (x + y)?;
            }
        }
        let pooled = x.mean(2)?.mean(1)?;
        let embedding = self.ln(&pooled, "norm")?;
        let logits = linear(&embedding, &self.params.get("head.weight")?, Some(&self.params.get("head.bias")?))?;
        Ok(Output { logits, embedding, features: x.permute((0, 3, 1, 2))? })
    }

    super::model_accessors!();

    fn name(&self) -> String {
        format!("convnext-v2(dims {:?}, depths {:?}, {}, {} classes)", self.config.dims, self.config.depths, self.config.input, self.config.classes)
    }

    fn freeze_prefixes(&self, layers: usize) -> Vec<String> {
        let mut out = vec!["downsample_layers.0.".to_string()];
        for i in 0..layers.min(4) {
            out.push(format!("stages.{i}."));
            if i + 1 < 4 {
                out.push(format!("downsample_layers.{}.", i + 1));
            }
        }
        out
    }
}
