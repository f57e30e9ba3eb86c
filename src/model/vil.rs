//! Vision-LSTM ("VisionLSTM2"), as described in `../shared/docs/vil.md`: patch embedding,
//! learnable position embedding, block pairs scanning the tokens forward then flipped,
//! the ViL layer around an mLSTM cell, final norm, bilateral concat pooling, legacy norm
//! and head. Parameter names are the official checkpoint names.

use super::fused;
use super::ops::{flip, layer_norm, linear, silu};
use super::params::{Init, Params};
use super::{ImageModel, InputSize, ModelError, Output};
use candle_core::{Device, Tensor, D};
use serde::Serialize;

/// mLSTM heads per layer.
pub const HEADS: usize = 4;
/// Block size of the headwise q/k/v projections.
const QKV_BLOCK: usize = 4;
/// LayerNorm epsilon of the block norms and the final norm.
const EPS: f64 = 1e-6;
/// LayerNorm epsilon of the legacy norm and the per-head output norm (PyTorch's default).
const EPS_DEFAULT: f64 = 1e-5;

/// A ViL configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct VilConfig {
    /// Token width.
    pub dim: usize,
    /// Block pairs (each pair: one forward and one flipped sub-block).
    pub depth: usize,
    /// Patch side (pixels).
    pub patch: usize,
    /// Input image size (pixels; each side a multiple of `patch`).
    pub input: InputSize,
    /// Output classes.
    pub classes: usize,
}

impl VilConfig {
    /// A preset by name: `vil-t`, `vil-s`, `vil-b` (patch 16) or `vil-micro` (dim 32,
    /// 2 pairs, patch 8: for tests on the CPU).
    pub fn preset(name: &str, classes: usize, input: InputSize) -> Option<Self> {
        let (dim, depth, patch) = match name {
            "vil-t" => (192, 12, 16),
            "vil-s" => (384, 12, 16),
            "vil-b" => (768, 12, 16),
            "vil-micro" => (32, 2, 8),
            _ => return None,
        };
        Some(VilConfig { dim, depth, patch, input, classes })
    }

    /// Inner width of the ViL layer (2 · dim).
    pub fn inner(&self) -> usize {
        2 * self.dim
    }

    /// Patch rows and columns.
    pub fn grid(&self) -> (usize, usize) {
        (self.input.height / self.patch, self.input.width / self.patch)
    }
}

/// A ViL model over its parameters.
pub struct Vil {
    /// The configuration.
    pub config: VilConfig,
    /// The parameters, by official name.
    pub params: Params,
}

fn sub_block_names(i: usize) -> [String; 2] {
    [format!("blocks.{i}.rowwise_from_top_left"), format!("blocks.{i}.rowwise_from_bot_right")]
}

impl Vil {
    /// A freshly initialised model (the official initialisation; values from `seed`).
    pub fn new(config: VilConfig, seed: u64, device: &Device) -> Result<Self, ModelError> {
        let InputSize { width, height } = config.input;
        if width % config.patch != 0 || height % config.patch != 0 || width.min(height) < config.patch {
            return Err(ModelError::Config(format!("image size {} is not a multiple of the patch size {}", config.input, config.patch)));
        }
        if !config.inner().is_multiple_of(HEADS * QKV_BLOCK) || config.classes == 0 {
            return Err(ModelError::Config(format!("dim {} must be a multiple of 8, and classes at least 1", config.dim)));
        }
        let mut p = Params::new(seed, device);
        let (dim, inner, (gh, gw), pp) = (config.dim, config.inner(), config.grid(), config.patch);
        p.make("patch_embed.proj.weight", &[dim, 3, pp, pp], Init::Uniform(1.0 / ((3 * pp * pp) as f32).sqrt()))?;
        p.make("patch_embed.proj.bias", &[dim], Init::Zeros)?;
        p.make("pos_embed.embed", &[1, gh, gw, dim], Init::TruncNormal(0.02))?;
        let up_std = (2.0 / (5.0 * dim as f32)).sqrt();
        for i in 0..config.depth {
            for b in sub_block_names(i) {
                let n = |s: &str| format!("{b}.{s}");
                p.make(&n("norm.weight"), &[dim], Init::Zeros)?;
                p.make(&n("norm.bias"), &[dim], Init::Zeros)?;
                p.make(&n("layer.proj_up.weight"), &[2 * inner, dim], Init::Normal(up_std))?;
                p.make(&n("layer.proj_up.bias"), &[2 * inner], Init::Zeros)?;
                for qkv in ["q_proj", "k_proj", "v_proj"] {
                    p.make(&n(&format!("layer.{qkv}.weight")), &[inner / QKV_BLOCK, QKV_BLOCK, QKV_BLOCK], Init::Normal(up_std))?;
                    p.make(&n(&format!("layer.{qkv}.bias")), &[inner], Init::Zeros)?;
                }
                p.make(&n("layer.conv.weight"), &[inner, 1, 3, 3], Init::Uniform(1.0 / 3.0))?;
                p.make(&n("layer.conv.bias"), &[inner], Init::Zeros)?;
                p.make(&n("layer.mlstm_cell.igate.weight"), &[HEADS, 3 * inner], Init::Zeros)?;
                p.make(&n("layer.mlstm_cell.igate.bias"), &[HEADS], Init::Normal(0.1))?;
                p.make(&n("layer.mlstm_cell.fgate.weight"), &[HEADS, 3 * inner], Init::Zeros)?;
                p.make(&n("layer.mlstm_cell.fgate.bias"), &[HEADS], Init::Linspace(3.0, 6.0))?;
                p.make(&n("layer.mlstm_cell.outnorm.weight"), &[inner], Init::Zeros)?;
                p.make(&n("layer.mlstm_cell.outnorm.bias"), &[inner], Init::Zeros)?;
                p.make(&n("layer.learnable_skip"), &[inner], Init::Ones)?;
                p.make(&n("layer.proj_down.weight"), &[dim, inner], Init::Normal(2.0 / (dim as f32).sqrt() / (2 * config.depth) as f32))?;
                p.make(&n("layer.proj_down.bias"), &[dim], Init::Zeros)?;
            }
        }
        p.make("norm.weight", &[dim], Init::Zeros)?;
        p.make("norm.bias", &[dim], Init::Zeros)?;
        p.make("legacy_norm.weight", &[2 * dim], Init::Ones)?;
        p.make("legacy_norm.bias", &[2 * dim], Init::Zeros)?;
        p.make("head.weight", &[config.classes, 2 * dim], Init::Normal(2e-5))?;
        p.make("head.bias", &[config.classes], Init::Zeros)?;
        Ok(Vil { config, params: p })
    }

    /// LayerNorm with the "residual weight" gamma = 1 + weight.
    fn residual_norm(&self, x: &Tensor, prefix: &str, eps: f64) -> Result<Tensor, ModelError> {
        let gamma = (self.params.get(&format!("{prefix}.weight"))? + 1.0)?;
        Ok(layer_norm(x, &gamma, &self.params.get(&format!("{prefix}.bias"))?, eps)?)
    }

    /// One sub-block: x + layer(norm(x)).
    fn sub_block(&self, x: &Tensor, prefix: &str) -> Result<Tensor, ModelError> {
        let c = &self.config;
        let (bsz, n, _) = x.dims3()?;
        let (inner, (gh, gw)) = (c.inner(), c.grid());
        let p = |s: &str| self.params.get(&format!("{prefix}.layer.{s}"));
        let h = self.residual_norm(x, &format!("{prefix}.norm"), EPS)?;
        // The up-projection's two halves as two products: x_m and z come out contiguous, and
        // backward nothing pads their gradients back to the joint width (a narrow's
        // backward), only the weight's halves.
        let (w_up, b_up) = (p("proj_up.weight")?, p("proj_up.bias")?);
        let half = |i: usize| linear(&h, &w_up.narrow(0, i * inner, inner)?, Some(&b_up.narrow(0, i * inner, inner)?));
        let (x_m, z) = (half(0)?, half(1)?);
        let grid = x_m.reshape((bsz, gh, gw, inner))?;
        let x_c = silu(&fused::depthwise::depthwise(&grid, &p("conv.weight")?, &p("conv.bias")?, 3)?)?.reshape((bsz, n, inner))?;
        // [q | k | v] per token: q and k headwise from x_c, v from x_m, in one op.
        let proj = |s: &str| [p(&format!("q_proj.{s}")), p(&format!("k_proj.{s}")), p(&format!("v_proj.{s}"))];
        let ([wq, wk, wv], [bq, bk, bv]) = (proj("weight"), proj("bias"));
        let packed = fused::qkv::pack([&wq?, &wk?, &wv?], [&bq?, &bk?, &bv?])?;
        let gates_in = fused::qkv::qkv(&x_c, &x_m, &packed, QKV_BLOCK)?;
        let cell = |s: &str| self.params.get(&format!("{prefix}.layer.mlstm_cell.{s}"));
        // Both gates in one projection: (B, N, 2·NH), ĩ then f̃ per head.
        let gate_w = Tensor::cat(&[cell("igate.weight")?, cell("fgate.weight")?], 0)?;
        let gate_b = Tensor::cat(&[cell("igate.bias")?, cell("fgate.bias")?], 0)?;
        // The fused cell reads [q, k, v] per token as it is, (B, N, 3, NH, DH): no head
        // transposes; it projects the gates from them itself (one consumer of qkv).
        let qkv = gates_in.reshape((bsz, n, 3, HEADS, inner / HEADS))?;
        let hcell = fused::mlstm::chunkwise_gated(&qkv, &gate_w, &gate_b, fused::mlstm::CHUNK)?; // (B, N, NH, DH)
        // The per-head output norm: a LayerNorm over each head's channels, then one affine.
        let gamma = (cell("outnorm.weight")? + 1.0)?;
        let normed = fused::layer_norm::layer_norm(&hcell.reshape((bsz, n, inner))?, &gamma, &cell("outnorm.bias")?, HEADS, EPS_DEFAULT)?;
        let h = (normed + fused::channel::scale(&x_c, &p("learnable_skip")?)?)?;
        let h = fused::gate::silu_gate(&h, &z)?;
        let out = linear(&h, &p("proj_down.weight")?, Some(&p("proj_down.bias")?))?;
        Ok((x + out)?)
    }
}

/// Patches (B, 3, H, W) → (B, N, 3·p·p), row-major over the patch grid, each patch
/// flattened as (channel, row, column) like a convolution weight.
pub fn patchify(images: &Tensor, patch: usize) -> candle_core::Result<Tensor> {
    let (b, c, h, w) = images.dims4()?;
    let (gh, gw) = (h / patch, w / patch);
    images.reshape((b, c, gh, patch, gw, patch))?.permute((0, 2, 4, 1, 3, 5))?.contiguous()?.reshape((b, gh * gw, c * patch * patch))
}

impl ImageModel for Vil {
    fn forward(&self, images: &Tensor) -> Result<Output, ModelError> {
        let c = &self.config;
        let (b, ch, h, w) = images.dims4()?;
        if ch != 3 || h != c.input.height || w != c.input.width {
            return Err(ModelError::Config(format!("ViL expects (B, 3, {}, {}) images, got ({b}, {ch}, {h}, {w})", c.input.height, c.input.width)));
        }
        let pw = self.params.get("patch_embed.proj.weight")?;
        let patches = patchify(images, c.patch)?;
        let mut x = linear(&patches, &pw.reshape((c.dim, 3 * c.patch * c.patch))?, Some(&self.params.get("patch_embed.proj.bias")?))?;
        let (gh, gw) = c.grid();
        let n = gh * gw;
        x = x.broadcast_add(&self.params.get("pos_embed.embed")?.reshape((1, n, c.dim))?)?;
        for i in 0..c.depth {
            let [fwd, bwd] = sub_block_names(i);
            x = self.sub_block(&x, &fwd)?;
            x = flip(&self.sub_block(&flip(&x, 1)?, &bwd)?, 1)?;
        }
        let x = self.residual_norm(&x, "norm", EPS)?;
        let pooled = Tensor::cat(&[x.narrow(1, 0, 1)?.squeeze(1)?, x.narrow(1, n - 1, 1)?.squeeze(1)?], D::Minus1)?;
        let embedding = layer_norm(&pooled, &self.params.get("legacy_norm.weight")?, &self.params.get("legacy_norm.bias")?, EPS_DEFAULT)?;
        let logits = linear(&embedding, &self.params.get("head.weight")?, Some(&self.params.get("head.bias")?))?;
        let features = x.transpose(1, 2)?.reshape((b, c.dim, gh, gw))?;
        Ok(Output { logits, embedding, features })
    }

    super::model_accessors!();

    fn name(&self) -> String {
        format!("vil(dim {}, {} pairs, patch {}, {}, {} classes)", self.config.dim, self.config.depth, self.config.patch, self.config.input, self.config.classes)
    }

    fn freeze_prefixes(&self, layers: usize) -> Vec<String> {
        let mut out = vec!["patch_embed.".to_string(), "pos_embed.".to_string()];
        out.extend((0..layers.min(self.config.depth)).map(|i| format!("blocks.{i}.")));
        out
    }
}
