//! Dense 2-D convolution (NCHW, groups 1, any kernel, stride and zero padding) as one op with
//! a hand-written, threaded backward: ResNet's convolutions and ConvNeXt's patchify stem and
//! downsampling layers.
//!
//! **What.** y[b, o, i, j] = Σ_{c,u,v} w[o, c, u, v] · x[b, c, i·s + u − p, j·s + v − p],
//! out-of-image taps zero (PyTorch's `conv2d` without bias). Images are unfolded into a column
//! matrix (im2col: one row per (c, u, v), one column per output pixel, K = C·kh·kw rows) and
//! y = W (O × K) · col through `gemm`, single-threaded, the threads being the images. An image
//! with few output pixels (ResNet-18's 14×14 and 7×7 stages) makes a product too narrow for
//! gemm's kernels (W · col ran at 156 GFLOP/s on 49 columns, Wᵀ · ∂y at 71, on this machine's
//! 2 cores), so a few consecutive images are unfolded side by side into one matrix of about
//! `COLUMNS` (384) columns and multiplied at once (188 and 161 GFLOP/s), their outputs scattered
//! back into NCHW. The unfolded input never exists for the whole batch.
//!
//! **Backward.** ∂W = Σ ∂y · colᵀ (the columns recomputed from x, not kept), summed over a
//! fixed partition of the batch (at most 8 parts, each accumulating its image groups in order,
//! then the parts in order: the same bits on any thread count); ∂x = col2im(Wᵀ · ∂y) (the
//! transposed unfolding, adding every column back onto the pixels it was read from), for the
//! same image groups as the forward pass. Gradients are computed only for inputs the graph
//! tracks (an image batch needs no ∂x, a frozen weight no ∂W). candle's own `conv2d` unfolds
//! the whole batch at once and differentiates through `conv_transpose2d`, a direct loop of dot
//! products that took a quarter of ResNet-18's training step.

use super::packed::{matmul, matmul_into, View};
use super::{fusable, sum_in_order, values, with_values, write_copy, written};
use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::cell::RefCell;

thread_local! {
    /// Each thread's column, gradient and product buffers, kept from one call to the next:
    /// unfolding into a fresh buffer zero-filled it and faulted its pages in first (with the
    /// per-row fills, 9 % of a ResNet-18 training step in `memset`). They grow to the largest
    /// image group a thread has unfolded (ResNet-18 at 224²: ~7 MiB each) and stay.
    static SCRATCH: RefCell<[Vec<f32>; 3]> = RefCell::new(Default::default());
}

/// The first `len` values of `buf`, grown (never shrunk) to hold them. Callers overwrite
/// every value they read.
fn room(buf: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
    &mut buf[..len]
}

/// At most this many partial weight gradients (each part of the batch sums its own).
const PARTS: usize = 8;

/// Columns a product should have at least: images with fewer output pixels are unfolded
/// side by side, ⌈COLUMNS / pixels⌉ at a time. A function of the shape alone (never of the
/// thread count), so the rounding is the same on every machine.
const COLUMNS: usize = 384;

/// Output rows at least this wide are unfolded with `copy_from_slice` and `fill`; narrower
/// ones element by element (a call to `memcpy` and two to `memset` per 7-pixel row cost more
/// than the copy).
const WIDE: usize = 16;

/// Convolution of x (B, C, H, W) with weight (O, C, kh, kw), stride `stride`, zero padding
/// `padding` on every side: (B, O, (H + 2p − kh)/s + 1, (W + 2p − kw)/s + 1). f32 on the CPU
/// runs the fused op; other devices and dtypes candle's `conv2d`.
pub fn conv2d(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    let (b, c, h, wd) = x.dims4()?;
    let (o, wc, kh, kw) = w.dims4()?;
    if wc != c || stride == 0 || kh == 0 || kw == 0 || h + 2 * padding < kh || wd + 2 * padding < kw {
        bail!("conv2d: x {:?} (B, C, H, W) needs a weight (O, C, kh, kw) with C = {c} and a kernel that fits the padded image, and a stride ≥ 1; got weight {:?}, stride {stride}, padding {padding}", x.dims(), w.dims());
    }
    if !fusable(&[x, w]) {
        return composed(x, w, stride, padding);
    }
    let op = Conv { b, c, h, w: wd, o, kh, kw, stride, pad: padding, oh: (h + 2 * padding - kh) / stride + 1, ow: (wd + 2 * padding - kw) / stride + 1 };
    x.contiguous()?.apply_op2(&w.contiguous()?, op)
}

/// The same function from candle's ops (the fallback and the tests' reference).
pub fn composed(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    x.conv2d(w, padding, stride, 1, 1)
}

/// The fused op over one input and kernel shape.
struct Conv {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
    oh: usize,
    ow: usize,
}

impl Conv {
    /// Rows of the column matrix, C·kh·kw.
    fn k(&self) -> usize {
        self.c * self.kh * self.kw
    }

    /// Output pixels per image (the column matrix's columns).
    fn pixels(&self) -> usize {
        self.oh * self.ow
    }

    /// Whether the column matrix is the image itself (1×1, stride 1, no padding).
    fn identity(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.pad == 0
    }

    /// Images unfolded into one column matrix (1 for a 1×1 stride-1 kernel, whose column matrix
    /// is the image itself).
    fn group(&self) -> usize {
        if self.identity() {
            1
        } else {
            COLUMNS.div_ceil(self.pixels()).clamp(1, self.b.max(1))
        }
    }

    /// For kernel row `u`: the input row read by output row `i`, if inside the image.
    fn source_row(&self, i: usize, u: usize) -> Option<usize> {
        (i * self.stride + u).checked_sub(self.pad).filter(|&r| r < self.h)
    }

    /// For kernel column `v`: the output columns whose input column j·s + v − p is inside
    /// the image.
    fn columns(&self, v: usize) -> std::ops::Range<usize> {
        let s = self.stride;
        let lo = self.pad.saturating_sub(v).div_ceil(s).min(self.ow);
        let hi = if self.w + self.pad > v { ((self.w - 1 + self.pad - v) / s + 1).min(self.ow) } else { 0 };
        lo..hi.max(lo)
    }

    /// The input column read by output column `j` at kernel column `v` (j in [`Conv::columns`]).
    fn source_column(&self, j: usize, v: usize) -> usize {
        j * self.stride + v - self.pad
    }

    /// Unfolds one image (C, H, W) into the columns of `col` whose rows start `rs` floats
    /// apart (K rows of `pixels` values each; `rs` > pixels when images lie side by side).
    fn im2col(&self, x: &[f32], col: &mut [f32], rs: usize) {
        let (p, ow) = (self.pixels(), self.ow);
        for c in 0..self.c {
            let plane = &x[c * self.h * self.w..][..self.h * self.w];
            for u in 0..self.kh {
                for v in 0..self.kw {
                    let row = &mut col[((c * self.kh + u) * self.kw + v) * rs..][..p];
                    let cols = self.columns(v);
                    let wide = self.stride == 1 && cols.len() >= WIDE;
                    for (i, out) in row.chunks_mut(ow).enumerate() {
                        let Some(r) = self.source_row(i, u) else {
                            out.fill(0.0);
                            continue;
                        };
                        let src = &plane[r * self.w..][..self.w];
                        if wide {
                            let at = self.source_column(cols.start, v);
                            out[..cols.start].fill(0.0);
                            out[cols.end..].fill(0.0);
                            out[cols.clone()].copy_from_slice(&src[at..at + cols.len()]);
                        } else {
                            for (j, o) in out.iter_mut().enumerate() {
                                *o = if cols.contains(&j) { src[self.source_column(j, v)] } else { 0.0 };
                            }
                        }
                    }
                }
            }
        }
    }

    /// Adds the columns of `col` (rows `rs` floats apart, as [`Conv::im2col`] writes them) back
    /// onto the pixels of one image (C, H, W) they were unfolded from: the transposed unfolding.
    fn col2im(&self, col: &[f32], x: &mut [f32], rs: usize) {
        let (p, ow) = (self.pixels(), self.ow);
        for c in 0..self.c {
            let plane = &mut x[c * self.h * self.w..][..self.h * self.w];
            for u in 0..self.kh {
                for v in 0..self.kw {
                    let row = &col[((c * self.kh + u) * self.kw + v) * rs..][..p];
                    let cols = self.columns(v);
                    for (i, src) in row.chunks(ow).enumerate() {
                        let Some(r) = self.source_row(i, u) else { continue };
                        let dst = &mut plane[r * self.w..][..self.w];
                        if self.stride == 1 {
                            let at = self.source_column(cols.start, v);
                            dst[at..at + cols.len()].iter_mut().zip(&src[cols.clone()]).for_each(|(d, s)| *d += s);
                        } else {
                            for j in cols.clone() {
                                dst[self.source_column(j, v)] += src[j];
                            }
                        }
                    }
                }
            }
        }
    }

    /// The column matrix (K × n·pixels) of the `n` consecutive images in `xs`: the image itself
    /// for a 1×1 stride-1 kernel (n = 1), else the images unfolded side by side into `buf`.
    fn columns_of<'a>(&self, xs: &'a [f32], n: usize, buf: &'a mut Vec<f32>) -> &'a [f32] {
        if self.identity() {
            return xs;
        }
        let (p, chw) = (self.pixels(), self.c * self.h * self.w);
        let col = room(buf, self.k() * n * p);
        for i in 0..n {
            self.im2col(&xs[i * chw..][..chw], &mut col[i * p..], n * p);
        }
        col
    }

    /// ∂y of the `n` consecutive images in `dy` as one (O × n·pixels) matrix, the layout of their
    /// column matrix: `dy` itself for one image, else gathered into `buf`.
    fn gradient_of<'a>(&self, dy: &'a [f32], n: usize, buf: &'a mut Vec<f32>) -> &'a [f32] {
        if n == 1 {
            return dy;
        }
        let (p, np) = (self.pixels(), n * self.pixels());
        let dyg = room(buf, self.o * np);
        for (i, image) in dy.chunks(self.o * p).enumerate() {
            for (o, row) in image.chunks(p).enumerate() {
                dyg[o * np + i * p..][..p].copy_from_slice(row);
            }
        }
        dyg
    }
}

impl CustomOp2 for Conv {
    fn name(&self) -> &'static str {
        "conv2d"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, w) = (values(s1, l1)?, values(s2, l2)?);
        let (k, p, chw) = (self.k(), self.pixels(), self.c * self.h * self.w);
        let (g, op) = (self.group(), self.o * p);
        // SAFETY: every image's O × P outputs are written, by the product (one image) or row
        // by row from the product over the images side by side.
        let y = unsafe {
            written(self.b * op, |y| {
                y.par_chunks_mut(g * op).enumerate().for_each(|(at, yg)| {
                    SCRATCH.with_borrow_mut(|[cols, wide, _]| {
                        let n = yg.len() / op;
                        let col = self.columns_of(&x[at * g * chw..][..n * chw], n, cols);
                        if n == 1 {
                            matmul_into(yg, 1.0, View::new(w, self.o, k), View::new(col, k, p));
                            return;
                        }
                        // One product over the images side by side, then each image's rows back.
                        let np = n * p;
                        let wide = room(wide, self.o * np);
                        matmul(wide, 0.0, 1.0, View::new(w, self.o, k), View::new(col, k, np));
                        for (i, image) in yg.chunks_mut(op).enumerate() {
                            for (o, row) in image.chunks_mut(p).enumerate() {
                                write_copy(row, &wide[o * np + i * p..][..p]);
                            }
                        }
                    })
                })
            })
        };
        Ok((CpuStorage::F32(y), Shape::from((self.b, self.o, self.oh, self.ow))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (need_dx, need_dw) = (x.track_op(), w.track_op());
        let grad = grad.contiguous()?;
        let (k, p, chw, opx) = (self.k(), self.pixels(), self.c * self.h * self.w, self.o * self.pixels());
        // Parts of the batch (each sums its own ∂W): whole image groups, at most PARTS of them.
        let g = self.group();
        let per = self.b.div_ceil(PARTS).max(1).next_multiple_of(g);
        let parts = self.b.div_ceil(per);
        let mut dx = vec![0f32; if need_dx { self.b * chw } else { 0 }];
        let dw = with_values(x, |x| {
            with_values(w, |w| {
                with_values(&grad, |dy| {
                    let mut slots: Vec<Option<&mut [f32]>> = if need_dx { dx.chunks_mut(per * chw).map(Some).collect() } else { (0..parts).map(|_| None).collect() };
                    let partials: Vec<Vec<f32>> = slots
                        .par_iter_mut()
                        .enumerate()
                        .map(|(part, slot)| SCRATCH.with_borrow_mut(|[cols, dys, dcol]| {
                            let mut dw = vec![0f32; if need_dw { self.o * k } else { 0 }];
                            let (first, end) = (part * per, ((part + 1) * per).min(self.b));
                            for b in (first..end).step_by(g) {
                                let n = g.min(end - b);
                                let np = n * p;
                                let dyg = self.gradient_of(&dy[b * opx..][..n * opx], n, dys);
                                if need_dw {
                                    let col = self.columns_of(&x[b * chw..][..n * chw], n, cols);
                                    let keep = if b == first { 0.0 } else { 1.0 };
                                    matmul(&mut dw, keep, 1.0, View::new(dyg, self.o, np), View::new(col, k, np).t());
                                }
                                if let Some(dxp) = slot.as_deref_mut() {
                                    let dxg = &mut dxp[(b - first) * chw..][..n * chw];
                                    if self.identity() {
                                        matmul(dxg, 0.0, 1.0, View::new(w, self.o, k).t(), View::new(dyg, self.o, p));
                                    } else {
                                        let dcol = room(dcol, k * np);
                                        matmul(dcol, 0.0, 1.0, View::new(w, self.o, k).t(), View::new(dyg, self.o, np));
                                        for (i, dxb) in dxg.chunks_mut(chw).enumerate() {
                                            self.col2im(&dcol[i * p..], dxb, np);
                                        }
                                    }
                                }
                            }
                            dw
                        }))
                        .collect();
                    Ok(if need_dw { Some(sum_in_order(partials, self.o * k)) } else { None })
                })
            })
        })?;
        let dev = x.device();
        let dx = if need_dx { Some(Tensor::from_vec(dx, x.shape(), dev)?) } else { None };
        let dw = dw.map(|dw| Tensor::from_vec(dw, w.shape(), dev)).transpose()?;
        Ok((dx, dw))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;
    use candle_core::{Device, Var};

    #[test]
    fn equals_candles_convolution_with_its_gradients() {
        // (x dims, O, kernel, stride, padding): ResNet's 7×7/2 stem, 3×3 and strided 3×3, the
        // 1×1/2 shortcut, ConvNeXt's 4×4/4 and 2×2/2 patchify layers, a 1×1/1 (the image is
        // its own column matrix), non-square kernels and images, an image smaller than the
        // kernel (padding makes it fit), more images than gradient parts, images unfolded side by
        // side in groups (5 + 2 images of 81 pixels; 2 per group, 6 per part, 40 images). (candle's own
        // backward fails where the rows and the columns leave different remainders of the
        // stride, e.g. 7×8 at 3×3/2: its transposed convolution takes one output padding
        // from the rows; the fused op has no such case.)
        type Case = ([usize; 4], usize, (usize, usize), usize, usize);
        let cases: [Case; 11] = [
            ([2, 3, 11, 9], 4, (7, 7), 2, 3),
            ([3, 4, 6, 5], 5, (3, 3), 1, 1),
            ([2, 3, 8, 6], 2, (3, 3), 2, 1),
            ([2, 4, 7, 5], 3, (1, 1), 2, 0),
            ([1, 3, 8, 12], 6, (4, 4), 4, 0),
            ([10, 2, 4, 4], 3, (2, 2), 2, 0),
            ([2, 5, 3, 4], 3, (1, 1), 1, 0),
            ([1, 2, 5, 6], 2, (3, 2), 1, 2),
            ([2, 1, 2, 3], 2, (5, 5), 1, 2),
            ([7, 2, 9, 9], 3, (3, 3), 1, 1),
            ([40, 1, 10, 20], 2, (3, 3), 1, 1),
        ];
        for (n, &(dims, o, (kh, kw), s, pad)) in cases.iter().enumerate() {
            let seed = 40 * n as u64;
            let x = normal(&dims, 1.0, 0.1, seed);
            let w = normal(&[o, dims[1], kh, kw], 0.5, 0.0, seed + 1);
            let y = composed(&x, &w, s, pad).unwrap();
            let out = normal(y.dims(), 1.0, 0.0, seed + 2);
            check::against_composed(&|t| conv2d(&t[0], &t[1], s, pad).unwrap(), &|t| composed(&t[0], &t[1], s, pad).unwrap(), &[x, w], &out, 12, &format!("{dims:?} O {o} k {kh}×{kw} s {s} p {pad}"));
        }
    }

    #[test]
    fn rows_and_columns_with_different_remainders() {
        // 7×8 at 3×3/2, padding 1 (candle's backward fails here): the gradients against
        // finite differences of candle's forward.
        let x = normal(&[2, 3, 7, 8], 1.0, 0.1, 1);
        let w = normal(&[2, 3, 3, 3], 0.5, 0.0, 2);
        let y = conv2d(&x, &w, 2, 1).unwrap();
        assert!(check::rel(&y, &composed(&x, &w, 2, 1).unwrap(), 1e-3) < 1e-5);
        let out = normal(y.dims(), 1.0, 0.0, 3);
        let fused = |t: &[Tensor]| conv2d(&t[0], &t[1], 2, 1).unwrap();
        let grads = check::gradients(&fused, &[x.clone(), w.clone()], &out);
        check::against_differences(&grads, &|t| composed(&t[0], &t[1], 2, 1).unwrap(), &[x, w], &out, 40, "7×8 3×3/2");
    }

    #[test]
    fn a_hand_computed_convolution() {
        // One 3×3 image, a 2×2 kernel, stride 1, padding 0: each output the sum of its four
        // products.
        let dev = Device::Cpu;
        let x = Tensor::from_vec((1..=9).map(|v| v as f32).collect::<Vec<_>>(), (1, 1, 3, 3), &dev).unwrap();
        let w = Tensor::from_vec(vec![1f32, 0.0, 0.0, -1.0], (1, 1, 2, 2), &dev).unwrap();
        let y: Vec<f32> = conv2d(&x, &w, 1, 0).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(y, [1.0 - 5.0, 2.0 - 6.0, 4.0 - 8.0, 5.0 - 9.0]);
        // Padding 1, stride 2: the corners see one, three or four taps.
        let y: Vec<f32> = conv2d(&x, &w, 2, 1).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(y, [-1.0, -3.0, -7.0, 5.0 - 9.0]);
    }

    #[test]
    fn untracked_inputs_get_no_gradient() {
        // An image batch (a plain tensor) needs no ∂x; the weight's gradient is unchanged.
        let x = normal(&[2, 3, 6, 6], 1.0, 0.0, 1);
        let w = Var::from_tensor(&normal(&[4, 3, 3, 3], 0.5, 0.0, 2)).unwrap();
        let out = normal(&[2, 4, 3, 3], 1.0, 0.0, 3);
        let grads = (conv2d(&x, w.as_tensor(), 2, 1).unwrap() * &out).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(grads.get(&x).is_none());
        let theirs = (composed(&x, w.as_tensor(), 2, 1).unwrap() * &out).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(check::rel(grads.get(w.as_tensor()).unwrap(), theirs.get(w.as_tensor()).unwrap(), 1e-3) < 1e-5);
    }

    #[test]
    fn bad_shapes_are_refused() {
        let x = normal(&[1, 3, 4, 4], 1.0, 0.0, 1);
        assert!(conv2d(&x, &normal(&[2, 2, 3, 3], 1.0, 0.0, 2), 1, 1).is_err(), "channel mismatch");
        assert!(conv2d(&x, &normal(&[2, 3, 7, 7], 1.0, 0.0, 2), 1, 1).is_err(), "kernel larger than the padded image");
        assert!(conv2d(&x, &normal(&[2, 3, 3, 3], 1.0, 0.0, 2), 0, 1).is_err(), "stride 0");
    }
}
