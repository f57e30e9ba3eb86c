//! The mLSTM cell of Vision-LSTM in its stabilised parallel form (what the model
//! computes) and its recurrent form (a step-by-step oracle for tests).
//!
//! Shapes: q, k, v (B, NH, S, DH); input and forget pre-activations ĩ, f̃ (B, NH, S).

use super::ops::{log_sigmoid, lower_ones};
use candle_core::{Result, Tensor, D};

/// A large finite negative used for masked (s > t) log-decay entries.
const MASKED: f64 = -1e30;

/// The stabilised parallel mLSTM: for every query t, h_t = Σ_s C_ts / (n_t + 1e-6) · v_s
/// with C_ts = (q_t·k_s/√DH)·exp(log D_ts − m_t), log D_ts = F_t − F_s + ĩ_s (s ≤ t),
/// m_t = max_s log D_ts, n_t = max(|Σ_s C_ts|, exp(−m_t)), F_t = Σ_{r≤t} log σ(f̃_r).
///
/// Computed with fewer S×S tensors than the formula suggests: with a_s = ĩ_s − F_s,
/// log D_ts − m_t = a_s − M_t where M_t = max_{s≤t} a_s (a prefix maximum, O(S)), and
/// m_t = F_t + M_t. M_t is computed without a gradient: it is a common factor of row t of
/// C and of exp(−m_t), so it cancels in h (up to the 1e-6) whichever branch of n is
/// taken; F_t keeps its gradient, as it survives in the exp(−m_t) branch. The division by n is
/// applied after the product with v (per row, not per S×S entry).
pub fn parallel(q: &Tensor, k: &Tensor, v: &Tensor, igate: &Tensor, fgate: &Tensor) -> Result<Tensor> {
    let (b, nh, s, dh) = q.dims4()?;
    let dev = q.device();
    let tri = lower_ones(s, dev)?; // tri[t, r] = 1 for r ≤ t
    let logf = log_sigmoid(fgate)?;
    let f_cum = logf.broadcast_matmul(&tri.t()?)?; // F (B, NH, S)
    let a = (igate - &f_cum)?; // a_s = ĩ_s − F_s
    let prefix_max = {
        let values = a.detach().flatten_all()?.to_vec1::<f32>()?;
        let mut out = Vec::with_capacity(values.len());
        for row in values.chunks(s) {
            let mut m = f32::NEG_INFINITY;
            out.extend(row.iter().map(|v| {
                m = m.max(*v);
                m
            }));
        }
        Tensor::from_vec(out, (b, nh, s), dev)?
    };
    let m = (&f_cum + &prefix_max)?; // m_t = F_t + M_t
    // exp(a_s − M_t) for s ≤ t (always ≤ 1), zero above the diagonal. The exponent is
    // clamped to [−60, 1]: e^−60 ≈ 9e−27 is far below anything that matters, and it keeps
    // denormal floats out of the product with v (measured: denormals made that matmul
    // 15× slower); above the diagonal the clamp prevents inf · 0. The upper bound is 1, not
    // 0: on and below the diagonal the exponent is ≤ 0, and is exactly 0 where s is the
    // prefix maximum, where a bound of 0 would tie and candle's `minimum` would halve the
    // gradient (measured: ∂ĩ off by up to 50 %, against finite differences).
    let decay = (a.unsqueeze(2)?.broadcast_sub(&prefix_max.unsqueeze(D::Minus1)?)?.clamp(-60f32, 1f32)?.exp()?.broadcast_mul(&tri))?;
    let scores = (q.matmul(&k.t()?)? * (1.0 / (dh as f64).sqrt()))?;
    let c = (scores * decay)?;
    let n = c.sum_keepdim(D::Minus1)?.abs()?.maximum(&m.neg()?.exp()?.unsqueeze(D::Minus1)?)?;
    c.matmul(v)?.broadcast_div(&(n + 1e-6)?)
}

/// The recurrent mLSTM, one step at a time (tests compare it with [`parallel`]).
pub fn recurrent(q: &Tensor, k: &Tensor, v: &Tensor, igate: &Tensor, fgate: &Tensor) -> Result<Tensor> {
    let (b, nh, s, dh) = q.dims4()?;
    let dev = q.device();
    let scale = 1.0 / (dh as f64).sqrt();
    let mut c = Tensor::zeros((b, nh, dh, dh), q.dtype(), dev)?;
    let mut n = Tensor::zeros((b, nh, dh, 1), q.dtype(), dev)?;
    // m₀ = −∞, so that m_t = max_s log D_ts exactly as in the parallel form.
    let mut m = (Tensor::ones((b, nh, 1, 1), q.dtype(), dev)? * MASKED)?;
    let logf_all = log_sigmoid(fgate)?;
    let mut out = Vec::with_capacity(s);
    for t in 0..s {
        let qt = q.narrow(2, t, 1)?.transpose(2, 3)?; // (B, NH, DH, 1)
        let kt = (k.narrow(2, t, 1)?.transpose(2, 3)? * scale)?;
        let vt = v.narrow(2, t, 1)?; // (B, NH, 1, DH)
        let logf = logf_all.narrow(2, t, 1)?.unsqueeze(D::Minus1)?; // (B, NH, 1, 1)
        let it = igate.narrow(2, t, 1)?.unsqueeze(D::Minus1)?;
        let m_new = (logf.clone() + &m)?.maximum(&it)?;
        let f = (logf + &m)?.sub(&m_new)?.exp()?;
        let i = it.sub(&m_new)?.exp()?;
        c = (c.broadcast_mul(&f)? + kt.matmul(&vt)?.broadcast_mul(&i)?)?;
        n = (n.broadcast_mul(&f)? + kt.broadcast_mul(&i)?)?;
        m = m_new;
        let num = qt.transpose(2, 3)?.matmul(&c)?; // (B, NH, 1, DH)
        let den = qt.transpose(2, 3)?.matmul(&n)?.abs()?.maximum(&m.neg()?.exp()?)?; // (B, NH, 1, 1)
        out.push(num.broadcast_div(&(den + 1e-6)?)?);
    }
    Tensor::cat(&out, 2)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::Device;

    /// Seeded normal values (candle's `randn` is not seedable on the CPU).
    pub(crate) fn normal(shape: &[usize], std: f32, mean: f32, seed: u64) -> Tensor {
        use rand::SeedableRng;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| mean + std * crate::dataset::rng::standard_normal(&mut rng)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn parallel_equals_recurrent_step_by_step() {
        let (b, nh, s, dh) = (2, 4, 13, 8);
        let mut worst = 0f32;
        for seed in 0..40 {
            let q = normal(&[b, nh, s, dh], 1.0, 0.0, 5 * seed);
            let k = normal(&[b, nh, s, dh], 1.0, 0.0, 5 * seed + 1);
            let v = normal(&[b, nh, s, dh], 1.0, 0.0, 5 * seed + 2);
            let i = normal(&[b, nh, s], 2.0, 0.0, 5 * seed + 3);
            let f = normal(&[b, nh, s], 2.0, 2.0, 5 * seed + 4);
            let p = parallel(&q, &k, &v, &i, &f).unwrap();
            let r = recurrent(&q, &k, &v, &i, &f).unwrap();
            // Relative to the output's scale: h can be large where n is small.
            let scale = r.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().max(1.0);
            let diff = (p - r).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() / scale;
            worst = worst.max(diff);
        }
        assert!(worst <= 1e-4, "max |parallel − recurrent| / max(|h|, 1) = {worst} over 40 seeds");
    }
}
