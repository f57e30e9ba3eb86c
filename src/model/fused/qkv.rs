//! ViL's q, k and v projections as one op: each is headwise (block-diagonal: x's last
//! dimension cut into nb blocks of bs channels, block h projected by its own bs × bs
//! matrix, y[h·bs + o] = Σ_d W[h, o, d] · x[h·bs + d] + b[h·bs + o]; ViL: bs = 4, W
//! (nb, 4, 4) as the official `q_proj`, `k_proj`, `v_proj` weights); q and k from the
//! convolved branch x_c, v from x_m, written side by side as the rows [q | k | v] that the
//! gate projection and the fused cell read.
//!
//! **Why one op.** Three headwise ops and candle's `cat` made the same rows with a copy of
//! all three outputs forward, three narrowed (strided) gradients backward, and a full-size
//! add of x_c's two input gradients; the composed form before them (one batched matmul
//! over the blocks, [`composed`]) copied inputs and outputs through two transposes each
//! and kept all the copies. Here the forward writes each row's three parts in place and
//! the backward reads ∂y's parts where they lie; the graph keeps x_c and x_m alone.
//!
//! **Backward.** ∂x[h·bs + d] = Σ_o ∂y[h·bs + o] · W[h, o, d] for each row (x_c's from q's
//! and k's parts, each summed from zero, then added); ∂W[h, o, d] = Σ_rows ∂y[h·bs + o] ·
//! x[h·bs + d] and ∂b = Σ_rows ∂y, summed threaded over fixed row blocks.
//!
//! The weights travel as one vector (a `CustomOp3` has three inputs): W_q, W_k, W_v (each
//! nb·bs·bs) then b_q, b_k, b_v (each nb·bs) — [`pack`].

use super::{blocks_and_sums, fusable, rows_per_task, values, with_values, written};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// The six projection parameters as the one vector [`qkv`] takes: W_q, W_k, W_v (each
/// (nb, bs, bs)) flattened, then b_q, b_k, b_v.
pub fn pack(w: [&Tensor; 3], b: [&Tensor; 3]) -> Result<Tensor> {
    let parts = w.iter().map(|t| t.flatten_all()).chain(b.iter().map(|t| t.flatten_all())).collect::<Result<Vec<_>>>()?;
    Tensor::cat(&parts, 0)
}

/// [q | k | v] (…, 3·nb·bs): q = headwise(x_c, W_q, b_q), k = headwise(x_c, W_k, b_k),
/// v = headwise(x_m, W_v, b_v), with `packed` from [`pack`] and blocks of `bs`. f32 on the
/// CPU runs the fused op; other devices and dtypes the composed form.
pub fn qkv(x_c: &Tensor, x_m: &Tensor, packed: &Tensor, bs: usize) -> Result<Tensor> {
    let inner = x_c.dim(D::Minus1)?;
    if x_c.dims() != x_m.dims() || bs == 0 || !inner.is_multiple_of(bs) || packed.dims() != [3 * inner * bs + 3 * inner] {
        bail!("qkv: x_c {:?} and x_m {:?} must match, with blocks of {bs} dividing their width and the packed weights of 3·(width·{bs} + width); got {:?}", x_c.dims(), x_m.dims(), packed.dims());
    }
    // The fused backward keeps a block's sums in registers, for blocks of these sizes.
    if !fusable(&[x_c, x_m, packed]) || ![1, 2, 3, 4, 8].contains(&bs) {
        return composed(x_c, x_m, packed, bs);
    }
    x_c.contiguous()?.apply_op3(&x_m.contiguous()?, packed, Qkv { nb: inner / bs, bs })
}

/// The same function from three headwise projections of candle's ops and `cat` (the
/// fallback and the tests' reference).
pub fn composed(x_c: &Tensor, x_m: &Tensor, packed: &Tensor, bs: usize) -> Result<Tensor> {
    let inner = x_c.dim(D::Minus1)?;
    let (nb, wl) = (inner / bs, inner * bs);
    let w = |i: usize| packed.narrow(0, i * wl, wl)?.reshape((nb, bs, bs));
    let b = |i: usize| packed.narrow(0, 3 * wl + i * inner, inner);
    let hw = headwise;
    Tensor::cat(&[hw(x_c, &w(0)?, &b(0)?)?, hw(x_c, &w(1)?, &b(1)?)?, hw(x_m, &w(2)?, &b(2)?)?], D::Minus1)
}

/// One headwise projection from candle's ops, y[h·bs + o] = Σ_d W[h, o, d] · x[h·bs + d] +
/// b[h·bs + o]: one batched matmul over the blocks, (nb, rows, bs) × (nb, bs, bs)ᵀ.
fn headwise(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let (nb, bs, _) = w.dims3()?;
    let rows = x.elem_count() / (nb * bs);
    let xs = x.reshape((rows, nb, bs))?.transpose(0, 1)?.contiguous()?;
    let y = xs.matmul(&w.transpose(1, 2)?.contiguous()?)?.transpose(0, 1)?.contiguous()?;
    y.reshape(dims)?.broadcast_add(b)
}

/// The fused op: nb blocks of bs channels in each of the three projections.
struct Qkv {
    nb: usize,
    bs: usize,
}

impl CustomOp3 for Qkv {
    fn name(&self) -> &'static str {
        "qkv"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (xc, xm, p) = (values(s1, l1)?, values(s2, l2)?, values(s3, l3)?);
        let (bs, inner) = (self.bs, self.nb * self.bs);
        let wl = inner * bs;
        let (w, b) = p.split_at(3 * wl);
        let rows = xc.len() / inner;
        let per = rows_per_task(rows);
        // SAFETY: every row of 3·inner is written: its three parts of `inner` by
        // `forward_row`, which writes each of a part's blocks in full.
        let y = unsafe {
            written(rows * 3 * inner, |y| {
                y.par_chunks_mut(per * 3 * inner).enumerate().for_each(|(task, yc)| {
                    for (i, yr) in yc.chunks_mut(3 * inner).enumerate() {
                        let r = task * per + i;
                        let (xcr, xmr) = (&xc[r * inner..][..inner], &xm[r * inner..][..inner]);
                        for (part, (out, x)) in yr.chunks_mut(inner).zip([xcr, xcr, xmr]).enumerate() {
                            let (wp, bp) = (&w[part * wl..][..wl], &b[part * inner..][..inner]);
                            match bs {
                                4 => forward_row(4, wp, bp, out, x),
                                _ => forward_row(bs, wp, bp, out, x),
                            }
                        }
                    }
                })
            })
        };
        let mut dims = l1.shape().dims().to_vec();
        *dims.last_mut().expect("x_c has a last dimension") = 3 * inner;
        Ok((CpuStorage::F32(y), Shape::from(dims)))
    }

    fn bwd(&self, x_c: &Tensor, x_m: &Tensor, packed: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (bs, inner) = (self.bs, self.nb * self.bs);
        let wl = inner * bs;
        let (dxc, dxm, dp) = with_values(x_c, |xc| {
            with_values(x_m, |xm| {
                with_values(packed, |p| {
                    with_values(&grad, |dy| {
                        let w = |part: usize| &p[part * wl..][..wl];
                        // The rows of a block of ∂y (3·inner wide) from `first`, and its
                        // part's columns from `part`.
                        let dy_of = |first: usize, rows: usize| &dy[first * 3 * inner..][..rows * 3 * inner];
                        // ∂x_c: q's part, then k's added (as the two separate ops' gradients
                        // and their sum). Accumulator: ∂W_q, ∂W_k, ∂b_q, ∂b_k.
                        let mut dxc = vec![0f32; xc.len()];
                        let qk = blocks_and_sums(&mut dxc, inner, 2 * wl + 2 * inner, |first, dx, acc| {
                            let rows = dx.len() / inner;
                            let (x, g) = (&xc[first * inner..][..rows * inner], dy_of(first, rows));
                            let (dw, db) = acc.split_at_mut(2 * wl);
                            let (dwq, dwk) = dw.split_at_mut(wl);
                            let (dbq, dbk) = db.split_at_mut(inner);
                            backward_block(bs, w(0), x, g, 0, dx, dwq, dbq, false);
                            backward_block(bs, w(1), x, g, inner, dx, dwk, dbk, true);
                        });
                        // ∂x_m from v's part; accumulator ∂W_v, ∂b_v.
                        let mut dxm = vec![0f32; xm.len()];
                        let v = blocks_and_sums(&mut dxm, inner, wl + inner, |first, dx, acc| {
                            let rows = dx.len() / inner;
                            let (dw, db) = acc.split_at_mut(wl);
                            backward_block(bs, w(2), &xm[first * inner..][..rows * inner], dy_of(first, rows), 2 * inner, dx, dw, db, false);
                        });
                        // In `pack`'s order: ∂W_q, ∂W_k, ∂W_v, ∂b_q, ∂b_k, ∂b_v.
                        let dp = [&qk[..2 * wl], &v[..wl], &qk[2 * wl..], &v[wl..]].concat();
                        Ok((dxc, dxm, dp))
                    })
                })
            })
        })?;
        let dev = x_c.device();
        Ok((Some(Tensor::from_vec(dxc, x_c.shape(), dev)?), Some(Tensor::from_vec(dxm, x_m.shape(), dev)?), Some(Tensor::from_vec(dp, packed.shape(), dev)?)))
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

/// One part's backward over a block of rows: ∂x (`dx`, rows of `inner`) from the part's
/// columns of ∂y (rows of 3·inner from column `at`): ∂x[h·bs + d] = Σ_o ∂y[h·bs + o] ·
/// W[h, o, d], written (or, with `add`, added to what `dx` holds); and the rows' terms of
/// ∂W (`dw`, as W) and ∂b (`db`) added in. Blocks outermost, rows inside: a block's ∂W and
/// ∂b sums and its weights stay in registers over the rows (row-outermost, every row
/// loaded and stored all of them), and each sum still takes the rows in order.
#[allow(clippy::too_many_arguments)]
fn backward_block(bs: usize, w: &[f32], x: &[f32], dy: &[f32], at: usize, dx: &mut [f32], dw: &mut [f32], db: &mut [f32], add: bool) {
    match bs {
        1 => block_of::<1>(w, x, dy, at, dx, dw, db, add),
        2 => block_of::<2>(w, x, dy, at, dx, dw, db, add),
        3 => block_of::<3>(w, x, dy, at, dx, dw, db, add),
        4 => block_of::<4>(w, x, dy, at, dx, dw, db, add),
        8 => block_of::<8>(w, x, dy, at, dx, dw, db, add),
        _ => unreachable!("qkv: blocks of {bs} take the composed form"),
    }
}

/// [`backward_block`] for blocks of `N` (a constant, so the block's sums are registers).
#[allow(clippy::too_many_arguments)]
fn block_of<const N: usize>(w: &[f32], x: &[f32], dy: &[f32], at: usize, dx: &mut [f32], dw: &mut [f32], db: &mut [f32], add: bool) {
    let inner = db.len();
    let rows = x.len() / inner;
    for h in 0..inner / N {
        let (wh, dwh, dbh) = (&w[h * N * N..][..N * N], &mut dw[h * N * N..][..N * N], &mut db[h * N..][..N]);
        let mut wt = [[0f32; N]; N];
        let mut acc = [[0f32; N]; N];
        for o in 0..N {
            wt[o].copy_from_slice(&wh[o * N..][..N]);
            acc[o].copy_from_slice(&dwh[o * N..][..N]);
        }
        let mut bias: [f32; N] = dbh.try_into().expect("a block of N");
        for r in 0..rows {
            let xb: &[f32; N] = x[r * inner + h * N..][..N].try_into().expect("a block of N");
            let gb: &[f32; N] = dy[r * 3 * inner + at + h * N..][..N].try_into().expect("a block of N");
            let mut s = [0f32; N];
            for o in 0..N {
                let g = gb[o];
                for d in 0..N {
                    s[d] += g * wt[o][d];
                    acc[o][d] += g * xb[d];
                }
                bias[o] += g;
            }
            let out: &mut [f32; N] = (&mut dx[r * inner + h * N..][..N]).try_into().expect("a block of N");
            for d in 0..N {
                out[d] = if add { out[d] + s[d] } else { s[d] };
            }
        }
        for o in 0..N {
            dwh[o * N..][..N].copy_from_slice(&acc[o]);
        }
        dbh.copy_from_slice(&bias);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    #[test]
    fn equals_three_composed_projections_side_by_side_with_their_gradients() {
        for (n, (dims, bs)) in [(&[3usize, 8][..], 4usize), (&[2, 5, 12], 4), (&[1, 6], 3), (&[130, 4], 1)].into_iter().enumerate() {
            let inner = dims[dims.len() - 1];
            let seed = 70 * n as u64;
            let (xc, xm, p) = (normal(dims, 1.0, 0.2, seed), normal(dims, 1.0, -0.1, seed + 1), normal(&[3 * inner * bs + 3 * inner], 0.5, 0.0, seed + 2));
            let mut out_dims = dims.to_vec();
            out_dims[dims.len() - 1] = 3 * inner;
            let out = normal(&out_dims, 1.0, 0.0, seed + 3);
            check::against_composed(&|t| qkv(&t[0], &t[1], &t[2], bs).unwrap(), &|t| composed(&t[0], &t[1], &t[2], bs).unwrap(), &[xc, xm, p], &out, 12, &format!("{dims:?} blocks of {bs}"));
        }
    }

    #[test]
    fn projects_each_block_by_its_own_matrix_by_hand() {
        // Two blocks of 2. q: block 0 swaps its channels, block 1 doubles them, bias 1 on
        // channel 3; k: the identity; v: the identity plus 10 on every channel.
        let dev = candle_core::Device::Cpu;
        let t = |v: &[f32], shape: &[usize]| Tensor::from_vec(v.to_vec(), shape, &dev).unwrap();
        let (swap_double, id) = (t(&[0., 1., 1., 0., 2., 0., 0., 2.], &[2, 2, 2]), t(&[1., 0., 0., 1., 1., 0., 0., 1.], &[2, 2, 2]));
        let packed = pack([&swap_double, &id, &id], [&t(&[0., 0., 0., 1.], &[4]), &t(&[0.; 4], &[4]), &t(&[10.; 4], &[4])]).unwrap();
        let (xc, xm) = (t(&[1., 2., 3., 4.], &[1, 4]), t(&[5., 6., 7., 8.], &[1, 4]));
        assert_eq!(qkv(&xc, &xm, &packed, 2).unwrap().to_vec2::<f32>().unwrap(), [[2., 1., 6., 9., 1., 2., 3., 4., 15., 16., 17., 18.]]);
    }

    #[test]
    fn mismatched_inputs_are_refused() {
        let dev = candle_core::Device::Cpu;
        let x = Tensor::zeros((2, 8), candle_core::DType::F32, &dev).unwrap();
        let p = Tensor::zeros(3 * 8 * 4 + 3 * 8, candle_core::DType::F32, &dev).unwrap();
        assert!(qkv(&x, &x, &p, 4).is_ok());
        assert!(qkv(&x, &x.narrow(1, 0, 4).unwrap(), &p, 4).is_err());
        assert!(qkv(&x, &x, &p.narrow(0, 1, p.dim(0).unwrap() - 1).unwrap(), 4).is_err());
        assert!(qkv(&x, &x, &p, 3).is_err());
    }
}
