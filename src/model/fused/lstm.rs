//! The LSTM recurrence over a whole sequence as one op with a hand-written backward
//! (back-propagation through time): the temporal model of the junction experiment
//! ([`crate::model::bilstm`]) spent most of its training in candle's graph of ~15 nodes per
//! time step and direction.
//!
//! **What.** With the input projections already made, gx_t = W_ih·x_t + b_ih + b_hh (one
//! matrix product over every frame of every clip, outside the op), PyTorch's gate order
//! i, f, g, o and a zero initial state: z_t = gx_t + W_hh·h_{t−1};
//! i = σ(z_i), f = σ(z_f), g = tanh(z_g), o = σ(z_o); c_t = f∘c_{t−1} + i∘g;
//! h_t = o∘tanh(c_t) — candle-nn's `LSTM::step` (and `torch.nn.LSTM`) exactly. A reversed op
//! walks t = T−1 … 0 (the backward direction of a bidirectional layer) without copying the
//! clips backwards; h_t is then the state after frames T−1 … t.
//!
//! **Backward.** The graph keeps gx's activated gates (i, f, g, o per step) and the cells
//! c_t; h is the op's output. Walking the steps backwards with the gradients ∂h_next and
//! ∂c_next carried from the step after: ∂h = ∂y_t + ∂h_next, ∂o = ∂h∘tanh(c_t),
//! ∂c = ∂c_next + ∂h∘o∘(1 − tanh²c_t), ∂i = ∂c∘g, ∂g = ∂c∘i, ∂f = ∂c∘c_{t−1},
//! ∂c_next = ∂c∘f; the pre-activations' gradients ∂z (σ′ = σ(1 − σ), tanh′ = 1 − tanh²)
//! are ∂gx_t, ∂h_next = W_hhᵀ·∂z_t, and ∂W_hh = Σ_t ∂z_t·h_{t−1}ᵀ — one product over
//! every clip and step after the loop.
//!
//! **Threads.** Each step's product is one `gemm` call over every clip's row on rayon's
//! threads (one call per step amortises the packing of W_hh over the batch: cutting the
//! batch into per-thread blocks packed it once per block and ran slower), the element-wise
//! gate work is threaded over the clips; every dot product is one thread's, so the bits do
//! not depend on the thread count.
//!
//! **Element-wise.** σ and tanh are `fused::math`'s branch-free forms (within 4 and 3 ulp),
//! not glibc's `expf`/`tanhf` calls, so the gate loops over a row's slices vectorise (the
//! Siamese BiLSTM trained 1.3–1.4× faster, BENCHMARKS.md); the composed reference keeps
//! candle's own, and the tests compare the two.

use super::math::{sigmoid, tanh, vectorised};
use super::packed::{matmul_threaded, View};
use super::{fusable, values, with_values};
use candle_core::{bail, CpuStorage, CustomOp2, IndexOp, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::sync::OnceLock;

/// The hidden states h (B, T, H) of an LSTM over input projections `gx` (B, T, 4H: W_ih·x_t
/// with both biases, gate order i, f, g, o) and recurrent weights `w_hh` (4H, H), from a zero
/// state; `reverse` runs the steps from t = T−1 down to 0. f32 on the CPU runs the fused op;
/// other devices and dtypes the composed form.
pub fn lstm(gx: &Tensor, w_hh: &Tensor, reverse: bool) -> Result<Tensor> {
    let (b, t, four) = gx.dims3()?;
    let (rows, h) = w_hh.dims2()?;
    if four != 4 * h || rows != 4 * h || h == 0 {
        bail!("lstm: gx {:?} must be (B, T, 4H) for w_hh {:?} (4H, H)", gx.dims(), w_hh.dims());
    }
    if !fusable(&[gx, w_hh]) {
        return composed(gx, w_hh, reverse);
    }
    gx.contiguous()?.apply_op2(&w_hh.contiguous()?, Lstm { dims: Dims { b, t, h }, reverse, saved: OnceLock::new() })
}

/// The same recurrence from candle's ops, one step at a time as candle-nn's `LSTM` (the
/// fallback and the tests' reference).
pub fn composed(gx: &Tensor, w_hh: &Tensor, reverse: bool) -> Result<Tensor> {
    let (b, t, _) = gx.dims3()?;
    let h = w_hh.dim(1)?;
    let (mut state, mut cell) = (Tensor::zeros((b, h), gx.dtype(), gx.device())?, Tensor::zeros((b, h), gx.dtype(), gx.device())?);
    let mut out = vec![None; t];
    for step in order(t, reverse) {
        let z = (gx.i((.., step, ..))? + state.matmul(&w_hh.t()?)?)?;
        let gate = |k: usize| z.narrow(1, k * h, h);
        let (i, f, g, o) = (candle_nn::ops::sigmoid(&gate(0)?)?, candle_nn::ops::sigmoid(&gate(1)?)?, gate(2)?.tanh()?, candle_nn::ops::sigmoid(&gate(3)?)?);
        cell = ((f * &cell)? + (i * g)?)?;
        state = (o * cell.tanh()?)?;
        out[step] = Some(state.clone());
    }
    Tensor::stack(&out.into_iter().map(|s| s.expect("every step ran")).collect::<Vec<_>>(), 1)
}

/// The time steps in the order the recurrence visits them.
fn order(t: usize, reverse: bool) -> impl Iterator<Item = usize> {
    (0..t).map(move |k| if reverse { t - 1 - k } else { k })
}

/// The shapes of one call: batch, steps, hidden units.
#[derive(Debug, Clone, Copy)]
struct Dims {
    b: usize,
    t: usize,
    h: usize,
}

/// What the forward pass keeps for the backward: the activated gates (B, T, 4H) and the
/// cells (B, T, H).
struct Saved {
    gates: Vec<f32>,
    cells: Vec<f32>,
}

/// The fused op.
struct Lstm {
    dims: Dims,
    reverse: bool,
    saved: OnceLock<Saved>,
}

/// A clip's cells (T, H) split into step `step`'s row, to write, and the row of the step
/// before it in the walk (`before`, either side of it), to read.
fn step_and_before(cells: &mut [f32], step: usize, before: Option<usize>, h: usize) -> (Option<&[f32]>, &mut [f32]) {
    match before {
        Some(p) if p < step => {
            let (lo, hi) = cells.split_at_mut(step * h);
            (Some(&lo[p * h..(p + 1) * h]), &mut hi[..h])
        }
        Some(p) => {
            let (lo, hi) = cells.split_at_mut(p * h);
            (Some(&hi[..h]), &mut lo[step * h..(step + 1) * h])
        }
        None => (None, &mut cells[step * h..(step + 1) * h]),
    }
}

vectorised! {
    /// One step of one clip, forward: the gates [i f g o] (each of H) from z = W_ih·x + W_hh·h
    /// + b (i and f through σ, g through tanh, o through σ), the cell c = f·c_before + i·g
    /// (i·g at the walk's first step, `before` None) and the output y = o·tanh c.
    fn step_forward(gates: &mut [f32], z: &[f32], before: Option<&[f32]>, c: &mut [f32], y: &mut [f32]) {
        let h = c.len();
        let (i_f, rest) = gates.split_at_mut(2 * h);
        let (g, o) = rest.split_at_mut(h);
        i_f.iter_mut().zip(&z[..2 * h]).for_each(|(a, &z)| *a = sigmoid(z));
        g.iter_mut().zip(&z[2 * h..3 * h]).for_each(|(a, &z)| *a = tanh(z));
        o.iter_mut().zip(&z[3 * h..4 * h]).for_each(|(a, &z)| *a = sigmoid(z));
        let (i, f, g, o) = (&gates[..h], &gates[h..2 * h], &gates[2 * h..3 * h], &gates[3 * h..4 * h]);
        match before {
            Some(cb) => c.iter_mut().zip(cb).zip(f).zip(i.iter().zip(g)).for_each(|(((c, &cb), &f), (&i, &g))| *c = f * cb + i * g),
            None => c.iter_mut().zip(i.iter().zip(g)).for_each(|(c, (&i, &g))| *c = i * g),
        }
        for ((y, &c), &o) in y.iter_mut().zip(&*c).zip(o) {
            *y = o * tanh(c);
        }
    }
}

vectorised! {
    /// One step of one clip, backward: from the step's gates [i f g o] (4H), its cell and
    /// the cell before it (zeros at the walk's first step), the gradients of its output
    /// (`dy`) and of h from the next step (`dh_next`), and c's from the next step
    /// (`dc_next`, replaced by the gradient this step passes on to the cell before it), the
    /// gradients `dz` (4H) of the four gates' pre-activations z.
    fn step_backward(gates: &[f32], [c, c_before]: [&[f32]; 2], [dy, dh_next]: [&[f32]; 2], dc_next: &mut [f32], dz: &mut [f32]) {
        let h = c.len();
        let (i, f, g, o) = (&gates[..h], &gates[h..2 * h], &gates[2 * h..3 * h], &gates[3 * h..4 * h]);
        let (c_before, dy, dh_next, dc_next) = (&c_before[..h], &dy[..h], &dh_next[..h], &mut dc_next[..h]);
        let (dz_i, rest) = dz[..4 * h].split_at_mut(h);
        let (dz_f, rest) = rest.split_at_mut(h);
        let (dz_g, dz_o) = rest.split_at_mut(h);
        for j in 0..h {
            let (i, f, g, o) = (i[j], f[j], g[j], o[j]);
            let dh = dy[j] + dh_next[j];
            let tc = tanh(c[j]);
            let dc = dc_next[j] + dh * o * (1.0 - tc * tc);
            dc_next[j] = dc * f;
            dz_i[j] = dc * g * i * (1.0 - i);
            dz_f[j] = dc * c_before[j] * f * (1.0 - f);
            dz_g[j] = dc * i * (1.0 - g * g);
            dz_o[j] = dh * tc * o * (1.0 - o);
        }
    }
}

impl CustomOp2 for Lstm {
    fn name(&self) -> &'static str {
        "lstm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (gx, w) = (values(s1, l1)?, values(s2, l2)?);
        let Dims { b, t, h } = self.dims;
        let (mut hs, mut gates, mut cells) = (vec![0f32; b * t * h], vec![0f32; b * t * 4 * h], vec![0f32; b * t * h]);
        let mut z = vec![0f32; b * 4 * h];
        let steps: Vec<usize> = order(t, self.reverse).collect();
        for (k, &step) in steps.iter().enumerate() {
            let before = (k > 0).then(|| steps[k - 1]);
            // z_t = gx_t + W_hh·h_{t−1}, every clip's row at once.
            for (r, zr) in z.chunks_mut(4 * h).enumerate() {
                let at = (r * t + step) * 4 * h;
                zr.copy_from_slice(&gx[at..at + 4 * h]);
            }
            if let Some(p) = before {
                matmul_threaded(&mut z, 1.0, 1.0, View::rows(&hs[p * h..], b, h, t * h), View::new(w, 4 * h, h).t());
            }
            gates.par_chunks_mut(t * 4 * h).zip(cells.par_chunks_mut(t * h)).zip(hs.par_chunks_mut(t * h)).zip(z.par_chunks(4 * h)).for_each(|(((gr, cr), hr), zr)| {
                let (before, c) = step_and_before(cr, step, before, h);
                step_forward(&mut gr[step * 4 * h..(step + 1) * 4 * h], zr, before, c, &mut hr[step * h..(step + 1) * h]);
            });
        }
        let _ = self.saved.set(Saved { gates, cells });
        Ok((CpuStorage::F32(hs), Shape::from((b, t, h))))
    }

    fn bwd(&self, gx: &Tensor, w_hh: &Tensor, res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let Some(saved) = self.saved.get() else { bail!("lstm: backward before forward") };
        let Dims { b, t, h } = self.dims;
        let grad = grad.contiguous()?;
        let (dgx, dw) = with_values(w_hh, |w| {
            with_values(res, |hs| {
                with_values(&grad, |dy| {
                    let mut dgx = vec![0f32; b * t * 4 * h];
                    let (mut dh_next, mut dc_next, zeros) = (vec![0f32; b * h], vec![0f32; b * h], vec![0f32; h]);
                    let steps: Vec<usize> = order(t, self.reverse).collect();
                    for k in (0..t).rev() {
                        let (step, before) = (steps[k], (k > 0).then(|| steps[k - 1]));
                        dgx.par_chunks_mut(t * 4 * h).zip(dh_next.par_chunks(h)).zip(dc_next.par_chunks_mut(h)).enumerate().for_each(|(r, ((dz, dh_next), dc_next))| {
                            let at = (r * t + step) * h;
                            let c_before = before.map_or(&zeros[..], |p| &saved.cells[(r * t + p) * h..(r * t + p + 1) * h]);
                            let cells = [&saved.cells[at..at + h], c_before];
                            step_backward(&saved.gates[at * 4..(at + h) * 4], cells, [&dy[at..at + h], dh_next], dc_next, &mut dz[step * 4 * h..(step + 1) * 4 * h]);
                        });
                        if k > 0 {
                            matmul_threaded(&mut dh_next, 0.0, 1.0, View::rows(&dgx[step * 4 * h..], b, 4 * h, t * 4 * h), View::new(w, 4 * h, h));
                        }
                    }
                    // ∂W_hh = Σ ∂z_t·h_{t−1}ᵀ over every clip and step with a predecessor: the
                    // pairs gathered into two matrices, then one product.
                    let pairs = b * (t - 1);
                    let (mut dzs, mut hps) = (vec![0f32; pairs * 4 * h], vec![0f32; pairs * h]);
                    if pairs > 0 {
                        dzs.par_chunks_mut((t - 1) * 4 * h).zip(hps.par_chunks_mut((t - 1) * h)).enumerate().for_each(|(r, (dzr, hpr))| {
                            for k in 1..t {
                                let (step, p) = ((r * t + steps[k]), (r * t + steps[k - 1]));
                                dzr[(k - 1) * 4 * h..k * 4 * h].copy_from_slice(&dgx[step * 4 * h..(step + 1) * 4 * h]);
                                hpr[(k - 1) * h..k * h].copy_from_slice(&hs[p * h..(p + 1) * h]);
                            }
                        });
                    }
                    let mut dw = vec![0f32; 4 * h * h];
                    matmul_threaded(&mut dw, 0.0, 1.0, View::new(&dzs, pairs, 4 * h).t(), View::new(&hps, pairs, h));
                    Ok((dgx, dw))
                })
            })
        })?;
        let dev = gx.device();
        Ok((Some(Tensor::from_vec(dgx, gx.shape(), dev)?), Some(Tensor::from_vec(dw, w_hh.shape(), dev)?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    /// Forward and both gradients against the step-by-step composition of candle's ops (and
    /// finite differences), both directions, one-step clips and odd batch, step and
    /// hidden sizes.
    #[test]
    fn equals_the_composed_recurrence_with_its_gradients() {
        for (n, (b, t, h)) in [(3usize, 5usize, 4usize), (1, 1, 3), (11, 7, 6), (2, 2, 1)].into_iter().enumerate() {
            for reverse in [false, true] {
                let seed = 10 * n as u64 + u64::from(reverse);
                let (gx, w, out) = (normal(&[b, t, 4 * h], 1.5, 0.1, 200 + seed), normal(&[4 * h, h], 0.6, 0.0, 300 + seed), normal(&[b, t, h], 1.0, 0.0, 400 + seed));
                let what = format!("B {b} T {t} H {h} reverse {reverse}");
                check::against_composed(&|x| lstm(&x[0], &x[1], reverse).unwrap(), &|x| composed(&x[0], &x[1], reverse).unwrap(), &[gx, w], &out, 16, &what);
            }
        }
    }

    /// One unit by hand: gx = (0, 0, 1, 0) at t = 0 gives i = f = o = ½, g = tanh 1,
    /// c = ½·tanh 1, h = ½·tanh(½·tanh 1); the reversed op reaches the same state at t = 0
    /// from a one-step clip, and a second step with W_hh = 0 and gx = 0 decays c by f = ½.
    #[test]
    fn a_hand_computed_unit() {
        let dev = candle_core::Device::Cpu;
        let gx = Tensor::new(&[[[0f32, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]]], &dev).unwrap();
        let w = Tensor::zeros((4, 1), candle_core::DType::F32, &dev).unwrap();
        let y = lstm(&gx, &w, false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let c0 = 0.5 * 1f32.tanh();
        let want = [0.5 * c0.tanh(), 0.5 * (0.5 * c0).tanh()];
        assert!(y.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6), "{y:?} vs {want:?}");
        let back = lstm(&gx.narrow(1, 0, 1).unwrap(), &w, true).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!((back[0] - want[0]).abs() < 1e-6);
    }

    /// The same bits on one thread and on three (products large enough for `gemm` to split).
    #[test]
    fn gradients_do_not_depend_on_the_thread_count() {
        let (gx, w, out) = (normal(&[48, 3, 384], 1.0, 0.0, 51), normal(&[384, 96], 0.2, 0.0, 52), normal(&[48, 3, 96], 1.0, 0.0, 53));
        let grads = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| check::gradients(&|x| lstm(&x[0], &x[1], true).unwrap(), &[gx.clone(), w.clone()], &out).into_iter().map(|g| g.flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect::<Vec<_>>())
        };
        assert_eq!(grads(1), grads(3));
    }

    #[test]
    fn bad_shapes_are_refused() {
        let (gx, w) = (normal(&[2, 3, 8], 1.0, 0.0, 1), normal(&[8, 3], 1.0, 0.0, 2));
        assert!(lstm(&gx, &w, false).is_err());
        assert!(lstm(&gx.narrow(2, 0, 4).unwrap(), &normal(&[4, 1], 1.0, 0.0, 3), false).is_ok());
    }
}
