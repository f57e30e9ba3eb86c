//! Frozen descriptors of real frames and renders: nothing here is trained.

use crate::dataset::real::decode_image;
use crate::eval::vpr;
use crate::train::data::normalise;
use image::imageops::FilterType;
use image::RgbImage;
use crate::model::efficientnet::EfficientNet;
use crate::model::ops::{grid_descriptor, GRID_CELLS};
use crate::model::{ImageModel, InputSize, ModelError};
use candle_core::{Device, Tensor};
use std::path::{Path, PathBuf};

/// A frozen image descriptor, compared by cosine similarity.
pub enum Descriptor {
    /// HOG of the grey image at 64×48 (`eval::vpr::hog_descriptor`, the workbench's
    /// baseline).
    Hog,
    /// The ImageNet EfficientNet-Lite0's feature map after one block, as a 4×4 grid of
    /// unit-norm cell means (`model::ops::grid_descriptor`), the image resized to the
    /// model's input.
    Backbone(Box<EfficientNet>),
}

impl Descriptor {
    /// EfficientNet-Lite0 with its installed ImageNet weights (`weights`: a checkpoint path,
    /// or `imagenet` for the file `./simgap.sh weights` installs), its features taken after
    /// block `block` (0–15; 12 is the preset's), inputs of `size`.
    pub fn backbone(weights_path: &Path, block: usize, size: InputSize) -> Result<Self, ModelError> {
        Ok(Descriptor::Backbone(Box::new(EfficientNet::lite0_at_block(weights_path, block, size)?)))
    }

    /// A short name for tables and `metrics.json` keys (`hog`, `lite0_block12`).
    pub fn name(&self) -> String {
        match self {
            Descriptor::Hog => "hog".into(),
            Descriptor::Backbone(m) => format!("lite0_block{}", m.config.feature_block),
        }
    }

    /// The descriptor of every image in `paths`, in order.
    pub fn describe(&self, paths: &[PathBuf]) -> Result<Vec<Vec<f32>>, ModelError> {
        let images: Result<Vec<RgbImage>, ModelError> = paths.iter().map(|p| decode_image(p).map(|i| i.to_rgb8()).map_err(ModelError::Config)).collect();
        self.describe_images(&images?)
    }

    /// The descriptor of every image, in order (the images a fit renders, never written).
    pub fn describe_images(&self, images: &[RgbImage]) -> Result<Vec<Vec<f32>>, ModelError> {
        match self {
            Descriptor::Hog => Ok(images.iter().map(|i| vpr::hog_of(&image::DynamicImage::ImageRgb8(i.clone()), 64, 48)).collect()),
            Descriptor::Backbone(m) => {
                let size = m.input_size();
                let mut out = Vec::with_capacity(images.len());
                for chunk in images.chunks(16) {
                    let mut values = Vec::with_capacity(chunk.len() * 3 * size.pixels());
                    for img in chunk {
                        // As `train::data::load_rgb` resizes a frame for a model.
                        values.extend(normalise(&image::imageops::resize(img, size.width as u32, size.height as u32, FilterType::Triangle)));
                    }
                    let x = Tensor::from_vec(values, (chunk.len(), 3, size.height, size.width), &Device::Cpu)?;
                    let grid = grid_descriptor(&m.forward(&x)?.features, GRID_CELLS)?;
                    out.extend(grid.to_vec2::<f32>()?);
                }
                Ok(out)
            }
        }
    }
}
