//! Max pooling (NCHW, k×k window, stride, padding that never wins) as one op with a
//! hand-written, threaded backward: ResNet's 3×3/2 stem pooling.
//!
//! **What.** y[b, c, i, j] = max over the window's in-image pixels x[b, c, i·s + u − p,
//! j·s + v − p] (PyTorch's `max_pool2d`: padding is −∞, p ≤ k/2 so every window holds a
//! pixel). Planes (b, c) run in parallel.
//!
//! **Backward.** Each output's gradient goes to its window's first maximum in row-major
//! order (PyTorch's routing), found again from x instead of kept. The composed form (k²
//! shifted slices, k² − 1 `maximum`s and two index selections) kept every slice for its
//! backward and split ties evenly.

use super::{fusable, input_gradient, values};
use candle_core::{bail, CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Max pooling of x (B, C, H, W) over k×k windows with stride `stride` and padding
/// `padding` ≤ k/2 (never the maximum): (B, C, (H + 2p − k)/s + 1, (W + 2p − k)/s + 1). f32
/// on the CPU runs the fused op; other devices and dtypes the composed form.
pub fn max_pool2d(x: &Tensor, k: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if k == 0 || stride == 0 || padding > k / 2 || h + 2 * padding < k || w + 2 * padding < k {
        bail!("max_pool2d: x {:?} (B, C, H, W) needs a window k ≥ 1 that fits the padded image, a stride ≥ 1 and padding ≤ k/2; got k {k}, stride {stride}, padding {padding}", x.dims());
    }
    if !fusable(&[x]) {
        return composed(x, k, stride, padding);
    }
    x.contiguous()?.apply_op1(MaxPool { h, w, k, stride, pad: padding, oh: (h + 2 * padding - k) / stride + 1, ow: (w + 2 * padding - k) / stride + 1 })
}

/// The same function from candle's ops (the fallback and the tests' reference): the maximum
/// of k² shifted slices of the edge-replicated input (a replicated pixel never exceeds the
/// window's own, since p ≤ k/2), then every s-th row and column.
pub fn composed(x: &Tensor, k: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let (oh, ow) = ((h + 2 * padding - k) / stride + 1, (w + 2 * padding - k) / stride + 1);
    let padded = x.pad_with_same(2, padding, padding)?.pad_with_same(3, padding, padding)?;
    let (rows, cols) = ((oh - 1) * stride + 1, (ow - 1) * stride + 1);
    let mut m: Option<Tensor> = None;
    for u in 0..k {
        for v in 0..k {
            let s = padded.narrow(2, u, rows)?.narrow(3, v, cols)?;
            m = Some(match m {
                None => s,
                Some(a) => a.maximum(&s)?,
            });
        }
    }
    let every = |n: usize| Tensor::from_vec((0..n as u32).map(|i| i * stride as u32).collect::<Vec<_>>(), n, x.device());
    m.expect("k ≥ 1").index_select(&every(oh)?, 2)?.index_select(&every(ow)?, 3)
}

/// The fused op over one input shape.
struct MaxPool {
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: usize,
    oh: usize,
    ow: usize,
}

impl MaxPool {
    /// The in-image input indices (start..end) of output index `i`'s window along an axis of
    /// `n` pixels.
    fn window(&self, i: usize, n: usize) -> std::ops::Range<usize> {
        let start = i * self.stride;
        start.saturating_sub(self.pad)..(start + self.k - self.pad).min(n)
    }

    /// Calls `f(n, at)` for each output n of a plane in row-major order, `at` the index
    /// within the plane of its window's first maximum (row-major; a NaN first pixel wins, a
    /// later NaN never does). Outputs are walked by row, so a window's row bounds are found
    /// once per output row (its column bounds per output, two compares), with no division
    /// per output, and the running maximum is a select, not a branch.
    fn for_each_argmax(&self, plane: &[f32], mut f: impl FnMut(usize, usize)) {
        for i in 0..self.oh {
            let rows = self.window(i, self.h);
            for j in 0..self.ow {
                let cols = self.window(j, self.w);
                let mut at = rows.start * self.w + cols.start;
                let mut best = plane[at];
                for r in rows.clone() {
                    for c in cols.clone() {
                        let v = plane[r * self.w + c];
                        let gt = v > best;
                        best = if gt { v } else { best };
                        at = if gt { r * self.w + c } else { at };
                    }
                }
                f(i * self.ow + j, at);
            }
        }
    }
}

impl CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        "max_pool2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = values(s, l)?;
        let (hw, opx) = (self.h * self.w, self.oh * self.ow);
        let mut y = vec![0f32; x.len() / hw * opx];
        y.par_chunks_mut(opx).zip(x.par_chunks(hw)).for_each(|(yp, xp)| self.for_each_argmax(xp, |n, at| yp[n] = xp[at]));
        let d = l.shape().dims();
        Ok((CpuStorage::F32(y), Shape::from((d[0], d[1], self.oh, self.ow))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (hw, opx) = (self.h * self.w, self.oh * self.ow);
        input_gradient(x, grad, |x, dy| {
            let mut dx = vec![0f32; x.len()];
            dx.par_chunks_mut(hw).zip(x.par_chunks(hw)).zip(dy.par_chunks(opx)).for_each(|((dp, xp), gp)| self.for_each_argmax(xp, |n, at| dp[at] += gp[n]));
            dx
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;
    use candle_core::Device;

    #[test]
    fn equals_the_composed_pooling_with_its_gradients() {
        // ResNet's 3×3/2 p1 on even and odd sides, 2×2/2, a window as large as the image,
        // overlapping 3×3/1.
        for (n, &(dims, k, s, p)) in [([2usize, 3, 8, 7], 3usize, 2usize, 1usize), ([1, 2, 9, 9], 3, 2, 1), ([2, 2, 6, 4], 2, 2, 0), ([1, 3, 3, 3], 3, 1, 0), ([2, 1, 5, 6], 3, 1, 1)].iter().enumerate() {
            let x = normal(&dims, 1.0, 0.0, 60 + n as u64);
            let y = composed(&x, k, s, p).unwrap();
            let out = normal(y.dims(), 1.0, 0.0, 70 + n as u64);
            check::against_composed(&|t| max_pool2d(&t[0], k, s, p).unwrap(), &|t| composed(&t[0], k, s, p).unwrap(), std::slice::from_ref(&x), &out, 16, &format!("{dims:?} k {k} s {s} p {p}"));
        }
    }

    #[test]
    fn pools_and_routes_by_hand() {
        // A 3×3 plane at 3×3/2 p1: four windows of four, one pixel each; negative values show
        // that padding never wins. Ties go to the first maximum.
        let dev = Device::Cpu;
        let x = Tensor::new(&[[[[-1f32, -5.0, -2.0], [-3.0, -4.0, -6.0], [-7.0, -8.0, -9.0]]]], &dev).unwrap();
        let y: Vec<f32> = max_pool2d(&x, 3, 2, 1).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(y, [-1.0, -2.0, -3.0, -4.0]);
        let v = candle_core::Var::from_tensor(&Tensor::new(&[[[[2f32, 2.0], [1.0, 2.0]]]], &dev).unwrap()).unwrap();
        let g = max_pool2d(v.as_tensor(), 2, 2, 0).unwrap().sum_all().unwrap().backward().unwrap();
        assert_eq!(g.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap(), [1.0, 0.0, 0.0, 0.0]);
        assert!(max_pool2d(&x, 3, 2, 2).is_err(), "padding above k/2 is refused");
    }
}
