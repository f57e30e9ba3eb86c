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
//! **Speed.** For ViL's blocks of 4 on a CPU with AVX, both passes take two blocks per
//! 8-lane vector (`forward_row_avx`, `block_of4_avx`: the same bits as the portable loops,
//! tested), and the backward passes over tiles of 4 rows that stay in L1 (BENCHMARKS.md,
//! 2026-12-22, commit 5d29acc: the forward was 6.75 % of a ViL-T training step as scalar dot products).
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
        // Each part's weights by column for the AVX path (blocks of 4 only).
        let wt: Vec<Vec<f32>> = (0..3).map(|part| if bs == AVX_BLOCK { by_column(&w[part * wl..][..wl]) } else { Vec::new() }).collect();
        // SAFETY: every row of 3·inner is written: its three parts of `inner` by `project`,
        // which writes each of a part's blocks in full.
        let y = unsafe {
            written(rows * 3 * inner, |y| {
                y.par_chunks_mut(per * 3 * inner).enumerate().for_each(|(task, yc)| {
                    for (i, yr) in yc.chunks_mut(3 * inner).enumerate() {
                        let r = task * per + i;
                        let (xcr, xmr) = (&xc[r * inner..][..inner], &xm[r * inner..][..inner]);
                        for (part, (out, x)) in yr.chunks_mut(inner).zip([xcr, xcr, xmr]).enumerate() {
                            project(bs, &w[part * wl..][..wl], &wt[part], &b[part * inner..][..inner], out, x);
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
                        let (dxc, qk) = blocks_and_sums(xc.len(), inner, 2 * wl + 2 * inner, |first, dx, acc| {
                            let (dw, db) = acc.split_at_mut(2 * wl);
                            let (dwq, dwk) = dw.split_at_mut(wl);
                            let (dbq, dbk) = db.split_at_mut(inner);
                            for (t, dx) in in_tiles(first, dx, inner) {
                                let (x, g) = (&xc[t * inner..][..dx.len()], dy_of(t, dx.len() / inner));
                                backward_block(bs, w(0), x, g, 0, dx, dwq, dbq, false);
                                backward_block(bs, w(1), x, g, inner, dx, dwk, dbk, true);
                            }
                        });
                        // ∂x_m from v's part; accumulator ∂W_v, ∂b_v.
                        let (dxm, v) = blocks_and_sums(xm.len(), inner, wl + inner, |first, dx, acc| {
                            let (dw, db) = acc.split_at_mut(wl);
                            for (t, dx) in in_tiles(first, dx, inner) {
                                backward_block(bs, w(2), &xm[t * inner..][..dx.len()], dy_of(t, dx.len() / inner), 2 * inner, dx, dw, db, false);
                            }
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

/// One row of the forward pass: y[h·bs + o] = b[h·bs + o] + Σ_d W[h, o, d] · x[h·bs + d],
/// the products summed d = 0, 1, … in order. Inlined into each call site, so a call with a
/// literal `bs` compiles to unrolled blocks without bounds checks.
#[inline(always)]
fn forward_row(bs: usize, w: &[f32], b: &[f32], yr: &mut [MaybeUninit<f32>], xr: &[f32]) {
    for (h, (yb, xb)) in yr.chunks_exact_mut(bs).zip(xr.chunks_exact(bs)).enumerate() {
        let (wh, bh) = (&w[h * bs * bs..][..bs * bs], &b[h * bs..][..bs]);
        for (o, out) in yb.iter_mut().enumerate() {
            let mut s = wh[o * bs] * xb[0];
            for d in 1..bs {
                s += wh[o * bs + d] * xb[d];
            }
            out.write(bh[o] + s);
        }
    }
}

/// ViL's blocks of 4 as [`by_column`] lays the weights out for [`forward_row_avx`].
const AVX_BLOCK: usize = 4;

/// A part's weights W (nb, 4, 4) as 4 columns of `inner` = 4·nb channels: column d holds
/// W[h, o, d] at channel 4h + o, the weight that input d of the channel's block carries
/// into it, so that [`forward_row_avx`] reads eight channels of a column as one vector.
fn by_column(w: &[f32]) -> Vec<f32> {
    let inner = w.len() / AVX_BLOCK;
    let mut out = vec![0f32; w.len()];
    for (c, row) in w.chunks_exact(AVX_BLOCK).enumerate() {
        for (d, v) in row.iter().enumerate() {
            out[d * inner + c] = *v;
        }
    }
    out
}

/// [`forward_row`] for blocks of 4 with AVX, two blocks per 8-lane vector: input d of each
/// block spread over the block's four lanes is one in-lane permute (`vpermilps`), times
/// column d of the weights ([`by_column`]'s `wt`), summed d = 0…3 in order with separate
/// multiplies and adds: the bits of [`forward_row`]. A compiler left to vectorise the
/// per-channel dot products of `forward_row` keeps them scalar (measured alone at ViL-T's
/// width: 1.4 ms a part over 3 136 rows, here 0.52). A last odd block goes through
/// `forward_row`.
///
/// # Safety
/// The CPU must have AVX; `x`, `b` and `y` hold `inner` channels and `wt` 4·inner.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn forward_row_avx(w: &[f32], wt: &[f32], b: &[f32], y: &mut [MaybeUninit<f32>], x: &[f32]) {
    use std::arch::x86_64::{_mm256_add_ps, _mm256_loadu_ps, _mm256_mul_ps, _mm256_permute_ps, _mm256_storeu_ps};
    let inner = b.len();
    assert!(x.len() == inner && y.len() == inner && wt.len() == AVX_BLOCK * inner, "qkv: row lengths");
    let whole = inner - inner % 8;
    for c in (0..whole).step_by(8) {
        // SAFETY: c + 8 ≤ inner, and column d runs to d·inner + inner ≤ wt.len() (asserted).
        unsafe {
            let xv = _mm256_loadu_ps(x.as_ptr().add(c));
            let col = |d: usize| _mm256_loadu_ps(wt.as_ptr().add(d * inner + c));
            let p0 = _mm256_mul_ps(col(0), _mm256_permute_ps::<0x00>(xv));
            let p1 = _mm256_mul_ps(col(1), _mm256_permute_ps::<0x55>(xv));
            let p2 = _mm256_mul_ps(col(2), _mm256_permute_ps::<0xaa>(xv));
            let p3 = _mm256_mul_ps(col(3), _mm256_permute_ps::<0xff>(xv));
            let s = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(p0, p1), p2), p3);
            _mm256_storeu_ps(y.as_mut_ptr().add(c).cast(), _mm256_add_ps(_mm256_loadu_ps(b.as_ptr().add(c)), s));
        }
    }
    forward_row(AVX_BLOCK, &w[whole * AVX_BLOCK..], &b[whole..], &mut y[whole..], &x[whole..]);
}

/// One row of one part of the forward pass, through [`forward_row_avx`] where the blocks
/// are ViL's 4 and the CPU has AVX (`wt` from [`by_column`]), else [`forward_row`].
fn project(bs: usize, w: &[f32], wt: &[f32], b: &[f32], y: &mut [MaybeUninit<f32>], x: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if bs == AVX_BLOCK && super::math::has_avx() {
        // SAFETY: the CPU has AVX; the caller hands over one row of `inner` channels and
        // `wt` of 4·inner (by_column of the part's weights).
        unsafe { forward_row_avx(w, wt, b, y, x) };
        return;
    }
    match bs {
        4 => forward_row(4, w, b, y, x),
        _ => forward_row(bs, w, b, y, x),
    }
}

/// Rows of the backward pass per tile: a tile's rows of x, ∂y's part and ∂x (3·4·inner
/// floats, 18 KB at ViL-T's width) stay in L1 while each part's blocks pass over them; over
/// a task's 49 rows at once, every block's pass streamed them from L2 or memory again (the
/// load of x was half the AVX loop's time).
const TILE: usize = 4;

/// A block of rows cut into tiles of [`TILE`]: each tile's first row (counted from `first`)
/// and its rows of `row_len` in `out`. Tile by tile, each sum of ∂W and ∂b still takes the
/// rows in order.
fn in_tiles(first: usize, out: &mut [f32], row_len: usize) -> impl Iterator<Item = (usize, &mut [f32])> {
    out.chunks_mut(TILE * row_len).enumerate().map(move |(i, tile)| (first + i * TILE, tile))
}

/// One part's backward over a block of rows: ∂x (`dx`, rows of `inner`) from the part's
/// columns of ∂y (rows of 3·inner from column `at`): ∂x[h·bs + d] = Σ_o ∂y[h·bs + o] ·
/// W[h, o, d], written (or, with `add`, added to what `dx` holds); and the rows' terms of
/// ∂W (`dw`, as W) and ∂b (`db`) added in. Blocks outermost, rows inside: a block's ∂W and
/// ∂b sums and its weights stay in registers over the rows (row-outermost, every row
/// loaded and stored all of them), and each sum still takes the rows in order.
#[allow(clippy::too_many_arguments)]
fn backward_block(bs: usize, w: &[f32], x: &[f32], dy: &[f32], at: usize, dx: &mut [f32], dw: &mut [f32], db: &mut [f32], add: bool) {
    #[cfg(target_arch = "x86_64")]
    if bs == AVX_BLOCK && super::math::has_avx() {
        // SAFETY: the CPU has AVX; the slices are one part's, as `block_of` takes them.
        unsafe { block_of4_avx(w, x, dy, at, dx, dw, db, add) };
        return;
    }
    match bs {
        1 => block_of::<1>(w, x, dy, at, dx, dw, db, add, 0),
        2 => block_of::<2>(w, x, dy, at, dx, dw, db, add, 0),
        3 => block_of::<3>(w, x, dy, at, dx, dw, db, add, 0),
        4 => block_of::<4>(w, x, dy, at, dx, dw, db, add, 0),
        8 => block_of::<8>(w, x, dy, at, dx, dw, db, add, 0),
        _ => unreachable!("qkv: blocks of {bs} take the composed form"),
    }
}

/// [`block_of`] for blocks of 4 with AVX, two blocks per 8-lane vector (lanes: block, then
/// channel in the block): ∂y's output o spread over its block's lanes is one in-lane permute,
/// times row o of each block's W for ∂x and times x for row o of ∂W; the sums in the order
/// and with the separate multiplies and adds of `block_of`, so the same bits. A last odd
/// block goes through `block_of`.
///
/// # Safety
/// The CPU must have AVX; the slices as [`backward_block`] takes them.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[allow(clippy::too_many_arguments)]
unsafe fn block_of4_avx(w: &[f32], x: &[f32], dy: &[f32], at: usize, dx: &mut [f32], dw: &mut [f32], db: &mut [f32], add: bool) {
    use std::arch::x86_64::{__m256, _mm256_add_ps, _mm256_loadu2_m128, _mm256_loadu_ps, _mm256_mul_ps, _mm256_permute_ps, _mm256_setzero_ps, _mm256_storeu2_m128, _mm256_storeu_ps};
    const N: usize = AVX_BLOCK;
    let inner = db.len();
    let rows = x.len() / inner;
    assert!(w.len() == inner * N && dw.len() == inner * N && dx.len() == rows * inner && dy.len() >= rows * 3 * inner && at + inner <= 3 * inner, "qkv: block lengths");
    let pairs = inner / (2 * N);
    for pair in 0..pairs {
        let c = 2 * N * pair;
        // SAFETY: channels c … c + 7 lie in every row (c + 8 ≤ inner), and blocks 2·pair and
        // 2·pair + 1 of W and ∂W (16 floats each) in their slices (asserted above).
        unsafe {
            // Row o of the pair's two blocks: lanes (block, d) = W[h, o, d].
            let (w0, w1) = (w.as_ptr().add(N * c), w.as_ptr().add(N * c + N * N));
            let wrow: [__m256; N] = std::array::from_fn(|o| _mm256_loadu2_m128(w1.add(N * o), w0.add(N * o)));
            let (a0, a1) = (dw.as_mut_ptr().add(N * c), dw.as_mut_ptr().add(N * c + N * N));
            let mut acc: [__m256; N] = std::array::from_fn(|o| _mm256_loadu2_m128(a1.add(N * o), a0.add(N * o)));
            let mut bias = _mm256_loadu_ps(db.as_ptr().add(c));
            for r in 0..rows {
                let g = _mm256_loadu_ps(dy.as_ptr().add(r * 3 * inner + at + c));
                let xv = _mm256_loadu_ps(x.as_ptr().add(r * inner + c));
                let spread = [_mm256_permute_ps::<0x00>(g), _mm256_permute_ps::<0x55>(g), _mm256_permute_ps::<0xaa>(g), _mm256_permute_ps::<0xff>(g)];
                let mut s = _mm256_setzero_ps();
                for o in 0..N {
                    s = _mm256_add_ps(s, _mm256_mul_ps(spread[o], wrow[o]));
                    acc[o] = _mm256_add_ps(acc[o], _mm256_mul_ps(spread[o], xv));
                }
                bias = _mm256_add_ps(bias, g);
                let out = dx.as_mut_ptr().add(r * inner + c);
                _mm256_storeu_ps(out, if add { _mm256_add_ps(_mm256_loadu_ps(out), s) } else { s });
            }
            for (o, a) in acc.iter().enumerate() {
                _mm256_storeu2_m128(a1.add(N * o), a0.add(N * o), *a);
            }
            _mm256_storeu_ps(db.as_mut_ptr().add(c), bias);
        }
    }
    block_of::<N>(w, x, dy, at, dx, dw, db, add, 2 * pairs);
}

/// [`backward_block`] for blocks of `N` (a constant, so the block's sums are registers),
/// from block `from` on (the blocks before it done by the caller).
#[allow(clippy::too_many_arguments)]
fn block_of<const N: usize>(w: &[f32], x: &[f32], dy: &[f32], at: usize, dx: &mut [f32], dw: &mut [f32], db: &mut [f32], add: bool, from: usize) {
    let inner = db.len();
    let rows = x.len() / inner;
    for h in from..inner / N {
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
        // Widths with and without a last odd block of 4 past the forward's 8-channel vectors.
        for (n, (dims, bs)) in [(&[3usize, 8][..], 4usize), (&[2, 5, 12], 4), (&[2, 3, 40], 4), (&[3, 32], 8), (&[1, 6], 3), (&[130, 4], 1), (&[5, 18], 2)].into_iter().enumerate() {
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
    fn sums_each_channel_over_its_block_in_order() {
        // Width 44 in blocks of 4: five 8-channel vectors and a last single block. Each channel
        // must be b + ((w₀x₀ + w₁x₁) + w₂x₂) + w₃x₃ bit for bit, whichever path wrote it.
        let (inner, bs) = (44, 4);
        let (xc, xm, p) = (normal(&[3, inner], 1.0, 0.0, 1), normal(&[3, inner], 1.0, 0.0, 2), normal(&[3 * inner * bs + 3 * inner], 0.5, 0.0, 3));
        let y = qkv(&xc, &xm, &p, bs).unwrap().to_vec2::<f32>().unwrap();
        let (xc, xm, p) = (xc.to_vec2::<f32>().unwrap(), xm.to_vec2::<f32>().unwrap(), p.to_vec1::<f32>().unwrap());
        for (r, row) in y.iter().enumerate() {
            for part in 0..3 {
                let x = if part < 2 { &xc[r] } else { &xm[r] };
                for c in 0..inner {
                    let (h, o) = (c / bs, c % bs);
                    let w = |d: usize| p[part * inner * bs + h * bs * bs + o * bs + d];
                    let x = |d: usize| x[h * bs + d];
                    let want = p[3 * inner * bs + part * inner + c] + (((w(0) * x(0) + w(1) * x(1)) + w(2) * x(2)) + w(3) * x(3));
                    assert_eq!(row[part * inner + c].to_bits(), want.to_bits(), "row {r}, part {part}, channel {c}");
                }
                // The portable row (what a CPU without AVX runs) gives the same bits.
                let mut out = vec![MaybeUninit::new(f32::NAN); inner];
                forward_row(bs, &p[part * inner * bs..][..inner * bs], &p[3 * inner * bs + part * inner..][..inner], &mut out, x);
                // SAFETY: forward_row wrote every channel (over the NaN it started with).
                let out: Vec<f32> = out.iter().map(|v| unsafe { v.assume_init() }).collect();
                assert_eq!(out.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), row[part * inner..][..inner].iter().map(|v| v.to_bits()).collect::<Vec<_>>(), "row {r}, part {part}: portable");
            }
        }
    }

    #[test]
    fn backward_blocks_have_the_bits_of_the_portable_loop() {
        // Width 44: five pairs of blocks of 4 for the AVX path (where the CPU has it) and a
        // last odd block; ∂x added to what it holds, ∂W and ∂b added to nonzero sums.
        let (inner, rows, at) = (44, 7, 44);
        let v = |n: usize, seed: u64| normal(&[n], 1.0, 0.0, seed).to_vec1::<f32>().unwrap();
        let (w, x, dy) = (v(inner * 4, 1), v(rows * inner, 2), v(rows * 3 * inner, 3));
        for add in [false, true] {
            let (mut dx, mut dw, mut db) = (v(rows * inner, 4), v(inner * 4, 5), v(inner, 6));
            let (mut dx2, mut dw2, mut db2) = (dx.clone(), dw.clone(), db.clone());
            backward_block(4, &w, &x, &dy, at, &mut dx, &mut dw, &mut db, add);
            block_of::<4>(&w, &x, &dy, at, &mut dx2, &mut dw2, &mut db2, add, 0);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&dx), bits(&dx2), "∂x, add {add}");
            assert_eq!(bits(&dw), bits(&dw2), "∂W, add {add}");
            assert_eq!(bits(&db), bits(&db2), "∂b, add {add}");
        }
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
