//! CORAL (Sun & Saenko, "Deep CORAL", ECCV workshops 2016): the squared Frobenius
//! distance between the covariance matrices of a descriptor over the source batch and over
//! the target batch, ℓ = ‖C_s − C_t‖²_F / (4 d²), where C = (X − x̄)ᵀ(X − x̄) / (n − 1) for
//! a batch X of n descriptors of width d. It aligns the second-order statistics of the
//! two domains without a classifier; the classification loss keeps the features
//! discriminative.

use super::align::FeatureAligner;
use crate::model::{ModelError, Output};
use crate::train::metric::Descriptor;
use candle_core::Tensor;

/// The CORAL term on a descriptor.
pub struct Coral {
    /// The descriptor aligned.
    pub on: Descriptor,
}

/// The covariance (d, d) of the rows of `x` (n, d), with n − 1 in the denominator.
pub fn covariance(x: &Tensor) -> Result<Tensor, ModelError> {
    let n = x.dim(0)?;
    let centred = x.broadcast_sub(&x.mean_keepdim(0)?)?;
    Ok((centred.t()?.matmul(&centred)? / (n.max(2) - 1) as f64)?)
}

/// ‖cov(source) − cov(target)‖²_F / (4 d²) for descriptors (n, d) and (m, d).
pub fn coral_loss(source: &Tensor, target: &Tensor) -> Result<Tensor, ModelError> {
    let d = source.dim(1)?;
    let diff = (covariance(source)? - covariance(target)?)?;
    Ok((diff.sqr()?.sum_all()? / (4.0 * (d * d) as f64))?)
}

impl FeatureAligner for Coral {
    fn loss(&self, source: &Output, target: &Output, _progress: f64) -> Result<Option<Tensor>, ModelError> {
        Ok(Some(coral_loss(&self.on.of(source)?, &self.on.of(target)?)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    #[test]
    fn covariance_and_loss_by_hand() {
        // Rows (0, 0), (2, 0), (0, 2), (2, 2): mean (1, 1), covariance diag(4/3, 4/3).
        let x = Tensor::new(&[[0f64, 0.0], [2.0, 0.0], [0.0, 2.0], [2.0, 2.0]], &Device::Cpu).unwrap();
        let c = covariance(&x).unwrap().to_vec2::<f64>().unwrap();
        assert!((c[0][0] - 4.0 / 3.0).abs() < 1e-12 && c[0][1].abs() < 1e-12 && (c[1][1] - 4.0 / 3.0).abs() < 1e-12, "{c:?}");
        // Target: the same rows scaled by 2 (covariance diag(16/3, 16/3)): ‖diff‖² = 2·4² = 32, / (4·4) = 2.
        let y = (&x * 2.0).unwrap();
        let l = coral_loss(&x, &y).unwrap().to_scalar::<f64>().unwrap();
        assert!((l - 2.0).abs() < 1e-12, "{l}");
        // Equal covariances (a shifted copy): zero.
        let shifted = (&x + 5.0).unwrap();
        assert!(coral_loss(&x, &shifted).unwrap().to_scalar::<f64>().unwrap().abs() < 1e-12);
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let device = Device::Cpu;
        let s = Var::from_tensor(&Tensor::randn(0f64, 1.0, (6, 3), &device).unwrap()).unwrap();
        let t = Tensor::randn(0.5f64, 2.0, (5, 3), &device).unwrap();
        let g = coral_loss(s.as_tensor(), &t).unwrap().backward().unwrap().get(s.as_tensor()).unwrap().to_vec2::<f64>().unwrap();
        let base = s.as_tensor().to_vec2::<f64>().unwrap();
        let eps = 1e-6;
        for i in 0..6 {
            for j in 0..3 {
                let at = |delta: f64| {
                    let mut v = base.clone();
                    v[i][j] += delta;
                    coral_loss(&Tensor::new(v, &device).unwrap(), &t).unwrap().to_scalar::<f64>().unwrap()
                };
                let fd = (at(eps) - at(-eps)) / (2.0 * eps);
                assert!((fd - g[i][j]).abs() <= 1e-6 * (1.0 + fd.abs()), "({i}, {j}): analytic {} vs finite differences {fd}", g[i][j]);
            }
        }
        assert_eq!(s.dtype(), DType::F64);
    }
}
