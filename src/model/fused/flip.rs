//! Reversing one axis (ViL's flipped token order in every second sub-block) as one op whose
//! backward is the same reversal of the gradient.
//!
//! **Why.** The composed form is an `index_select`, whose forward runs on one thread and whose
//! backward scatters the gradient through `index_add` into a fresh zero tensor; a reversal is
//! a permutation, so both directions are one threaded copy.

use super::{fusable, values, with_values, write_copy, written};
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// x with axis `dim` reversed. f32 on the CPU runs the fused op; other devices and dtypes
/// the composed form.
pub fn flip(x: &Tensor, dim: usize) -> Result<Tensor> {
    let dims = x.dims();
    let n = x.dim(dim)?;
    if !fusable(&[x]) {
        return composed(x, dim);
    }
    let inner: usize = dims[dim + 1..].iter().product();
    x.contiguous()?.apply_op1(Flip { n, inner })
}

/// The same function from candle's ops (the fallback and the tests' reference).
pub fn composed(x: &Tensor, dim: usize) -> Result<Tensor> {
    let n = x.dim(dim)?;
    let idx = Tensor::from_vec((0..n as u32).rev().collect::<Vec<u32>>(), n, x.device())?;
    x.index_select(&idx, dim)
}

/// The fused op: `n` slices of `inner` values reversed within every outer index.
struct Flip {
    n: usize,
    inner: usize,
}

impl Flip {
    fn apply(&self, x: &[f32]) -> Vec<f32> {
        let block = self.n * self.inner;
        if block == 0 {
            return vec![0f32; x.len()];
        }
        // SAFETY: every block of n rows of `inner` is written, each row from its mirror.
        unsafe {
            written(x.len(), |y| {
                y.par_chunks_mut(block).zip(x.par_chunks(block)).for_each(|(yb, xb)| {
                    for (i, out) in yb.chunks_mut(self.inner).enumerate() {
                        write_copy(out, &xb[(self.n - 1 - i) * self.inner..][..self.inner]);
                    }
                })
            })
        }
    }
}

impl CustomOp1 for Flip {
    fn name(&self) -> &'static str {
        "flip"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        Ok((CpuStorage::F32(self.apply(values(s, l)?)), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let grad = grad.contiguous()?;
        let dx = with_values(&grad, |g| Ok(self.apply(g)))?;
        Ok(Some(Tensor::from_vec(dx, res.shape(), res.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    #[test]
    fn equals_index_select_with_its_gradient() {
        for (n, (dims, dim)) in [(&[2usize, 5, 3][..], 1usize), (&[4, 3], 0), (&[3, 4], 1), (&[2, 1, 6], 1), (&[2, 3, 4, 5], 2)].into_iter().enumerate() {
            let x = normal(dims, 1.0, 0.0, 100 + n as u64);
            let w = normal(dims, 1.0, 0.0, 110 + n as u64);
            check::against_composed(&|t| flip(&t[0], dim).unwrap(), &|t| composed(&t[0], dim).unwrap(), std::slice::from_ref(&x), &w, 8, &format!("{dims:?} axis {dim}"));
        }
        let x = Tensor::new(&[[1f32, 2.0, 3.0], [4.0, 5.0, 6.0]], &candle_core::Device::Cpu).unwrap();
        assert_eq!(flip(&x, 1).unwrap().to_vec2::<f32>().unwrap(), [[3.0, 2.0, 1.0], [6.0, 5.0, 4.0]]);
        assert_eq!(flip(&x, 0).unwrap().to_vec2::<f32>().unwrap(), [[4.0, 5.0, 6.0], [1.0, 2.0, 3.0]]);
    }
}
