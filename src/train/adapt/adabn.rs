//! AdaBN (Li et al., "Revisiting batch normalization for practical domain adaptation",
//! 2016): after training on the source, every batch-norm layer's running mean and
//! variance are replaced by the statistics of its inputs over the target frames, so that
//! the network normalises real frames as it normalised renders. No training, no labels.
//!
//! Each statistic is the average of the per-batch means and unbiased variances over the
//! target frames in batches of the recipe's size, every layer seeing inputs normalised by
//! the target's own batch statistics upstream ([`crate::model::ImageModel::reestimate_norms`]).
//! With one batch they are exactly that batch's. Models with LayerNorm only (ViL, ViT,
//! ConvNeXt) keep no batch statistics: AdaBN leaves them unchanged, and says so.

use super::align::FeatureAligner;
use crate::model::{ImageModel, ModelError};
use candle_core::Tensor;

/// AdaBN, applied when training ends.
pub struct AdaBn;

/// Re-estimates the batch-norm statistics of `model` on `frames` (N, 3, H, W) in batches of
/// `batch`; returns how many layers changed.
pub fn reestimate(model: &mut dyn ImageModel, frames: &Tensor, batch: usize) -> Result<usize, ModelError> {
    let n = frames.dim(0)?;
    let batches: Vec<Tensor> = (0..n).step_by(batch.max(1)).map(|s| frames.narrow(0, s, batch.max(1).min(n - s))).collect::<Result<_, _>>()?;
    model.reestimate_norms(&batches)
}

impl FeatureAligner for AdaBn {
    fn per_step(&self) -> bool {
        false
    }

    fn finish(&self, model: &mut dyn ImageModel, target: &Tensor, batch: usize) -> Result<Option<String>, ModelError> {
        let layers = reestimate(model, target, batch)?;
        Ok(Some(if layers == 0 {
            format!("AdaBN: {} has no batch-norm statistics (LayerNorm normalises each image by its own); nothing re-estimated", model.name())
        } else {
            format!("AdaBN: the statistics of {layers} batch-norm layers re-estimated on {} target frames", target.dim(0)?)
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, D};

    #[test]
    fn the_first_layers_statistics_equal_the_target_batchs() {
        let device = Device::Cpu;
        let mut m = crate::model::build("resnet-micro", 3, 32, 7, &device).unwrap();
        let frames = Tensor::randn(0.3f32, 1.5, (6, 3, 32, 32), &device).unwrap();
        assert!(m.params().get("bn1.running_mean").unwrap().to_vec1::<f32>().unwrap().iter().all(|v| *v == 0.0));
        let changed = reestimate(m.as_mut(), &frames, 6).unwrap();
        assert!(changed > 4, "every batch-norm layer of the ResNet: {changed}");
        // bn1 normalises conv1's output: its mean and unbiased variance over batch, rows, columns.
        let c = frames.conv2d(&m.params().get("conv1.weight").unwrap(), 3, 2, 1, 1).unwrap();
        let (b, ch, h, w) = c.dims4().unwrap();
        let flat = c.transpose(0, 1).unwrap().reshape((ch, b * h * w)).unwrap();
        let mean = flat.mean(D::Minus1).unwrap();
        let var = (flat.broadcast_sub(&mean.unsqueeze(1).unwrap()).unwrap().sqr().unwrap().sum(D::Minus1).unwrap() / (b * h * w - 1) as f64).unwrap();
        let close = |a: Vec<f32>, b: Vec<f32>| a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-4 * (1.0 + y.abs()));
        assert!(close(m.params().get("bn1.running_mean").unwrap().to_vec1().unwrap(), mean.to_vec1().unwrap()));
        assert!(close(m.params().get("bn1.running_var").unwrap().to_vec1().unwrap(), var.to_vec1().unwrap()));
        // Two batches: the average of their statistics.
        let mut m2 = crate::model::build("resnet-micro", 3, 32, 7, &device).unwrap();
        reestimate(m2.as_mut(), &frames, 3).unwrap();
        let mean_of = |x: &Tensor| x.conv2d(&m.params().get("conv1.weight").unwrap(), 3, 2, 1, 1).unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap();
        let halves = (mean_of(&frames.narrow(0, 0, 3).unwrap()) + mean_of(&frames.narrow(0, 3, 3).unwrap())) / 2.0;
        let got: f32 = m2.params().get("bn1.running_mean").unwrap().mean_all().unwrap().to_scalar().unwrap();
        assert!((got - halves).abs() < 1e-4, "{got} vs {halves}");
    }

    #[test]
    fn layernorm_models_are_left_unchanged_and_it_says_so() {
        let device = Device::Cpu;
        let mut m = crate::model::build("vil-micro", 3, 32, 7, &device).unwrap();
        let values = |m: &dyn ImageModel| m.params().all().iter().map(|(n, v)| (n.clone(), v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap())).collect::<Vec<_>>();
        let before = values(m.as_ref());
        let frames = Tensor::randn(0f32, 1.0, (4, 3, 32, 32), &device).unwrap();
        let line = AdaBn.finish(m.as_mut(), &frames, 4).unwrap().unwrap();
        assert!(line.contains("nothing re-estimated"), "{line}");
        assert_eq!(before, values(m.as_ref()));
    }
}
