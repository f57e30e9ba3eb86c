//! Global response normalisation (ConvNeXt V2) on channels-last activations as one op with a
//! hand-written, threaded backward.
//!
//! **What.** Per image b and channel c: g_bc = ‖x[b, ·, ·, c]‖₂ over the H·W pixels,
//! n_bc = g_bc / (mean_c g_b· + 10⁻⁶), and y = γ_c · x · n_bc + β_c + x (timm's `GlobalResponseNorm`).
//!
//! **Backward.** With s_bc = Σ_pixels ∂y · x and a_bc = γ_c s_bc (∂L/∂n_bc), m_b = mean_c g_bc + 10⁻⁶:
//! ∂L/∂g_bd = a_bd/m_b − Σ_c a_bc g_bc / (C m_b²), and
//! ∂x = ∂y · (γ_c n_bc + 1) + ∂L/∂g_bc · x / g_bc (zero where g_bc = 0, as x is);
//! ∂γ_c = Σ_b n_bc s_bc, ∂β_c = Σ ∂y. The per-image sums run one image per task, in pixel
//! order. The composed form reduced over the two image axes and summed both parameters'
//! gradients through candle's single-threaded strided reductions: over a quarter of
//! ConvNeXt-Atto's training step.

use super::{fusable, values, with_values};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

/// The constant added to the mean response.
const EPS: f32 = 1e-6;

/// GRN of channels-last x (B, H, W, C) with γ and β of C values each (any shape, e.g.
/// timm's (1, 1, 1, C)). f32 on the CPU runs the fused op; other devices and dtypes the
/// composed form.
pub fn grn(x: &Tensor, gamma: &Tensor, beta: &Tensor) -> Result<Tensor> {
    let (_, h, w, c) = x.dims4()?;
    if gamma.elem_count() != c || beta.elem_count() != c {
        bail!("grn: x {:?} (B, H, W, C) needs γ and β of C values, got {:?}, {:?}", x.dims(), gamma.dims(), beta.dims());
    }
    if !fusable(&[x, gamma, beta]) {
        return composed(x, gamma, beta);
    }
    x.contiguous()?.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, Grn { pixels: h * w, c })
}

/// The same function from candle's ops (the fallback and the tests' reference).
pub fn composed(x: &Tensor, gamma: &Tensor, beta: &Tensor) -> Result<Tensor> {
    let c = x.dim(D::Minus1)?;
    let (gamma, beta) = (gamma.reshape((1, 1, 1, c))?, beta.reshape((1, 1, 1, c))?);
    let g = x.sqr()?.sum_keepdim(1)?.sum_keepdim(2)?.sqrt()?; // (B, 1, 1, C)
    let n = g.broadcast_div(&(g.mean_keepdim(D::Minus1)? + EPS as f64)?)?;
    x.broadcast_mul(&n)?.broadcast_mul(&gamma)?.broadcast_add(&beta)? + x
}

/// The fused op over one activation shape.
struct Grn {
    pixels: usize,
    c: usize,
}

impl Grn {
    /// One image's (pixels × C) per-channel norms g and normalised responses n, and the
    /// mean m + ε.
    fn norms(&self, x: &[f32]) -> (Vec<f32>, Vec<f32>, f32) {
        let mut g = vec![0f32; self.c];
        for row in x.chunks(self.c) {
            g.iter_mut().zip(row).for_each(|(a, v)| *a += v * v);
        }
        g.iter_mut().for_each(|v| *v = v.sqrt());
        let m = g.iter().sum::<f32>() / self.c as f32 + EPS;
        let n = g.iter().map(|v| v / m).collect();
        (g, n, m)
    }
}

impl CustomOp3 for Grn {
    fn name(&self) -> &'static str {
        "grn"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, gamma, beta) = (values(s1, l1)?, values(s2, l2)?, values(s3, l3)?);
        let image = self.pixels * self.c;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(image).zip(x.par_chunks(image)).for_each(|(yi, xi)| {
            let (_, n, _) = self.norms(xi);
            let scale: Vec<f32> = gamma.iter().zip(&n).map(|(g, n)| g * n + 1.0).collect();
            for (yr, xr) in yi.chunks_mut(self.c).zip(xi.chunks(self.c)) {
                for (((o, v), s), bt) in yr.iter_mut().zip(xr).zip(&scale).zip(beta) {
                    *o = v * s + bt;
                }
            }
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, gamma: &Tensor, beta: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (c, image) = (self.c, self.pixels * self.c);
        let (dx, dgamma, dbeta) = with_values(x, |x| {
            with_values(gamma, |gamma| {
                with_values(&grad, |dy| {
                    let mut dx = vec![0f32; x.len()];
                    // Per image: ∂x, and that image's shares of ∂γ (n·s) and ∂β (Σ ∂y).
                    let shares: Vec<(Vec<f32>, Vec<f32>)> = dx
                        .par_chunks_mut(image)
                        .zip(x.par_chunks(image).zip(dy.par_chunks(image)))
                        .map(|(dxi, (xi, dyi))| {
                            let (g, n, m) = self.norms(xi);
                            let (mut s, mut t) = (vec![0f32; c], vec![0f32; c]);
                            for (xr, dr) in xi.chunks(c).zip(dyi.chunks(c)) {
                                for (((sv, tv), xv), dv) in s.iter_mut().zip(t.iter_mut()).zip(xr).zip(dr) {
                                    *sv += dv * xv;
                                    *tv += dv;
                                }
                            }
                            let a: Vec<f32> = gamma.iter().zip(&s).map(|(g, s)| g * s).collect();
                            let mean_term = a.iter().zip(&g).map(|(a, g)| a * g).sum::<f32>() / (c as f32 * m * m);
                            // ∂L/∂g / g per channel (0 where the channel is all zeros).
                            let through: Vec<f32> = a.iter().zip(&g).map(|(a, g)| if *g > 0.0 { (a / m - mean_term) / g } else { 0.0 }).collect();
                            let direct: Vec<f32> = gamma.iter().zip(&n).map(|(g, n)| g * n + 1.0).collect();
                            for ((o, xr), dr) in dxi.chunks_mut(c).zip(xi.chunks(c)).zip(dyi.chunks(c)) {
                                for ((((o, xv), dv), d), th) in o.iter_mut().zip(xr).zip(dr).zip(&direct).zip(&through) {
                                    *o = dv * d + th * xv;
                                }
                            }
                            (n.iter().zip(&s).map(|(n, s)| n * s).collect(), t)
                        })
                        .collect();
                    let (mut dgamma, mut dbeta) = (vec![0f32; c], vec![0f32; c]);
                    for (dg, db) in &shares {
                        dgamma.iter_mut().zip(dg).for_each(|(a, v)| *a += v);
                        dbeta.iter_mut().zip(db).for_each(|(a, v)| *a += v);
                    }
                    Ok((dx, dgamma, dbeta))
                })
            })
        })?;
        let dev = x.device();
        Ok((Some(Tensor::from_vec(dx, x.shape(), dev)?), Some(Tensor::from_vec(dgamma, gamma.shape(), dev)?), Some(Tensor::from_vec(dbeta, beta.shape(), dev)?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::fused::check;
    use crate::model::mlstm::tests::normal;

    #[test]
    fn equals_the_composed_normalisation_with_its_gradients() {
        // One pixel, one channel, odd sizes.
        for (n, dims) in [[2usize, 3, 4, 5], [1, 1, 1, 3], [3, 2, 5, 1], [2, 7, 3, 8]].iter().enumerate() {
            let seed = 80 + 10 * n as u64;
            let c = dims[3];
            let x = normal(dims, 1.0, 0.1, seed);
            let gamma = normal(&[1, 1, 1, c], 0.5, 0.2, seed + 1);
            let beta = normal(&[1, 1, 1, c], 0.5, 0.0, seed + 2);
            let out = normal(dims, 1.0, 0.0, seed + 3);
            check::against_composed(&|t| grn(&t[0], &t[1], &t[2]).unwrap(), &|t| composed(&t[0], &t[1], &t[2]).unwrap(), &[x, gamma, beta], &out, 12, &format!("grn {dims:?}"));
        }
    }

    #[test]
    fn normalises_by_hand() {
        // One image of two pixels, two channels: norms 5 and 0 → mean 2.5, n = (2, 0) (up to
        // ε); γ = (1, 1), β = (0.5, 0.5): y = x·(1 + n) + 0.5.
        let dev = candle_core::Device::Cpu;
        let x = Tensor::new(&[[[[3f32, 0.0], [4.0, 0.0]]]], &dev).unwrap();
        let p = |v: f32| Tensor::new(&[[[[v, v]]]], &dev).unwrap();
        let y: Vec<f32> = grn(&x, &p(1.0), &p(0.5)).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        for (a, b) in y.iter().zip([3.0 * 3.0 + 0.5, 0.5, 4.0 * 3.0 + 0.5, 0.5]) {
            assert!((a - b).abs() < 1e-4, "{y:?}");
        }
        // The all-zero channel's gradient is ∂y (n = 0, the norm's subgradient 0), where the
        // composed form's square root gives NaN.
        let v = candle_core::Var::from_tensor(&x).unwrap();
        let g = grn(v.as_tensor(), &p(1.0), &p(0.5)).unwrap().sum_all().unwrap().backward().unwrap();
        let dx: Vec<f32> = g.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!((dx[1] - 1.0).abs() < 1e-6 && (dx[3] - 1.0).abs() < 1e-6, "{dx:?}");
    }
}
