//! Image models in candle behind one interface: Vision-LSTM ([`vil`]) and the baselines
//! the seed paper compares it with ([`vit`], [`resnet`], [`convnext`]). Every model returns logits and
//! a pooled embedding (for retrieval); parameters carry official checkpoint names.

pub mod checkpoint;
pub mod convnext;
pub mod fused;
pub mod mlstm;
pub mod ops;
pub mod params;
pub mod resnet;
pub mod vil;
pub mod vit;
pub mod weights;

use candle_core::{Device, Tensor};
pub use params::Params;

/// What can go wrong building, loading or running a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A tensor operation failed.
    #[error("{0}")]
    Tensor(#[from] candle_core::Error),
    /// The configuration is not valid.
    #[error("{0}")]
    Config(String),
    /// Weights could not be read, or do not fit the model.
    #[error("{0}")]
    Weights(String),
}

/// A forward pass's result.
#[derive(Debug, Clone)]
pub struct Output {
    /// Class scores (B, classes).
    pub logits: Tensor,
    /// The pooled features before the head (B, features), for retrieval.
    pub embedding: Tensor,
    /// The last spatial feature map (B, channels, rows, columns): a ViT's or ViL's final
    /// patch tokens on their grid, a CNN's last stage. Place retrieval pools it into a
    /// coarse grid that keeps where things are in the view.
    pub features: Tensor,
}

/// The `params`, `params_mut` and `input_size` methods of a model struct with `params`
/// and `config.size` fields.
macro_rules! model_accessors {
    () => {
        fn params(&self) -> &$crate::model::Params {
            &self.params
        }

        fn params_mut(&mut self) -> &mut $crate::model::Params {
            &mut self.params
        }

        fn input_size(&self) -> usize {
            self.config.size
        }
    };
}
pub(crate) use model_accessors;

/// A trainable image model.
pub trait ImageModel: Send + Sync {
    /// Images (B, 3, S, S), normalised, to logits and embeddings.
    fn forward(&self, images: &Tensor) -> Result<Output, ModelError>;
    /// The parameters.
    fn params(&self) -> &Params;
    /// The parameters, for loading and freezing.
    fn params_mut(&mut self) -> &mut Params;
    /// Input image side.
    fn input_size(&self) -> usize;
    /// A one-line description.
    fn name(&self) -> String;
    /// Name prefix of the classification head's parameters (`head.`, ResNet's `fc.`): what
    /// is re-initialised when a checkpoint was trained for other classes.
    fn head_prefix(&self) -> &'static str {
        "head."
    }
    /// Name prefixes of the lower feature-extraction layers: the stem and the first
    /// `layers` stages/blocks (what fine-tuning freezes).
    fn freeze_prefixes(&self, layers: usize) -> Vec<String>;
    /// Switches train-time behaviour (batch statistics) on or off; most models have none.
    fn set_training(&mut self, _training: bool) {}
}

/// The device to train and evaluate on: the first CUDA GPU when built with the `cuda`
/// feature and one is present, the CPU otherwise.
pub fn device() -> Device {
    #[cfg(feature = "cuda")]
    if let Ok(d) = Device::cuda_if_available(0) {
        return d;
    }
    Device::Cpu
}

/// Tunes glibc's allocator for tensor work: large blocks stay in the heap instead of being
/// `mmap`ed and returned on every free, whose fresh pages the kernel must zero (measured:
/// ViL-T inference 3.3 → 5.4 images/s; see BENCHMARKS.md). Call once, early, from the
/// binary; a no-op elsewhere than Linux/glibc.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before heavy allocation.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}

/// The model presets: `vil-t`, `vil-s`, `vil-b`, `vil-micro`, `vit-tiny`, `vit-micro`,
/// `resnet18`, `resnet-micro`, `convnext-atto`, `convnext-micro`.
pub const PRESETS: [&str; 10] = ["vil-t", "vil-s", "vil-b", "vil-micro", "vit-tiny", "vit-micro", "resnet18", "resnet-micro", "convnext-atto", "convnext-micro"];

/// Builds a preset for `classes` outputs at `size`² input, initialised from `seed`.
pub fn build(preset: &str, classes: usize, size: usize, seed: u64, device: &Device) -> Result<Box<dyn ImageModel>, ModelError> {
    if let Some(c) = vil::VilConfig::preset(preset, classes, size) {
        return Ok(Box::new(vil::Vil::new(c, seed, device)?));
    }
    if let Some(c) = vit::VitConfig::preset(preset, classes, size) {
        return Ok(Box::new(vit::Vit::new(c, seed, device)?));
    }
    if let Some(c) = resnet::ResNetConfig::preset(preset, classes, size) {
        return Ok(Box::new(resnet::ResNet::new(c, seed, device)?));
    }
    if let Some(c) = convnext::ConvNextConfig::preset(preset, classes, size) {
        return Ok(Box::new(convnext::ConvNext::new(c, seed, device)?));
    }
    Err(ModelError::Config(format!("unknown model `{preset}` (presets: {})", PRESETS.join(", "))))
}
