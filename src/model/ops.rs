//! Differentiable building blocks: written from candle's basic ops, or through
//! [`super::fused`]'s ops with their own backward where candle's op has no gradient
//! (`LayerNorm` with a bias; see `../shared/docs/toolchain-notes.md`) or the composed form
//! was the bottleneck (LayerNorm, linear layers, activations, flips).

use super::fused;
use candle_core::{Result, Tensor, D};

/// LayerNorm over the last dimension: (x − mean) / √(var + eps) · gamma + beta (the fused op
/// of [`fused::layer_norm`], one group).
pub fn layer_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    fused::layer_norm::layer_norm(x, gamma, beta, 1, eps)
}

/// Each row of a (B, D) tensor scaled to unit Euclidean length (zero rows stay zero):
/// the cosine-similarity form of embeddings and descriptors.
pub fn unit_rows(x: &Tensor) -> Result<Tensor> {
    x.broadcast_div(&(x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()? + 1e-12)?)
}

/// Cells per side of the grid descriptor.
pub const GRID_CELLS: usize = 4;

/// A spatial descriptor of a feature map (B, C, H, W): the mean feature of each of
/// `cells` × `cells` equal bands of rows and columns (band edges rounded down), each cell
/// L2-normalised, concatenated row-major into (B, cells²·C). Unlike the pooled embedding
/// it keeps where in the view things are, as SAD and HOG do.
pub fn grid_descriptor(features: &Tensor, cells: usize) -> Result<Tensor> {
    grid_descriptor_mapped(features, cells, |cell| Ok(cell.clone()))
}

/// [`grid_descriptor`] with `map` applied to each cell's mean feature (B, C) before it is
/// normalised: a learned projection of a student's cells into a teacher's feature space
/// (`crate::train::distill`). Differentiable through `map`.
pub fn grid_descriptor_mapped(features: &Tensor, cells: usize, map: impl Fn(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    let (_, _, h, w) = features.dims4()?;
    // Band k of n: [⌊k·n/cells⌋, ⌊(k+1)·n/cells⌋), at least one row or column wide.
    let band = |k: usize, n: usize| {
        let a = (k * n / cells).min(n - 1);
        (a, ((k + 1) * n / cells).clamp(a + 1, n))
    };
    let mut parts = Vec::with_capacity(cells * cells);
    for i in 0..cells {
        let (r0, r1) = band(i, h);
        for j in 0..cells {
            let (c0, c1) = band(j, w);
            let cell = features.narrow(2, r0, r1 - r0)?.narrow(3, c0, c1 - c0)?.mean(3)?.mean(2)?;
            parts.push(unit_rows(&map(&cell)?)?);
        }
    }
    Tensor::cat(&parts, 1)
}

/// log σ(x) = min(x, 0) − log(1 + e^(−|x|)), stable for large |x|.
pub fn log_sigmoid(x: &Tensor) -> Result<Tensor> {
    let neg_abs = x.abs()?.neg()?;
    x.minimum(0f64)? - (neg_abs.exp()? + 1.0)?.log()?
}

/// x · σ(x) (the fused op of [`fused::activation`]).
pub fn silu(x: &Tensor) -> Result<Tensor> {
    fused::activation::silu(x)
}

/// x Wᵀ + b for x (…, in), W (out, in), b (out): the fused op of [`fused::linear`].
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    fused::linear::linear(x, w, b)
}

/// GELU(x Wᵀ + b): [`linear`] with the exact GELU after it in the same node
/// ([`fused::linear::linear_gelu`]; ViT's MLP, ConvNeXt's pointwise convolution).
pub fn linear_gelu(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    fused::linear::linear_gelu(x, w, b)
}

/// Reverses axis `dim` (the fused op of [`fused::flip`]).
pub fn flip(x: &Tensor, dim: usize) -> Result<Tensor> {
    fused::flip::flip(x, dim)
}

/// A lower-triangular (t ≥ s) matrix of ones, for cumulative sums as matmuls.
pub fn lower_ones(n: usize, device: &candle_core::Device) -> Result<Tensor> {
    let v: Vec<f32> = (0..n * n).map(|i| if i % n <= i / n { 1.0 } else { 0.0 }).collect();
    Tensor::from_vec(v, (n, n), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn log_sigmoid_matches_the_definition() {
        let x = Tensor::new(&[-30.0f32, -2.0, 0.0, 1.5, 40.0], &Device::Cpu).unwrap();
        let got = log_sigmoid(&x).unwrap().to_vec1::<f32>().unwrap();
        for (g, v) in got.iter().zip([-30.0f32, -2.0, 0.0, 1.5, 40.0]) {
            let want = -((-v as f64).exp().ln_1p()) as f32;
            assert!((g - want).abs() < 1e-5, "{v}: {g} vs {want}");
        }
    }

    #[test]
    fn layer_norm_has_gradients_for_input_and_affine() {
        let dev = Device::Cpu;
        let x = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, 8), &dev).unwrap()).unwrap();
        let g = candle_core::Var::from_tensor(&Tensor::ones(8, candle_core::DType::F32, &dev).unwrap()).unwrap();
        let b = candle_core::Var::from_tensor(&Tensor::zeros(8, candle_core::DType::F32, &dev).unwrap()).unwrap();
        let y = layer_norm(&x, &g, &b, 1e-5).unwrap();
        let w = Tensor::randn(0f32, 1.0, (3, 8), &dev).unwrap();
        let grads = (y * w).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&x, &g, &b] {
            let gr = grads.get(v.as_tensor()).expect("a gradient");
            assert!(gr.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        }
    }

    #[test]
    fn grid_descriptor_by_hand() {
        // One image, 2 channels, 2 × 4 map, 2 × 2 cells: cell (0, 0) covers row 0, columns
        // 0–1. Channel 0 is 3 everywhere; channel 1 is the column index.
        let v: Vec<f32> = (0..2).flat_map(|ch| (0..2).flat_map(move |_| (0..4).map(move |c| if ch == 0 { 3.0 } else { c as f32 }))).collect();
        let x = Tensor::from_vec(v, (1, 2, 2, 4), &Device::Cpu).unwrap();
        let d = grid_descriptor(&x, 2).unwrap().to_vec2::<f32>().unwrap().remove(0);
        assert_eq!(d.len(), 8);
        // Cell (0, 0): means (3, 0.5), normalised by √(9.25); cell (0, 1): (3, 2.5) by √(15.25).
        let want = [3.0 / 9.25f32.sqrt(), 0.5 / 9.25f32.sqrt(), 3.0 / 15.25f32.sqrt(), 2.5 / 15.25f32.sqrt()];
        for (a, b) in d[..4].iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{d:?}");
        }
        assert_eq!(&d[..4], &d[4..], "both rows of the map are the same");
    }
}
