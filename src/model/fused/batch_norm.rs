//! Batch normalisation in training mode (the batch's own statistics) on (B, C, H, W)
//! activations as one op with a hand-written, threaded backward.
//!
//! **What.** Per channel c over the N = B·H·W values of the batch: μ_c, the biased σ²_c,
//! x̂ = (x − μ_c)/√(σ²_c + ε), y = x̂·γ_c + β_c (PyTorch's `BatchNorm2d` in training mode).
//! The statistics are summed in f64, channel by channel in a fixed order.
//!
//! **Backward.** The full batch-norm gradient (μ and σ² depend on x):
//! ∂x = γ/√(σ² + ε) · (∂y − Σ∂y/N − x̂ · Σ(∂y·x̂)/N), ∂γ = Σ ∂y·x̂, ∂β = Σ ∂y, per channel.
//! The composed form (a reduction over the batch and both image axes, then four broadcasts)
//! went through candle's single-threaded strided reductions forward and backward.
//!
//! **With fixed statistics** (the running ones: evaluation and frozen layers,
//! [`with_statistics`]) y = (x − μ)/√(σ² + ε)·γ + β is one threaded pass, ∂x = ∂y·γ/√(σ² + ε)
//! another.

use super::{fusable, values, with_values, written};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Batch norm of x (B, C, H, W) with the batch's statistics and γ, β (C): returns y and the
/// batch's per-channel mean and biased variance (C), detached (for the running statistics).
/// f32 on the CPU runs the fused op; other devices and dtypes the composed form.
pub fn batch_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<(Tensor, Tensor, Tensor)> {
    let (b, c, h, w) = x.dims4()?;
    if gamma.dims() != [c] || beta.dims() != [c] {
        bail!("batch_norm: x {:?} (B, C, H, W) needs γ, β of C values, got {:?}, {:?}", x.dims(), gamma.dims(), beta.dims());
    }
    if !fusable(&[x, gamma, beta]) {
        return composed(x, gamma, beta, eps);
    }
    let x = x.contiguous()?;
    let stats = with_values(&x, |v| Ok(channel_stats(v, b, c, h * w)))?;
    let (mean, var): (Vec<f32>, Vec<f32>) = stats.iter().map(|&(m, v)| (m as f32, v as f32)).unzip();
    let inv = var.iter().map(|v| 1.0 / (v + eps as f32).sqrt()).collect();
    let op = BatchNorm { c, plane: h * w, mean: mean.clone(), inv };
    let y = x.apply_op3(gamma, beta, op)?;
    Ok((y, Tensor::from_vec(mean, c, x.device())?, Tensor::from_vec(var, c, x.device())?))
}

/// The same function from candle's ops (the fallback and the tests' reference).
pub fn composed(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<(Tensor, Tensor, Tensor)> {
    let mean = x.mean_keepdim(0)?.mean_keepdim(2)?.mean_keepdim(3)?.flatten_all()?;
    let centred = x.broadcast_sub(&mean.reshape((1, mean.dim(0)?, 1, 1))?)?;
    let var = centred.sqr()?.mean_keepdim(0)?.mean_keepdim(2)?.mean_keepdim(3)?.flatten_all()?;
    let y = with_statistics_composed(x, &mean, &var, gamma, beta, eps)?;
    Ok((y, mean.detach(), var.detach()))
}

/// Batch norm of x (B, C, H, W) with given per-channel statistics mean and var (C), the
/// running statistics (evaluation, frozen layers): (x − mean)/√(var + ε)·γ + β, the
/// statistics constants. f32 on the CPU runs the fused op (`Fixed`: the composed form's
/// bits forward and for ∂x, one threaded pass each instead of four single-threaded
/// broadcasts, measured as most of EfficientNet-Lite0's inference); other devices and
/// dtypes the composed form.
pub fn with_statistics(x: &Tensor, mean: &Tensor, var: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    let c = x.dim(1)?;
    if [mean, var, gamma, beta].iter().any(|t| t.dims() != [c]) {
        bail!("batch_norm: x {:?} (B, C, H, W) needs statistics, γ and β of C values, got {:?}, {:?}, {:?}, {:?}", x.dims(), mean.dims(), var.dims(), gamma.dims(), beta.dims());
    }
    if !fusable(&[x, mean, var, gamma, beta]) {
        return with_statistics_composed(x, mean, var, gamma, beta, eps);
    }
    let (_, _, h, w) = x.dims4()?;
    let mean = mean.detach().to_vec1::<f32>()?;
    // √(var + ε) as candle computes it: var · 1 + ε in f32, then the f32 square root.
    let root = var.detach().to_vec1::<f32>()?.iter().map(|v| (v * 1.0 + eps as f32).sqrt()).collect();
    x.contiguous()?.apply_op3(gamma, beta, Fixed { c, plane: h * w, mean, root })
}

/// [`with_statistics`] from candle's ops (the fallback, the tests' reference, and the last
/// step of [`composed`]).
pub fn with_statistics_composed(x: &Tensor, mean: &Tensor, var: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    let shape = (1, x.dim(1)?, 1, 1);
    let y = x.broadcast_sub(&mean.reshape(shape)?)?.broadcast_div(&(var + eps)?.sqrt()?.reshape(shape)?)?;
    y.broadcast_mul(&gamma.reshape(shape)?)?.broadcast_add(&beta.reshape(shape)?)
}

/// Per-channel (mean, biased variance) of a (B, C, plane) layout, in f64, threaded over
/// channels.
fn channel_stats(x: &[f32], b: usize, c: usize, plane: usize) -> Vec<(f64, f64)> {
    let n = (b * plane) as f64;
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let planes = || (0..b).map(move |i| &x[(i * c + ch) * plane..][..plane]);
            let mean = planes().map(|p| p.iter().map(|&v| v as f64).sum::<f64>()).sum::<f64>() / n;
            let var = planes().map(|p| p.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>()).sum::<f64>() / n;
            (mean, var)
        })
        .collect()
}

/// A new (B, C, plane) array from `x` of that layout, plane by plane in parallel: `f(channel,
/// x's plane, the output plane)` must write every element of the output plane.
fn map_planes(x: &[f32], c: usize, plane: usize, f: impl Fn(usize, &[f32], &mut [MaybeUninit<f32>]) + Sync) -> Vec<f32> {
    // SAFETY: every plane of the output is written in full by `f` (its contract); the planes
    // cover the output, as they zip with x's planes of the same length.
    unsafe { written(x.len(), |y| y.par_chunks_mut(plane).zip(x.par_chunks(plane)).enumerate().for_each(|(p, (yp, xp))| f(p % c, xp, yp))) }
}

/// Per channel of a (B, C, plane) layout: (Σ ∂y, Σ ∂y·x̂) in f64, the batch's images in
/// order, channels in parallel; `term(channel)` gives the function (x, ∂y) ↦ ∂y·x̂ of that
/// channel, in the f32 operations of the op it serves (the gradient sums of γ and β).
fn channel_sums<T: Fn(f32, f32) -> f32>(x: &[f32], dy: &[f32], c: usize, plane: usize, term: impl Fn(usize) -> T + Sync) -> Vec<(f64, f64)> {
    let b = x.len() / (c * plane);
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let f = term(ch);
            (0..b).fold((0f64, 0f64), |(a, q), i| {
                let at = (i * c + ch) * plane;
                let (xp, dp) = (&x[at..at + plane], &dy[at..at + plane]);
                let (sa, sq) = xp.iter().zip(dp).fold((0f64, 0f64), |(sa, sq), (v, d)| (sa + *d as f64, sq + f(*v, *d) as f64));
                (a + sa, q + sq)
            })
        })
        .collect()
}

/// The fused op with the batch's statistics (μ and 1/√(σ² + ε) per channel).
struct BatchNorm {
    c: usize,
    plane: usize,
    mean: Vec<f32>,
    inv: Vec<f32>,
}

impl CustomOp3 for BatchNorm {
    fn name(&self) -> &'static str {
        "batch-norm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, gamma, beta) = (values(s1, l1)?, values(s2, l2)?, values(s3, l3)?);
        let y = map_planes(x, self.c, self.plane, |ch, xp, yp| {
            let (m, s, g, b) = (self.mean[ch], self.inv[ch], gamma[ch], beta[ch]);
            yp.iter_mut().zip(xp).for_each(|(o, v)| {
                o.write((v - m) * s * g + b);
            });
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, gamma: &Tensor, _beta: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (c, plane) = (self.c, self.plane);
        let (dx, dgamma, dbeta) = with_values(x, |x| {
            with_values(gamma, |gamma| {
                with_values(&grad, |dy| {
                    let n = (x.len() / c) as f64;
                    let sums = channel_sums(x, dy, c, plane, |ch| {
                        let (m, s) = (self.mean[ch], self.inv[ch]);
                        move |v: f32, d: f32| d * (v - m) * s
                    });
                    let mut dx = vec![0f32; x.len()];
                    dx.par_chunks_mut(plane).enumerate().for_each(|(p, dxp)| {
                        let ch = p % c;
                        let (m, s, g) = (self.mean[ch], self.inv[ch], gamma[ch]);
                        let (mdy, mdyx) = ((sums[ch].0 / n) as f32, (sums[ch].1 / n) as f32);
                        let at = p * plane;
                        for ((o, v), d) in dxp.iter_mut().zip(&x[at..at + plane]).zip(&dy[at..at + plane]) {
                            *o = g * s * (d - mdy - (v - m) * s * mdyx);
                        }
                    });
                    let dgamma: Vec<f32> = sums.iter().map(|s| s.1 as f32).collect();
                    let dbeta: Vec<f32> = sums.iter().map(|s| s.0 as f32).collect();
                    Ok((dx, dgamma, dbeta))
                })
            })
        })?;
        let dev = x.device();
        Ok((Some(Tensor::from_vec(dx, x.shape(), dev)?), Some(Tensor::from_vec(dgamma, c, dev)?), Some(Tensor::from_vec(dbeta, c, dev)?)))
    }
}

/// The fused op with fixed statistics (μ and √(σ² + ε) per channel): the composed form's
/// element operations in its order, ((x − μ)/√(σ² + ε))·γ + β forward and ∂x = (∂y·γ)/√(σ² + ε)
/// backward, so both have its bits; ∂γ = Σ ∂y·x̂ and ∂β = Σ ∂y per channel in f64.
struct Fixed {
    c: usize,
    plane: usize,
    mean: Vec<f32>,
    root: Vec<f32>,
}

impl CustomOp3 for Fixed {
    fn name(&self) -> &'static str {
        "batch-norm-fixed"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, gamma, beta) = (values(s1, l1)?, values(s2, l2)?, values(s3, l3)?);
        let y = map_planes(x, self.c, self.plane, |ch, xp, yp| {
            let (m, d, g, b) = (self.mean[ch], self.root[ch], gamma[ch], beta[ch]);
            yp.iter_mut().zip(xp).for_each(|(o, v)| {
                o.write((v - m) / d * g + b);
            });
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, gamma: &Tensor, beta: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (c, plane) = (self.c, self.plane);
        let (need_dx, need_params) = (x.track_op(), gamma.track_op() || beta.track_op());
        let (dx, sums) = with_values(x, |x| {
            with_values(gamma, |gamma| {
                with_values(&grad, |dy| {
                    let sums = if need_params {
                        channel_sums(x, dy, c, plane, |ch| {
                            let (m, d) = (self.mean[ch], self.root[ch]);
                            move |v: f32, g: f32| g * ((v - m) / d)
                        })
                    } else {
                        Vec::new()
                    };
                    let dx = need_dx.then(|| {
                        map_planes(dy, c, plane, |ch, dp, dxp| {
                            let (g, d) = (gamma[ch], self.root[ch]);
                            dxp.iter_mut().zip(dp).for_each(|(o, v)| {
                                o.write(v * g / d);
                            });
                        })
                    });
                    Ok((dx, sums))
                })
            })
        })?;
        let dev = x.device();
        let dx = dx.map(|v| Tensor::from_vec(v, x.shape(), dev)).transpose()?;
        let (dgamma, dbeta) = if need_params {
            (Some(Tensor::from_vec(sums.iter().map(|s| s.1 as f32).collect::<Vec<_>>(), c, dev)?), Some(Tensor::from_vec(sums.iter().map(|s| s.0 as f32).collect::<Vec<_>>(), c, dev)?))
        } else {
            (None, None)
        };
        Ok((dx, dgamma, dbeta))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    #[test]
    fn equals_the_composed_batch_norm_with_its_gradients() {
        for (n, dims) in [[2usize, 3, 4, 5], [1, 2, 1, 1], [4, 5, 3, 1], [3, 1, 7, 6]].into_iter().enumerate() {
            let c = dims[1];
            let seed = 60 * n as u64;
            let (x, g, b, w) = (normal(&dims, 2.0, 0.5, seed), normal(&[c], 0.5, 1.0, seed + 1), normal(&[c], 0.5, 0.0, seed + 2), normal(&dims, 1.0, 0.0, seed + 3));
            let fused = |t: &[Tensor]| batch_norm(&t[0], &t[1], &t[2], 1e-5).unwrap().0;
            let reference = |t: &[Tensor]| composed(&t[0], &t[1], &t[2], 1e-5).unwrap().0;
            check::against_composed(&fused, &reference, &[x.clone(), g.clone(), b.clone()], &w, 12, &format!("{dims:?}"));
            // The returned statistics are the composed ones.
            let (_, m, v) = batch_norm(&x, &g, &b, 1e-5).unwrap();
            let (_, m2, v2) = composed(&x, &g, &b, 1e-5).unwrap();
            assert!(check::rel(&m, &m2, 1.0) < 1e-5 && check::rel(&v, &v2, 1.0) < 1e-5, "{dims:?}: statistics");
        }
    }

    #[test]
    fn fixed_statistics_have_the_composed_bits_and_gradients() {
        for (n, dims) in [[2usize, 3, 4, 5], [1, 2, 1, 1], [3, 4, 7, 6]].into_iter().enumerate() {
            let c = dims[1];
            let seed = 90 * n as u64 + 7;
            let (x, g, b, w) = (normal(&dims, 2.0, 0.5, seed), normal(&[c], 0.5, 1.0, seed + 1), normal(&[c], 0.5, 0.0, seed + 2), normal(&dims, 1.0, 0.0, seed + 3));
            let (m, v) = (normal(&[c], 0.3, 0.1, seed + 4), (normal(&[c], 0.2, 0.0, seed + 5).abs().unwrap() + 0.5).unwrap());
            let fused = |t: &[Tensor]| with_statistics(&t[0], &m, &v, &t[1], &t[2], 1e-3).unwrap();
            // (The finite differences evaluate it in f64.)
            let reference = |t: &[Tensor]| with_statistics_composed(&t[0], &m.to_dtype(t[0].dtype()).unwrap(), &v.to_dtype(t[0].dtype()).unwrap(), &t[1], &t[2], 1e-3).unwrap();
            check::against_composed(&fused, &reference, &[x.clone(), g.clone(), b.clone()], &w, 12, &format!("{dims:?}"));
            // The same bits as the composed form forward and for ∂x (evaluation and frozen
            // layers compute what they did before the op was fused).
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(flat(&fused(&[x.clone(), g.clone(), b.clone()])), flat(&reference(&[x.clone(), g.clone(), b.clone()])), "{dims:?}");
            let only_x = |op: &dyn Fn(&[Tensor]) -> Tensor| flat(&check::gradients(&|t| op(&[t[0].clone(), g.clone(), b.clone()]), std::slice::from_ref(&x), &w)[0]);
            assert_eq!(only_x(&fused), only_x(&reference), "{dims:?}: ∂x");
        }
    }

    #[test]
    fn normalises_each_channel_over_the_batch_by_hand() {
        // Two images of one pixel: channel 0 holds 1, 3 (mean 2, variance 1 → −1, 1),
        // channel 1 holds 10, 14 (mean 12, variance 4 → −1, 1).
        let dev = candle_core::Device::Cpu;
        let x = Tensor::new(&[1f32, 10.0, 3.0, 14.0], &dev).unwrap().reshape((2, 2, 1, 1)).unwrap();
        let ones = Tensor::new(&[1f32, 1.0], &dev).unwrap();
        let (y, m, v) = batch_norm(&x, &ones, &ones.zeros_like().unwrap(), 0.0).unwrap();
        assert_eq!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), [-1.0, -1.0, 1.0, 1.0]);
        assert_eq!((m.to_vec1::<f32>().unwrap(), v.to_vec1::<f32>().unwrap()), (vec![2.0, 12.0], vec![1.0, 4.0]));
    }
}
