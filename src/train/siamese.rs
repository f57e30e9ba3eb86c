//! The Siamese contrastive loss over pairs of descriptors (Hadsell, Chopra and LeCun,
//! "Dimensionality Reduction by Learning an Invariant Mapping", CVPR 2006), as the IROS
//! 2018 seed trains its clip model: a pair at distance d with label y (1: the same
//! junction) costs `w·y·d²/2 + (1 − y)·max(0, m − d)²/2`, averaged over the pairs, with
//! margin m and positive weight w (the seed's sets hold more negatives than positives;
//! w > 1 makes up for it). Positives are pulled together; negatives pushed out to the
//! margin and left alone beyond it.

use candle_core::Tensor;

/// The mean contrastive loss of pair `distances` (P) with labels `same` (P; 1.0 for a
/// positive pair, 0.0 for a negative), margin `margin`, positives weighted by
/// `positive_weight`.
pub fn contrastive_pairs(distances: &Tensor, same: &Tensor, margin: f64, positive_weight: f64) -> candle_core::Result<Tensor> {
    let pull = (distances.sqr()? * same)?.affine(positive_weight / 2.0, 0.0)?;
    let push = distances.affine(-1.0, margin)?.relu()?.sqr()?.mul(&same.affine(-1.0, 1.0)?)?.affine(0.5, 0.0)?;
    (pull + push)?.mean_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn the_loss_and_its_gradient_are_the_hand_computed_ones() {
        // Two positives (0.2, 0.9), a negative inside the margin (0.3) and one beyond it
        // (1.5); margin 1, positives weighted 2:
        // (2·0.04/2 + 2·0.81/2 + 0.7²/2 + 0) / 4 = (0.04 + 0.81 + 0.245) / 4 = 0.27375.
        let d = Var::from_vec(vec![0.2f64, 0.9, 0.3, 1.5], 4, &Device::Cpu).unwrap();
        let same = Tensor::from_vec(vec![1.0f64, 1.0, 0.0, 0.0], 4, &Device::Cpu).unwrap();
        let loss = contrastive_pairs(d.as_tensor(), &same, 1.0, 2.0).unwrap();
        assert!((loss.to_scalar::<f64>().unwrap() - 0.27375).abs() < 1e-12);
        // ∂/∂d: w·d/P for positives, −(m − d)/P inside the margin, 0 beyond it.
        let g = loss.backward().unwrap().get(d.as_tensor()).unwrap().to_vec1::<f64>().unwrap();
        for (got, want) in g.iter().zip([0.1, 0.45, -0.175, 0.0]) {
            assert!((got - want).abs() < 1e-12, "{g:?}");
        }
    }
}
