//! Element-wise activations, SiLU, exact GELU, ReLU and ReLU6, as one op each with a hand-written,
//! threaded backward.
//!
//! **Why.** candle's forward kernels for these run on one thread, and their backward is
//! composed from five to nine element-wise ops (each a full pass over the activation and a
//! node of the graph). Here the forward and the backward are one threaded pass each:
//! SiLU y = x·σ(x), y' = σ(x)·(1 + x·(1 − σ(x))); GELU y = x·Φ(x) with
//! Φ(x) = (1 + erf(x/√2))/2, y' = Φ(x) + x·φ(x), φ the standard normal density; ReLU
//! y = max(x, 0), y' = 1 where x > 0, else 0 (PyTorch's choice at 0; candle's backward is a
//! comparison, a cast and a product); ReLU6 y = min(max(x, 0), 6), y' = 1 where 0 < x < 6,
//! else 0 (PyTorch's `hardtanh` backward; candle composes it from a `clamp`).

use super::math::{erf, exp, sigmoid, vectorised};
use super::{fusable, input_gradient, values, written};
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// SiLU, x · σ(x) (ViL's convolution output and gate).
pub fn silu(x: &Tensor) -> Result<Tensor> {
    apply(x, Kind::Silu)
}

/// GELU, exact: x · Φ(x) with the normal CDF Φ(x) = (1 + erf(x/√2)) / 2, as PyTorch's
/// `nn.GELU()` used by timm's ViT and ConvNeXt and the official ConvNeXt V2 (the tanh
/// approximation differs by up to ~5e-4 per activation, which moved ConvNeXt V2 logits
/// 4e-4 relative to timm's). After a linear layer, [`super::linear::linear_gelu`] is the
/// same function in the layer's own node.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    apply(x, Kind::Gelu)
}

/// ReLU, max(x, 0) (ResNet).
pub fn relu(x: &Tensor) -> Result<Tensor> {
    apply(x, Kind::Relu)
}

/// ReLU6, min(max(x, 0), 6) (EfficientNet-Lite: bounded for quantisation).
pub fn relu6(x: &Tensor) -> Result<Tensor> {
    apply(x, Kind::Relu6)
}

/// Which activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Kind {
    Silu,
    Gelu,
    Relu,
    Relu6,
}

/// Elements per parallel task.
pub(super) const BLOCK: usize = 1 << 14;

fn apply(x: &Tensor, kind: Kind) -> Result<Tensor> {
    if !fusable(&[x]) {
        return match kind {
            Kind::Silu => x.silu(),
            Kind::Gelu => x.gelu_erf(),
            Kind::Relu => x.relu(),
            Kind::Relu6 => x.clamp(0f32, 6f32),
        };
    }
    x.contiguous()?.apply_op1(Activation { kind })
}

/// 1/√(2π).
const INV_SQRT_2PI: f32 = 0.398_942_3;

impl Kind {
    #[inline(always)]
    pub(super) fn value(self, x: f32) -> f32 {
        match self {
            Kind::Silu => x / (1.0 + exp(-x)),
            Kind::Gelu => x * cdf(x),
            Kind::Relu => x.max(0.0),
            Kind::Relu6 => x.clamp(0.0, 6.0),
        }
    }

    #[inline(always)]
    pub(super) fn derivative(self, x: f32) -> f32 {
        match self {
            Kind::Silu => {
                let s = sigmoid(x);
                s * (1.0 + x * (1.0 - s))
            }
            Kind::Gelu => cdf(x) + x * INV_SQRT_2PI * exp(-0.5 * x * x),
            Kind::Relu => f32::from(x > 0.0),
            Kind::Relu6 => f32::from(x > 0.0 && x < 6.0),
        }
    }
}

/// The standard normal CDF Φ(x), through the vectorisable erf PyTorch's CPU GELU uses
/// ([`super::math`]; candle's `gelu_erf`, the composed form, calls `libm`'s).
#[inline(always)]
fn cdf(x: f32) -> f32 {
    0.5 * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

vectorised! {
    /// y = f(x) element by element over y's length, at the CPU's vector width.
    fn values_of(kind: Kind, x: &[f32], y: &mut [MaybeUninit<f32>]) {
        y.iter_mut().zip(x).for_each(|(o, v)| {
            o.write(kind.value(*v));
        });
    }
}

vectorised! {
    /// ∂x = ∂y · f′(x) element by element over ∂x's length, at the CPU's vector width.
    fn gradients_of(kind: Kind, x: &[f32], dy: &[f32], dx: &mut [MaybeUninit<f32>]) {
        dx.iter_mut().zip(x).zip(dy).for_each(|((o, v), d)| {
            o.write(d * kind.derivative(*v));
        });
    }
}

/// f(x) of every element, threaded over blocks of [`BLOCK`]: the op's forward, and the GELU
/// inside [`super::linear::linear_gelu`].
pub(super) fn map_values(kind: Kind, x: &[f32]) -> Vec<f32> {
    // SAFETY: each block of y is written in full: it zips with the block of x of its length.
    unsafe { written(x.len(), |y| y.par_chunks_mut(BLOCK).zip(x.par_chunks(BLOCK)).for_each(|(yc, xc)| values_of(kind, xc, yc))) }
}

/// ∂x = ∂y · f′(x) of every element (x and ∂y of one length), threaded over blocks of
/// [`BLOCK`]: the op's backward, and the GELU's inside [`super::linear::linear_gelu`].
pub(super) fn map_gradients(kind: Kind, x: &[f32], dy: &[f32]) -> Vec<f32> {
    assert_eq!(x.len(), dy.len(), "activation gradient lengths");
    // SAFETY: each block of ∂x is written in full: x and ∂y run at least as far as it.
    unsafe { written(x.len(), |dx| dx.par_chunks_mut(BLOCK).enumerate().for_each(|(t, dc)| gradients_of(kind, &x[t * BLOCK..], &dy[t * BLOCK..], dc))) }
}

/// The fused op.
struct Activation {
    kind: Kind,
}

impl CustomOp1 for Activation {
    fn name(&self) -> &'static str {
        match self.kind {
            Kind::Silu => "silu",
            Kind::Gelu => "gelu",
            Kind::Relu => "relu",
            Kind::Relu6 => "relu6",
        }
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        Ok((CpuStorage::F32(map_values(self.kind, values(s, l)?)), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        input_gradient(x, grad, |x, dy| map_gradients(self.kind, x, dy))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    #[test]
    fn equal_candles_own_activations_with_their_gradients() {
        // Sizes around the task block; inputs wide enough to reach both tails.
        for (n, len) in [7usize, BLOCK + 3, 3 * BLOCK].into_iter().enumerate() {
            let x = normal(&[len], 3.0, 0.0, 40 + n as u64);
            let w = normal(&[len], 1.0, 0.0, 50 + n as u64);
            check::against_composed(&|t| silu(&t[0]).unwrap(), &|t| t[0].silu().unwrap(), std::slice::from_ref(&x), &w, 16, &format!("silu {len}"));
            check::against_composed(&|t| gelu(&t[0]).unwrap(), &|t| t[0].gelu_erf().unwrap(), std::slice::from_ref(&x), &w, 16, &format!("gelu {len}"));
            check::against_composed(&|t| relu(&t[0]).unwrap(), &|t| t[0].relu().unwrap(), std::slice::from_ref(&x), &w, 16, &format!("relu {len}"));
            let x6 = (&x * 3.0).unwrap();
            check::against_composed(&|t| relu6(&t[0]).unwrap(), &|t| t[0].clamp(0f32, 6f32).unwrap(), std::slice::from_ref(&x6), &w, 16, &format!("relu6 {len}"));
        }
    }

    #[test]
    fn gelu_is_exact_and_has_its_derivative() {
        let points = [-2f32, -1.0, 0.0, 0.5, 1.0, 2.0];
        let x = candle_core::Var::new(&points, &candle_core::Device::Cpu).unwrap();
        let y = gelu(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        // x·Φ(x) from tables of the normal CDF.
        let want = [-0.045_500_26f32, -0.158_655_25, 0.0, 0.345_731_37, 0.841_344_7, 1.954_499_7];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{y:?}");
        }
        // d/dx = Φ(x) + x·φ(x), through the backward pass.
        let g = gelu(x.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap().get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        let phi = |v: f32| (-v * v / 2.0).exp() / (2.0 * std::f32::consts::PI).sqrt();
        for (i, v) in points.into_iter().enumerate() {
            let d = if v == 0.0 { 0.5 } else { want[i] / v + v * phi(v) };
            assert!((g[i] - d).abs() < 1e-5, "gelu'({v}) = {}, want {d}", g[i]);
        }
    }

    #[test]
    fn values_and_derivatives_by_hand() {
        let x = Tensor::new(&[-2f32, 0.0, 1.0], &candle_core::Device::Cpu).unwrap();
        // SiLU(1) = 1/(1 + e^−1); SiLU'(0) = 1/2. GELU(1) = Φ(1) = 0.841 344 7; GELU(−2) = −2·Φ(−2).
        let s = silu(&x).unwrap().to_vec1::<f32>().unwrap();
        let g = gelu(&x).unwrap().to_vec1::<f32>().unwrap();
        assert!((s[2] - 1.0 / (1.0 + (-1f32).exp())).abs() < 1e-7 && s[1] == 0.0, "{s:?}");
        assert!((g[2] - 0.841_344_7).abs() < 1e-6 && (g[0] + 2.0 * 0.022_750_132).abs() < 1e-6, "{g:?}");
        assert!((Kind::Silu.derivative(0.0) - 0.5).abs() < 1e-7);
        // GELU'(1) = Φ(1) + φ(1) = 0.841 344 7 + 0.241 970 7.
        assert!((Kind::Gelu.derivative(1.0) - 1.083_315_4).abs() < 1e-6);
        assert_eq!(relu(&x).unwrap().to_vec1::<f32>().unwrap(), [0.0, 0.0, 1.0]);
        assert_eq!([-2.0, 0.0, 1.0].map(|v| Kind::Relu.derivative(v)), [0.0, 0.0, 1.0]);
        let x = Tensor::new(&[-2f32, 0.0, 1.0, 6.0, 7.5], &candle_core::Device::Cpu).unwrap();
        assert_eq!(relu6(&x).unwrap().to_vec1::<f32>().unwrap(), [0.0, 0.0, 1.0, 6.0, 6.0]);
        assert_eq!([-2.0, 0.0, 1.0, 6.0, 7.5].map(|v| Kind::Relu6.derivative(v)), [0.0, 0.0, 1.0, 0.0, 0.0]);
    }
}
