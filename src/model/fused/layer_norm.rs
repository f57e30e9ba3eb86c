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
                        let mean = side_sums(xb, g, segs, |_, v| v).map(|s| s / g as f32);
                        let var = side_sums(xb, g, segs, |l, v| (v - mean[l]) * (v - mean[l])).map(|s| s / g as f32);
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
                    let ab = gradient_means(x, dy, gamma, stats, g, groups);
                    let mut dx = vec![0f32; x.len()];
                    // ∂x row by row, with ∂γ and ∂β side by side in the same sweep: [Σ ∂y·x̂ | Σ ∂y].
                    let sums = rows_and_sums(&mut dx, d, 2 * d, |row, dxr, acc| {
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

/// For every row group (g values of x and ∂y, γ's group by its index mod `groups`), the
/// means of ∂y·γ and of ∂y·γ·x̂, side by side as [a, b] per group: the backward pass's two
/// reductions, SIDE groups at once ([`SIDE`]), each sum from 0 in element order.
fn gradient_means(x: &[f32], dy: &[f32], gamma: &[f32], stats: &[f32], g: usize, groups: usize) -> Vec<f32> {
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
            for k in 0..g {
                for (l, &(xo, go, mean, inv)) in lanes[..count].iter().enumerate() {
                    let (dv, gv, xv) = (dy[xo + k], gamma[go + k], x[xo + k]);
                    a[l] += dv * gv;
                    b[l] += dv * gv * (xv - mean) * inv;
                }
            }
            for (l, o) in abb.chunks_mut(2).enumerate() {
                o.copy_from_slice(&[a[l] / g as f32, b[l] / g as f32]);
            }
        }
    });
    ab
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

    #[test]
    fn rejects_groups_that_do_not_divide_the_width() {
        let x = normal(&[2, 6], 1.0, 0.0, 1);
        let p = normal(&[6], 1.0, 0.0, 2);
        assert!(layer_norm(&x, &p, &p, 4, 1e-5).is_err());
        assert!(layer_norm(&x, &normal(&[5], 1.0, 0.0, 2), &p, 1, 1e-5).is_err());
    }
}
