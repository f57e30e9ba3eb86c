//! A per-channel bias or scale over the last dimension, x (…, C) + b (C) or x · s (C), as
//! one op with a hand-written, threaded backward.
//!
//! **Why.** A per-channel bias (ConvNeXt's convolution biases, the BiLSTM's; a linear
//! layer's is in [`super::linear`]) and a per-channel scale (ViL's learnable skip) is a
//! broadcast in candle, whose backward sums the gradient over all rows through a
//! single-threaded strided reduction — in a ViL-T training step the largest single item of
//! the profile. Here ∂b = Σ_rows ∂y and ∂s = Σ_rows ∂y · x are summed threaded over row
//! blocks; ∂x = ∂y (bias) or ∂y · s (scale).

use super::{bias_gradient, column_sums, fusable, rows_per_task, values, with_values, written};
use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

/// x (…, C) + b (C).
pub fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    apply(x, b, Kind::Bias)
}

/// x (…, C) · s (C).
pub fn scale(x: &Tensor, s: &Tensor) -> Result<Tensor> {
    apply(x, s, Kind::Scale)
}

/// What the per-channel vector does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Bias,
    Scale,
}

fn apply(x: &Tensor, p: &Tensor, kind: Kind) -> Result<Tensor> {
    let c = x.dim(D::Minus1)?;
    if p.dims() != [c] {
        bail!("per-channel {kind:?}: x {:?} needs a vector of its last dimension, got {:?}", x.dims(), p.dims());
    }
    if !fusable(&[x, p]) {
        return match kind {
            Kind::Bias => x.broadcast_add(p),
            Kind::Scale => x.broadcast_mul(p),
        };
    }
    x.contiguous()?.apply_op2(p, Channel { kind })
}

/// The fused op.
struct Channel {
    kind: Kind,
}

impl Channel {
    fn combine(&self, x: f32, p: f32) -> f32 {
        match self.kind {
            Kind::Bias => x + p,
            Kind::Scale => x * p,
        }
    }
}

impl CustomOp2 for Channel {
    fn name(&self) -> &'static str {
        match self.kind {
            Kind::Bias => "channel-bias",
            Kind::Scale => "channel-scale",
        }
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, p) = (values(s1, l1)?, values(s2, l2)?);
        let c = p.len();
        let per = rows_per_task(x.len() / c.max(1)) * c;
        // SAFETY: every row of c is written (x's length is a multiple of c, p has c values).
        let y = unsafe {
            written(x.len(), |y| {
                y.par_chunks_mut(per).zip(x.par_chunks(per)).for_each(|(yc, xc)| {
                    for (yr, xr) in yc.chunks_mut(c).zip(xc.chunks(c)) {
                        for ((o, v), q) in yr.iter_mut().zip(xr).zip(p) {
                            o.write(self.combine(*v, *q));
                        }
                    }
                })
            })
        };
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, p: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let c = p.elem_count();
        let rows = x.elem_count() / c.max(1);
        let (dx, dp) = match self.kind {
            Kind::Bias => {
                let dp = with_values(&grad, |dy| Ok(bias_gradient(dy, rows, c)))?;
                (grad.clone(), dp)
            }
            Kind::Scale => {
                let dp = with_values(&grad, |dy| {
                    with_values(x, |x| Ok(column_sums(rows, c, |r, acc| acc.iter_mut().zip(&dy[r * c..(r + 1) * c]).zip(&x[r * c..(r + 1) * c]).for_each(|((a, d), v)| *a += d * v))))
                })?;
                (grad.apply_op2_no_bwd(p, &Channel { kind: Kind::Scale })?, dp)
            }
        };
        Ok((Some(dx), Some(Tensor::from_vec(dp, c, p.device())?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    #[test]
    fn bias_and_scale_equal_the_broadcasts_with_their_gradients() {
        for (n, dims) in [&[3usize, 5][..], &[2, 7, 9], &[1, 4], &[130, 3]].into_iter().enumerate() {
            let c = dims[dims.len() - 1];
            let seed = 20 * n as u64;
            let (x, p, w) = (normal(dims, 1.0, 0.3, seed), normal(&[c], 1.0, 0.5, seed + 1), normal(dims, 1.0, 0.0, seed + 2));
            let inputs = [x, p];
            check::against_composed(&|t| add_bias(&t[0], &t[1]).unwrap(), &|t| t[0].broadcast_add(&t[1]).unwrap(), &inputs, &w, 8, &format!("bias {dims:?}"));
            check::against_composed(&|t| scale(&t[0], &t[1]).unwrap(), &|t| t[0].broadcast_mul(&t[1]).unwrap(), &inputs, &w, 8, &format!("scale {dims:?}"));
        }
    }

    #[test]
    fn bias_gradient_by_hand() {
        // ∂(Σ w ∘ (x + b))/∂b = column sums of w; ∂/∂s of Σ w ∘ x·s = column sums of w ∘ x.
        let dev = candle_core::Device::Cpu;
        let x = candle_core::Var::new(&[[1f32, 2.0], [3.0, 4.0], [5.0, 6.0]], &dev).unwrap();
        let b = candle_core::Var::new(&[10f32, 20.0], &dev).unwrap();
        let w = Tensor::new(&[[1f32, 0.0], [2.0, 1.0], [0.0, 3.0]], &dev).unwrap();
        let y = add_bias(x.as_tensor(), b.as_tensor()).unwrap();
        assert_eq!(y.to_vec2::<f32>().unwrap(), [[11.0, 22.0], [13.0, 24.0], [15.0, 26.0]]);
        let g = (y * &w).unwrap().sum_all().unwrap().backward().unwrap();
        assert_eq!(g.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap(), [3.0, 4.0]);
        let g = (scale(x.as_tensor(), b.as_tensor()).unwrap() * &w).unwrap().sum_all().unwrap().backward().unwrap();
        assert_eq!(g.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap(), [7.0, 22.0]);
        assert_eq!(g.get(x.as_tensor()).unwrap().to_vec2::<f32>().unwrap(), [[10.0, 0.0], [20.0, 20.0], [0.0, 60.0]]);
        assert!(add_bias(x.as_tensor(), &Tensor::new(&[1f32, 2.0, 3.0], &dev).unwrap()).is_err());
    }
}
