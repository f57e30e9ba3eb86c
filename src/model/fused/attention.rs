//! Scaled dot-product attention over a packed qkv tensor as one op with a hand-written
//! backward that recomputes the attention matrix.
//!
//! **What.** Per batch element and head, with q, k, v (N × dh) read straight out of the qkv
//! projection's output (B, N, 3·H·dh, i.e. (B, N, 3, H, dh)): P = softmax(q kᵀ/√dh) row by
//! row, o = P v, written as (B, N, H·dh) — the layout the output projection reads, so neither
//! the three head transposes nor the output's transpose are copied, and the graph keeps qkv,
//! o and one log-sum-exp per row instead of the scores, the softmax and the copies.
//!
//! The softmax is computed in the op (max-shifted, as candle's `softmax_last_dim`, which has
//! no backward of its own).
//!
//! **Backward** (the standard attention gradient, as FlashAttention's): P is recomputed from
//! q, k and the saved log-sum-exp; ∂v = Pᵀ ∂o, ∂P = ∂o vᵀ, ∂S = P ∘ (∂P − rowsum(∂o ∘ o)),
//! ∂q = ∂S k/√dh, ∂k = ∂Sᵀ q/√dh. Heads run in parallel, each product through `gemm`.

use super::math::{exp, lanewise, vectorised};
use super::packed::{matmul_new, Packed, View};
use super::{values, with_values};
use candle_core::D;
use candle_core::{bail, CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use std::sync::OnceLock;

/// Attention over qkv (B, N, 3·H·dh) — a qkv linear layer's output, each token's q, k and v
/// of every head side by side ([q | k | v], each H heads of dh) — with `heads` heads:
/// (B, N, H·dh), each token's heads side by side, the layout the output projection reads.
/// Taking and giving the linear layers' own layouts keeps reshapes (each a node of the
/// autograd graph, whose gradient candle accumulates into a zero tensor) out of the block.
/// f32 on the CPU runs the fused op; other devices and dtypes the composed form.
pub fn attention(qkv: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, s, dh) = head_width(qkv, heads)?;
    if !super::fusable(&[qkv]) {
        return composed(qkv, heads);
    }
    qkv.contiguous()?.apply_op1(Attention { p: Packed { b, s, nh: heads }, dh, lse: OnceLock::new() })
}

/// (B, N, dh) of qkv (B, N, 3·heads·dh), or the error naming its shape.
fn head_width(qkv: &Tensor, heads: usize) -> Result<(usize, usize, usize)> {
    let (b, n, width) = qkv.dims3()?;
    if heads == 0 || width % (3 * heads) != 0 {
        bail!("attention: qkv {:?} must be (B, N, 3·{heads}·dh)", qkv.dims());
    }
    Ok((b, n, width / (3 * heads)))
}

/// The same function from candle's ops (the fallback and the tests' reference).
pub fn composed(qkv: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, dh) = head_width(qkv, heads)?;
    let d = heads * dh;
    let heads = qkv.reshape((b, n, 3, heads, dh))?.permute((2, 0, 3, 1, 4))?; // (3, B, H, N, dh)
    let (q, k, v) = (heads.get(0)?.contiguous()?, heads.get(1)?.contiguous()?, heads.get(2)?.contiguous()?);
    let scores = (q.matmul(&k.t()?)? / (dh as f64).sqrt())?;
    let e = scores.broadcast_sub(&scores.max_keepdim(D::Minus1)?.detach())?.exp()?;
    let att = e.broadcast_div(&e.sum_keepdim(D::Minus1)?)?;
    att.matmul(&v)?.transpose(1, 2)?.reshape((b, n, d))
}

vectorised! {
    /// Each row of the scores `s` (rows of `lse.len()`) to its softmax in place (max-shifted),
    /// and the row's log-sum-exp into `lse`.
    fn softmax_rows(s: &mut [f32], lse: &mut [f32]) {
        for (row, l) in s.chunks_mut(lse.len().max(1)).zip(lse.iter_mut()) {
            let max = lanewise(row, f32::NEG_INFINITY, f32::max);
            row.iter_mut().for_each(|v| *v = exp(*v - max));
            let sum = lanewise(row, 0.0, |a, b| a + b);
            row.iter_mut().for_each(|v| *v /= sum);
            *l = max + sum.ln();
        }
    }
}

vectorised! {
    /// The scores `s` (rows of `lse.len()`) back to the softmax in place, from each row's
    /// saved log-sum-exp.
    fn probabilities(s: &mut [f32], lse: &[f32]) {
        for (row, l) in s.chunks_mut(lse.len().max(1)).zip(lse) {
            row.iter_mut().for_each(|v| *v = exp(*v - l));
        }
    }
}

vectorised! {
    /// ∂S = P ∘ (∂P − rowsum(∂o ∘ o)) in place of ∂P (`ds`, n × n), from P (`p`) and one head's
    /// output o and its gradient ∂o (n × dh each, read where they lie).
    fn score_gradients(ds: &mut [f32], p: &[f32], o: View, dout: View, n: usize) {
        for (i, (dsr, pr)) in ds.chunks_mut(n.max(1)).zip(p.chunks(n.max(1))).enumerate() {
            let d: f32 = o.row(i).iter().zip(dout.row(i)).map(|(a, b)| a * b).sum();
            dsr.iter_mut().zip(pr).for_each(|(x, p)| *x = p * (*x - d));
        }
    }
}

/// The fused op; the forward pass leaves every head's per-row log-sum-exp in `lse`.
struct Attention {
    p: Packed,
    dh: usize,
    lse: OnceLock<Vec<Vec<f32>>>,
}

impl Attention {
    fn scale(&self) -> f32 {
        1.0 / (self.dh as f32).sqrt()
    }

    /// One head's q, k, v (N × dh each), where they lie in the packed qkv tensor (no copies).
    fn head<'a>(&self, qkv: &'a [f32], head: usize) -> [View<'a>; 3] {
        [0, 1, 2].map(|part| self.p.view(qkv, 3, self.dh, head, part))
    }

    /// The scores q kᵀ/√dh (N × N).
    fn scores(&self, q: View, k: View) -> Vec<f32> {
        matmul_new(self.scale(), q, k.t())
    }
}

impl CustomOp1 for Attention {
    fn name(&self) -> &'static str {
        "attention"
    }

    fn cpu_fwd(&self, st: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let qkv = values(st, l)?;
        let (n, dh) = (self.p.s, self.dh);
        let head = |head| {
            let [q, k, v] = self.head(qkv, head);
            let mut s = self.scores(q, k);
            let mut lse = vec![0f32; n];
            softmax_rows(&mut s, &mut lse);
            (matmul_new(1.0, View::new(&s, n, n), v), lse)
        };
        let (out, heads) = self.p.map_heads(1, dh, head, |(o, _), _| &o[..]);
        let _ = self.lse.set(heads.into_iter().map(|(_, lse)| lse).collect());
        Ok((CpuStorage::F32(out), Shape::from((self.p.b, n, self.p.nh * dh))))
    }

    fn bwd(&self, qkv: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let Some(lses) = self.lse.get() else { bail!("attention: backward before forward") };
        let grad = grad.contiguous()?;
        let (n, dh) = (self.p.s, self.dh);
        let dqkv = with_values(qkv, |qkv| {
            with_values(res, |o| {
                with_values(&grad, |g| {
                    let head = |head| {
                        let [q, k, v] = self.head(qkv, head);
                        let (oh, dout) = (self.p.view(o, 1, dh, head, 0), self.p.view(g, 1, dh, head, 0));
                        // P recomputed from the scores and the saved log-sum-exp.
                        let mut pm = self.scores(q, k);
                        probabilities(&mut pm, &lses[head]);
                        let dv = matmul_new(1.0, View::new(&pm, n, n).t(), dout);
                        let mut ds = matmul_new(1.0, dout, v.t());
                        score_gradients(&mut ds, &pm, oh, dout, n);
                        let dq = matmul_new(self.scale(), View::new(&ds, n, n), k);
                        let dk = matmul_new(self.scale(), View::new(&ds, n, n).t(), q);
                        [dq, dk, dv]
                    };
                    Ok(self.p.map_heads(3, dh, head, |g: &[Vec<f32>; 3], part| &g[part][..]).0)
                })
            })
        })?;
        Ok(Some(Tensor::from_vec(dqkv, qkv.shape(), qkv.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    #[test]
    fn equals_the_composed_attention_with_its_gradients() {
        // (B, N, H, dh): one token, one head, N not a power of two, large scores.
        for (n, (dims, std)) in [([2usize, 7, 3, 4], 1.0f32), ([1, 1, 1, 8], 1.0), ([2, 13, 2, 6], 3.0), ([1, 33, 1, 16], 1.0)].into_iter().enumerate() {
            let [b, s, h, dh] = dims;
            let qkv = normal(&[b, s, 3 * h * dh], std, 0.0, 150 + n as u64);
            let w = normal(&[b, s, h * dh], 1.0, 0.0, 160 + n as u64);
            check::against_composed(&|t| attention(&t[0], h).unwrap(), &|t| composed(&t[0], h).unwrap(), std::slice::from_ref(&qkv), &w, 16, &format!("{dims:?}"));
        }
    }

    #[test]
    fn one_key_gives_its_value_and_equal_scores_the_mean() {
        let dev = candle_core::Device::Cpu;
        // Two tokens, one head, dh 1, equal keys: each output is the mean of the values.
        let qkv = Tensor::new(&[1f32, 1.0, 2.0, 3.0, 1.0, 6.0], &dev).unwrap().reshape((1, 2, 3)).unwrap();
        let o = attention(&qkv, 1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(o.iter().all(|v| (v - 4.0).abs() < 1e-6), "{o:?}");
        assert!(attention(&Tensor::zeros((1, 2, 4), candle_core::DType::F32, &dev).unwrap(), 1).is_err());
        assert!(attention(&qkv, 0).is_err());
    }
}
