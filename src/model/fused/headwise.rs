//! The headwise (block-diagonal) linear projection of ViL's q, k and v as one op with a
//! hand-written, threaded backward.
//!
//! **What.** x (…, nb·bs) is cut into nb blocks of bs channels; block h is projected by its
//! own bs × bs matrix: y[h·bs + o] = Σ_d W[h, o, d] · x[h·bs + d] + b[h·bs + o] (ViL: bs = 4,
//! W (nb, 4, 4) as the official `q_proj`, `k_proj`, `v_proj` weights).
//!
//! **Backward.** ∂x[h·bs + d] = Σ_o ∂y[h·bs + o] · W[h, o, d] row by row; ∂W[h, o, d] =
//! Σ_rows ∂y[h·bs + o] · x[h·bs + d] and ∂b = Σ_rows ∂y, summed threaded over row blocks. The
//! graph keeps x alone: the composed form (one batched matmul over the blocks, [`composed`])
//! copied the input and the output through two transposes each and kept all four copies,
//! a fifth of a ViL-T training step's memory.

use super::{fusable, rows_and_sums, rows_per_task, values, with_values, written};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// The headwise projection of x (…, nb·bs) by W (nb, bs, bs) and bias (nb·bs). f32 on the
/// CPU runs the fused op; other devices and dtypes the composed form.
pub fn headwise(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let inner = x.dim(D::Minus1)?;
    let (nb, bs, bs2) = w.dims3()?;
    if bs != bs2 || nb * bs != inner || b.dims() != [inner] {
        bail!("headwise: x {:?} needs W (nb, bs, bs) with nb·bs its last dimension and a bias of that width; got {:?}, {:?}", x.dims(), w.dims(), b.dims());
    }
    if !fusable(&[x, w, b]) {
        return composed(x, w, b);
    }
    x.contiguous()?.apply_op3(&w.contiguous()?, b, Headwise { nb, bs })
}

/// The same function from candle's ops (the fallback and the tests' reference): one batched
/// matmul over the blocks, (nb, rows, bs) × (nb, bs, bs)ᵀ.
pub fn composed(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let (nb, bs, _) = w.dims3()?;
    let rows = x.elem_count() / (nb * bs);
    let xs = x.reshape((rows, nb, bs))?.transpose(0, 1)?.contiguous()?;
    let y = xs.matmul(&w.transpose(1, 2)?.contiguous()?)?.transpose(0, 1)?.contiguous()?;
    y.reshape(dims)?.broadcast_add(b)
}

/// The fused op: nb blocks of bs channels.
struct Headwise {
    nb: usize,
    bs: usize,
}

impl CustomOp3 for Headwise {
    fn name(&self) -> &'static str {
        "headwise"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, w, b) = (values(s1, l1)?, values(s2, l2)?, values(s3, l3)?);
        let (bs, inner) = (self.bs, self.nb * self.bs);
        let per = rows_per_task(x.len() / inner) * inner;
        // SAFETY: every row of `inner` is written (x's length is a multiple of it, bs divides
        // it, and `forward_row` writes each of a row's blocks in full).
        let y = unsafe {
            written(x.len(), |y| {
                y.par_chunks_mut(per).zip(x.par_chunks(per)).for_each(|(yc, xc)| {
                    for (yr, xr) in yc.chunks_mut(inner).zip(xc.chunks(inner)) {
                        // ViL's blocks of 4 with the width a constant: unrolled, no bounds checks.
                        match bs {
                            4 => forward_row(4, w, b, yr, xr),
                            _ => forward_row(bs, w, b, yr, xr),
                        }
                    }
                })
            })
        };
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (nb, bs) = (self.nb, self.bs);
        let inner = nb * bs;
        let (dx, dw, db) = with_values(x, |x| {
            with_values(w, |w| {
                with_values(&grad, |dy| {
                    let mut dx = vec![0f32; x.len()];
                    // ∂x row by row, with ∂W (nb·bs·bs, as W) and ∂b (inner) side by side in the same sweep.
                    let sums = rows_and_sums(&mut dx, inner, inner * bs + inner, |r, dr, acc| {
                        let (xr, gr) = (&x[r * inner..][..inner], &dy[r * inner..][..inner]);
                        let (dwa, dba) = acc.split_at_mut(inner * bs);
                        match bs {
                            4 => backward_row(4, w, xr, gr, dr, dwa),
                            _ => backward_row(bs, w, xr, gr, dr, dwa),
                        }
                        dba.iter_mut().zip(gr).for_each(|(a, g)| *a += g);
                    });
                    Ok((dx, sums[..inner * bs].to_vec(), sums[inner * bs..].to_vec()))
                })
            })
        })?;
        let dev = x.device();
        Ok((Some(Tensor::from_vec(dx, x.shape(), dev)?), Some(Tensor::from_vec(dw, (nb, bs, bs), dev)?), Some(Tensor::from_vec(db, inner, dev)?)))
    }
}

/// One row of the forward pass: y[h·bs + o] = b[h·bs + o] + Σ_d W[h, o, d] · x[h·bs + d].
/// Inlined into each call site, so a call with a literal `bs` (ViL's 4) compiles to
/// unrolled blocks without bounds checks; the sums run in the same order either way.
#[inline(always)]
fn forward_row(bs: usize, w: &[f32], b: &[f32], yr: &mut [MaybeUninit<f32>], xr: &[f32]) {
    for (h, (yb, xb)) in yr.chunks_exact_mut(bs).zip(xr.chunks_exact(bs)).enumerate() {
        let (wh, bh) = (&w[h * bs * bs..][..bs * bs], &b[h * bs..][..bs]);
        for (o, out) in yb.iter_mut().enumerate() {
            out.write(bh[o] + wh[o * bs..][..bs].iter().zip(xb).map(|(a, v)| a * v).sum::<f32>());
        }
    }
}

/// One row of the backward pass: ∂x's row (`dr`) from ∂y's (`gr`), and this row's terms of ∂W
/// added into `dwa` (nb·bs·bs, as W). Inlined as [`forward_row`], for the same reason.
#[inline(always)]
fn backward_row(bs: usize, w: &[f32], xr: &[f32], gr: &[f32], dr: &mut [f32], dwa: &mut [f32]) {
    for (h, (db, gb)) in dr.chunks_exact_mut(bs).zip(gr.chunks_exact(bs)).enumerate() {
        let (xb, wh, dwh) = (&xr[h * bs..][..bs], &w[h * bs * bs..][..bs * bs], &mut dwa[h * bs * bs..][..bs * bs]);
        for (o, g) in gb.iter().enumerate() {
            for d in 0..bs {
                db[d] += g * wh[o * bs + d];
                dwh[o * bs + d] += g * xb[d];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    #[test]
    fn equals_the_composed_projection_with_its_gradients() {
        for (n, (dims, bs)) in [(&[3usize, 8][..], 4usize), (&[2, 5, 12], 4), (&[1, 6], 3), (&[130, 4], 1), (&[2, 2, 3, 8], 2)].into_iter().enumerate() {
            let inner = dims[dims.len() - 1];
            let seed = 90 * n as u64;
            let (x, w, b, out) = (normal(dims, 1.0, 0.2, seed), normal(&[inner / bs, bs, bs], 0.5, 0.0, seed + 1), normal(&[inner], 0.5, 0.0, seed + 2), normal(dims, 1.0, 0.0, seed + 3));
            check::against_composed(&|t| headwise(&t[0], &t[1], &t[2]).unwrap(), &|t| composed(&t[0], &t[1], &t[2]).unwrap(), &[x, w, b], &out, 12, &format!("{dims:?} blocks of {bs}"));
        }
    }

    #[test]
    fn projects_each_block_by_its_own_matrix_by_hand() {
        // Two blocks of 2: block 0 swaps its channels, block 1 doubles them; bias 1 on channel 3.
        let dev = candle_core::Device::Cpu;
        let w = Tensor::new(&[[[0f32, 1.0], [1.0, 0.0]], [[2.0, 0.0], [0.0, 2.0]]], &dev).unwrap();
        let b = Tensor::new(&[0f32, 0.0, 0.0, 1.0], &dev).unwrap();
        let x = Tensor::new(&[[1f32, 2.0, 3.0, 4.0]], &dev).unwrap();
        assert_eq!(headwise(&x, &w, &b).unwrap().to_vec2::<f32>().unwrap(), [[2.0, 1.0, 6.0, 9.0]]);
        assert!(headwise(&x, &w, &Tensor::new(&[0f32; 3], &dev).unwrap()).is_err());
    }
}
