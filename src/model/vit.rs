//! ViT (Dosovitskiy et al.): patch embedding, class token, learnable position embedding,
//! pre-norm transformer blocks (multi-head self-attention, GELU MLP), final norm, class
//! token to the head. LayerNorm and softmax are written by hand from differentiable ops
//! (candle's fused versions have no gradient).
//! Parameter names follow timm's `vit_tiny_patch16_224`.

use super::fused;
use super::ops::{layer_norm, linear, linear_gelu};
use super::params::{Init, Params};
use super::vil::patchify;
use super::{ImageModel, InputSize, ModelError, Output};
use candle_core::{Device, Tensor};
use serde::Serialize;

/// A ViT configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct VitConfig {
    /// Token width.
    pub dim: usize,
    /// Transformer blocks.
    pub depth: usize,
    /// Attention heads.
    pub heads: usize,
    /// Patch side.
    pub patch: usize,
    /// Input image size.
    pub input: InputSize,
    /// Classes.
    pub classes: usize,
}

impl VitConfig {
    /// `vit-tiny` (192, 12 blocks, 3 heads, patch 16) or `vit-micro` (32, 2, 2, patch 8).
    pub fn preset(name: &str, classes: usize, input: InputSize) -> Option<Self> {
        let (dim, depth, heads, patch) = match name {
            "vit-tiny" => (192, 12, 3, 16),
            "vit-micro" => (32, 2, 2, 8),
            _ => return None,
        };
        Some(VitConfig { dim, depth, heads, patch, input, classes })
    }
}

/// A ViT over its parameters.
pub struct Vit {
    /// The configuration.
    pub config: VitConfig,
    /// Parameters (timm names).
    pub params: Params,
}

const EPS: f64 = 1e-6;

impl Vit {
    /// A freshly initialised model.
    pub fn new(config: VitConfig, seed: u64, device: &Device) -> Result<Self, ModelError> {
        if !config.input.width.is_multiple_of(config.patch) || !config.input.height.is_multiple_of(config.patch) || !config.dim.is_multiple_of(config.heads) || config.classes == 0 {
            return Err(ModelError::Config(format!("ViT: size {} must be a multiple of patch {}, dim {} of heads {}", config.input, config.patch, config.dim, config.heads)));
        }
        let mut p = Params::new(seed, device);
        let (d, pp) = (config.dim, config.patch);
        let n = config.input.pixels() / (pp * pp);
        p.make("patch_embed.proj.weight", &[d, 3, pp, pp], Init::Uniform(1.0 / ((3 * pp * pp) as f32).sqrt()))?;
        p.make("patch_embed.proj.bias", &[d], Init::Zeros)?;
        p.make("cls_token", &[1, 1, d], Init::TruncNormal(0.02))?;
        p.make("pos_embed", &[1, n + 1, d], Init::TruncNormal(0.02))?;
        for i in 0..config.depth {
            let b = |s: &str| format!("blocks.{i}.{s}");
            for (name, out, inp) in [("attn.qkv", 3 * d, d), ("attn.proj", d, d), ("mlp.fc1", 4 * d, d), ("mlp.fc2", d, 4 * d)] {
                p.make(&b(&format!("{name}.weight")), &[out, inp], Init::TruncNormal(0.02))?;
                p.make(&b(&format!("{name}.bias")), &[out], Init::Zeros)?;
            }
            for norm in ["norm1", "norm2"] {
                p.make(&b(&format!("{norm}.weight")), &[d], Init::Ones)?;
                p.make(&b(&format!("{norm}.bias")), &[d], Init::Zeros)?;
            }
        }
        p.make("norm.weight", &[d], Init::Ones)?;
        p.make("norm.bias", &[d], Init::Zeros)?;
        p.make("head.weight", &[config.classes, d], Init::TruncNormal(0.02))?;
        p.make("head.bias", &[config.classes], Init::Zeros)?;
        Ok(Vit { config, params: p })
    }

    fn norm(&self, x: &Tensor, prefix: &str) -> Result<Tensor, ModelError> {
        Ok(layer_norm(x, &self.params.get(&format!("{prefix}.weight"))?, &self.params.get(&format!("{prefix}.bias"))?, EPS)?)
    }

    fn lin(&self, x: &Tensor, prefix: &str) -> Result<Tensor, ModelError> {
        Ok(linear(x, &self.params.get(&format!("{prefix}.weight"))?, Some(&self.params.get(&format!("{prefix}.bias"))?))?)
    }

    /// [`Self::lin`] with the GELU after it, in one node.
    fn lin_gelu(&self, x: &Tensor, prefix: &str) -> Result<Tensor, ModelError> {
        Ok(linear_gelu(x, &self.params.get(&format!("{prefix}.weight"))?, Some(&self.params.get(&format!("{prefix}.bias"))?))?)
    }
}

impl ImageModel for Vit {
    fn forward(&self, images: &Tensor) -> Result<Output, ModelError> {
        let c = &self.config;
        let (b, _, h, w) = images.dims4()?;
        if h != c.input.height || w != c.input.width {
            return Err(ModelError::Config(format!("ViT expects {} images, got {w}×{h}", c.input)));
        }
        let d = c.dim;
        let pw = self.params.get("patch_embed.proj.weight")?.reshape((d, 3 * c.patch * c.patch))?;
        let x = linear(&patchify(images, c.patch)?, &pw, Some(&self.params.get("patch_embed.proj.bias")?))?;
        let cls = self.params.get("cls_token")?.broadcast_as((b, 1, d))?;
        let mut x = Tensor::cat(&[&cls, &x], 1)?.broadcast_add(&self.params.get("pos_embed")?)?;
        let n = x.dim(1)?;
        for i in 0..c.depth {
            let pre = |s: &str| format!("blocks.{i}.{s}");
            let qkv = self.lin(&self.norm(&x, &pre("norm1"))?, &pre("attn.qkv"))?;
            let y = fused::attention::attention(&qkv, c.heads)?;
            x = (&x + self.lin(&y, &pre("attn.proj"))?)?;
            let m = self.lin_gelu(&self.norm(&x, &pre("norm2"))?, &pre("mlp.fc1"))?;
            x = (&x + self.lin(&m, &pre("mlp.fc2"))?)?;
        }
        let x = self.norm(&x, "norm")?;
        let embedding = x.narrow(1, 0, 1)?.squeeze(1)?;
        let logits = self.lin(&embedding, "head")?;
        let features = x.narrow(1, 1, n - 1)?.transpose(1, 2)?.reshape((b, d, c.input.height / c.patch, c.input.width / c.patch))?;
        Ok(Output { logits, embedding, features })
    }

    super::model_accessors!();

    fn name(&self) -> String {
        format!("vit(dim {}, {} blocks, {} heads, patch {}, {}, {} classes)", self.config.dim, self.config.depth, self.config.heads, self.config.patch, self.config.input, self.config.classes)
    }

    fn freeze_prefixes(&self, layers: usize) -> Vec<String> {
        let mut out = vec!["patch_embed.".to_string(), "cls_token".to_string(), "pos_embed".to_string()];
        out.extend((0..layers.min(self.config.depth)).map(|i| format!("blocks.{i}.")));
        out
    }
}
