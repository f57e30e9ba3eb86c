//! What the fused ops over packed per-token tensors share: the packed (B, S, parts, NH,
//! width) layout (ViL's [q, k, v] per token, ViT's qkv projection as it comes out of the
//! linear layer), gathering one head's rows out of it and scattering them back, and
//! single-threaded small matrix products through the `gemm` crate (the threads are the heads).

use super::{write_copy, written};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// The leading sizes of a packed (B, S, parts, NH, width) tensor: batch, tokens, heads.
#[derive(Debug, Clone, Copy)]
pub(super) struct Packed {
    /// Batch.
    pub b: usize,
    /// Tokens.
    pub s: usize,
    /// Heads.
    pub nh: usize,
}

impl Packed {
    /// Heads over the batch, B·NH.
    pub(super) fn heads(&self) -> usize {
        self.b * self.nh
    }

    /// Where row t of `part` of head `head` starts in a packed (B, S, parts, NH, width) tensor.
    pub(super) fn offset(&self, parts: usize, width: usize, head: usize, t: usize, part: usize) -> usize {
        let (b, h) = (head / self.nh, head % self.nh);
        (((b * self.s + t) * parts + part) * self.nh + h) * width
    }

    /// One head's rows (S, width) of `part`, gathered from a packed tensor.
    pub(super) fn gather(&self, src: &[f32], parts: usize, width: usize, head: usize, part: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.s * width);
        for t in 0..self.s {
            let o = self.offset(parts, width, head, t, part);
            out.extend_from_slice(&src[o..o + width]);
        }
        out
    }

    /// The packed (B, S, parts, NH, width) tensor of every head's rows (`rows(head, part)`,
    /// (S, width) each), one batch element per thread, written straight into fresh memory.
    pub(super) fn scatter<'a>(&self, parts: usize, width: usize, rows: impl Fn(usize, usize) -> &'a [f32] + Sync) -> Vec<f32> {
        let slab = self.s * parts * self.nh * width;
        if slab == 0 {
            return Vec::new();
        }
        // SAFETY: every element is written: in each batch element's slab the loops cover all
        // NH·parts·S rows of `width`, which is the whole slab.
        unsafe {
            written(self.b * slab, |out| {
                out.par_chunks_mut(slab).enumerate().for_each(|(b, o)| {
                    for h in 0..self.nh {
                        let head = b * self.nh + h;
                        for part in 0..parts {
                            let src = rows(head, part);
                            for t in 0..self.s {
                                let at = self.offset(parts, width, h, t, part);
                                write_copy(&mut o[at..at + width], &src[t * width..(t + 1) * width]);
                            }
                        }
                    }
                })
            })
        }
    }
}

/// A strided f32 matrix: element (i, j) is `data[i·rs + j·cs]`.
#[derive(Clone, Copy)]
pub(super) struct View<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    /// The row-major `rows` × `cols` matrix at the start of `data`.
    pub(super) fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        View { data, rows, cols, rs: cols, cs: 1 }
    }

    /// The `rows` × `cols` matrix at the start of `data` whose rows lie `row_stride` floats
    /// apart (rows of a larger row-major tensor, e.g. one time step of a (B, T, width) one).
    pub(super) fn rows(data: &'a [f32], rows: usize, cols: usize, row_stride: usize) -> Self {
        View { data, rows, cols, rs: row_stride, cs: 1 }
    }

    /// The transpose (no copy).
    pub(super) fn t(self) -> Self {
        View { rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs, ..self }
    }

    fn fits(&self) -> bool {
        self.rows == 0 || self.cols == 0 || (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len()
    }
}

/// dst (row-major, lhs.rows × rhs.cols) = keep·dst + scale·lhs·rhs (dst is not read when
/// keep = 0), single-threaded through the `gemm` crate: the threads are the heads.
pub(super) fn matmul(dst: &mut [f32], keep: f32, scale: f32, lhs: View, rhs: View) {
    assert!(dst.len() >= lhs.rows * rhs.cols, "matmul shapes");
    // SAFETY: dst (a unique borrow, aliasing neither operand) holds the whole product.
    unsafe { product(dst.as_mut_ptr(), keep, scale, lhs, rhs, gemm::Parallelism::None) }
}

/// [`matmul`] on rayon's threads, for a product with nothing else to run beside it (one
/// step of a recurrence). `gemm` splits the output, never a dot product, so the result is
/// the same bit for bit on any thread count.
pub(super) fn matmul_threaded(dst: &mut [f32], keep: f32, scale: f32, lhs: View, rhs: View) {
    assert!(dst.len() >= lhs.rows * rhs.cols, "matmul shapes");
    // SAFETY: as in `matmul`.
    unsafe { product(dst.as_mut_ptr(), keep, scale, lhs, rhs, threads()) }
}

/// scale·lhs·rhs as a new row-major lhs.rows × rhs.cols matrix, single-threaded: the same
/// values as [`matmul`] with keep = 0 into zeros, written by `gemm` straight into fresh
/// memory instead of over a zero fill first (the fill is a memset of every output, 4–6 % of
/// a training step when every product paid it).
pub(super) fn matmul_new(scale: f32, lhs: View, rhs: View) -> Vec<f32> {
    // SAFETY: `matmul_into` writes every one of the product's elements.
    unsafe { written(lhs.rows * rhs.cols, |dst| matmul_into(dst, scale, lhs, rhs)) }
}

/// scale·lhs·rhs written into `dst` (row-major, lhs.rows × rhs.cols, not yet initialised),
/// single-threaded: [`matmul_new`] into a part of a larger fresh output.
pub(super) fn matmul_into(dst: &mut [MaybeUninit<f32>], scale: f32, lhs: View, rhs: View) {
    assert!(dst.len() >= lhs.rows * rhs.cols, "matmul shapes");
    // SAFETY: dst (a unique borrow, aliasing neither operand) holds the whole product, and
    // with keep = 0 gemm writes every element without reading any; MaybeUninit<f32> has
    // f32's layout.
    unsafe { product(dst.as_mut_ptr().cast(), 0.0, scale, lhs, rhs, gemm::Parallelism::None) }
}

/// `start` (rhs.cols values: a bias) in every row plus scale·lhs·rhs, as a new row-major
/// matrix, on rayon's threads: [`matmul_threaded`] into fresh memory (see [`matmul_new`]).
pub(super) fn matmul_threaded_new(start: Option<&[f32]>, scale: f32, lhs: View, rhs: View) -> Vec<f32> {
    let n = rhs.cols;
    // SAFETY: every element is written: without `start` gemm writes scale·lhs·rhs into each
    // (zeros when the inner dimension is empty); with it, each row is first written as
    // `start` (n values, asserted) and the product added into it.
    unsafe {
        written(lhs.rows * n, |dst| {
            if let Some(start) = start {
                assert!(start.len() == n, "matmul start row");
                dst.chunks_mut(n.max(1)).for_each(|row| write_copy(row, start));
            }
            product(dst.as_mut_ptr().cast(), if start.is_some() { 1.0 } else { 0.0 }, scale, lhs, rhs, threads());
        })
    }
}

fn threads() -> gemm::Parallelism {
    gemm::Parallelism::Rayon(rayon::current_num_threads())
}

/// dst (row-major, lhs.rows × rhs.cols) = keep·dst + scale·lhs·rhs, dst not read when keep = 0.
///
/// # Safety
/// `dst` must be valid for writes (and, when keep ≠ 0, reads) of lhs.rows × rhs.cols floats
/// and alias neither operand.
unsafe fn product(dst: *mut f32, keep: f32, scale: f32, lhs: View, rhs: View, parallelism: gemm::Parallelism) {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    assert!(rhs.rows == k && lhs.fits() && rhs.fits(), "matmul shapes");
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the assertion keeps every element gemm reads inside `lhs.data` and `rhs.data`;
    // the caller vouches for `dst`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            n as isize,
            keep != 0.0,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            keep,
            scale,
            false,
            false,
            false,
            parallelism,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fresh_products_are_written_in_full() {
        // [[1, 2], [3, 4]] · [[5, 6], [7, 8]] = [[19, 22], [43, 50]]; with the right factor
        // transposed, [[17, 23], [39, 53]], halved and [1, −1] added to each row.
        let (a, b) = ([1f32, 2.0, 3.0, 4.0], [5f32, 6.0, 7.0, 8.0]);
        assert_eq!(matmul_new(1.0, View::new(&a, 2, 2), View::new(&b, 2, 2)), [19.0, 22.0, 43.0, 50.0]);
        assert_eq!(matmul_threaded_new(Some(&[1.0, -1.0]), 0.5, View::new(&a, 2, 2), View::new(&b, 2, 2).t()), [9.5, 10.5, 20.5, 25.5]);
        assert_eq!(matmul_threaded_new(None, 1.0, View::new(&a, 2, 2), View::new(&b, 2, 2)), [19.0, 22.0, 43.0, 50.0]);
        // An empty inner dimension: zeros, or the start row in every row.
        assert_eq!(matmul_new(1.0, View::new(&[], 3, 0), View::new(&[], 0, 2)), [0.0; 6]);
        assert_eq!(matmul_threaded_new(Some(&[1.0, 2.0]), 1.0, View::new(&[], 2, 0), View::new(&[], 0, 2)), [1.0, 2.0, 1.0, 2.0]);
    }

    #[test]
    fn scatter_is_the_inverse_of_gather() {
        // (B 2, S 3, parts 2, NH 2, width 2): every element distinct.
        let p = Packed { b: 2, s: 3, nh: 2 };
        let src: Vec<f32> = (0..2 * 3 * 2 * 2 * 2).map(|i| i as f32).collect();
        let rows: Vec<Vec<Vec<f32>>> = (0..p.heads()).map(|h| (0..2).map(|part| p.gather(&src, 2, 2, h, part)).collect()).collect();
        assert_eq!(rows[1][0], [2.0, 3.0, 10.0, 11.0, 18.0, 19.0]);
        assert_eq!(p.scatter(2, 2, |h, part| &rows[h][part][..]), src);
    }
}
