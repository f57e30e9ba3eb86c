//! Depthwise k×k convolution (odd k, zero padding k/2, stride 1) on channels-last
//! activations as one op with a hand-written, threaded backward.
//!
//! **What.** y[b, i, j, c] = bias\[c\] + Σ_{u,v} w[c, u, v] · x[b, i + u − p, j + v − p, c],
//! p = k/2, out-of-image taps zero: ViL's 3×3 and ConvNeXt's 7×7 token mixers. Channels are
//! the innermost axis, so every tap is a vector multiply-add over C contiguous floats; rows
//! (b, i) run in parallel.
//!
//! **Backward.** ∂x[b, i, j, c] = Σ_{u,v} w[c, u, v] · ∂y[b, i − u + p, j − v + p, c] (each
//! task writes its own rows of ∂x); ∂w[c, u, v] = Σ_{b,i,j} ∂y[b, i, j, c] · x[b, i + u − p,
//! j + v − p, c] and ∂bias = Σ ∂y, summed threaded over row blocks. The composed form
//! ([`composed`]: k² shifted slices of the padded input times each tap)
//! kept k² products of the whole activation for its backward (49 for ConvNeXt) and summed each
//! tap's gradient through candle's single-threaded strided reduction.

use super::{fusable, rows_and_sums, values, with_values, write_copy, written};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Depthwise k×k convolution of channels-last x (B, H, W, C) with weight (C, 1, k, k) and
/// bias (C), zero padding k/2: (B, H, W, C). f32 on the CPU runs the fused op; other devices
/// and dtypes the composed form.
pub fn depthwise(x: &Tensor, w: &Tensor, b: &Tensor, k: usize) -> Result<Tensor> {
    let (_, h, wd, c) = x.dims4()?;
    if k.is_multiple_of(2) || w.dims() != [c, 1, k, k] || b.dims() != [c] {
        bail!("depthwise: x {:?} (B, H, W, C) needs an odd k, weight (C, 1, k, k) and bias (C); got k {k}, {:?}, {:?}", x.dims(), w.dims(), b.dims());
    }
    if !fusable(&[x, w, b]) {
        return composed(x, w, b, k);
    }
    x.contiguous()?.apply_op3(&w.contiguous()?, b, Depthwise { k, h, w: wd, c })
}

/// The same function from candle's ops (the fallback and the tests' reference): k² shifted
/// slices of the zero-padded input times each tap (faster in candle than its grouped
/// convolution).
pub fn composed(x: &Tensor, w: &Tensor, b: &Tensor, k: usize) -> Result<Tensor> {
    let (_, h, wd, c) = x.dims4()?;
    let pad = k / 2;
    let padded = x.pad_with_zeros(1, pad, pad)?.pad_with_zeros(2, pad, pad)?;
    let taps = w.reshape((c, k * k))?.t()?.contiguous()?; // (k², C)
    let mut acc = b.reshape((1, 1, 1, c))?.broadcast_as(x.shape())?.contiguous()?;
    for ky in 0..k {
        for kx in 0..k {
            let tap = taps.narrow(0, ky * k + kx, 1)?.reshape(c)?;
            acc = (acc + padded.narrow(1, ky, h)?.narrow(2, kx, wd)?.broadcast_mul(&tap)?)?;
        }
    }
    Ok(acc)
}

/// The fused op over one activation shape.
struct Depthwise {
    k: usize,
    h: usize,
    w: usize,
    c: usize,
}

impl Depthwise {
    /// The taps as (k², C) from the weight (C, 1, k, k).
    fn taps(&self, w: &[f32]) -> Vec<f32> {
        let kk = self.k * self.k;
        (0..kk * self.c).map(|i| w[(i % self.c) * kk + i / self.c]).collect()
    }

    /// For output row `i` and kernel row `u`: the input row read, if inside the image.
    fn source_row(&self, i: usize, u: usize) -> Option<usize> {
        (i + u).checked_sub(self.k / 2).filter(|&r| r < self.h)
    }

    /// For kernel column `v`: the output columns whose input column j + v − p is inside the
    /// image, and that input column's offset from the output column's.
    fn columns(&self, v: usize) -> (std::ops::Range<usize>, isize) {
        let p = self.k / 2;
        let lo = p.saturating_sub(v);
        let hi = (self.w + p).saturating_sub(v).min(self.w);
        (lo..hi.max(lo), v as isize - p as isize)
    }

    /// Accumulates into `out` (one row of W × C) the correlation of `src` (B·H rows of W × C)
    /// at output row (b, i) with `taps` (k², C); `flip` mirrors the kernel (the input
    /// gradient's transposed convolution).
    fn row(&self, out: &mut [f32], src: &[f32], taps: &[f32], b: usize, i: usize, flip: bool) {
        let (k, c, w) = (self.k, self.c, self.w);
        for u in 0..k {
            let uu = if flip { k - 1 - u } else { u };
            let Some(r) = self.source_row(i, u) else { continue };
            let src_row = &src[(b * self.h + r) * w * c..][..w * c];
            for v in 0..k {
                let vv = if flip { k - 1 - v } else { v };
                let tap = &taps[(uu * k + vv) * c..][..c];
                let (cols, shift) = self.columns(v);
                for j in cols {
                    let s = &src_row[(j as isize + shift) as usize * c..][..c];
                    for ((o, a), t) in out[j * c..(j + 1) * c].iter_mut().zip(s).zip(tap) {
                        *o += a * t;
                    }
                }
            }
        }
    }
}

impl CustomOp3 for Depthwise {
    fn name(&self) -> &'static str {
        "depthwise"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, w, bias) = (values(s1, l1)?, values(s2, l2)?, values(s3, l3)?);
        let taps = self.taps(w);
        let row_len = self.w * self.c;
        // SAFETY: every row is written: first as the bias (W pixels of C values), then added into.
        let y = unsafe {
            written(x.len(), |y| {
                y.par_chunks_mut(row_len).enumerate().for_each(|(row, out)| {
                    out.chunks_mut(self.c).for_each(|o| write_copy(o, bias));
                    // SAFETY: every element of the row was just written; MaybeUninit<f32> has
                    // f32's layout.
                    let out = &mut *(out as *mut [MaybeUninit<f32>] as *mut [f32]);
                    self.row(out, x, &taps, row / self.h, row % self.h, false);
                })
            })
        };
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (k, c) = (self.k, self.c);
        let kk = k * k;
        let row_len = self.w * c;
        let (dx, dw, db) = with_values(x, |x| {
            with_values(w, |w| {
                with_values(&grad, |dy| {
                    let taps = self.taps(w);
                    // ∂x: the kernel mirrored over ∂y (p = k/2 makes the mirrored offsets the
                    // same), row by row, with ∂w (as k² × C taps) then ∂bias side by side in the
                    // same sweep over output rows.
                    let (dx, sums) = rows_and_sums(x.len(), row_len, (kk + 1) * c, |row, out, acc| {
                        let (b, i) = (row / self.h, row % self.h);
                        self.row(out, dy, &taps, b, i, true);
                        let dyr = &dy[row * row_len..][..row_len];
                        let (dtaps, dbias) = acc.split_at_mut(kk * c);
                        for j in 0..self.w {
                            dbias.iter_mut().zip(&dyr[j * c..(j + 1) * c]).for_each(|(a, d)| *a += d);
                        }
                        for u in 0..k {
                            let Some(r) = self.source_row(i, u) else { continue };
                            let xr = &x[(b * self.h + r) * row_len..][..row_len];
                            for v in 0..k {
                                let acc = &mut dtaps[(u * k + v) * c..][..c];
                                let (cols, shift) = self.columns(v);
                                for j in cols {
                                    let s = &xr[(j as isize + shift) as usize * c..][..c];
                                    for ((a, d), xv) in acc.iter_mut().zip(&dyr[j * c..(j + 1) * c]).zip(s) {
                                        *a += d * xv;
                                    }
                                }
                            }
                        }
                    });
                    let dw: Vec<f32> = (0..c * kk).map(|i| sums[(i % kk) * c + i / kk]).collect();
                    Ok((dx, dw, sums[kk * c..].to_vec()))
                })
            })
        })?;
        let dev = x.device();
        Ok((Some(Tensor::from_vec(dx, x.shape(), dev)?), Some(Tensor::from_vec(dw, (c, 1, k, k), dev)?), Some(Tensor::from_vec(db, c, dev)?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    #[test]
    fn equals_the_composed_convolution_with_its_gradients() {
        // Kernel sides 1, 3, 7; images smaller than the kernel, non-square, one channel.
        for (n, &(dims, k)) in [([2usize, 5, 4, 3], 3usize), ([1, 3, 2, 5], 7), ([2, 9, 8, 4], 7), ([1, 4, 4, 1], 1), ([3, 1, 6, 2], 3)].iter().enumerate() {
            let c = dims[3];
            let seed = 30 * n as u64;
            let x = normal(&dims, 1.0, 0.2, seed);
            let w = normal(&[c, 1, k, k], 0.5, 0.0, seed + 1);
            let b = normal(&[c], 0.5, 0.0, seed + 2);
            let out = normal(&dims, 1.0, 0.0, seed + 3);
            check::against_composed(&|t| depthwise(&t[0], &t[1], &t[2], k).unwrap(), &|t| composed(&t[0], &t[1], &t[2], k).unwrap(), &[x, w, b], &out, 12, &format!("{dims:?} k {k}"));
        }
    }

    #[test]
    fn equals_candles_grouped_convolution() {
        let dev = candle_core::Device::Cpu;
        let x = normal(&[2, 6, 5, 3], 1.0, 0.0, 1);
        let w = normal(&[3, 1, 3, 3], 1.0, 0.0, 2);
        let b = Tensor::new(&[0.1f32, -0.2, 0.3], &dev).unwrap();
        let ours = depthwise(&x, &w, &b, 3).unwrap();
        let nchw = x.permute((0, 3, 1, 2)).unwrap().contiguous().unwrap();
        let theirs = nchw.conv2d(&w, 1, 1, 1, 3).unwrap().broadcast_add(&b.reshape((1, 3, 1, 1)).unwrap()).unwrap().permute((0, 2, 3, 1)).unwrap();
        assert!(check::rel(&ours, &theirs.contiguous().unwrap(), 1.0) < 1e-5);
        assert!(depthwise(&x, &w, &b, 2).is_err(), "even kernels are refused");
    }
}
