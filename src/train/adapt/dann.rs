//! DANN (Ganin et al., "Domain-adversarial training of neural networks", JMLR 2016): a
//! small domain classifier (descriptor → 64 → ReLU → 1) learns to tell renders (label 0)
//! from target frames (label 1) with a logistic loss, and reaches the features through a
//! gradient-reversal layer: the identity going forward, −λ times the gradient going back,
//! so that the features are trained to make the domains indistinguishable while the head
//! stays a good classifier. λ follows the paper's schedule, λ = 2 / (1 + e^(−10 p)) − 1 over
//! the training progress p, starting at 0 while the classifier is still random.

use super::align::FeatureAligner;
use crate::model::params::Init;
use crate::model::{ModelError, Output, Params};
use crate::train::metric::Descriptor;
use candle_core::{Device, Tensor};

/// Hidden width of the domain classifier.
pub const HIDDEN: usize = 64;

/// The gradient-reversal layer: `x` going forward (exactly), −λ · gradient going back.
/// Written as x̂ + (x − x̂)·(−λ) with x̂ = x detached: x − x̂ is exactly zero, so the value is
/// x̂ bit for bit, and only the second term carries a gradient. Runs on any device.
pub fn reverse_gradient(x: &Tensor, lambda: f64) -> Result<Tensor, ModelError> {
    let fixed = x.detach();
    Ok((&fixed + ((x - &fixed)? * -lambda)?)?)
}

/// Ganin et al.'s λ at training progress `p` (0 to 1).
pub fn lambda(p: f64) -> f64 {
    2.0 / (1.0 + (-10.0 * p.clamp(0.0, 1.0)).exp()) - 1.0
}

/// log(1 + eˣ), computed stably as max(x, 0) + log(1 + e^(−|x|)).
fn softplus(x: &Tensor) -> Result<Tensor, ModelError> {
    Ok((x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?)
}

/// The DANN term: its domain classifier and the descriptor it reads.
pub struct Dann {
    params: Params,
    on: Descriptor,
}

impl Dann {
    /// A domain classifier for descriptors of width `features`, initialised from `seed`.
    pub fn new(features: usize, on: Descriptor, seed: u64, device: &Device) -> Result<Self, ModelError> {
        let mut params = Params::new(seed ^ 0xda77, device);
        let a = 1.0 / (features as f32).sqrt();
        params.make("align.domain.0.weight", &[HIDDEN, features], Init::Uniform(a))?;
        params.make("align.domain.0.bias", &[HIDDEN], Init::Uniform(a))?;
        let b = 1.0 / (HIDDEN as f32).sqrt();
        params.make("align.domain.2.weight", &[1, HIDDEN], Init::Uniform(b))?;
        params.make("align.domain.2.bias", &[1], Init::Uniform(b))?;
        Ok(Dann { params, on })
    }

    /// The classifier's logit (n, 1) that a descriptor (n, features) is a target frame.
    pub fn domain_logit(&self, x: &Tensor) -> Result<Tensor, ModelError> {
        let g = |n: &str| self.params.get(&format!("align.domain.{n}"));
        let h = crate::model::ops::linear(x, &g("0.weight")?, Some(&g("0.bias")?))?.relu()?;
        Ok(crate::model::ops::linear(&h, &g("2.weight")?, Some(&g("2.bias")?))?)
    }

    /// The domain loss of source and target descriptors through the reversal at `lambda`:
    /// the mean of the two domains' logistic losses.
    pub fn domain_loss(&self, source: &Tensor, target: &Tensor, lambda: f64) -> Result<Tensor, ModelError> {
        let zs = self.domain_logit(&reverse_gradient(source, lambda)?)?;
        let zt = self.domain_logit(&reverse_gradient(target, lambda)?)?;
        // Source label 0: −log(1 − σ(z)) = softplus(z); target label 1: softplus(−z).
        Ok(((softplus(&zs)?.mean_all()? + softplus(&zt.neg()?)?.mean_all()?)? * 0.5)?)
    }
}

impl FeatureAligner for Dann {
    fn params(&self) -> Option<&Params> {
        Some(&self.params)
    }

    fn params_mut(&mut self) -> Option<&mut Params> {
        Some(&mut self.params)
    }

    fn loss(&self, source: &Output, target: &Output, progress: f64) -> Result<Option<Tensor>, ModelError> {
        Ok(Some(self.domain_loss(&self.on.of(source)?, &self.on.of(target)?, lambda(progress))?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    #[test]
    fn reversal_keeps_the_value_and_flips_the_gradient() {
        let device = Device::Cpu;
        let x = Var::from_tensor(&Tensor::new(&[0.3f32, -1.7, 2.5e-7, 1e6], &device).unwrap()).unwrap();
        let w = Tensor::new(&[1f32, 2.0, 3.0, 4.0], &device).unwrap();
        let y = reverse_gradient(x.as_tensor(), 0.5).unwrap();
        assert_eq!(y.to_vec1::<f32>().unwrap(), x.as_tensor().to_vec1::<f32>().unwrap(), "forward: the identity, bit for bit");
        // d/dx Σ w·y = −0.5 w; without the layer it would be +w.
        let g = (y * &w).unwrap().sum_all().unwrap().backward().unwrap().get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(g, vec![-0.5, -1.0, -1.5, -2.0]);
        assert_eq!((lambda(0.0), (lambda(1.0) - 0.999_909).abs() < 1e-5), (0.0, true));
    }

    #[test]
    fn the_classifier_learns_the_domains_while_the_features_are_pushed_the_other_way() {
        let device = Device::Cpu;
        let d = Dann::new(2, Descriptor::Embedding, 3, &device).unwrap();
        // Source near (1, 0), target near (−1, 0).
        let src = Var::from_tensor(&Tensor::new(&[[1f32, 0.1], [0.9, -0.1]], &device).unwrap()).unwrap();
        let tgt = Tensor::new(&[[-1f32, 0.0], [-1.1, 0.1]], &device).unwrap();
        let l = d.domain_loss(src.as_tensor(), &tgt, 1.0).unwrap();
        let grads = l.backward().unwrap();
        // Every classifier parameter gets the loss's own gradient (not reversed): a step
        // of plain descent on them lowers the loss.
        let stepped = Dann::new(2, Descriptor::Embedding, 3, &device).unwrap();
        for (name, var) in d.params.all() {
            let g = grads.get(var.as_tensor()).expect("classifier gradient");
            stepped.params.set(name, &(var.as_tensor() - (g * 0.5).unwrap()).unwrap()).unwrap();
        }
        let l_stepped = stepped.domain_loss(src.as_tensor(), &tgt, 1.0).unwrap().to_scalar::<f32>().unwrap();
        assert!(l_stepped < l.to_scalar::<f32>().unwrap());
        // The features' gradient is the reversed one: a descent step on them raises the
        // classifier's loss (the domains become harder to tell apart).
        let gs = grads.get(src.as_tensor()).unwrap();
        let moved = (src.as_tensor() - (gs * 0.5).unwrap()).unwrap();
        let l_moved = d.domain_loss(&moved, &tgt, 1.0).unwrap().to_scalar::<f32>().unwrap();
        assert!(l_moved > l.to_scalar::<f32>().unwrap(), "{l_moved} vs {l}");
    }
}
