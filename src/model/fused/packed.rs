//! What the fused ops over packed per-token tensors share: the packed (B, S, parts, NH,
//! width) layout (ViL's [q, k, v] per token, ViT's qkv projection as it comes out of the
//! linear layer), gathering one head's rows out of it and scattering them back, and
//! single-threaded small matrix products through the `gemm` crate (the threads are the heads).

use rayon::prelude::*;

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

    /// Writes every head's rows (`rows(head, part)`, (S, width) each) into a packed tensor,
    /// one batch element per thread.
    pub(super) fn scatter<'a>(&self, out: &mut [f32], parts: usize, width: usize, rows: impl Fn(usize, usize) -> &'a [f32] + Sync) {
        let slab = self.s * parts * self.nh * width;
        if slab == 0 {
            return;
        }
        out.par_chunks_mut(slab).enumerate().for_each(|(b, o)| {
            for h in 0..self.nh {
                let head = b * self.nh + h;
                for part in 0..parts {
                    let src = rows(head, part);
                    for t in 0..self.s {
                        let at = self.offset(parts, width, h, t, part);
                        o[at..at + width].copy_from_slice(&src[t * width..(t + 1) * width]);
                    }
                }
            }
        });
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
    product(dst, keep, scale, lhs, rhs, gemm::Parallelism::None);
}

/// [`matmul`] on rayon's threads, for a product with nothing else to run beside it (one
/// step of a recurrence). `gemm` splits the output, never a dot product, so the result is
/// the same bit for bit on any thread count.
pub(super) fn matmul_threaded(dst: &mut [f32], keep: f32, scale: f32, lhs: View, rhs: View) {
    product(dst, keep, scale, lhs, rhs, gemm::Parallelism::Rayon(rayon::current_num_threads()));
}

fn product(dst: &mut [f32], keep: f32, scale: f32, lhs: View, rhs: View, parallelism: gemm::Parallelism) {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    assert!(rhs.rows == k && lhs.fits() && rhs.fits() && dst.len() >= m * n, "matmul shapes");
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the assertion keeps every element gemm reads inside `lhs.data` and `rhs.data`
    // and every element it writes inside `dst`, which (a unique borrow) aliases neither.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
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
