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

    /// One head's rows (S, width) of `part` where they lie in a packed tensor: no copy, rows
    /// parts·NH·width floats apart.
    pub(super) fn view<'a>(&self, src: &'a [f32], parts: usize, width: usize, head: usize, part: usize) -> View<'a> {
        View::rows(&src[self.offset(parts, width, head, 0, part)..], self.s, width, parts * self.nh * width)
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
        self.map_heads(parts, width, |head| (0..parts).map(|part| rows(head, part)).collect::<Vec<_>>(), |r, part| r[part]).0
    }

    /// Runs `head` for every head, one batch element per thread (its NH heads in order), and
    /// writes the rows each result holds (`rows(result, part)`, (S, width) each) into the
    /// packed (B, S, parts, NH, width) tensor as soon as the head is done, while they are
    /// still in cache: the tensor and the results, in head order. (Scattered afterwards, the
    /// rows came back from memory: the mLSTM op's scatters were most of the `memmove` of a
    /// ViL-T training step.) With fewer batch elements than threads (one image), the heads
    /// run in parallel first and their rows are scattered after, as before.
    pub(super) fn map_heads<R: Send + Sync>(&self, parts: usize, width: usize, head: impl Fn(usize) -> R + Sync, rows: impl Fn(&R, usize) -> &[f32] + Sync) -> (Vec<f32>, Vec<R>) {
        let slab = self.s * parts * self.nh * width;
        if slab == 0 {
            return (Vec::new(), (0..self.heads()).map(head).collect());
        }
        // Head h's rows into its batch element's slab `o`.
        let write = |o: &mut [MaybeUninit<f32>], h: usize, r: &R| {
            for part in 0..parts {
                let src = rows(r, part);
                for t in 0..self.s {
                    let at = self.offset(parts, width, h, t, part);
                    write_copy(&mut o[at..at + width], &src[t * width..(t + 1) * width]);
                }
            }
        };
        if self.b < rayon::current_num_threads() {
            let results: Vec<R> = (0..self.heads()).into_par_iter().map(&head).collect();
            // SAFETY: every element is written: in each batch element's slab the loops cover
            // all NH·parts·S rows of `width`, which is the whole slab.
            let out = unsafe {
                written(self.b * slab, |out| {
                    out.par_chunks_mut(slab).enumerate().for_each(|(b, o)| (0..self.nh).for_each(|h| write(o, h, &results[b * self.nh + h])))
                })
            };
            return (out, results);
        }
        let mut results = Vec::with_capacity(self.heads());
        // SAFETY: as above, each batch element's slab is written whole by its NH heads.
        let out = unsafe {
            written(self.b * slab, |out| {
                let per_batch: Vec<Vec<R>> = out
                    .par_chunks_mut(slab)
                    .enumerate()
                    .map(|(b, o)| {
                        (0..self.nh)
                            .map(|h| {
                                let r = head(b * self.nh + h);
                                write(o, h, &r);
                                r
                            })
                            .collect()
                    })
                    .collect();
                results.extend(per_batch.into_iter().flatten());
            })
        };
        (out, results)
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

    /// (rows, columns).
    pub(super) fn shape(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    /// Row i as a slice (a view whose rows are contiguous: not a transpose).
    pub(super) fn row(&self, i: usize) -> &'a [f32] {
        debug_assert!(self.cs == 1 && i < self.rows, "row of a view");
        &self.data[i * self.rs..i * self.rs + self.cols]
    }

    /// Rows [r₀, r₁) (no copy).
    pub(super) fn sub(&self, (r0, r1): (usize, usize)) -> Self {
        View { data: &self.data[(r0 * self.rs).min(self.data.len())..], rows: r1 - r0, ..*self }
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
    unsafe { product(dst.as_mut_ptr(), keep, scale, lhs, rhs, false, None) }
}

/// [`matmul`] on rayon's threads, for a product with nothing else to run beside it (one
/// step of a recurrence). The output is cut into one block per thread (see [`product`]),
/// never a dot product, so the result is the same bit for bit on any thread count.
pub(super) fn matmul_threaded(dst: &mut [f32], keep: f32, scale: f32, lhs: View, rhs: View) {
    assert!(dst.len() >= lhs.rows * rhs.cols, "matmul shapes");
    // SAFETY: as in `matmul`.
    unsafe { product(dst.as_mut_ptr(), keep, scale, lhs, rhs, true, None) }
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
    unsafe { product(dst.as_mut_ptr().cast(), 0.0, scale, lhs, rhs, false, None) }
}

/// [`matmul_into`], returning the product it wrote as floats (initialised now) for the caller
/// to add more into: a gradient each row block of which one product writes first.
pub(super) fn matmul_init<'a>(dst: &'a mut [MaybeUninit<f32>], scale: f32, lhs: View, rhs: View) -> &'a mut [f32] {
    let n = lhs.rows * rhs.cols;
    matmul_into(dst, scale, lhs, rhs);
    // SAFETY: `matmul_into` wrote each of the first n elements (it asserts dst holds them),
    // and MaybeUninit<f32> has f32's layout.
    unsafe { &mut *(std::ptr::from_mut(&mut dst[..n]) as *mut [f32]) }
}

/// `start` (rhs.cols values: a bias) in every row plus scale·lhs·rhs, as a new row-major
/// matrix, on rayon's threads: [`matmul_threaded`] into fresh memory (see [`matmul_new`]).
pub(super) fn matmul_threaded_new(start: Option<&[f32]>, scale: f32, lhs: View, rhs: View) -> Vec<f32> {
    assert!(start.is_none_or(|s| s.len() == rhs.cols), "matmul start row");
    // SAFETY: every element is written: without `start` gemm writes scale·lhs·rhs into each
    // (zeros when the inner dimension is empty); with it, each block's rows are first written
    // as `start` (n values, asserted) and the product added into them.
    unsafe { written(lhs.rows * rhs.cols, |dst| product(dst.as_mut_ptr().cast(), 0.0, scale, lhs, rhs, true, start)) }
}

/// The least multiply-adds (m·n·k) for which [`product`] splits a threaded product: below
/// it one call on one thread is quicker than waking the others.
const SPLIT_WORK: usize = 1 << 18;

/// Block edges for splitting the output: multiples of 16 (whole register tiles of `gemm`'s
/// kernels) so that no block ends in a partial tile the undivided product would not have.
const SPLIT_ALIGN: usize = 16;

/// The shortest block along the split side, and the least length of the other side, for
/// which every block takes the same path through `gemm` as the whole product: its general
/// kernels, whose blocking of the inner dimension depends on k (and the L1 cache) alone
/// (gemm-common 0.19, `kernel_params`). Smaller blocks can fall into its small-matrix path
/// (m ≤ 64 and n ≤ 64, which blocks k by 512), matrix–vector or "horizontal" kernels,
/// which sum in another order (`gemm_basic_generic`). 80 is the least multiple of
/// [`SPLIT_ALIGN`] above 64; it lets a 192-wide output split in two (ViT's 192 × 192
/// weight gradients, 3152 deep, ran on one thread at 128).
const SPLIT_MIN_BLOCK: usize = 80;
/// See [`SPLIT_MIN_BLOCK`]: with the other side at least 4, no block is a matrix–vector
/// product or small enough (m·n ≤ 256) for the "horizontal" kernels.
const SPLIT_MIN_OTHER: usize = 4;

/// dst (row-major, lhs.rows × rhs.cols) = keep·dst + scale·lhs·rhs, dst not read when keep = 0.
///
/// Threaded, the output is cut along its longer side into one block per rayon thread and
/// each block is one single-threaded `gemm` call, instead of handing `gemm` the whole
/// product with `Parallelism::Rayon`. Each output element is still one dot product summed
/// in the same order (with blocks as [`SPLIT_MIN_BLOCK`] says, `gemm`'s blocking of the
/// inner dimension depends on k and the caches, not on the block's m or n; the tests check
/// the bits), and on 2 cores the split runs ViT's and ViL's short-k layer products and their
/// weight gradients 5–25 % faster than `gemm`'s own split (BENCHMARKS.md, 2026-12-22, commit 5908622).
///
/// With `start` (rhs.cols values), each block first sets its rows of dst to `start` (its
/// columns of it) and adds the product to them (keep is then 1): the bias of a linear layer,
/// written by the thread that computes the block just before its product reads it back,
/// instead of a single-threaded pass over the whole output first.
///
/// # Safety
/// `dst` must be valid for writes (and, when keep ≠ 0 and there is no `start`, reads) of
/// lhs.rows × rhs.cols floats and alias neither operand.
unsafe fn product(dst: *mut f32, keep: f32, scale: f32, lhs: View, rhs: View, threaded: bool, start: Option<&[f32]>) {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    assert!(rhs.rows == k && lhs.fits() && rhs.fits(), "matmul shapes");
    if m == 0 || n == 0 {
        return;
    }
    let (side, other) = (m.max(n), m.min(n));
    let parts = if threaded && m * n * k >= SPLIT_WORK && other >= SPLIT_MIN_OTHER { rayon::current_num_threads().min(side / SPLIT_MIN_BLOCK) } else { 1 };
    if parts <= 1 {
        // SAFETY: as promised by the caller, for the whole product.
        return unsafe { block(dst, n, keep, scale, lhs, rhs, start) };
    }
    let by_rows = m >= n;
    // Blocks of at least SPLIT_MIN_BLOCK (side ≥ parts · SPLIT_MIN_BLOCK); rounding the step up
    // to SPLIT_ALIGN can leave the last block shorter, so it is folded into the one before.
    let step = side.div_ceil(parts).next_multiple_of(SPLIT_ALIGN);
    let blocks = if side % step != 0 && side % step < SPLIT_MIN_BLOCK { side / step } else { side.div_ceil(step) };
    // The destination as an address, to share it with the threads: each writes (and reads)
    // only its own block.
    let at = dst as usize;
    (0..blocks).into_par_iter().for_each(|i| {
        let first = i * step;
        let len = if i + 1 == blocks { side - first } else { step };
        // SAFETY: blocks are disjoint rows (or columns) of dst, each inside the product that
        // the caller vouches for; the sub-views stay inside their operands (`fits`).
        unsafe {
            if by_rows {
                let lhs = View { data: &lhs.data[first * lhs.rs..], rows: len, ..lhs };
                block((at as *mut f32).add(first * n), n, keep, scale, lhs, rhs, start);
            } else {
                let rhs = View { data: &rhs.data[first * rhs.cs..], cols: len, ..rhs };
                block((at as *mut f32).add(first), n, keep, scale, lhs, rhs, start.map(|s| &s[first..first + len]));
            }
        }
    });
}

/// One single-threaded `gemm` call: dst (rows `dst_rs` floats apart) = keep·dst + scale·lhs·rhs,
/// or, with `start` (n values), each row set to `start` first and the product added.
///
/// # Safety
/// As [`product`], with dst's rows `dst_rs` apart.
unsafe fn block(dst: *mut f32, dst_rs: usize, keep: f32, scale: f32, lhs: View, rhs: View, start: Option<&[f32]>) {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    assert!(rhs.rows == k && lhs.fits() && rhs.fits(), "matmul shapes");
    let keep = match start {
        Some(s) => {
            assert!(s.len() == n, "matmul start row");
            // SAFETY: row i of the block (n floats from dst + i·dst_rs) lies in dst, which the
            // caller vouches for, and `s` (a separate borrow) does not alias it.
            (0..m).for_each(|i| unsafe { std::ptr::copy_nonoverlapping(s.as_ptr(), dst.add(i * dst_rs), n) });
            1.0
        }
        None => keep,
    };
    // SAFETY: the assertion keeps every element gemm reads inside `lhs.data` and `rhs.data`;
    // the caller vouches for `dst`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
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
            gemm::Parallelism::None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_heads_puts_every_row_where_the_layout_says_on_either_path() {
        // Two batch elements of 3 tokens, 2 heads, 2 parts of width 4; head h's part p, row t,
        // column j holds 1000h + 100p + 10t + j. One thread takes the per-batch path (2 ≥ 1
        // batch elements), four the parallel heads then the scatter (2 < 4).
        let p = Packed { b: 2, s: 3, nh: 2 };
        let (parts, width) = (2, 4);
        let head = |h: usize| (0..parts).map(|part| (0..p.s * width).map(|i| (1000 * h + 100 * part + 10 * (i / width) + i % width) as f32).collect::<Vec<_>>()).collect::<Vec<_>>();
        for threads in [1, 4] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let (out, results) = pool.install(|| p.map_heads(parts, width, head, |r: &Vec<Vec<f32>>, part| &r[part][..]));
            assert_eq!(results.len(), 4, "{threads} threads");
            assert_eq!(results[3], head(3), "results in head order, {threads} threads");
            for h in 0..p.heads() {
                for part in 0..parts {
                    for t in 0..p.s {
                        let at = p.offset(parts, width, h, t, part);
                        let want: Vec<f32> = (0..width).map(|j| (1000 * h + 100 * part + 10 * t + j) as f32).collect();
                        assert_eq!(out[at..at + width], want[..], "head {h}, part {part}, row {t}, {threads} threads");
                    }
                }
            }
        }
    }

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
    fn threaded_products_have_the_bits_of_one_call() {
        // Split by rows (m ≥ n) and by columns, with transposed operands, an inner dimension
        // long enough for gemm to block it, a short other side, keep = 0 and keep ≠ 0, on 3
        // threads, with a start row too (blocks that do not divide the side evenly, a short last block folded into
        // the one before; one product too short (97 < 2 blocks of 80) to split; 192-row
        // outputs in two blocks of 96, one beside a short side of 40, which blocks of 64
        // would send to gemm's small-matrix path) — against one single-threaded call.
        let values = |len: usize, mul: usize| -> Vec<f32> { (0..len).map(|i| ((i * mul) % 1009) as f32 / 1009.0 - 0.5).collect() };
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        for (m, k, n) in [(300, 70, 40), (40, 70, 300), (400, 1300, 65), (5, 90, 1000), (1000, 80, 4), (410, 30, 200), (97, 1300, 65), (192, 3152, 192), (192, 1300, 40)] {
            let (a, b, start) = (values(m * k, 7919), values(k * n, 104_729), values(m * n, 31));
            for (lhs, rhs) in [(View::new(&a, m, k), View::new(&b, k, n)), (View::new(&a, k, m).t(), View::new(&b, n, k).t())] {
                for keep in [0.0, 0.5] {
                    let (mut one, mut split) = (start.clone(), start.clone());
                    matmul(&mut one, keep, 0.75, lhs, rhs);
                    pool.install(|| matmul_threaded(&mut split, keep, 0.75, lhs, rhs));
                    assert!(one.iter().zip(&split).all(|(x, y)| x.to_bits() == y.to_bits()), "{m}×{k}×{n}, keep {keep}");
                }
                // A start row (a bias) written block by block: the bits of one call over a
                // destination filled with it.
                let row = &start[..n];
                let mut one: Vec<f32> = row.iter().copied().cycle().take(m * n).collect();
                matmul(&mut one, 1.0, 0.75, lhs, rhs);
                let split = pool.install(|| matmul_threaded_new(Some(row), 0.75, lhs, rhs));
                assert!(one.iter().zip(&split).all(|(x, y)| x.to_bits() == y.to_bits()), "{m}×{k}×{n}, start row");
            }
            // And the value itself, for one element: row 1 · column 2.
            let want: f64 = (0..k).map(|j| a[k + j] as f64 * b[j * n + 2] as f64).sum();
            let got = pool.install(|| matmul_threaded_new(None, 1.0, View::new(&a, m, k), View::new(&b, k, n)))[n + 2];
            assert!((got as f64 - want).abs() < 1e-4, "{got} vs {want}");
        }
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
