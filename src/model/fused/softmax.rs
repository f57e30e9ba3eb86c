//! Softmax over the last dimension as one op with a hand-written, threaded backward.
//!
//! **What.** y = exp(x − max x) / Σ exp(x − max x) per row (ViT's attention weights).
//! **Backward.** ∂x = y ∘ (∂y − Σ_row ∂y ∘ y): the graph keeps y alone, instead of the
//! composed form's shifted input, exponentials and row sums (candle's own
//! `softmax_last_dim` has no backward; see `../shared/docs/toolchain-notes.md`).

use super::{fusable, rows_per_task, values, with_values};
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

/// Softmax of x over its last dimension. f32 on the CPU runs the fused op; other devices
/// and dtypes the composed form.
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    if !fusable(&[x]) {
        return composed(x);
    }
    let width = x.dim(D::Minus1)?;
    x.contiguous()?.apply_op1(Softmax { width })
}

/// The same function from candle's ops (the fallback and the tests' reference).
pub fn composed(x: &Tensor) -> Result<Tensor> {
    let shifted = x.broadcast_sub(&x.max_keepdim(D::Minus1)?.detach())?;
    let e = shifted.exp()?;
    e.broadcast_div(&e.sum_keepdim(D::Minus1)?)
}

/// The fused op over rows of `width`.
struct Softmax {
    width: usize,
}

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = values(s, l)?;
        let d = self.width;
        let per = rows_per_task(x.len() / d.max(1)) * d;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(per).zip(x.par_chunks(per)).for_each(|(yc, xc)| {
            for (yr, xr) in yc.chunks_mut(d).zip(xc.chunks(d)) {
                let max = xr.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
                let mut sum = 0f32;
                for (o, v) in yr.iter_mut().zip(xr) {
                    *o = (v - max).exp();
                    sum += *o;
                }
                yr.iter_mut().for_each(|o| *o /= sum);
            }
        });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let grad = grad.contiguous()?;
        let d = self.width;
        let dx = with_values(res, |y| {
            with_values(&grad, |dy| {
                let per = rows_per_task(y.len() / d.max(1)) * d;
                let mut dx = vec![0f32; y.len()];
                dx.par_chunks_mut(per).enumerate().for_each(|(t, dc)| {
                    for (r, dr) in dc.chunks_mut(d).enumerate() {
                        let at = t * per + r * d;
                        let (yr, gr) = (&y[at..at + d], &dy[at..at + d]);
                        let dot: f32 = yr.iter().zip(gr).map(|(a, b)| a * b).sum();
                        for ((o, a), b) in dr.iter_mut().zip(yr).zip(gr) {
                            *o = a * (b - dot);
                        }
                    }
                });
                Ok(dx)
            })
        })?;
        Ok(Some(Tensor::from_vec(dx, res.shape(), res.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    #[test]
    fn equals_the_composed_softmax_with_its_gradient() {
        for (n, dims) in [&[3usize, 5][..], &[2, 3, 7, 17], &[1, 1], &[70, 4]].into_iter().enumerate() {
            let x = normal(dims, 3.0, 1.0, 70 + n as u64);
            let w = normal(dims, 1.0, 0.0, 80 + n as u64);
            check::against_composed(&|t| softmax(&t[0]).unwrap(), &|t| composed(&t[0]).unwrap(), std::slice::from_ref(&x), &w, 12, &format!("{dims:?}"));
        }
    }

    #[test]
    fn rows_sum_to_one_and_large_inputs_stay_finite() {
        let x = Tensor::new(&[[1.0f32, 2.0, 3.0], [1000.0, 1000.0, 0.0]], &candle_core::Device::Cpu).unwrap();
        let y = softmax(&x).unwrap().to_vec2::<f32>().unwrap();
        let z: f32 = [1.0f32, 2.0, 3.0].iter().map(|v| v.exp()).sum();
        for (k, v) in [1.0f32, 2.0, 3.0].iter().enumerate() {
            assert!((y[0][k] - v.exp() / z).abs() < 1e-6);
        }
        assert!((y[1][0] - 0.5).abs() < 1e-6 && y[1][2] < 1e-30, "{:?}", y[1]);
    }
}
