//! LayerNorm with its affine part as one op, optionally in groups of the last dimension,
//! with a hand-written backward.
//!
//! **What.** x (…, D) is cut into `groups` equal groups of the last dimension; each row's
//! group is normalised, x̂ = (x − μ) / √(σ² + ε) (biased variance, as PyTorch's
//! `LayerNorm`), then y = x̂ · γ + β per channel of D. One group is the usual LayerNorm (ViL's
//! block norms, ViT, ConvNeXt); ViL's per-head output norm is the grouped form (a LayerNorm
//! over each head's channels, then an affine over all of them).
//!
//! **Backward.** With g = ∂y · γ, per row group: ∂x = (g − mean(g) − x̂ · mean(g · x̂)) / √(σ² + ε);
//! ∂γ = Σ_rows ∂y · x̂, ∂β = Σ_rows ∂y, summed threaded over row blocks. The graph keeps x, γ
//! and each row group's (μ, 1/√(σ² + ε)) — not the five intermediates of the composed form
//! ([`composed`]), whose ∂γ, ∂β went through candle's single-threaded
//! strided reduction (the largest item of a ViL-T training step's profile).
//!
//! **Speed.** Each row group's sums (μ, σ², and the backward pass's two means) are chains of
//! dependent adds, so `SIDE` (8) groups run side by side; on x86-64 with AVX a full block of
//! them runs in the lanes of one vector, each 8 × 8 block of the rows transposed in registers
//! (`avx`), with the portable loops' bits (tested).

use super::math::has_avx;
use super::{fusable, rows_and_sums, rows_per_task, values, with_values, written_pair};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;
use std::sync::OnceLock;

/// LayerNorm of x (…, D) over `groups` equal groups of its last dimension, then · γ + β
/// (both (D)); `groups` = 1 is the usual LayerNorm. f32 on the CPU runs the fused op; other
/// devices and dtypes the composed form.
pub fn layer_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, groups: usize, eps: f64) -> Result<Tensor> {
    let d = x.dim(D::Minus1)?;
    if groups == 0 || d % groups != 0 || gamma.dims() != [d] || beta.dims() != [d] {
        bail!("layer_norm: x {:?} needs a last dimension divisible into {groups} groups and γ, β of that width (got {:?}, {:?})", x.dims(), gamma.dims(), beta.dims());
    }
    if !fusable(&[x, gamma, beta]) {
        return composed(x, gamma, beta, groups, eps);
    }
    let op = LayerNorm { width: d, groups, eps: eps as f32, stats: OnceLock::new() };
    x.contiguous()?.apply_op3(gamma, beta, op)
}

/// The same function from candle's ops (the fallback and the tests' reference).
pub fn composed(x: &Tensor, gamma: &Tensor, beta: &Tensor, groups: usize, eps: f64) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let d = dims[dims.len() - 1];
    let mut grouped = dims.clone();
    grouped.pop();
    grouped.extend([groups, d / groups]);
    let x = x.reshape(grouped)?;
    let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    centred.broadcast_div(&(var + eps)?.sqrt()?)?.reshape(dims)?.broadcast_mul(gamma)?.broadcast_add(beta)
}

/// The fused op; the forward pass leaves each row group's mean and inverse deviation in
/// `stats` (μ, r interleaved) for the backward pass.
struct LayerNorm {
    width: usize,
    groups: usize,
    eps: f32,
    stats: OnceLock<Vec<f32>>,
}

impl LayerNorm {
    fn group(&self) -> usize {
        self.width / self.groups
    }
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "layer-norm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, gamma, beta) = (values(s1, l1)?, values(s2, l2)?, values(s3, l3)?);
        let (d, g) = (self.width, self.group());
        let rows = x.len() / d;
        let per = rows_per_task(rows);
        let avx = has_avx(); // once per call, outside the threaded loops
        // SAFETY: every element of both is written: each task's rows of d, in blocks of SIDE
        // groups of g (g divides d, so a block holds whole groups), and each group's pair of
        // statistics.
        let (y, stats) = unsafe {
            written_pair(x.len(), 2 * rows * self.groups, |y, stats| {
                y.par_chunks_mut(per * d).zip(stats.par_chunks_mut(per * 2 * self.groups)).enumerate().for_each(|(task, (yc, sc))| {
                    let first = task * per * self.groups; // the task's first row group
                    let xc = &x[first * g..][..yc.len()];
                    for (n, ((xb, yb), sb)) in xc.chunks(SIDE * g).zip(yc.chunks_mut(SIDE * g)).zip(sc.chunks_mut(2 * SIDE)).enumerate() {
                        let segs = xb.len() / g;
                        let (mean, var) = side_moments(xb, g, segs, avx);
                        for (l, ((xg, yg), st)) in xb.chunks(g).zip(yb.chunks_mut(g)).zip(sb.chunks_mut(2)).enumerate() {
                            let j = (first + n * SIDE + l) % self.groups;
                            let (mean, inv) = (mean[l], 1.0 / (var[l] + self.eps).sqrt());
                            let (gg, bg) = (&gamma[j * g..][..g], &beta[j * g..][..g]);
                            for (((o, v), gm), bt) in yg.iter_mut().zip(xg).zip(gg).zip(bg) {
                                o.write((v - mean) * inv * gm + bt);
                            }
                            st[0].write(mean);
                            st[1].write(inv);
                        }
                    }
                })
            })
        };
        let _ = self.stats.set(stats);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, gamma: &Tensor, _beta: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let Some(stats) = self.stats.get() else { bail!("layer_norm: backward before forward") };
        let grad = grad.contiguous()?;
        let (d, g, groups) = (self.width, self.group(), self.groups);
        let (dx, dgamma, dbeta) = with_values(x, |x| {
            with_values(gamma, |gamma| {
                with_values(&grad, |dy| {
                    // a, b: the means of ∂y·γ and ∂y·γ·x̂ over each row group, SIDE groups at once.
                    let ab = gradient_means(x, dy, gamma, stats, g, groups, has_avx());
                    // ∂x row by row, with ∂γ and ∂β side by side in the same sweep: [Σ ∂y·x̂ | Σ ∂y].
                    let (dx, sums) = rows_and_sums(x.len(), d, 2 * d, |row, dxr, acc| {
                        let (dga, dbe) = acc.split_at_mut(d);
                        for (j, dxg) in dxr.chunks_mut(g).enumerate() {
                            let at = row * d + j * g;
                            let (xg, dyg, gm) = (&x[at..at + g], &dy[at..at + g], &gamma[j * g..][..g]);
                            let seg = row * groups + j;
                            let (mean, inv, a, b) = (stats[2 * seg], stats[2 * seg + 1], ab[2 * seg], ab[2 * seg + 1]);
                            for (((o, dv), gv), xv) in dxg.iter_mut().zip(dyg).zip(gm).zip(xg) {
                                *o = (dv * gv - a - (xv - mean) * inv * b) * inv;
                            }
                            for k in 0..g {
                                let dv = dyg[k];
                                dga[j * g + k] += dv * (xg[k] - mean) * inv;
                                dbe[j * g + k] += dv;
                            }
                        }
                    });
                    Ok((dx, sums[..d].to_vec(), sums[d..].to_vec()))
                })
            })
        })?;
        let dev = x.device();
        Ok((Some(Tensor::from_vec(dx, x.shape(), dev)?), Some(Tensor::from_vec(dgamma, d, dev)?), Some(Tensor::from_vec(dbeta, d, dev)?)))
    }
}

/// Row groups normalised side by side: their sums run as SIDE independent chains, where one
/// group's sum is a chain of dependent adds (its latency, not the adder's throughput, was
/// the cost: the statistics were 6.6 % of a ViT-Tiny forward pass). Each sum is still added
/// in element order, so the bits are those of one group at a time.
const SIDE: usize = 8;

/// Σ_k f(l, xs[l·g + k]) for each of the first `n` (≤ [`SIDE`]) groups l of `xs`, g values
/// each, added side by side, each in element order from −0.0 (as `Iterator::sum`).
#[inline(always)]
fn side_sums(xs: &[f32], g: usize, n: usize, f: impl Fn(usize, f32) -> f32) -> [f32; SIDE] {
    let mut acc = [-0.0f32; SIDE];
    let xs = &xs[..n * g];
    // A full block with the lane count a constant (unrolled, the common case), else the tail.
    if n == SIDE {
        for k in 0..g {
            for (l, a) in acc.iter_mut().enumerate() {
                *a += f(l, xs[l * g + k]);
            }
        }
    } else {
        for k in 0..g {
            for (l, a) in acc[..n].iter_mut().enumerate() {
                *a += f(l, xs[l * g + k]);
            }
        }
    }
    acc
}

/// The means and (biased) variances of the first `n` (≤ [`SIDE`]) groups of `xs`, g values
/// each: [`side_sums`] of the values, then of their squared deviations, each over g. With
/// `avx` and a full block of groups, eight groups' sums in the lanes of one vector
/// ([`avx::side_sums`], the same bits).
fn side_moments(xs: &[f32], g: usize, n: usize, avx: bool) -> ([f32; SIDE], [f32; SIDE]) {
    #[cfg(target_arch = "x86_64")]
    if avx && n == SIDE {
        let rows: [&[f32]; SIDE] = std::array::from_fn(|l| &xs[l * g..][..g]);
        // SAFETY: `avx` says the CPU has AVX; eight rows of g.
        let mean = unsafe { avx::side_sums(&rows, None) }.map(|s| s / g as f32);
        let var = unsafe { avx::side_sums(&rows, Some(&mean)) }.map(|s| s / g as f32);
        return (mean, var);
    }
    let _ = avx;
    let mean = side_sums(xs, g, n, |_, v| v).map(|s| s / g as f32);
    let var = side_sums(xs, g, n, |l, v| (v - mean[l]) * (v - mean[l])).map(|s| s / g as f32);
    (mean, var)
}

/// For every row group (g values of x and ∂y, γ's group by its index mod `groups`), the
/// means of ∂y·γ and of ∂y·γ·x̂, side by side as [a, b] per group: the backward pass's two
/// reductions, SIDE groups at once ([`SIDE`]), each sum from 0 in element order; with `avx`,
/// full blocks of SIDE groups through [`avx::gradient_sums`] (the same bits).
fn gradient_means(x: &[f32], dy: &[f32], gamma: &[f32], stats: &[f32], g: usize, groups: usize, avx: bool) -> Vec<f32> {
    let segs = x.len() / g;
    let mut ab = vec![0f32; 2 * segs];
    let blocks = rows_per_task(segs.div_ceil(SIDE)); // blocks of SIDE groups per task
    ab.par_chunks_mut(2 * SIDE * blocks).enumerate().for_each(|(task, abt)| {
        for (n, abb) in abt.chunks_mut(2 * SIDE).enumerate() {
            let s0 = (task * blocks + n) * SIDE;
            let (mut a, mut b) = ([0f32; SIDE], [0f32; SIDE]);
            let count = abb.len() / 2;
            let at = |l: usize| ((s0 + l) * g, (s0 + l) % groups * g, stats[2 * (s0 + l)], stats[2 * (s0 + l) + 1]);
            let lanes: [(usize, usize, f32, f32); SIDE] = std::array::from_fn(|l| if l < count { at(l) } else { (0, 0, 0.0, 0.0) });
            // A full block through the AVX sums (`avx` is false off x86-64), else the loop below.
            let vector = avx && count == SIDE;
            #[cfg(target_arch = "x86_64")]
            if vector {
                let dyr: [&[f32]; SIDE] = std::array::from_fn(|l| &dy[lanes[l].0..][..g]);
                let xr: [&[f32]; SIDE] = std::array::from_fn(|l| &x[lanes[l].0..][..g]);
                let gr: [&[f32]; SIDE] = std::array::from_fn(|l| &gamma[lanes[l].1..][..g]);
                let (mean, inv) = (lanes.map(|l| l.2), lanes.map(|l| l.3));
                // SAFETY: `avx` says the CPU has AVX; eight rows of g each.
                (a, b) = unsafe { avx::gradient_sums(&dyr, &gr, &xr, &mean, &inv) };
            }
            if !vector {
                for k in 0..g {
                    for (l, &(xo, go, mean, inv)) in lanes[..count].iter().enumerate() {
                        let (dv, gv, xv) = (dy[xo + k], gamma[go + k], x[xo + k]);
                        a[l] += dv * gv;
                        b[l] += dv * gv * (xv - mean) * inv;
                    }
                }
            }
            for (l, o) in abb.chunks_mut(2).enumerate() {
                o.copy_from_slice(&[a[l] / g as f32, b[l] / g as f32]);
            }
        }
    });
    ab
}

/// The row-group sums with eight groups in the lanes of an AVX vector: each 8 × 8 block of
/// eight rows is transposed in registers so that vector j holds every row's element k + j,
/// and the sums run down the rows' elements in order, with the portable loops' separate
/// multiplies and adds — their bits. On the two vCPUs (AMD EPYC, AVX2) measured on 2026-12-22
/// (commits 5908622 to c466c98) the portable loops were scalar (eight rows read element by
/// element, ~3 % of a ViL-T training step).
#[cfg(target_arch = "x86_64")]
mod avx {
    use super::SIDE;
    use std::arch::x86_64::{__m256, _mm256_add_ps, _mm256_loadu_ps, _mm256_mul_ps, _mm256_permute2f128_ps, _mm256_set1_ps, _mm256_setzero_ps, _mm256_shuffle_ps, _mm256_storeu_ps, _mm256_sub_ps, _mm256_unpackhi_ps, _mm256_unpacklo_ps};

    /// Elements k..k + 8 of eight rows, transposed: vector j holds element k + j of row l in
    /// lane l.
    ///
    /// # Safety
    /// The CPU must have AVX; every row must hold k + 8 elements (checked by the slicing).
    #[target_feature(enable = "avx")]
    #[inline]
    unsafe fn columns(rows: &[&[f32]; SIDE], k: usize) -> [__m256; SIDE] {
        // SAFETY: each load reads the eight floats of a slice of eight.
        let r: [__m256; SIDE] = std::array::from_fn(|l| unsafe { _mm256_loadu_ps(rows[l][k..k + SIDE].as_ptr()) });
        let lo = |a, b| _mm256_unpacklo_ps(a, b);
        let hi = |a, b| _mm256_unpackhi_ps(a, b);
        let (t0, t1, t2, t3) = (lo(r[0], r[1]), hi(r[0], r[1]), lo(r[2], r[3]), hi(r[2], r[3]));
        let (t4, t5, t6, t7) = (lo(r[4], r[5]), hi(r[4], r[5]), lo(r[6], r[7]), hi(r[6], r[7]));
        let (u0, u1) = (_mm256_shuffle_ps::<0x44>(t0, t2), _mm256_shuffle_ps::<0xEE>(t0, t2));
        let (u2, u3) = (_mm256_shuffle_ps::<0x44>(t1, t3), _mm256_shuffle_ps::<0xEE>(t1, t3));
        let (u4, u5) = (_mm256_shuffle_ps::<0x44>(t4, t6), _mm256_shuffle_ps::<0xEE>(t4, t6));
        let (u6, u7) = (_mm256_shuffle_ps::<0x44>(t5, t7), _mm256_shuffle_ps::<0xEE>(t5, t7));
        let low = |a, b| _mm256_permute2f128_ps::<0x20>(a, b);
        let high = |a, b| _mm256_permute2f128_ps::<0x31>(a, b);
        [low(u0, u4), low(u1, u5), low(u2, u6), low(u3, u7), high(u0, u4), high(u1, u5), high(u2, u6), high(u3, u7)]
    }

    fn lanes(v: __m256) -> [f32; SIDE] {
        let mut out = [0f32; SIDE];
        // SAFETY: stores eight floats into an array of eight.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), v) };
        out
    }

    /// Per row: Σ v, or with `mean` Σ (v − mean_l)², in element order from −0.0 — the bits of
    /// `side_sums` with those functions.
    ///
    /// # Safety
    /// The CPU must have AVX; the rows all of one length.
    #[target_feature(enable = "avx")]
    pub(super) unsafe fn side_sums(rows: &[&[f32]; SIDE], mean: Option<&[f32; SIDE]>) -> [f32; SIDE] {
        let g = rows[0].len();
        let full = g / SIDE * SIDE;
        let mut acc = _mm256_set1_ps(-0.0);
        // SAFETY: reads the eight floats of the array.
        let m = mean.map(|m| unsafe { _mm256_loadu_ps(m.as_ptr()) });
        for k in (0..full).step_by(SIDE) {
            // SAFETY: AVX, as this function; k + 8 ≤ g.
            for c in unsafe { columns(rows, k) } {
                acc = match m {
                    None => _mm256_add_ps(acc, c),
                    Some(m) => {
                        let d = _mm256_sub_ps(c, m);
                        _mm256_add_ps(acc, _mm256_mul_ps(d, d))
                    }
                };
            }
        }
        // The last elements, each row's in order.
        let mut out = lanes(acc);
        for (l, (o, row)) in out.iter_mut().zip(rows).enumerate() {
            for &v in &row[full..] {
                *o += match mean {
                    None => v,
                    Some(m) => (v - m[l]) * (v - m[l]),
                };
            }
        }
        out
    }

    /// Per row group: a = Σ ∂y·γ and b = Σ ∂y·γ·(x − μ)·r in element order from 0 — the
    /// bits of `gradient_means`' loop, before its division by g.
    ///
    /// # Safety
    /// The CPU must have AVX; the rows all of one length.
    #[target_feature(enable = "avx")]
    pub(super) unsafe fn gradient_sums(dy: &[&[f32]; SIDE], gamma: &[&[f32]; SIDE], x: &[&[f32]; SIDE], mean: &[f32; SIDE], inv: &[f32; SIDE]) -> ([f32; SIDE], [f32; SIDE]) {
        let g = dy[0].len();
        let full = g / SIDE * SIDE;
        let (mut a, mut b) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        // SAFETY: reads the eight floats of each array.
        let (m, r) = unsafe { (_mm256_loadu_ps(mean.as_ptr()), _mm256_loadu_ps(inv.as_ptr())) };
        for k in (0..full).step_by(SIDE) {
            // SAFETY: AVX, as this function; k + 8 ≤ g.
            let (dv, gv, xv) = unsafe { (columns(dy, k), columns(gamma, k), columns(x, k)) };
            for j in 0..SIDE {
                let t = _mm256_mul_ps(dv[j], gv[j]);
                a = _mm256_add_ps(a, t);
                b = _mm256_add_ps(b, _mm256_mul_ps(_mm256_mul_ps(t, _mm256_sub_ps(xv[j], m)), r));
            }
        }
        let (mut a, mut b) = (lanes(a), lanes(b));
        for k in full..g {
            for l in 0..SIDE {
                let (dv, gv, xv) = (dy[l][k], gamma[l][k], x[l][k]);
                a[l] += dv * gv;
                b[l] += dv * gv * (xv - mean[l]) * inv[l];
            }
        }
        (a, b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    /// Shapes (rows as leading dims, width) and groups, including one row, one channel per
    /// group and widths that do not split evenly across the thread tasks.
    const CASES: [(&[usize], usize); 6] = [(&[3, 8], 1), (&[2, 5, 12], 3), (&[1, 1, 7], 1), (&[4, 6], 6), (&[2, 3, 4, 20], 4), (&[97, 24], 2)];

    #[test]
    fn equals_the_composed_layer_norm_with_its_gradients() {
        for (n, &(dims, groups)) in CASES.iter().enumerate() {
            let d = dims[dims.len() - 1];
            let seed = 10 * n as u64;
            // An offset mean and scale, as activations have.
            let x = normal(dims, 2.0, 0.7, seed);
            let gamma = normal(&[d], 0.5, 1.0, seed + 1);
            let beta = normal(&[d], 0.5, 0.0, seed + 2);
            let w = normal(dims, 1.0, 0.0, seed + 3);
            let fused = |t: &[Tensor]| layer_norm(&t[0], &t[1], &t[2], groups, 1e-5).unwrap();
            let reference = |t: &[Tensor]| composed(&t[0], &t[1], &t[2], groups, 1e-5).unwrap();
            check::against_composed(&fused, &reference, &[x, gamma, beta], &w, 12, &format!("{dims:?} in {groups} groups"));
        }
    }

    #[test]
    fn normalises_each_group_by_hand() {
        // One row of 4 in 2 groups: (1, 3) → mean 2, variance 1 → (−1, 1)/√(1 + ε); (0, 0) → 0.
        let dev = candle_core::Device::Cpu;
        let x = Tensor::new(&[[1f32, 3.0, 0.0, 0.0]], &dev).unwrap();
        let gamma = Tensor::new(&[2f32, 2.0, 1.0, 1.0], &dev).unwrap();
        let beta = Tensor::new(&[0f32, 1.0, 0.5, -0.5], &dev).unwrap();
        let y = layer_norm(&x, &gamma, &beta, 2, 1e-5).unwrap().to_vec2::<f32>().unwrap();
        let s = 1.0 / (1.0f32 + 1e-5).sqrt();
        for (a, b) in y[0].iter().zip([-2.0 * s, 2.0 * s + 1.0, 0.5, -0.5]) {
            assert!((a - b).abs() < 1e-6, "{y:?}");
        }
        // Off the CPU kernel (f64): the composed fallback, same values.
        let y64 = layer_norm(&x.to_dtype(candle_core::DType::F64).unwrap(), &gamma.to_dtype(candle_core::DType::F64).unwrap(), &beta.to_dtype(candle_core::DType::F64).unwrap(), 2, 1e-5).unwrap();
        assert!(check::rel(&y64.to_dtype(candle_core::DType::F32).unwrap(), &Tensor::new(&y[0][..], &dev).unwrap().unsqueeze(0).unwrap(), 1.0) < 1e-6);
    }

    /// The AVX sums (where the CPU has AVX) give the portable loops' bits: group widths that
    /// are and are not multiples of 8, one and several groups per row (γ per lane), a last
    /// block of fewer than 8 groups.
    #[test]
    fn avx_sums_have_the_bits_of_the_portable_loops() {
        let v = |n: usize, seed: u64| normal(&[n], 1.5, 0.4, seed).to_vec1::<f32>().unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for (n, &(g, groups, segs)) in [(96, 4, 40), (192, 1, 16), (13, 3, 27), (8, 2, 9), (5, 1, 8)].iter().enumerate() {
            let seed = 50 + 10 * n as u64;
            let (x, dy, gamma) = (v(segs * g, seed), v(segs * g, seed + 1), v(groups * g, seed + 2));
            for blk in x.chunks(SIDE * g) {
                let segs = blk.len() / g;
                let ((m1, v1), (m2, v2)) = (side_moments(blk, g, segs, has_avx()), side_moments(blk, g, segs, false));
                assert_eq!((bits(&m1), bits(&v1)), (bits(&m2), bits(&v2)), "moments, g {g}, {segs} groups");
            }
            let stats: Vec<f32> = (0..segs).flat_map(|s| [0.1 * s as f32 - 1.0, 0.5 + 0.01 * s as f32]).collect();
            let (fast, portable) = (gradient_means(&x, &dy, &gamma, &stats, g, groups, has_avx()), gradient_means(&x, &dy, &gamma, &stats, g, groups, false));
            assert_eq!(bits(&fast), bits(&portable), "gradient means, g {g}, {groups} groups");
        }
    }

    #[test]
    fn rejects_groups_that_do_not_divide_the_width() {
        let x = normal(&[2, 6], 1.0, 0.0, 1);
        let p = normal(&[6], 1.0, 0.0, 2);
        assert!(layer_norm(&x, &p, &p, 4, 1e-5).is_err());
        assert!(layer_norm(&x, &normal(&[5], 1.0, 0.0, 2), &p, 1, 1e-5).is_err());
    }
}
