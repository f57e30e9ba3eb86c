//! Fused CPU ops with hand-written backward; one op per file with its forward, backward and
//! gradient test. Each op is a candle custom op over raw `f32` slices of the CPU storage
//! (threads through rayon, small matmuls through the `gemm` crate candle itself uses), so
//! the autograd graph keeps only the op's inputs and what its backward needs instead of every
//! intermediate of the composed form, and the reductions of the backward pass (a bias's or a
//! norm's gradient summed over every row) run threaded instead of through candle's
//! single-threaded strided reduction; on other devices the entry point falls back to the
//! op composed from candle's own kernels.
//!
//! An output every element of which the op writes is allocated without a zero fill
//! (`vec![0.0; n]` was a `memset` over every output, 4–6 % of a training step): products
//! through `packed::matmul_new`, `matmul_threaded_new` and `matmul_into`, other writes through
//! `MaybeUninit` into the storage `written` hands out, each call beside a note of why every
//! element is written.
//! Outputs the op adds into (scattered gradients, running sums) keep their zeros.

pub mod activation;
pub mod attention;
pub mod batch_norm;
pub mod channel;
pub mod conv;
pub mod depthwise;
pub mod flip;
pub mod gate;
pub mod grn;
pub mod layer_norm;
pub mod linear;
pub mod lstm;
mod math;
pub mod mlstm;
mod packed;
pub mod planar_depthwise;
pub mod pool;
pub mod qkv;

use candle_core::{bail, CpuStorage, Layout, Result, Storage, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// The values of a contiguous f32 CPU storage.
fn values<'a>(storage: &'a CpuStorage, layout: &Layout) -> Result<&'a [f32]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&storage.as_slice::<f32>()?[start..end]),
        None => bail!("fused op: the op needs contiguous inputs"),
    }
}

/// Runs `f` on the values of a contiguous f32 CPU tensor.
fn with_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(cpu) => f(values(cpu, layout)?),
        _ => bail!("fused op: the fused kernel runs on the CPU"),
    }
}

/// A new vector of `len` floats, every one of them written by `fill` into the vector's
/// uninitialised storage (through `MaybeUninit::write`, or by `gemm` with the destination
/// unread): an output without the zero fill `vec![0.0; len]` would cost first.
///
/// # Safety
/// `fill` must write every one of the `len` elements.
unsafe fn written(len: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
    // SAFETY: the caller's promise, passed on.
    unsafe { written_pair(len, 0, |out, _| fill(out)).0 }
}

/// [`written`] for two outputs filled together (`a` and `b` floats long).
///
/// # Safety
/// `fill` must write every element of both.
unsafe fn written_pair(a: usize, b: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>], &mut [MaybeUninit<f32>])) -> (Vec<f32>, Vec<f32>) {
    let (mut first, mut second) = (Vec::with_capacity(a), Vec::with_capacity(b));
    fill(&mut first.spare_capacity_mut()[..a], &mut second.spare_capacity_mut()[..b]);
    // SAFETY: the caller vouches that `fill` initialised all of both lengths.
    unsafe {
        first.set_len(a);
        second.set_len(b);
    }
    (first, second)
}

/// Copies `src` into the start of uninitialised `dst` (`dst` at least as long), initialising
/// those elements: `<[MaybeUninit<f32>]>::write_copy_of_slice`, which needs Rust 1.93 (the
/// crate keeps 1.89).
fn write_copy(dst: &mut [MaybeUninit<f32>], src: &[f32]) {
    dst[..src.len()].iter_mut().zip(src).for_each(|(d, v)| {
        d.write(*v);
    });
}

/// The input gradient of a one-input op: `f(x, ∂y)` gives ∂x (x's length) from the values of
/// x and of the (made contiguous) output gradient.
fn input_gradient(x: &Tensor, grad: &Tensor, f: impl FnOnce(&[f32], &[f32]) -> Vec<f32>) -> Result<Option<Tensor>> {
    let grad = grad.contiguous()?;
    let dx = with_values(x, |x| with_values(&grad, |dy| Ok(f(x, dy))))?;
    Ok(Some(Tensor::from_vec(dx, x.shape(), x.device())?))
}

/// Whether the fused CPU kernels apply: every tensor f32 on the CPU and none empty (other
/// devices and dtypes, and empty tensors, take the composed fallback).
fn fusable(ts: &[&Tensor]) -> bool {
    ts.iter().all(|t| t.device().is_cpu() && t.dtype() == candle_core::DType::F32 && t.elem_count() > 0)
}

/// Rows per parallel task for `rows` rows: at most 64 tasks, so uneven tasks still balance
/// on any thread count, and the partition (hence every partial sum's rounding) depends on
/// the shape alone, never on the machine's threads.
fn rows_per_task(rows: usize) -> usize {
    rows.div_ceil(64).max(1)
}

/// Per-column sums of `f(row, column)` over the rows of a (rows × width) layout, threaded over
/// row blocks: each block's partial sums, then their sum in block order, so the result is
/// the same bit for bit from run to run (a parallel reduce would add in the order threads
/// finish). The gradient of a per-channel parameter broadcast over rows.
fn column_sums(rows: usize, width: usize, f: impl Fn(usize, &mut [f32]) + Sync) -> Vec<f32> {
    let per = rows_per_task(rows);
    let partials = (0..rows.div_ceil(per))
        .into_par_iter()
        .map(|task| {
            let mut acc = vec![0f32; width];
            for r in task * per..((task + 1) * per).min(rows) {
                f(r, &mut acc);
            }
            acc
        })
        .collect();
    sum_in_order(partials, width)
}

/// The gradient of a per-channel bias: ∂b = Σ_rows ∂y over `rows` rows of `width`
/// ([`column_sums`]' fixed row blocks).
fn bias_gradient(dy: &[f32], rows: usize, width: usize) -> Vec<f32> {
    column_sums(rows, width, |r, acc| acc.iter_mut().zip(&dy[r * width..(r + 1) * width]).for_each(|(a, v)| *a += v))
}

/// Row-wise outputs and per-column sums in one pass over the rows: `f(row, out_row, acc)`
/// writes row `row` of the output (`len` floats, rows of `row_len`, each zero when `f` gets
/// it) and adds that row's share into `acc` (`width` sums) — an input's gradient and a
/// parameter's in the same sweep. The same row blocks and block-order sum as
/// [`column_sums`], hence the same bits. Returns (output, sums).
fn rows_and_sums(len: usize, row_len: usize, width: usize, f: impl Fn(usize, &mut [f32], &mut [f32]) + Sync) -> (Vec<f32>, Vec<f32>) {
    blocks_and_sums(len, row_len, width, |first, block, acc| {
        for (r, o) in block.chunks_mut(row_len).enumerate() {
            f(first + r, o, acc);
        }
    })
}

/// [`rows_and_sums`] a row block at a time: `f(first_row, out_rows, acc)` writes the block's
/// rows and adds their shares into `acc`, in whatever loop order keeps its sums in
/// registers (each sum must still take the rows in order, for the same bits).
///
/// Each task zeroes its own block of the output just before `f` writes it, on its thread
/// and while the block is in cache, instead of one `vec![0.0; len]` first: that fill was a
/// single-threaded pass over the whole gradient out to memory, read back by `f` (the fills
/// of ViL's q, k, v, LayerNorm and depthwise input gradients, most of the ~1.8 % of a ViL-T
/// training step's samples in `memset`).
fn blocks_and_sums(len: usize, row_len: usize, width: usize, f: impl Fn(usize, &mut [f32], &mut [f32]) + Sync) -> (Vec<f32>, Vec<f32>) {
    let per = rows_per_task(len / row_len);
    let mut partials = Vec::new();
    // SAFETY: the chunks cover the output, and each is filled with zeros before `f` sees it.
    let out = unsafe {
        written(len, |out| {
            partials = out
                .par_chunks_mut(per * row_len)
                .enumerate()
                .map(|(task, chunk)| {
                    let mut acc = vec![0f32; width];
                    f(task * per, zeroed(chunk), &mut acc);
                    acc
                })
                .collect();
        })
    };
    (out, sum_in_order(partials, width))
}

/// `block` filled with zeros, as the floats it now holds.
fn zeroed(block: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    block.fill(MaybeUninit::new(0.0));
    // SAFETY: every element was just initialised, and MaybeUninit<f32> has f32's layout.
    unsafe { &mut *(std::ptr::from_mut(block) as *mut [f32]) }
}

/// The sum of the row blocks' partial sums, in block order.
fn sum_in_order(partials: Vec<Vec<f32>>, width: usize) -> Vec<f32> {
    let mut sum = vec![0f32; width];
    for p in &partials {
        sum.iter_mut().zip(p).for_each(|(a, b)| *a += b);
    }
    sum
}

/// Shared checks of the fused ops' tests: forward and gradients against the composed op in
/// f32, and gradients against central finite differences of the composed op in f64.
#[cfg(test)]
pub(crate) mod check {
    use candle_core::{DType, Tensor, Var};

    /// max |a − b| / max(max |b|, floor).
    pub fn rel(a: &Tensor, b: &Tensor, floor: f32) -> f32 {
        let max = |t: &Tensor| t.abs().unwrap().max_all().unwrap().to_dtype(DType::F32).unwrap().to_scalar::<f32>().unwrap();
        max(&(a - b).unwrap()) / max(b).max(floor)
    }

    /// Gradients of Σ op(x) ∘ w for every input.
    pub fn gradients(op: &dyn Fn(&[Tensor]) -> Tensor, x: &[Tensor], w: &Tensor) -> Vec<Tensor> {
        let vars: Vec<Var> = x.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let grads = (op(&ts) * w).unwrap().sum_all().unwrap().backward().unwrap();
        ts.iter().map(|t| grads.get(t).expect("a gradient for every input").clone()).collect()
    }

    /// The fused op against the composed one: forward (relative 1e-5), every input's
    /// gradient in f32 (relative 1e-4) and, on `probes` coordinates of each input, against
    /// central differences of the composed op evaluated in f64 (relative 1e-4 of the
    /// gradient's scale).
    pub fn against_composed(fused: &dyn Fn(&[Tensor]) -> Tensor, composed: &dyn Fn(&[Tensor]) -> Tensor, x: &[Tensor], w: &Tensor, probes: usize, what: &str) {
        let (yf, yc) = (fused(x), composed(x));
        assert_eq!(yf.dims(), yc.dims(), "{what}: output shape");
        let e = rel(&yf, &yc, 1e-3);
        assert!(e <= 1e-5, "{what}: forward differs by {e:e}");
        let gf = gradients(fused, x, w);
        let gc = gradients(composed, x, w);
        for (i, (a, b)) in gf.iter().zip(&gc).enumerate() {
            let e = rel(a, b, 1e-3);
            assert!(e <= 1e-4, "{what}: ∂input {i} differs from the composed op's by {e:e}");
        }
        against_differences(&gf, composed, x, w, probes, what);
    }

    /// Gradients `gf` (of Σ op(x) ∘ w, one per input) against central finite differences of
    /// the composed op evaluated in f64, on `probes` coordinates of each input (relative 1e-4
    /// of the gradient's scale).
    pub fn against_differences(gf: &[Tensor], composed: &dyn Fn(&[Tensor]) -> Tensor, x: &[Tensor], w: &Tensor, probes: usize, what: &str) {
        let x64: Vec<Tensor> = x.iter().map(|t| t.to_dtype(DType::F64).unwrap()).collect();
        let w64 = w.to_dtype(DType::F64).unwrap();
        let loss = |xs: &[Tensor]| (composed(xs) * &w64).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap();
        for (i, g) in gf.iter().enumerate() {
            let g: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
            let scale = g.iter().fold(1e-3f32, |m, v| m.max(v.abs())) as f64;
            let n = g.len();
            for p in 0..probes.min(n) {
                let j = (p * 7919 + 13) % n;
                let h = 1e-4;
                let at = |d: f64| {
                    let mut v: Vec<f64> = x64[i].flatten_all().unwrap().to_vec1().unwrap();
                    v[j] += d;
                    let mut xs = x64.clone();
                    xs[i] = Tensor::from_vec(v, x64[i].shape(), x64[i].device()).unwrap();
                    loss(&xs)
                };
                let fd = (at(h) - at(-h)) / (2.0 * h);
                let e = (g[j] as f64 - fd).abs() / scale;
                assert!(e <= 1e-4, "{what}: ∂input {i}[{j}] = {} against the finite difference {fd} (relative {e:e})", g[j]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::mlstm::tests::normal;

    /// The backward passes that sum over rows give the same bits on one thread and on three
    /// (training resumes bit for bit, and runs repeat, on any machine).
    #[test]
    fn gradients_do_not_depend_on_the_thread_count() {
        let x = normal(&[3, 7, 5, 24], 1.0, 0.2, 1);
        let w = normal(&[24, 1, 3, 3], 1.0, 0.0, 2);
        let p = normal(&[24], 1.0, 1.0, 3);
        let k = normal(&[24, 24, 3, 3], 0.2, 0.0, 5);
        let grads = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let f = |t: &[Tensor]| {
                    let y = depthwise::depthwise(&t[0], &t[1], &t[2], 3).unwrap();
                    let y = conv::conv2d(&y.permute((0, 3, 1, 2)).unwrap(), &t[3], 1, 1).unwrap().permute((0, 2, 3, 1)).unwrap();
                    let y = layer_norm::layer_norm(&y, &t[2], &t[2], 4, 1e-5).unwrap();
                    let y = activation::gelu(&channel::scale(&channel::add_bias(&y, &t[2]).unwrap(), &t[2]).unwrap()).unwrap();
                    linear::linear(&y, &t[3].reshape((216, 24)).unwrap(), Some(&t[3].flatten_all().unwrap().narrow(0, 0, 216).unwrap())).unwrap()
                };
                let out = normal(&[3, 7, 5, 216], 1.0, 0.0, 4);
                check::gradients(&f, &[x.clone(), w.clone(), p.clone(), k.clone()], &out).into_iter().map(|g| g.flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect::<Vec<_>>()
            })
        };
        assert_eq!(grads(1), grads(3));
    }

    /// Empty inputs take the composed forms: a result or an error, never a panic.
    #[test]
    fn empty_tensors_do_not_panic() {
        let dev = candle_core::Device::Cpu;
        let e = Tensor::zeros((2, 0), candle_core::DType::F32, &dev).unwrap();
        let p = Tensor::zeros(0, candle_core::DType::F32, &dev).unwrap();
        let _ = layer_norm::layer_norm(&e, &p, &p, 1, 1e-5);
        let _ = channel::add_bias(&e, &p);
        let _ = linear::linear(&e, &Tensor::zeros((3, 0), candle_core::DType::F32, &dev).unwrap(), Some(&Tensor::zeros(3, candle_core::DType::F32, &dev).unwrap()));
        let _ = activation::gelu(&e);
        let _ = flip::flip(&e, 1);
        let _ = gate::silu_gate(&e, &e);
        let x = Tensor::zeros((1, 0, 3, 2), candle_core::DType::F32, &dev).unwrap();
        let _ = depthwise::depthwise(&x, &Tensor::zeros((2, 1, 3, 3), candle_core::DType::F32, &dev).unwrap(), &Tensor::zeros(2, candle_core::DType::F32, &dev).unwrap(), 3);
        let _ = attention::attention(&Tensor::zeros((1, 0, 12), candle_core::DType::F32, &dev).unwrap(), 1);
        let _ = pool::max_pool2d(&Tensor::zeros((0, 2, 3, 3), candle_core::DType::F32, &dev).unwrap(), 3, 2, 1);
        let _ = conv::conv2d(&Tensor::zeros((0, 2, 3, 3), candle_core::DType::F32, &dev).unwrap(), &Tensor::zeros((2, 2, 3, 3), candle_core::DType::F32, &dev).unwrap(), 1, 1);
    }
}
