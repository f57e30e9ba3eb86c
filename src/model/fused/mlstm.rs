//! The mLSTM cell as one fused op: the chunkwise form of the stabilised parallel mLSTM of
//! [`crate::model::mlstm::parallel`], with a hand-written backward.
//!
//! **What.** Per head, with F_t = Σ_{r≤t} log σ(f̃_r), a_s = ĩ_s − F_s, the prefix maximum
//! M_t = max_{s≤t} a_s and m_t = F_t + M_t (the parallel form's stabiliser):
//! h_t = Σ_{s≤t} C_ts v_s / (n_t + 1e-6), C_ts = (q_t·k_s/√DH)·e^{a_s − M_t},
//! n_t = max(|Σ_s C_ts|, e^{−m_t}) — exactly the function `mlstm::parallel` computes.
//!
//! **Chunkwise form** (Beck et al., NX-AI `mlstm-kernels` 2.0.6, native PyTorch version in
//! `mlstm_kernels/torch/chunkwise/native/fw.py` and `bw.py`): the tokens are cut into chunks
//! of L; within a chunk the parallel form over its L×L pairs, and every token before the
//! chunk through the recurrent state C⁽ᶜ⁾ = Σ_{s<c₀} e^{a_s − μ_c} k_s v_sᵀ (DH × DH),
//! n⁽ᶜ⁾ = Σ_{s<c₀} e^{a_s − μ_c} k_s, stabilised by μ_c = M_{c₀−1}: row t of chunk c gains
//! e^{μ_c − M_t}·q_tᵀC⁽ᶜ⁾/√DH in its numerator and e^{μ_c − M_t}·q_t·n⁽ᶜ⁾/√DH in Σ_s C_ts.
//! Unlike `mlstm-kernels`, which stabilises with a running maximum of its own, the
//! stabiliser is the parallel form's m_t (a prefix maximum, O(S)), so the normaliser
//! max(|·|, e^{−m_t}) + 1e-6 is the same function; every exponent is ≤ 0. The gate sums
//! are kept in f64 (F_t reaches −10³ for closed forget gates, where f32 would put errors
//! of 10⁻⁴ into a_s − M_t).
//!
//! **Backward.** The graph keeps q, k, v, the gates, h, each row's Σ_s C_ts and the states at
//! the chunk starts (ViL-T: 0.11 MB per head, 7 MB per sub-block at batch 16; the unfused
//! graph's S×S tensors took ~0.3 GB per sub-block: training peak 14.0 → 6.9 GiB); the
//! chunks' L×L pieces are recomputed. Like `mlstm::parallel` (which detaches it) M_t is held constant;
//! F_t keeps its gradient through e^{−m_t}. With dnum_t = ∂h_t/(n_t + ε),
//! dn_t = −∂h_t·h_t/(n_t + ε) going to |Σ C| (dden_t = sign(Σ_s C_ts)·dn_t) or to e^{−m_t}
//! (ties split in half and sign(0) = +1, as candle's `maximum` and `abs` do), G_ts = dnum_t·v_s + dden_t and
//! D_ts = e^{a_s − M_t}: ∂q_t = Σ_s G_ts D_ts k_s/√DH, ∂k_s = Σ_t G_ts D_ts q_t/√DH,
//! ∂v_s = Σ_t C_ts dnum_t, ∂ĩ_s = k_s·∂k_s (= Σ_t G_ts C_ts),
//! ∂F_t = −∂ĩ_t + [e^{−m_t} branch]·e^{−m_t}(∂h_t·h_t)/(n_t + ε), and
//! ∂f̃_r = σ(−f̃_r)·Σ_{t≥r} ∂F_t. The terms between chunks go forward through C⁽ᶜ⁾, n⁽ᶜ⁾ and
//! backward through dC̄⁽ᶜ⁾ = Σ_{t≥c₀} e^{μ_c − M_t} q_t dnum_tᵀ/√DH and dn̄⁽ᶜ⁾ (the same with
//! dden_t), `mlstm-kernels`' `recurrent_bw_dC` plus the normaliser's gradient, which it drops.
//!
//! **Layout.** The op reads ViL's own layout — q, k, v concatenated per token, (B, S, 3, NH, DH),
//! gates (B, S, 2, NH) — and writes h as (B, S, NH, DH), so no head transposes are copied;
//! [`chunkwise`] takes the (B, NH, S, DH) layout of `mlstm::parallel`, and
//! [`chunkwise_gated`] projects the gates from [q, k, v] itself (ViL's ĩ, f̃ layers), so that
//! qkv has one consumer in the graph and one gradient.

use crate::model::mlstm;
use super::math::{exp, vectorised};
use super::linear::{self, Rows};
use super::packed::{matmul, matmul_init, Packed, View};
use super::{fusable, values, with_values, written};
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use std::sync::OnceLock;

/// The default chunk length: 64 tokens (the `mlstm-kernels` default; ViL-T's 196 tokens
/// make 4 chunks).
pub const CHUNK: usize = 64;

/// The normaliser's ε, as in `mlstm::parallel`.
const EPS: f64 = 1e-6;

/// Decay exponents below this count as e^x = 0: e^−60 ≈ 9e−27 matters nowhere, and denormal
/// floats slow every product (`mlstm::parallel` clamps at −60 for the same reason).
const FLUSH: f32 = -60.0;

/// The mLSTM cell over q, k, v (B, NH, S, DH) and gate pre-activations ĩ, f̃ (B, NH, S), in
/// chunks of `chunk` tokens: the same function as [`mlstm::parallel`] (to f32 rounding),
/// h (B, NH, S, DH), with a fused CPU kernel and backward. Copies its inputs into the packed
/// layout of [`chunkwise_packed`] (measured at ViL-T's shapes: the copies take longer than
/// the op's forward, 52 vs 20 ms a call), so callers that can produce that layout use it.
pub fn chunkwise(q: &Tensor, k: &Tensor, v: &Tensor, igate: &Tensor, fgate: &Tensor, chunk: usize) -> Result<Tensor> {
    let qkv = Tensor::stack(&[q.transpose(1, 2)?, k.transpose(1, 2)?, v.transpose(1, 2)?], 2)?;
    let gates = Tensor::stack(&[igate.transpose(1, 2)?, fgate.transpose(1, 2)?], 2)?;
    chunkwise_packed(&qkv, &gates, chunk)?.transpose(1, 2)
}

/// The mLSTM cell on packed inputs: qkv (B, S, 3, NH, DH) holds q, k, v of each token (ViL's
/// concatenation [q, k, v] reshaped), gates (B, S, 2, NH) holds ĩ then f̃; returns h
/// (B, S, NH, DH). f32 on the CPU runs the fused op; other devices fall back to
/// [`mlstm::parallel`] built from candle's kernels.
pub fn chunkwise_packed(qkv: &Tensor, gates: &Tensor, chunk: usize) -> Result<Tensor> {
    let d = dims(qkv, chunk)?;
    let (gb, gs, gparts, gnh) = gates.dims4()?;
    if gparts != 2 || (gb, gs, gnh) != (d.b, d.s, d.nh) {
        bail!("mlstm chunkwise: gates {:?} must be (B, S, 2, NH) for qkv {:?}", gates.dims(), qkv.dims());
    }
    if !qkv.device().is_cpu() {
        return unfused_packed(qkv, gates);
    }
    qkv.contiguous()?.apply_op2(&gates.contiguous()?, Chunkwise::new(d))
}

/// The cell with its gate projection folded in: ĩ, f̃ = [q, k, v]·Wᵀ + b per token (W
/// (2·NH, 3·NH·DH), ĩ's NH rows then f̃'s; b (2·NH)), as ViL computes them, then
/// [`chunkwise_packed`] — one op. Why: as two ops qkv has two consumers, so candle's backward
/// computes the projection's input gradient as a second tensor of qkv's size and adds the
/// two (ViL-T: 1 152 floats a token, 3.6 M a sub-block); here the projection's gradient is
/// added straight into the cell's. Every value and gradient has the bits of the two ops
/// (`linear` and [`chunkwise_packed`]; tested).
pub fn chunkwise_gated(qkv: &Tensor, w: &Tensor, b: &Tensor, chunk: usize) -> Result<Tensor> {
    let d = dims(qkv, chunk)?;
    let width = 3 * d.nh * d.dh;
    if w.dims() != [2 * d.nh, width] || b.dims() != [2 * d.nh] {
        bail!("mlstm chunkwise: the gate projection needs W (2·NH, 3·NH·DH) = ({}, {width}) and b ({}), got W {:?}, b {:?}", 2 * d.nh, 2 * d.nh, w.dims(), b.dims());
    }
    if !fusable(&[qkv, w, b]) {
        let gates = linear::linear(&qkv.reshape((d.b, d.s, width))?, w, Some(b))?.reshape((d.b, d.s, 2, d.nh))?;
        return chunkwise_packed(qkv, &gates, chunk);
    }
    qkv.contiguous()?.apply_op3(&w.contiguous()?, &b.contiguous()?, Chunkwise::new(d))
}

/// The shapes of a call on qkv (B, S, 3, NH, DH) in chunks of `chunk` ≥ 1.
fn dims(qkv: &Tensor, chunk: usize) -> Result<Dims> {
    let (b, s, parts, nh, dh) = qkv.dims5()?;
    if parts != 3 || chunk == 0 {
        bail!("mlstm chunkwise: qkv {:?} must be (B, S, 3, NH, DH), chunk {chunk} ≥ 1", qkv.dims());
    }
    Ok(Dims { b, s, nh, dh, chunk })
}

/// The same cell on the same packed layout, composed from candle's ops: the heads copied
/// out to (B, NH, S, DH) for [`mlstm::parallel`] (what ViL did before the fused op). The
/// path off the CPU, and the benchmark's baseline.
pub fn unfused_packed(qkv: &Tensor, gates: &Tensor) -> Result<Tensor> {
    let part = |t: &Tensor, i: usize| t.narrow(2, i, 1)?.squeeze(2)?.transpose(1, 2)?.contiguous();
    mlstm::parallel(&part(qkv, 0)?, &part(qkv, 1)?, &part(qkv, 2)?, &part(gates, 0)?, &part(gates, 1)?)?.transpose(1, 2)
}

/// The shapes of one call.
#[derive(Debug, Clone, Copy)]
struct Dims {
    b: usize,
    s: usize,
    nh: usize,
    dh: usize,
    chunk: usize,
}

impl Dims {
    fn chunks(&self) -> usize {
        self.s.div_ceil(self.chunk)
    }

    /// Token range [c₀, c₁) of chunk c.
    fn range(&self, c: usize) -> (usize, usize) {
        (c * self.chunk, ((c + 1) * self.chunk).min(self.s))
    }

    /// Floats of one saved state: C (DH × DH), then n (DH).
    fn state(&self) -> usize {
        self.dh * (self.dh + 1)
    }

    /// The packed layout of the op's tensors.
    fn packed(&self) -> Packed {
        Packed { b: self.b, s: self.s, nh: self.nh }
    }

    /// The gate projection's products: every token's [q, k, v] in, its 2·NH gates out.
    fn projection(&self) -> Rows {
        Rows { rows: self.b * self.s, inp: 3 * self.nh * self.dh, out: 2 * self.nh }
    }
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// e^x for a decay exponent x ≤ 0, flushed to 0 below [`FLUSH`].
fn decay(x: f64) -> f32 {
    let x = x as f32;
    if x < FLUSH {
        0.0
    } else {
        x.exp()
    }
}

vectorised! {
    /// out[j] = e^{a[j] − m} for decay exponents a[j] − m ≤ 0 (flushed to 0 below [`FLUSH`],
    /// as [`decay`]), at the CPU's vector width: [`math::exp`](super::math) where `decay`
    /// calls libm's `expf` one element at a time (1.9–2.7 % of a ViL-T training step, the
    /// decay matrices of the forward and backward passes).
    fn decay_row(out: &mut [f32], a: &[f64], m: f64) {
        out.iter_mut().zip(a).for_each(|(o, a)| {
            let x = (a - m) as f32;
            let e = exp(x);
            *o = if x < FLUSH { 0.0 } else { e };
        });
    }
}

/// dst row i = w(i) · src row i (dst row-major, as many rows as src holds).
fn scale_rows(dst: &mut [f32], src: View, w: impl Fn(usize) -> f32) {
    let (rows, width) = src.shape();
    for (i, d) in dst.chunks_exact_mut(width).take(rows).enumerate() {
        let wi = w(i);
        d.iter_mut().zip(src.row(i)).for_each(|(d, s)| *d = wi * s);
    }
}

/// One head's inputs, q, k, v (S, DH) read where they lie in the packed qkv tensor (no
/// copies: gathering them took ~2 % of a ViL-T training step), and its gate terms in f64.
struct Head<'a> {
    q: View<'a>,
    k: View<'a>,
    v: View<'a>,
    fgate: Vec<f32>,
    /// a_s = ĩ_s − F_s.
    a: Vec<f64>,
    /// M_t = max_{s≤t} a_s.
    prefix: Vec<f64>,
    /// −m_t = −F_t − M_t.
    neg_m: Vec<f64>,
}

impl<'a> Head<'a> {
    fn new(d: &Dims, qkv: &'a [f32], gates: &[f32], head: usize) -> Self {
        let igate = d.packed().gather(gates, 2, 1, head, 0);
        let fgate = d.packed().gather(gates, 2, 1, head, 1);
        let (mut a, mut prefix, mut neg_m) = (Vec::with_capacity(d.s), Vec::with_capacity(d.s), Vec::with_capacity(d.s));
        let (mut f_cum, mut max) = (0f64, f64::NEG_INFINITY);
        for (i, f) in igate.iter().zip(&fgate) {
            let f = *f as f64;
            f_cum += f.min(0.0) - (-f.abs()).exp().ln_1p(); // log σ(f̃), stable
            let at = *i as f64 - f_cum;
            max = max.max(at);
            a.push(at);
            prefix.push(max);
            neg_m.push(-f_cum - max);
        }
        let [q, k, v] = [0, 1, 2].map(|part| d.packed().view(qkv, 3, d.dh, head, part));
        Head { q, k, v, fgate, a, prefix, neg_m }
    }

    /// The chunk's decay matrix from token c₀ (l × l): D_ij = e^{a_{c₀+j} − M_{c₀+i}} for
    /// j ≤ i, 0 above the diagonal.
    fn decay_matrix(&self, out: &mut [f32], c0: usize, l: usize) {
        for (i, row) in out.chunks_exact_mut(l).enumerate() {
            let (lower, upper) = row.split_at_mut(i + 1);
            decay_row(lower, &self.a[c0..=c0 + i], self.prefix[c0 + i]);
            upper.fill(0.0);
        }
    }

    /// Row t's n_t + ε = max(|Σ_s C_ts|, e^{−m_t}) + 1e-6, with the share of the normaliser's
    /// gradient that goes to |Σ C| (1, 0, or ½ on a tie, as candle's `maximum`). In f64:
    /// e^{−m_t} overflows f32 when every input gate is very negative.
    fn norm(&self, t: usize, den: f32) -> (f64, f64) {
        let (abs, bound) = ((den as f64).abs(), self.neg_m[t].exp());
        let to_den = if abs > bound {
            1.0
        } else if abs < bound {
            0.0
        } else {
            0.5
        };
        (abs.max(bound) + EPS, to_den)
    }
}

/// What the backward pass needs of one head's forward pass besides inputs and output.
struct Saved {
    /// Σ_s C_ts per row (signed), (S).
    den: Vec<f32>,
    /// C⁽ᶜ⁾ then n⁽ᶜ⁾ at the start of each chunk c ≥ 1.
    states: Vec<f32>,
}

/// One head's forward pass: h (S, DH) and what the backward pass keeps.
fn forward_head(d: &Dims, x: &Head) -> (Vec<f32>, Saved) {
    let (dh, lmax, chunks) = (d.dh, d.chunk.min(d.s), d.chunks());
    let tau = (1.0 / (dh as f64).sqrt()) as f32;
    let mut h = vec![0f32; d.s * dh];
    let mut den = vec![0f32; d.s];
    let mut states = Vec::with_capacity(chunks.saturating_sub(1) * d.state());
    let (mut c_state, mut n_state) = (vec![0f32; dh * dh], vec![0f32; dh]);
    let (mut cm, mut dm, mut scaled) = (vec![0f32; lmax * lmax], vec![0f32; lmax * lmax], vec![0f32; lmax * dh]);
    for c in 0..chunks {
        let r = d.range(c);
        let (c0, c1, l) = (r.0, r.1, r.1 - r.0);
        let (q, k, v) = (x.q.sub(r), x.k.sub(r), x.v.sub(r));
        let (cm, dm, scaled) = (&mut cm[..l * l], &mut dm[..l * l], &mut scaled[..l * dh]);
        // In the chunk: C = (Q Kᵀ/√DH) ∘ D, numerator C V, Σ_s C_ts.
        matmul(cm, 0.0, tau, q, k.t());
        x.decay_matrix(dm, c0, l);
        cm.iter_mut().zip(dm.iter()).for_each(|(c, w)| *c *= w);
        let hc = &mut h[c0 * dh..c1 * dh];
        matmul(hc, 0.0, 1.0, View::new(cm, l, l), v);
        let dc = &mut den[c0..c1];
        for (s, row) in dc.iter_mut().zip(cm.chunks_exact(l)) {
            *s = row.iter().sum();
        }
        if c > 0 {
            // Before the chunk, through the state: row i gains e^{μ_c − M_i}·q_iᵀ[C | n]/√DH.
            let mu = x.prefix[c0 - 1];
            scale_rows(scaled, q, |i| decay(mu - x.prefix[c0 + i]));
            matmul(hc, 1.0, tau, View::new(scaled, l, dh), View::new(&c_state, dh, dh));
            for (s, row) in dc.iter_mut().zip(scaled.chunks_exact(dh)) {
                *s += tau * dot(row, &n_state);
            }
        }
        for (i, row) in hc.chunks_exact_mut(dh).enumerate() {
            let inv = (1.0 / x.norm(c0 + i, dc[i]).0) as f32;
            row.iter_mut().for_each(|v| *v *= inv);
        }
        if c + 1 < chunks {
            // The state at the next chunk's start, stabilised by μ_{c+1} = M_{c₁−1}.
            let mu_next = x.prefix[c1 - 1];
            let carry = if c > 0 { decay(x.prefix[c0 - 1] - mu_next) } else { 0.0 };
            scale_rows(scaled, k, |j| decay(x.a[c0 + j] - mu_next));
            matmul(&mut c_state, carry, 1.0, View::new(scaled, l, dh).t(), v);
            for (e, n) in n_state.iter_mut().enumerate() {
                *n = carry * *n + scaled.chunks_exact(dh).map(|row| row[e]).sum::<f32>();
            }
            states.extend_from_slice(&c_state);
            states.extend_from_slice(&n_state);
        }
    }
    (h, Saved { den, states })
}

/// One head's gradients: ∂q, ∂k, ∂v (S, DH each, one after the other), ∂ĩ, ∂f̃ (S).
struct Grads {
    dqkv: Vec<f32>,
    di: Vec<f32>,
    df: Vec<f32>,
}

impl Grads {
    /// ∂q, ∂k or ∂v (part 0, 1, 2).
    fn part(&self, part: usize) -> &[f32] {
        let n = self.dqkv.len() / 3;
        &self.dqkv[part * n..(part + 1) * n]
    }
}

/// One head's backward pass from its output h, the output's gradient `dh` (both (S, DH), read
/// where they lie in the (B, S, NH, DH) tensors) and what the forward pass saved.
fn backward_head(d: &Dims, x: &Head, h: View, dh_out: View, saved: &Saved) -> Grads {
    let (dh, lmax, chunks) = (d.dh, d.chunk.min(d.s), d.chunks());
    let tau = (1.0 / (dh as f64).sqrt()) as f32;
    let n = d.s * dh;
    let mut dfc = vec![0f64; d.s]; // ∂F_t
    let (mut dc_bar, mut dn_bar) = (vec![0f32; dh * dh], vec![0f32; dh]);
    let (mut dnum, mut dden) = (vec![0f32; lmax * dh], vec![0f32; lmax]);
    let (mut sm, mut gm, mut dm) = (vec![0f32; lmax * lmax], vec![0f32; lmax * lmax], vec![0f32; lmax * lmax]);
    let (mut tmp, mut scaled) = (vec![0f32; lmax * dh], vec![0f32; lmax * dh]);
    // SAFETY: the chunks cover every token, and each chunk's rows of ∂q, ∂k, ∂v are first
    // written whole by one product (`matmul_init`) before anything adds into them.
    let dqkv = unsafe {
        written(3 * n, |out| {
            let (dq, rest) = out.split_at_mut(n);
            let (dk, dv) = rest.split_at_mut(n);
            for c in (0..chunks).rev() {
                let r = d.range(c);
                let (c0, c1, l) = (r.0, r.1, r.1 - r.0);
                let (q, k, v) = (x.q.sub(r), x.k.sub(r), x.v.sub(r));
                let (dnum, dden) = (&mut dnum[..l * dh], &mut dden[..l]);
                let (sm, gm, dm) = (&mut sm[..l * l], &mut gm[..l * l], &mut dm[..l * l]);
                let (tmp, scaled) = (&mut tmp[..l * dh], &mut scaled[..l * dh]);
                // Per row: dnum = ∂h/(n + ε); dn = −∂h·h/(n + ε) to Σ C (times its sign) or to e^{−m}.
                for i in 0..l {
                    let t = c0 + i;
                    let (n, to_den) = x.norm(t, saved.den[t]);
                    let g = dh_out.row(t);
                    let inv = (1.0 / n) as f32;
                    dnum[i * dh..(i + 1) * dh].iter_mut().zip(g).for_each(|(o, g)| *o = inv * g);
                    let gh = dot(g, h.row(t)) as f64;
                    let sign = if saved.den[t] >= 0.0 { 1.0 } else { -1.0 };
                    dden[i] = (-gh / n * to_den * sign) as f32;
                    if to_den < 1.0 {
                        // ∂e^{−m_t}/∂F_t = −e^{−m_t}, and e^{−m_t}/(n_t + ε) = 1/(1 + ε·e^{m_t}) here.
                        dfc[t] += (1.0 - to_den) * gh / (1.0 + EPS * (-x.neg_m[t]).exp());
                    }
                }
                // In the chunk: C = S ∘ D, dS = (dnum Vᵀ + dden) ∘ D.
                matmul(sm, 0.0, tau, q, k.t());
                matmul(gm, 0.0, 1.0, View::new(dnum, l, dh), v.t());
                x.decay_matrix(dm, c0, l);
                for (i, ((s, g), dd)) in sm.chunks_exact_mut(l).zip(gm.chunks_exact_mut(l)).zip(dm.chunks_exact(l)).enumerate() {
                    for ((s, g), dd) in s.iter_mut().zip(g.iter_mut()).zip(dd) {
                        *s *= dd;
                        *g = (*g + dden[i]) * dd;
                    }
                }
                let r_dh = c0 * dh..c1 * dh;
                let dq = matmul_init(&mut dq[r_dh.clone()], tau, View::new(gm, l, l), k);
                let dk = matmul_init(&mut dk[r_dh.clone()], tau, View::new(gm, l, l).t(), q);
                let dv = matmul_init(&mut dv[r_dh], 1.0, View::new(sm, l, l).t(), View::new(dnum, l, dh));
                if c + 1 < chunks {
                    // The tokens after the chunk, through dC̄, dn̄ at its end.
                    let mu_next = x.prefix[c1 - 1];
                    let w = |j: usize| decay(x.a[c0 + j] - mu_next);
                    matmul(tmp, 0.0, 1.0, v, View::new(&dc_bar, dh, dh).t());
                    for (j, (o, t)) in dk.chunks_exact_mut(dh).zip(tmp.chunks_exact(dh)).enumerate() {
                        let wj = w(j);
                        o.iter_mut().zip(t).zip(&dn_bar).for_each(|((o, t), n)| *o += wj * (t + n));
                    }
                    matmul(tmp, 0.0, 1.0, k, View::new(&dc_bar, dh, dh));
                    for (j, (o, t)) in dv.chunks_exact_mut(dh).zip(tmp.chunks_exact(dh)).enumerate() {
                        let wj = w(j);
                        o.iter_mut().zip(t).for_each(|(o, t)| *o += wj * t);
                    }
                }
                if c > 0 {
                    // The tokens before the chunk, through C⁽ᶜ⁾, n⁽ᶜ⁾; then dC̄, dn̄ move to its start.
                    let (c_prev, n_prev) = saved.states[(c - 1) * d.state()..c * d.state()].split_at(dh * dh);
                    let mu = x.prefix[c0 - 1];
                    let w = |i: usize| tau * decay(mu - x.prefix[c0 + i]);
                    matmul(tmp, 0.0, 1.0, View::new(dnum, l, dh), View::new(c_prev, dh, dh).t());
                    for (i, (o, t)) in dq.chunks_exact_mut(dh).zip(tmp.chunks_exact(dh)).enumerate() {
                        let wi = w(i);
                        o.iter_mut().zip(t).zip(n_prev).for_each(|((o, t), n)| *o += wi * (t + dden[i] * n));
                    }
                    let carry = if c + 1 < chunks { decay(mu - x.prefix[c1 - 1]) } else { 0.0 };
                    scale_rows(scaled, q, w);
                    matmul(&mut dc_bar, carry, 1.0, View::new(scaled, l, dh).t(), View::new(dnum, l, dh));
                    for (e, n) in dn_bar.iter_mut().enumerate() {
                        *n = carry * *n + scaled.chunks_exact(dh).zip(dden.iter()).map(|(row, g)| row[e] * g).sum::<f32>();
                    }
                }
            }
        })
    };
    // Gates: ∂ĩ_s = k_s·∂k_s, ∂F_s −= ∂ĩ_s, ∂f̃_r = σ(−f̃_r)·Σ_{t≥r} ∂F_t.
    let di: Vec<f32> = dqkv[n..2 * n].chunks_exact(dh).enumerate().map(|(t, g)| dot(x.k.row(t), g)).collect();
    let mut df = vec![0f32; d.s];
    let mut acc = 0f64;
    for t in (0..d.s).rev() {
        acc += dfc[t] - di[t] as f64;
        df[t] = (acc / (1.0 + (x.fgate[t] as f64).exp())) as f32;
    }
    Grads { dqkv, di, df }
}

/// The fused op over (qkv (B, S, 3, NH, DH), gates (B, S, 2, NH)) → h (B, S, NH, DH), or, as
/// a three-input op, over (qkv, W, b) with the gates projected from qkv. The forward pass
/// leaves what the backward pass needs in `saved` (one op per call).
struct Chunkwise {
    dims: Dims,
    saved: OnceLock<Vec<Saved>>,
    /// The gates the three-input op projected.
    gates: OnceLock<Vec<f32>>,
}

impl Chunkwise {
    fn new(dims: Dims) -> Self {
        Chunkwise { dims, saved: OnceLock::new(), gates: OnceLock::new() }
    }

    fn forward(&self, qkv: &[f32], gates: &[f32]) -> (CpuStorage, Shape) {
        let d = self.dims;
        let (out, heads) = d.packed().map_heads(1, d.dh, |head| forward_head(&d, &Head::new(&d, qkv, gates, head)), |(h, _), _| &h[..]);
        // A second forward pass through the same op cannot happen (one op per call).
        let _ = self.saved.set(heads.into_iter().map(|(_, saved)| saved).collect());
        (CpuStorage::F32(out), Shape::from((d.b, d.s, d.nh, d.dh)))
    }

    /// (∂qkv, ∂gates) in the packed layouts, from the output h (`res`) and its gradient.
    fn backward(&self, qkv: &Tensor, gates: &[f32], res: &Tensor, grad: &Tensor) -> Result<(Vec<f32>, Vec<f32>)> {
        let d = self.dims;
        let Some(saved) = self.saved.get() else { bail!("mlstm chunkwise: backward before forward") };
        let grad = grad.contiguous()?;
        let (dqkv, grads) = with_values(qkv, |qkv| {
            with_values(res, |h| {
                with_values(&grad, |g| {
                    let head = |head| backward_head(&d, &Head::new(&d, qkv, gates, head), d.packed().view(h, 1, d.dh, head, 0), d.packed().view(g, 1, d.dh, head, 0), &saved[head]);
                    Ok(d.packed().map_heads(3, d.dh, head, |g: &Grads, part| g.part(part)))
                })
            })
        })?;
        let dgates = d.packed().scatter(2, 1, |head, part| [&grads[head].di[..], &grads[head].df[..]][part]);
        Ok((dqkv, dgates))
    }
}

impl CustomOp2 for Chunkwise {
    fn name(&self) -> &'static str {
        "mlstm-chunkwise"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        Ok(self.forward(values(s1, l1)?, values(s2, l2)?))
    }

    fn bwd(&self, qkv: &Tensor, gates: &Tensor, res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dqkv, dgates) = with_values(gates, |gates| self.backward(qkv, gates, res, grad))?;
        Ok((Some(Tensor::from_vec(dqkv, qkv.shape(), qkv.device())?), Some(Tensor::from_vec(dgates, gates.shape(), gates.device())?)))
    }
}

impl CustomOp3 for Chunkwise {
    fn name(&self) -> &'static str {
        "mlstm-chunkwise-gated"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let qkv = values(s1, l1)?;
        let gates = self.dims.projection().forward(qkv, values(s2, l2)?, Some(values(s3, l3)?));
        let out = self.forward(qkv, &gates);
        let _ = self.gates.set(gates);
        Ok(out)
    }

    fn bwd(&self, qkv: &Tensor, w: &Tensor, b: &Tensor, res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let Some(gates) = self.gates.get() else { bail!("mlstm chunkwise: backward before forward") };
        let layer = self.dims.projection();
        let (mut dqkv, dgates) = self.backward(qkv, gates, res, grad)?;
        // The projection's input gradient straight into the cell's (qkv's only consumer).
        with_values(w, |w| {
            layer.add_input_gradient(&mut dqkv, &dgates, w);
            Ok(())
        })?;
        let dw = if w.track_op() { Some(with_values(qkv, |x| Ok(layer.weight_gradient(&dgates, x)))?) } else { None };
        let db = b.track_op().then(|| layer.bias_gradient(&dgates));
        let dev = qkv.device();
        Ok((
            Some(Tensor::from_vec(dqkv, qkv.shape(), dev)?),
            dw.map(|v| Tensor::from_vec(v, w.shape(), dev)).transpose()?,
            db.map(|v| Tensor::from_vec(v, b.shape(), dev)).transpose()?,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::mlstm::tests::normal;
    use candle_core::{Device, Var};

    /// A test shape, its chunk length and the gates' (mean, std): ĩ, then f̃.
    #[derive(Debug, Clone, Copy)]
    struct Case {
        b: usize,
        nh: usize,
        s: usize,
        dh: usize,
        chunk: usize,
        i: (f32, f32),
        f: (f32, f32),
    }

    const fn case(b: usize, nh: usize, s: usize, dh: usize, chunk: usize) -> Case {
        Case { b, nh, s, dh, chunk, i: (0.0, 2.0), f: (2.0, 2.0) }
    }

    /// Shapes with S a multiple of the chunk, not a multiple, S < chunk, chunk = 1, S = 1.
    const SHAPES: [Case; 6] = [case(2, 3, 13, 8, 4), case(1, 2, 37, 16, 64), case(2, 2, 20, 8, 1), case(1, 4, 70, 12, 16), case(2, 2, 64, 8, 16), case(1, 1, 1, 4, 3)];

    /// Gate regimes: moderate, closed forget gates (F_t down to −10²), large and very
    /// negative input gates (the e^{−m_t} branch of the normaliser).
    const GATES: [((f32, f32), (f32, f32)); 4] = [((0.0, 2.0), (2.0, 2.0)), ((0.0, 2.0), (-4.0, 3.0)), ((6.0, 3.0), (1.0, 2.0)), ((-8.0, 3.0), (3.0, 2.0))];

    fn cases() -> impl Iterator<Item = Case> {
        SHAPES.into_iter().flat_map(|c| GATES.into_iter().map(move |(i, f)| Case { i, f, ..c }))
    }

    /// q, k, v, ĩ, f̃ of a case.
    fn inputs(c: &Case, seed: u64) -> [Tensor; 5] {
        let (qkv, g) = ([c.b, c.nh, c.s, c.dh], [c.b, c.nh, c.s]);
        [normal(&qkv, 1.0, 0.0, 7 * seed), normal(&qkv, 1.0, 0.0, 7 * seed + 1), normal(&qkv, 1.0, 0.0, 7 * seed + 2), normal(&g, c.i.1, c.i.0, 7 * seed + 3), normal(&g, c.f.1, c.f.0, 7 * seed + 4)]
    }

    fn max_abs(t: &Tensor) -> f32 {
        t.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    /// max |a − b| / max(max |b|, floor).
    fn rel(a: &Tensor, b: &Tensor, floor: f32) -> f32 {
        max_abs(&(a - b).unwrap()) / max_abs(b).max(floor)
    }

    #[test]
    fn forward_equals_parallel_and_recurrent() {
        for (n, c) in cases().enumerate() {
            let [q, k, v, i, f] = inputs(&c, n as u64);
            let fused = chunkwise(&q, &k, &v, &i, &f, c.chunk).unwrap();
            assert_eq!(fused.dims(), q.dims());
            let parallel = mlstm::parallel(&q, &k, &v, &i, &f).unwrap();
            let recurrent = mlstm::recurrent(&q, &k, &v, &i, &f).unwrap();
            // Relative to the output's scale, as mlstm's own test: h is large where n is small.
            let x64: Vec<Vec<f64>> = [&q, &k, &v, &i, &f].iter().map(|t| to_f64(t)).collect();
            let exact = Tensor::from_vec(reference(&c, &x64, &prefix_maxima(&c, &x64)).0.into_iter().map(|v| v as f32).collect::<Vec<f32>>(), q.dims(), &Device::Cpu).unwrap();
            // Relative to the output's scale, as mlstm's own test: h is large where n is small.
            let e = rel(&fused, &exact, 1.0);
            assert!(e <= 1e-4, "{c:?}: vs the f64 reference {e:e}");
            // Within 1e-4 of both f32 forms, unless that form is itself further from the f64
            // values (large input gates, where |Σ C| nearly cancels in some rows: parallel and
            // recurrent differ by up to 2e-4 there).
            for (name, other) in [("parallel", &parallel), ("recurrent", &recurrent)] {
                let (e, own) = (rel(&fused, other, 1.0), rel(other, &exact, 1.0));
                assert!(e <= 1e-4f32.max(2.0 * own), "{c:?}: vs {name} {e:e} ({name} vs the f64 reference {own:e})");
            }
        }
    }

    /// The gradients of Σ h ∘ w for q, k, v, ĩ, f̃ through `cell`.
    fn gradients(cell: impl Fn(&[Tensor]) -> Tensor, x: &[Tensor], w: &Tensor) -> Vec<Tensor> {
        let vars: Vec<Var> = x.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let grads = (cell(&ts) * w).unwrap().sum_all().unwrap().backward().unwrap();
        ts.iter().map(|t| grads.get(t).expect("a gradient for every input").clone()).collect()
    }

    fn fused_cell(chunk: usize) -> impl Fn(&[Tensor]) -> Tensor {
        move |x| chunkwise(&x[0], &x[1], &x[2], &x[3], &x[4], chunk).unwrap()
    }

    fn unfused_cell(x: &[Tensor]) -> Tensor {
        mlstm::parallel(&x[0], &x[1], &x[2], &x[3], &x[4]).unwrap()
    }

    const NAMES: [&str; 5] = ["q", "k", "v", "ĩ", "f̃"];

    /// Against the unfused op in the regimes where f32 rounding stays small; with large input
    /// gates, gradients reach 10⁵ where |Σ C| nearly cancels and the two f32 ops differ by
    /// up to 1e-3: there both are checked against finite differences in f64 (the fused op
    /// is the closer one).
    #[test]
    fn gradients_equal_the_unfused_ones() {
        for (n, c) in cases().filter(|c| c.i.0 <= 0.0).enumerate() {
            let x = inputs(&c, 100 + n as u64);
            let w = normal(&[c.b, c.nh, c.s, c.dh], 1.0, 0.0, 999 + n as u64);
            let fused = gradients(fused_cell(c.chunk), &x, &w);
            let unfused = gradients(unfused_cell, &x, &w);
            for ((name, a), b) in NAMES.iter().zip(&fused).zip(&unfused) {
                let e = rel(a, b, 1e-2);
                assert!(e <= 1e-4, "{c:?} ∂{name}: relative difference {e:e} (max |∂| {})", max_abs(b));
            }
        }
    }

    #[test]
    fn backward_reaches_every_input() {
        let c = case(2, 2, 11, 4, 4);
        let x = inputs(&c, 5);
        let w = normal(&[c.b, c.nh, c.s, c.dh], 1.0, 0.0, 6);
        for (name, g) in NAMES.iter().zip(gradients(fused_cell(c.chunk), &x, &w)) {
            assert_eq!(g.dims(), x[NAMES.iter().position(|n| n == name).unwrap()].dims());
            assert!(max_abs(&g) > 1e-3, "∂{name} is zero");
        }
    }

    /// The cell with its gate projection folded in gives the bits of the projection and the
    /// cell as two ops, forward and every gradient (qkv's two gradients added by candle there,
    /// once into the cell's here), on shapes with S not a multiple of the chunk; and it
    /// refuses a projection of the wrong shape.
    #[test]
    fn gated_cell_has_the_bits_of_the_projection_then_the_cell() {
        for (n, &(b, s, nh, dh, chunk)) in [(2, 13, 3, 8, 4), (1, 70, 4, 12, 16), (3, 5, 2, 4, 8)].iter().enumerate() {
            let seed = 700 + 10 * n as u64;
            let x = [normal(&[b, s, 3, nh, dh], 1.0, 0.0, seed), normal(&[2 * nh, 3 * nh * dh], 0.3, 0.0, seed + 1), normal(&[2 * nh], 1.0, 1.0, seed + 2)];
            let w = normal(&[b, s, nh, dh], 1.0, 0.0, seed + 3);
            let gated = |x: &[Tensor]| chunkwise_gated(&x[0], &x[1], &x[2], chunk).unwrap();
            let two_ops = |x: &[Tensor]| {
                let gates = linear::linear(&x[0].reshape((b, s, 3 * nh * dh)).unwrap(), &x[1], Some(&x[2])).unwrap();
                chunkwise_packed(&x[0], &gates.reshape((b, s, 2, nh)).unwrap(), chunk).unwrap()
            };
            let bits = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(bits(&gated(&x)), bits(&two_ops(&x)), "h, case {n}");
            for ((name, a), e) in ["qkv", "W", "b"].iter().zip(gradients(gated, &x, &w)).zip(gradients(two_ops, &x, &w)) {
                assert!(max_abs(&a) > 1e-3, "∂{name} is zero, case {n}");
                assert_eq!(bits(&a), bits(&e), "∂{name}, case {n}");
            }
            assert!(chunkwise_gated(&x[0], &x[1].narrow(1, 1, 3 * nh * dh - 1).unwrap(), &x[2], chunk).is_err());
            assert!(chunkwise_gated(&x[0], &x[1], &x[2].narrow(0, 1, 2 * nh - 1).unwrap(), chunk).is_err());
        }
    }

    /// The stabilised parallel form in f64 from its definition, per head, with the prefix
    /// maxima M_t given (held constant, as both ops hold them). Returns h and how many rows
    /// took e^{−m_t} as their normaliser.
    fn reference(c: &Case, x: &[Vec<f64>], held: &[f64]) -> (Vec<f64>, usize) {
        let (s, dh) = (c.s, c.dh);
        let mut h = vec![0f64; x[0].len()];
        let mut bound_rows = 0;
        for head in 0..c.b * c.nh {
            let row = |m: &[f64], t: usize| m[(head * s + t) * dh..(head * s + t + 1) * dh].to_vec();
            let g = |m: &[f64], t: usize| m[head * s + t];
            let f_cum: Vec<f64> = (0..s).scan(0.0, |acc, t| {
                *acc += -(-g(&x[4], t)).exp().ln_1p();
                Some(*acc)
            }).collect();
            for t in 0..s {
                let mt = g(held, t);
                let (mut num, mut den) = (vec![0f64; dh], 0f64);
                for (u, fu) in f_cum.iter().enumerate().take(t + 1) {
                    let score: f64 = row(&x[0], t).iter().zip(row(&x[1], u)).map(|(a, b)| a * b).sum::<f64>() / (dh as f64).sqrt();
                    let cts = score * (g(&x[3], u) - fu - mt).exp();
                    num.iter_mut().zip(row(&x[2], u)).for_each(|(n, v)| *n += cts * v);
                    den += cts;
                }
                let bound = (-(f_cum[t] + mt)).exp();
                bound_rows += usize::from(bound > den.abs());
                let n = den.abs().max(bound) + EPS;
                h[(head * s + t) * dh..(head * s + t + 1) * dh].iter_mut().zip(num).for_each(|(o, v)| *o = v / n);
            }
        }
        (h, bound_rows)
    }

    /// M_t of every head (B·NH·S) from ĩ, f̃ in f64.
    fn prefix_maxima(c: &Case, x: &[Vec<f64>]) -> Vec<f64> {
        let mut out = Vec::with_capacity(x[3].len());
        for head in 0..c.b * c.nh {
            let (mut f_cum, mut m) = (0f64, f64::NEG_INFINITY);
            for t in 0..c.s {
                f_cum += -(-x[4][head * c.s + t]).exp().ln_1p();
                m = m.max(x[3][head * c.s + t] - f_cum);
                out.push(m);
            }
        }
        out
    }

    fn to_f64(t: &Tensor) -> Vec<f64> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap().into_iter().map(f64::from).collect()
    }

    #[test]
    fn gradients_match_finite_differences_in_f64() {
        // Moderate, negative (the e^{−m_t} branch) and large input gates.
        let regimes = [((0.0, 1.5), (1.0, 2.0)), ((-3.0, 2.0), (1.0, 2.0)), ((6.0, 3.0), (1.0, 2.0))];
        // Small shapes, every element; and ViL-like conditions at S = 70, 24 elements per input.
        let small = [(case(1, 2, 9, 4, 4), false), (case(2, 1, 7, 3, 1), false), (case(1, 1, 5, 4, 8), false), (case(1, 4, 70, 12, 16), true)];
        let mut bound_rows = [0, 0, 0];
        for (n, (c, sampled)) in small.into_iter().flat_map(|(c, s)| regimes.into_iter().map(move |(i, f)| (Case { i, f, ..c }, s))).enumerate() {
            let x = inputs(&c, 300 + n as u64);
            let w = normal(&[c.b, c.nh, c.s, c.dh], 1.0, 0.0, 400 + n as u64);
            let (x64, w64): (Vec<Vec<f64>>, Vec<f64>) = (x.iter().map(to_f64).collect(), to_f64(&w));
            let held = prefix_maxima(&c, &x64);
            let loss = |x: &[Vec<f64>]| reference(&c, x, &held).0.iter().zip(&w64).map(|(h, w)| h * w).sum::<f64>();
            bound_rows[n % 3] += reference(&c, &x64, &held).1;
            let fused: Vec<Vec<f64>> = gradients(fused_cell(c.chunk), &x, &w).iter().map(to_f64).collect();
            let unfused: Vec<Vec<f64>> = gradients(unfused_cell, &x, &w).iter().map(to_f64).collect();
            for (input, name) in NAMES.iter().enumerate() {
                let len = x64[input].len();
                // Sampled: the 12 largest gradients (where |Σ C| is small and rounding grows), and 12 spread out.
                let elements: Vec<usize> = if sampled {
                    let mut by_size: Vec<usize> = (0..len).collect();
                    by_size.sort_by(|a, b| unfused[input][*b].abs().total_cmp(&unfused[input][*a].abs()));
                    by_size.into_iter().take(12).chain((0..12).map(|j| j * len / 12)).collect()
                } else {
                    (0..len).collect()
                };
                let step = 1e-6;
                let numeric: Vec<f64> = elements
                    .iter()
                    .map(|&e| {
                        let mut xp = x64.clone();
                        xp[input][e] += step;
                        let up = loss(&xp);
                        xp[input][e] -= 2.0 * step;
                        (up - loss(&xp)) / (2.0 * step)
                    })
                    .collect();
                let scale = numeric.iter().fold(1e-3f64, |m, v| m.max(v.abs()));
                for (which, g) in [("fused", &fused[input]), ("unfused", &unfused[input])] {
                    let worst = elements.iter().zip(&numeric).fold(0f64, |m, (&e, b)| m.max((g[e] - b).abs())) / scale;
                    assert!(worst <= 1e-4, "{c:?} ∂{name} ({which}): max |analytic − numeric| / max |numeric| = {worst:e}");
                }
            }
        }
        // Both branches of the normaliser were exercised (rows normalised by e^{−m_t}, per regime).
        assert!(bound_rows[1] > 100 && bound_rows[0] < 200, "rows normalised by e^(−m): {bound_rows:?}");
    }
}
