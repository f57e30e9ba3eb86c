//! Running a model over labelled images: true labels, predictions, pooled embeddings and
//! grid descriptors.

use crate::model::ops::{grid_descriptor, GRID_CELLS};
use crate::model::{ImageModel, ModelError};
use crate::train::data::{batches, Sample};
use candle_core::D;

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

/// Runs `model` over `samples` (no augmentation, batches of 16).
pub fn predict(model: &dyn ImageModel, samples: &[Sample]) -> Result<Predictions, ModelError> {
    let mut p = Predictions { truth: Vec::new(), predicted: Vec::new(), embeddings: Vec::new(), grids: Vec::new() };
    for b in batches(samples.to_vec(), 16, model.input_size(), None, None, false, 0, 0) {
        let b = b?;
        let out = model.forward(&b.images.to_device(model.params().device())?)?;
        p.truth.extend(b.labels.to_vec1::<u32>()?.into_iter().map(|v| v as usize));
        p.predicted.extend(out.logits.argmax(D::Minus1)?.to_vec1::<u32>()?.into_iter().map(|v| v as usize));
        p.embeddings.extend(out.embedding.to_vec2::<f32>()?);
        p.grids.extend(grid_descriptor(&out.features, GRID_CELLS)?.to_vec2::<f32>()?);
    }
    Ok(p)
}
/// `model`'s pooled embeddings of the images at `paths`, each scaled to unit length: the
/// per-frame features clip models read (no augmentation, one pass).
pub fn unit_embeddings(model: &dyn ImageModel, paths: &[std::path::PathBuf]) -> Result<Vec<Vec<f32>>, ModelError> {
    let samples: Vec<Sample> = paths.iter().map(|p| Sample { path: p.clone(), label: 0, split: "test".into(), pose: None }).collect();
    Ok(predict(model, &samples)?
        .embeddings
        .into_iter()
        .map(|v| {
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            v.into_iter().map(|x| x / norm).collect()
        })
        .collect())
}

