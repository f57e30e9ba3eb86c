//! Depthwise k×k convolution on NCHW planes with a stride and asymmetric zero padding, no
//! bias, as one op with a hand-written, threaded backward: EfficientNet's depthwise layers
//! (3×3 and 5×5, stride 1 or 2, TensorFlow's "same" padding, which puts the odd pixel of
//! padding after the image: [`same_padding`]).
//!
//! **What.** y[b, c, i, j] = Σ_{u,v} w[c, u, v] · x[b, c, i·s + u − top, j·s + v − left],
//! out-of-image taps zero. Each plane (b, c) is copied once into a zero-bordered scratch
//! plane whose rows keep the columns of each remainder modulo the stride together (stride
//! 2: even columns, then odd), so every tap reads a contiguous run of a row without bounds
//! tests; sixteen outputs of a row are summed in one vector register over all k² taps
//! before they are stored. Planes run in parallel. The channels-last [`super::depthwise`] op (ViL's and
//! ConvNeXt's token mixers) has stride 1 and symmetric padding only.
//!
//! **Backward.** ∂x: each plane's output gradient scattered back through the taps into a
//! zero-bordered scratch plane, its interior copied out; ∂w[c, u, v] = Σ_{b,i,j} ∂y[b, c, i, j]
//! · x[b, c, i·s + u − top, j·s + v − left], each plane's k² sums summed over the batch in
//! batch order (the same bits on any thread count). Gradients only for inputs the graph
//! tracks. The composed form ([`composed`]: k² strided slices of the padded input times each
//! tap) kept k² products of the whole activation for its backward.

use super::math::vectorised;
use super::{fusable, values, with_values};
use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::cell::RefCell;

/// Zero padding before and after the image on each axis: (top, bottom, left, right).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Padding {
    /// Rows of zeros above the image.
    pub top: usize,
    /// Rows of zeros below it.
    pub bottom: usize,
    /// Columns of zeros left of it.
    pub left: usize,
    /// Columns of zeros right of it.
    pub right: usize,
}

impl Padding {
    /// TensorFlow's "same" padding of an (h, w) image for a k×k kernel at `stride`: the
    /// output has ⌈h/s⌉ × ⌈w/s⌉ pixels, and of an odd total the larger half goes after the
    /// image (what `efficientnet_pytorch`'s `Conv2dStaticSamePadding` and TF do).
    pub fn same(h: usize, w: usize, k: usize, stride: usize) -> Self {
        let (top, bottom) = same_padding(h, k, stride);
        let (left, right) = same_padding(w, k, stride);
        Padding { top, bottom, left, right }
    }

    /// The output size of an (h, w) image for a k×k kernel at `stride` with this padding.
    pub fn output(&self, h: usize, w: usize, k: usize, stride: usize) -> (usize, usize) {
        ((h + self.top + self.bottom - k) / stride + 1, (w + self.left + self.right - k) / stride + 1)
    }
}

/// TensorFlow "same" padding along one axis of `n` pixels for a kernel of `k` at `stride`:
/// (before, after), the total max((⌈n/s⌉ − 1)·s + k − n, 0) split with the odd pixel after.
pub fn same_padding(n: usize, k: usize, stride: usize) -> (usize, usize) {
    let out = n.div_ceil(stride.max(1));
    let total = ((out.max(1) - 1) * stride + k).saturating_sub(n);
    (total / 2, total - total / 2)
}

/// Depthwise convolution of x (B, C, H, W) with weight (C, 1, k, k) at `stride` with
/// `padding`: (B, C, H', W') as [`Padding::output`] gives. f32 on the CPU runs the fused op;
/// other devices and dtypes the composed form.
pub fn depthwise(x: &Tensor, w: &Tensor, stride: usize, padding: Padding) -> Result<Tensor> {
    let (_, c, h, wd) = x.dims4()?;
    let k = w.dims().get(2).copied().unwrap_or(0);
    if w.dims() != [c, 1, k, k] || k == 0 || stride == 0 || h + padding.top + padding.bottom < k || wd + padding.left + padding.right < k {
        bail!("planar depthwise: x {:?} (B, C, H, W) needs a weight (C, 1, k, k) whose kernel fits the padded image, and a stride ≥ 1; got weight {:?}, stride {stride}, padding {padding:?}", x.dims(), w.dims());
    }
    if !fusable(&[x, w]) {
        return composed(x, w, stride, padding);
    }
    let (oh, ow) = padding.output(h, wd, k, stride);
    let mut op = Planar { c, h, w: wd, k, stride, pad: padding, oh, ow, positions: Vec::new() };
    op.positions = (0..wd).map(|c| op.column(c + padding.left)).collect();
    x.contiguous()?.apply_op2(&w.contiguous()?, op)
}

/// The same function from candle's ops (the fallback and the tests' reference): the padded
/// input's k² shifted slices, every s-th row and column of each, times each tap.
pub fn composed(x: &Tensor, w: &Tensor, stride: usize, padding: Padding) -> Result<Tensor> {
    let (_, c, h, wd) = x.dims4()?;
    let k = w.dim(2)?;
    let (oh, ow) = padding.output(h, wd, k, stride);
    let padded = x.pad_with_zeros(2, padding.top, padding.bottom)?.pad_with_zeros(3, padding.left, padding.right)?;
    let every = |n: usize| Tensor::from_vec((0..n as u32).map(|i| i * stride as u32).collect::<Vec<_>>(), n, x.device());
    let (rows, cols) = (every(oh)?, every(ow)?);
    let taps = w.reshape((c, k * k))?;
    let mut acc: Option<Tensor> = None;
    for u in 0..k {
        for v in 0..k {
            let slice = padded.narrow(2, u, (oh - 1) * stride + 1)?.narrow(3, v, (ow - 1) * stride + 1)?.contiguous()?.index_select(&rows, 2)?.index_select(&cols, 3)?;
            let tap = taps.narrow(1, u * k + v, 1)?.reshape((1, c, 1, 1))?;
            let term = slice.broadcast_mul(&tap)?;
            acc = Some(match acc {
                None => term,
                Some(a) => (a + term)?,
            });
        }
    }
    Ok(acc.expect("k ≥ 1"))
}

/// The fused op over one input shape.
struct Planar {
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: Padding,
    oh: usize,
    ow: usize,
    /// Where each image column lies in a scratch row ([`Planar::column`] of left + c).
    positions: Vec<usize>,
}

thread_local! {
    /// Padded planes per thread: the input, and the input gradient being scattered.
    static PLANE: RefCell<[Vec<f32>; 2]> = const { RefCell::new([Vec::new(), Vec::new()]) };
}

/// Output pixels a forward step accumulates in registers (one AVX-512 vector).
const LANES: usize = 16;

impl Planar {
    /// Padded rows, and the length of a padded row in the scratch layout: its columns split
    /// by their remainder modulo the stride (for stride 2, the even columns then the odd),
    /// each part ⌈padded width / s⌉ long, so that output column j of tap column v reads (and
    /// its gradient writes) `part(v) + j`, contiguous in j.
    fn padded(&self) -> (usize, usize) {
        let pw = self.w + self.pad.left + self.pad.right;
        (self.h + self.pad.top + self.pad.bottom, pw.div_ceil(self.stride) * self.stride)
    }

    /// Where padded column `c` lies in a scratch row.
    fn column(&self, c: usize) -> usize {
        let part = self.padded().1 / self.stride;
        (c % self.stride) * part + c / self.stride
    }

    /// Each tap column's start in a scratch row ([`Self::column`] of 0..k).
    fn offsets(&self) -> Vec<usize> {
        (0..self.k).map(|v| self.column(v)).collect()
    }

    /// `plane` (H × W) copied into the zero-bordered scratch layout `buf`.
    fn pad_into(&self, plane: &[f32], buf: &mut Vec<f32>) {
        let (ph, rs) = self.padded();
        buf.clear();
        buf.resize(ph * rs, 0.0);
        for (r, row) in plane.chunks_exact(self.w).enumerate() {
            let dst = &mut buf[(r + self.pad.top) * rs..][..rs];
            if self.stride == 1 {
                dst[self.pad.left..][..self.w].copy_from_slice(row);
            } else {
                row.iter().zip(&self.positions).for_each(|(v, &at)| dst[at] = *v);
            }
        }
    }

    /// The image's pixels of scratch plane `buf` written into `plane` (H × W).
    fn crop_from(&self, buf: &[f32], plane: &mut [f32]) {
        let rs = self.padded().1;
        for (r, row) in plane.chunks_exact_mut(self.w).enumerate() {
            let src = &buf[(r + self.pad.top) * rs..][..rs];
            if self.stride == 1 {
                row.copy_from_slice(&src[self.pad.left..][..self.w]);
            } else {
                row.iter_mut().zip(&self.positions).for_each(|(v, &at)| *v = src[at]);
            }
        }
    }

    /// One output plane from a padded input plane and the channel's k² taps.
    fn forward_plane(&self, xp: &[f32], taps: &[f32], offsets: &[usize], y: &mut [f32]) {
        let rs = self.padded().1;
        for (i, yr) in y.chunks_exact_mut(self.ow).enumerate() {
            forward_row(&xp[i * self.stride * rs..], rs, taps, self.k, offsets, yr);
        }
    }

    /// The gradient of one plane: ∂x scattered into the scratch plane `gx` (zeroed here)
    /// when wanted, and the channel's k² tap sums added into `dw` when wanted.
    fn backward_plane(&self, xp: Option<&[f32]>, taps: &[f32], offsets: &[usize], dy: &[f32], gx: Option<&mut [f32]>, dw: Option<&mut [f32]>) {
        let (s, rs, k) = (self.stride, self.padded().1, self.k);
        if let Some(gx) = gx {
            gx.fill(0.0);
            for (i, gr) in dy.chunks_exact(self.ow).enumerate() {
                for u in 0..k {
                    scatter_row(&mut gx[(i * s + u) * rs..][..rs], gr, &taps[u * k..][..k], offsets);
                }
            }
        }
        if let (Some(dw), Some(xp)) = (dw, xp) {
            for (i, gr) in dy.chunks_exact(self.ow).enumerate() {
                for u in 0..k {
                    tap_sums(&xp[(i * s + u) * rs..][..rs], gr, offsets, &mut dw[u * k..][..k]);
                }
            }
        }
    }
}

/// One output row y[j] = Σ_u Σ_v taps[u·k + v] · rows[u][offsets[v] + j], the k rows `rs`
/// apart from the start of `rows`, for the kernel sides EfficientNet has (3, 5) through a
/// kernel compiled for that side, others through the general one.
fn forward_row(rows: &[f32], rs: usize, taps: &[f32], k: usize, offsets: &[usize], y: &mut [f32]) {
    match k {
        3 => forward_row_k::<3, 9>(rows, rs, taps.try_into().expect("k² taps"), offsets.try_into().expect("k offsets"), y),
        5 => forward_row_k::<5, 25>(rows, rs, taps.try_into().expect("k² taps"), offsets.try_into().expect("k offsets"), y),
        _ => forward_row_any(rows, rs, taps, k, offsets, y),
    }
}

vectorised! {
    /// [`forward_row`] for a K×K kernel (KK = K² taps): blocks of [`LANES`] outputs summed in
    /// registers over every tap, then stored (the taps in the same order for every output,
    /// the tail included, so an output's bits do not depend on where it falls).
    fn forward_row_k<const K: usize, const KK: usize>(rows: &[f32], rs: usize, taps: &[f32; KK], offsets: &[usize; K], y: &mut [f32]) {
        let n = y.len();
        let rows: [&[f32]; K] = std::array::from_fn(|u| &rows[u * rs..u * rs + rs]);
        let mut j0 = 0;
        while j0 + LANES <= n {
            let mut acc = [0f32; LANES];
            for (u, row) in rows.iter().enumerate() {
                for (v, &off) in offsets.iter().enumerate() {
                    let t = taps[u * K + v];
                    let src: &[f32; LANES] = row[off + j0..off + j0 + LANES].try_into().expect("a block");
                    for l in 0..LANES {
                        acc[l] += t * src[l];
                    }
                }
            }
            y[j0..j0 + LANES].copy_from_slice(&acc);
            j0 += LANES;
        }
        for (j, out) in y.iter_mut().enumerate().skip(j0) {
            let mut a = 0f32;
            for (u, row) in rows.iter().enumerate() {
                for (v, &off) in offsets.iter().enumerate() {
                    a += taps[u * K + v] * row[off + j];
                }
            }
            *out = a;
        }
    }
}

/// [`forward_row`] for any kernel side, in the same order of taps.
fn forward_row_any(rows: &[f32], rs: usize, taps: &[f32], k: usize, offsets: &[usize], y: &mut [f32]) {
    for (j, out) in y.iter_mut().enumerate() {
        let mut a = 0f32;
        for u in 0..k {
            for (v, &off) in offsets.iter().enumerate() {
                a += taps[u * k + v] * rows[u * rs + off + j];
            }
        }
        *out = a;
    }
}

vectorised! {
    /// One output row's gradient `dy` added through one tap row (k taps) into the scratch
    /// row `dst` it was read from: dst[offsets[v] + j] += taps[v] · dy[j].
    fn scatter_row(dst: &mut [f32], dy: &[f32], taps: &[f32], offsets: &[usize]) {
        for (&t, &off) in taps.iter().zip(offsets) {
            dst[off..off + dy.len()].iter_mut().zip(dy).for_each(|(o, g)| *o += t * g);
        }
    }
}

vectorised! {
    /// The k tap sums of one output row's gradient against the scratch row it read:
    /// sums[v] += Σ_j dy[j] · src[offsets[v] + j], each as [`LANES`] interleaved partial sums
    /// added in a fixed order.
    fn tap_sums(src: &[f32], dy: &[f32], offsets: &[usize], sums: &mut [f32]) {
        for (sum, &off) in sums.iter_mut().zip(offsets) {
            let x = &src[off..off + dy.len()];
            let mut acc = [0f32; LANES];
            let (dc, xc) = (dy.chunks_exact(LANES), x.chunks_exact(LANES));
            let tail: f32 = dc.remainder().iter().zip(xc.remainder()).map(|(g, v)| g * v).sum();
            for (d, v) in dc.zip(xc) {
                for l in 0..LANES {
                    acc[l] += d[l] * v[l];
                }
            }
            *sum += acc.iter().sum::<f32>() + tail;
        }
    }
}

impl CustomOp2 for Planar {
    fn name(&self) -> &'static str {
        "planar_depthwise"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, w) = (values(xs, xl)?, values(ws, wl)?);
        let (hw, opx, kk) = (self.h * self.w, self.oh * self.ow, self.k * self.k);
        let planes = x.len() / hw;
        let offsets = self.offsets();
        let mut y = vec![0f32; planes * opx];
        y.par_chunks_mut(opx).zip(x.par_chunks(hw)).enumerate().for_each(|(p, (yp, xp))| {
            PLANE.with_borrow_mut(|[buf, _]| {
                self.pad_into(xp, buf);
                self.forward_plane(buf, &w[(p % self.c) * kk..][..kk], &offsets, yp);
            })
        });
        Ok((CpuStorage::F32(y), Shape::from((planes / self.c, self.c, self.oh, self.ow))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (need_dx, need_dw) = (x.track_op(), w.track_op());
        let grad = grad.contiguous()?;
        let (hw, opx, kk) = (self.h * self.w, self.oh * self.ow, self.k * self.k);
        let (ph, rs) = self.padded();
        let offsets = self.offsets();
        let (dx, dw) = with_values(x, |xv| {
            with_values(w, |wv| {
                with_values(&grad, |dy| {
                    let planes = xv.len() / hw;
                    let mut dx = vec![0f32; if need_dx { planes * hw } else { 0 }];
                    let mut per_plane = vec![0f32; if need_dw { planes * kk } else { 0 }];
                    let mut dx_slots: Vec<Option<&mut [f32]>> = if need_dx { dx.chunks_mut(hw).map(Some).collect() } else { (0..planes).map(|_| None).collect() };
                    let mut dw_slots: Vec<Option<&mut [f32]>> = if need_dw { per_plane.chunks_mut(kk).map(Some).collect() } else { (0..planes).map(|_| None).collect() };
                    dx_slots.par_iter_mut().zip(dw_slots.par_iter_mut()).enumerate().for_each(|(p, (dxs, dws))| {
                        let taps = &wv[(p % self.c) * kk..][..kk];
                        let gp = &dy[p * opx..][..opx];
                        PLANE.with_borrow_mut(|[buf, gbuf]| {
                            if dws.is_some() {
                                self.pad_into(&xv[p * hw..][..hw], buf);
                            }
                            gbuf.resize(ph * rs, 0.0);
                            let gx = dxs.is_some().then_some(&mut gbuf[..]);
                            self.backward_plane(dws.is_some().then_some(&buf[..]), taps, &offsets, gp, gx, dws.as_deref_mut());
                            if let Some(dst) = dxs.as_deref_mut() {
                                self.crop_from(gbuf, dst);
                            }
                        })
                    });
                    // Each channel's taps summed over the batch in batch order.
                    let dw = need_dw.then(|| {
                        let mut sum = vec![0f32; self.c * kk];
                        for (p, part) in per_plane.chunks_exact(kk).enumerate() {
                            sum[(p % self.c) * kk..][..kk].iter_mut().zip(part).for_each(|(a, b)| *a += b);
                        }
                        sum
                    });
                    Ok((need_dx.then_some(dx), dw))
                })
            })
        })?;
        let dx = dx.map(|v| Tensor::from_vec(v, x.shape(), x.device())).transpose()?;
        let dw = dw.map(|v| Tensor::from_vec(v, w.shape(), w.device())).transpose()?;
        Ok((dx, dw))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;
    use candle_core::Device;

    #[test]
    fn same_padding_is_tensorflows() {
        // EfficientNet at 224²: the stem 3×3/2 and 5×5/2 on 56 put the odd pixel after.
        assert_eq!(same_padding(224, 3, 2), (0, 1));
        assert_eq!(same_padding(56, 5, 2), (1, 2));
        assert_eq!(same_padding(21, 3, 2), (1, 1));
        assert_eq!(same_padding(14, 5, 1), (2, 2));
        assert_eq!(same_padding(7, 3, 1), (1, 1));
        let p = Padding::same(21, 28, 3, 2);
        assert_eq!(p.output(21, 28, 3, 2), (11, 14));
    }

    #[test]
    fn equals_the_composed_convolution_with_its_gradients() {
        // EfficientNet's kernels and strides, on odd and even sides, asymmetric padding; rows
        // wide enough for whole register blocks of outputs and a tail.
        for (n, &(dims, k, s)) in [([2usize, 3, 8, 7], 3usize, 2usize), ([1, 4, 9, 10], 5, 2), ([2, 2, 6, 5], 3, 1), ([1, 3, 7, 7], 5, 1), ([2, 2, 5, 4], 3, 2), ([1, 2, 4, 37], 3, 1), ([1, 2, 5, 69], 5, 2)].iter().enumerate() {
            let x = normal(&dims, 1.0, 0.0, 80 + n as u64);
            let w = normal(&[dims[1], 1, k, k], 0.5, 0.0, 90 + n as u64);
            let pad = Padding::same(dims[2], dims[3], k, s);
            let y = composed(&x, &w, s, pad).unwrap();
            assert_eq!(y.dims()[2..], [dims[2].div_ceil(s), dims[3].div_ceil(s)]);
            let out = normal(y.dims(), 1.0, 0.0, 100 + n as u64);
            check::against_composed(&|t| depthwise(&t[0], &t[1], s, pad).unwrap(), &|t| composed(&t[0], &t[1], s, pad).unwrap(), &[x, w], &out, 16, &format!("{dims:?} k {k} s {s}"));
        }
    }

    #[test]
    fn convolves_by_hand() {
        // One 3×3 plane, a 3×3 kernel of ones at stride 2 with the "same" padding (0, 1):
        // outputs at (0,0) and (0,2), (2,0), (2,2) windows, the last row and column zeros.
        let dev = Device::Cpu;
        let x = Tensor::new(&[[[[1f32, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]]], &dev).unwrap();
        let w = Tensor::ones((1, 1, 3, 3), candle_core::DType::F32, &dev).unwrap();
        let pad = Padding::same(3, 3, 3, 2);
        assert_eq!(pad, Padding { top: 1, bottom: 1, left: 1, right: 1 });
        let y: Vec<f32> = depthwise(&x, &w, 2, pad).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(y, [12.0, 16.0, 24.0, 28.0]);
        // A 4×4 plane: "same" puts its one pixel of padding after the image, (0, 1).
        let x4 = Tensor::arange(1f32, 17.0, &dev).unwrap().reshape((1, 1, 4, 4)).unwrap();
        let pad = Padding::same(4, 4, 3, 2);
        assert_eq!(pad, Padding { top: 0, bottom: 1, left: 0, right: 1 });
        let y: Vec<f32> = depthwise(&x4, &w, 2, pad).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(y, [54.0, 45.0, 72.0, 54.0]);
        assert!(depthwise(&x, &Tensor::ones((2, 1, 3, 3), candle_core::DType::F32, &dev).unwrap(), 1, pad).is_err(), "a weight for other channels is refused");
    }
}
