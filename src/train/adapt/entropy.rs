//! Entropy minimisation (Grandvalet & Bengio 2005; as a domain-adaptation term e.g. Long et
//! al. 2016, Vu et al. 2019): the mean Shannon entropy of the class distribution the model
//! predicts for the target frames, H = −(1/n) Σ_i Σ_c p_ic log p_ic. Lowering it pushes the
//! decision boundaries away from the target frames, so that each real frame is assigned
//! confidently to one place; it helps when the source classifier is already mostly right
//! on the target and can entrench its errors when it is not.

use super::align::FeatureAligner;
use crate::model::{ModelError, Output};
use candle_core::{Tensor, D};

/// The entropy term on the target's logits.
pub struct Entropy;

/// The mean entropy (nats) of the softmax of `logits` (n, classes).
pub fn mean_entropy(logits: &Tensor) -> Result<Tensor, ModelError> {
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    Ok((logp.exp()? * &logp)?.sum(D::Minus1)?.mean_all()?.neg()?)
}

impl FeatureAligner for Entropy {
    fn loss(&self, _source: &Output, target: &Output, _progress: f64) -> Result<Option<Tensor>, ModelError> {
        Ok(Some(mean_entropy(&target.logits)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn entropy_by_hand_and_its_gradient_sharpens() {
        let device = Device::Cpu;
        // Uniform over 4 classes: ln 4; a near one-hot row: near 0. Mean (ln 4 + ~0) / 2.
        let logits = Var::from_tensor(&Tensor::new(&[[0f32, 0.0, 0.0, 0.0], [20.0, 0.0, 0.0, 0.0]], &device).unwrap()).unwrap();
        let h = mean_entropy(logits.as_tensor()).unwrap();
        assert!((f64::from(h.to_scalar::<f32>().unwrap()) - 4f64.ln() / 2.0).abs() < 1e-5, "{h}");
        // A row (1, 0): p = (e/(1+e), 1/(1+e)); a descent step makes it more confident.
        let two = Var::from_tensor(&Tensor::new(&[[1f32, 0.0]], &device).unwrap()).unwrap();
        let h0 = mean_entropy(two.as_tensor()).unwrap();
        let p = 1f64.exp() / (1.0 + 1f64.exp());
        let want = -(p * p.ln() + (1.0 - p) * (1.0 - p).ln());
        assert!((f64::from(h0.to_scalar::<f32>().unwrap()) - want).abs() < 1e-6);
        let g = h0.backward().unwrap().get(two.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        assert!(g[0][0] < 0.0 && g[0][1] > 0.0, "descent raises the larger logit: {g:?}");
    }
}
