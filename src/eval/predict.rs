//! Running a model over labelled images: true labels, predictions and pooled embeddings.

use crate::model::{ImageModel, ModelError};
use crate::train::data::{batches, Sample};
use candle_core::{Tensor, D};

/// What a model says about a list of images, in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Predictions {
    /// True class indices.
    pub truth: Vec<usize>,
    /// Predicted class indices (arg-max of the logits).
    pub predicted: Vec<usize>,
    /// Pooled embeddings, one per image.
    pub embeddings: Vec<Vec<f32>>,
    /// Grid descriptors, one per image: the last feature map pooled into
    /// [`GRID_CELLS`]² cells (see [`grid_descriptor`]).
    pub grids: Vec<Vec<f32>>,
}

/// Cells per side of the grid descriptor.
pub const GRID_CELLS: usize = 4;

/// A spatial descriptor of a feature map (B, C, H, W): the mean feature of each of
/// `cells` × `cells` equal bands of rows and columns (band edges rounded down), each cell
/// L2-normalised, concatenated row-major into (B, cells²·C). Unlike the pooled embedding
/// it keeps where in the view things are, as SAD and HOG do.
pub fn grid_descriptor(features: &Tensor, cells: usize) -> candle_core::Result<Tensor> {
    let (_, _, h, w) = features.dims4()?;
    // Band k of n: [⌊k·n/cells⌋, ⌊(k+1)·n/cells⌋), at least one row or column wide.
    let band = |k: usize, n: usize| {
        let a = (k * n / cells).min(n - 1);
        (a, ((k + 1) * n / cells).clamp(a + 1, n))
    };
    let mut parts = Vec::with_capacity(cells * cells);
    for i in 0..cells {
        let (r0, r1) = band(i, h);
        for j in 0..cells {
            let (c0, c1) = band(j, w);
            let cell = features.narrow(2, r0, r1 - r0)?.narrow(3, c0, c1 - c0)?.mean(3)?.mean(2)?;
            parts.push(crate::model::ops::unit_rows(&cell)?);
        }
    }
    Tensor::cat(&parts, 1)
}

/// Runs `model` over `samples` (no augmentation, batches of 16).
pub fn predict(model: &dyn ImageModel, samples: &[Sample]) -> Result<Predictions, ModelError> {
    let mut p = Predictions { truth: Vec::new(), predicted: Vec::new(), embeddings: Vec::new(), grids: Vec::new() };
    for b in batches(samples.to_vec(), 16, model.input_size() as u32, None, false, 0, 0) {
        let b = b?;
        let out = model.forward(&b.images.to_device(model.params().device())?)?;
        p.truth.extend(b.labels.to_vec1::<u32>()?.into_iter().map(|v| v as usize));
        p.predicted.extend(out.logits.argmax(D::Minus1)?.to_vec1::<u32>()?.into_iter().map(|v| v as usize));
        p.embeddings.extend(out.embedding.to_vec2::<f32>()?);
        p.grids.extend(grid_descriptor(&out.features, GRID_CELLS)?.to_vec2::<f32>()?);
    }
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn grid_descriptor_by_hand() {
        // One image, 2 channels, 2 × 4 map, 2 × 2 cells: cell (0, 0) covers row 0, columns
        // 0–1. Channel 0 is 3 everywhere; channel 1 is the column index.
        let v: Vec<f32> = (0..2).flat_map(|ch| (0..2).flat_map(move |_| (0..4).map(move |c| if ch == 0 { 3.0 } else { c as f32 }))).collect();
        let x = Tensor::from_vec(v, (1, 2, 2, 4), &Device::Cpu).unwrap();
        let d = grid_descriptor(&x, 2).unwrap().to_vec2::<f32>().unwrap().remove(0);
        assert_eq!(d.len(), 8);
        // Cell (0, 0): means (3, 0.5), normalised by √(9.25); cell (0, 1): (3, 2.5) by √(15.25).
        let want = [3.0 / 9.25f32.sqrt(), 0.5 / 9.25f32.sqrt(), 3.0 / 15.25f32.sqrt(), 2.5 / 15.25f32.sqrt()];
        for (a, b) in d[..4].iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{d:?}");
        }
        assert_eq!(&d[..4], &d[4..], "both rows of the map are the same");
    }
}
