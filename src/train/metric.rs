//! A pose-supervised contrastive loss on the pooled embedding or on the grid descriptor of
//! the last feature map (`on`): renders taken within
//! `radius_m` of each other (in the ground plane) are positives, every other render of the
//! batch a negative. It teaches what place retrieval needs and renders can supply: the same
//! spot under other lighting, materials, distractors, sensor noise and small offsets and
//! yaw swings maps to nearby embeddings, other spots far away.
//!
//! For anchor i with positives P(i) (j ≠ i within the radius) and cosine similarities
//! s_ij / τ: ℓ_i = −(1/|P(i)|) Σ_{p∈P(i)} log softmax_{a≠i}(s_ia / τ)_p (the supervised
//! contrastive loss of Khosla et al., 2020, with positives from poses); the loss is the
//! mean over anchors with at least one positive.

use crate::model::ModelError;
use candle_core::{Tensor, D};
use serde::{Deserialize, Serialize};

/// The contrastive term of a recipe.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricLoss {
    /// Weight of the term added to the classification loss.
    pub weight: f64,
    /// Softmax temperature τ.
    pub temperature: f64,
    /// Renders closer than this in the ground plane (x, z) are positives (m).
    pub radius_m: f32,
    /// Which descriptor the term shapes (default the pooled embedding).
    #[serde(default)]
    pub on: Descriptor,
}

impl MetricLoss {
    /// Checks the numbers (a finite weight ≥ 0, a temperature and a radius > 0); the error
    /// names the key under `key` (`metric`, `encoder.contrastive`).
    pub fn validate(&self, key: &str) -> Result<(), String> {
        if !(self.weight.is_finite() && self.weight >= 0.0) {
            return Err(format!("{key}.weight = {}: needs a finite weight ≥ 0", self.weight));
        }
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return Err(format!("{key}.temperature = {}: needs a temperature > 0", self.temperature));
        }
        if !(self.radius_m.is_finite() && self.radius_m > 0.0) {
            return Err(format!("{key}.radius_m = {}: needs a radius > 0", self.radius_m));
        }
        Ok(())
    }
}

/// A descriptor of an image that the contrastive term can shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Descriptor {
    /// The pooled embedding (what classification and pooled retrieval use).
    #[default]
    Embedding,
    /// The 4×4 grid descriptor of the last feature map ([`crate::model::ops::grid_descriptor`]),
    /// which place retrieval on the walks also uses.
    Grid,
}

impl Descriptor {
    /// The descriptor of a forward pass's output.
    pub fn of(self, out: &crate::model::Output) -> Result<Tensor, ModelError> {
        Ok(match self {
            Descriptor::Embedding => out.embedding.clone(),
            Descriptor::Grid => crate::model::ops::grid_descriptor(&out.features, crate::model::ops::GRID_CELLS)?,
        })
    }
}

/// The positive mask (1 where j ≠ i lies within `radius_m` of i in x and z).
pub fn positives(positions: &[[f32; 3]], radius_m: f32) -> Vec<f32> {
    let n = positions.len();
    let mut mask = vec![0f32; n * n];
    for i in 0..n {
        for j in 0..n {
            let (dx, dz) = (positions[i][0] - positions[j][0], positions[i][2] - positions[j][2]);
            if i != j && dx * dx + dz * dz < radius_m * radius_m {
                mask[i * n + j] = 1.0;
            }
        }
    }
    mask
}

/// The loss of `embedding` (B, D) with the positives of `positions`; `None` when no render
/// of the batch has a positive.
pub fn contrastive(embedding: &Tensor, positions: &[[f32; 3]], m: &MetricLoss) -> Result<Option<Tensor>, ModelError> {
    let n = positions.len();
    let mask = positives(positions, m.radius_m);
    let counts: Vec<f32> = mask.chunks(n).map(|r| r.iter().sum()).collect();
    let anchors = counts.iter().filter(|c| **c > 0.0).count();
    if anchors == 0 {
        return Ok(None);
    }
    let device = embedding.device();
    let unit = crate::model::ops::unit_rows(embedding)?;
    let sim = (unit.matmul(&unit.t()?)? / m.temperature)?;
    // The anchor itself is not a candidate: a large negative on the diagonal.
    let eye: Vec<f32> = (0..n * n).map(|k| if k / n == k % n { -1e4 } else { 0.0 }).collect();
    let logp = candle_nn::ops::log_softmax(&sim.broadcast_add(&Tensor::from_vec(eye, (n, n), device)?)?, D::Minus1)?;
    // Per anchor: the mean log-probability of its positives (anchors without any weigh 0).
    let weights: Vec<f32> = mask.iter().enumerate().map(|(k, v)| if counts[k / n] > 0.0 { v / counts[k / n] } else { 0.0 }).collect();
    let per_anchor = (logp * Tensor::from_vec(weights, (n, n), device)?)?.sum_all()?;
    Ok(Some((per_anchor.neg()? / anchors as f64)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn loss_by_hand_and_it_pulls_positives_together() {
        // Three renders: 0 and 1 half a metre apart (positives), 2 ten metres away.
        let positions = [[0.0f32, 1.1, 0.0], [0.0, 1.1, -0.5], [0.0, 1.1, -10.0]];
        assert_eq!(positives(&positions, 1.0), vec![0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        // Unit embeddings at 0°, 90° and 180°: s01 = 0, s02 = −1, s12 = 0.
        let e = Var::from_vec(vec![1.0f32, 0.0, 0.0, 1.0, -1.0, 0.0], (3, 2), &Device::Cpu).unwrap();
        let m = MetricLoss { weight: 1.0, temperature: 0.5, radius_m: 1.0, on: Descriptor::Embedding };
        let l = contrastive(e.as_tensor(), &positions, &m).unwrap().unwrap();
        // Anchor 0: −log(e^0 / (e^0 + e^−2)); anchor 1: −log(e^0 / (e^0 + e^0)) = log 2.
        let want = ((1.0 + (-2.0f64).exp()).ln() + 2f64.ln()) / 2.0;
        assert!((f64::from(l.to_scalar::<f32>().unwrap()) - want).abs() < 1e-5, "{l}");
        // A gradient step lowers the loss (moves 0 and 1 together).
        let g = l.backward().unwrap().get(e.as_tensor()).unwrap().clone();
        let stepped = (e.as_tensor() - (g * 0.1).unwrap()).unwrap();
        let l2 = contrastive(&stepped, &positions, &m).unwrap().unwrap();
        assert!(l2.to_scalar::<f32>().unwrap() < l.to_scalar::<f32>().unwrap());
        // No positives in the batch: no term.
        assert!(contrastive(e.as_tensor(), &positions, &MetricLoss { radius_m: 0.1, ..m }).unwrap().is_none());
    }
}
