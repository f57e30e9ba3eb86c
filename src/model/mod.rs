//! Image models in candle behind one interface: Vision-LSTM ([`vil`]), the baselines
//! the seed paper compares it with ([`vit`], [`resnet`], [`convnext`]) and a pretrained
//! backbone users start from ([`efficientnet`], whose ImageNet weights a PyPI package ships).
//! Every model returns logits and a pooled embedding (for retrieval); parameters carry
//! official checkpoint names.

pub mod bilstm;
pub mod checkpoint;
pub mod convnext;
pub mod efficientnet;
pub mod fused;
pub mod mlstm;
pub mod norms;
pub mod ops;
pub mod params;
pub mod pretrained;
pub mod pickle;
pub mod resnet;
pub mod temporal;
pub mod vil;
pub mod vit;
pub mod weights;

use candle_core::{Device, Tensor};
pub use params::Params;

/// What can go wrong building, loading or running a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A tensor operation failed.
    #[error(transparent)]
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
    /// patch tokens on their grid, a CNN's last stage (EfficientNet: the output of its
    /// configured feature block). Place retrieval pools it into a
    /// coarse grid that keeps where things are in the view.
    pub features: Tensor,
}

/// A model's input image size in pixels. Written `64` (a square) or `[96, 72]` / `96x72`
/// (width, height), so that inputs can keep a camera's aspect ratio (the corridor
/// camera's 160×120) instead of being squashed into a square.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct InputSize {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
}

impl InputSize {
    /// A square input of side `side`.
    pub const fn square(side: usize) -> Self {
        InputSize { width: side, height: side }
    }

    /// Whether width and height are equal.
    pub fn is_square(self) -> bool {
        self.width == self.height
    }

    /// Pixels per channel.
    pub fn pixels(self) -> usize {
        self.width * self.height
    }
}

impl From<usize> for InputSize {
    fn from(side: usize) -> Self {
        InputSize::square(side)
    }
}

impl std::fmt::Display for InputSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.is_square() { write!(f, "{}²", self.width) } else { write!(f, "{}×{}", self.width, self.height) }
    }
}

impl std::str::FromStr for InputSize {
    type Err = String;
    /// `64` or `96x72` (width × height).
    fn from_str(s: &str) -> Result<Self, String> {
        let num = |t: &str| t.trim().parse::<usize>().ok().filter(|v| *v > 0);
        let parsed = match s.split_once(['x', '×']) {
            Some((w, h)) => num(w).zip(num(h)).map(|(width, height)| InputSize { width, height }),
            None => num(s).map(InputSize::square),
        };
        parsed.ok_or_else(|| format!("`{s}` is not an input size (a side like `64`, or width×height like `96x72`)"))
    }
}

impl serde::Serialize for InputSize {
    /// A square as its side (as run records always were), else `[width, height]`.
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        if self.is_square() { s.serialize_u64(self.width as u64) } else { [self.width, self.height].serialize(s) }
    }
}

impl<'de> serde::Deserialize<'de> for InputSize {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(serde::Deserialize)]
        #[serde(untagged)]
        enum Form {
            Side(usize),
            WidthHeight([usize; 2]),
        }
        let size = match Form::deserialize(d).map_err(|_| serde::de::Error::custom("an input size is a side (64) or [width, height] ([96, 72])"))? {
            Form::Side(side) => InputSize::square(side),
            Form::WidthHeight([width, height]) => InputSize { width, height },
        };
        if size.width == 0 || size.height == 0 {
            return Err(serde::de::Error::custom("an input size must be positive"));
        }
        Ok(size)
    }
}

/// The `params`, `params_mut` and `input_size` methods of a model struct with `params`
/// and `config.input` fields.
macro_rules! model_accessors {
    () => {
        fn params(&self) -> &$crate::model::Params {
            &self.params
        }

        fn params_mut(&mut self) -> &mut $crate::model::Params {
            &mut self.params
        }

        fn input_size(&self) -> $crate::model::InputSize {
            self.config.input
        }
    };
}
pub(crate) use model_accessors;

/// A trainable image model.
pub trait ImageModel: Send + Sync {
    /// Images (B, 3, height, width), normalised, to logits and embeddings.
    fn forward(&self, images: &Tensor) -> Result<Output, ModelError>;
    /// The parameters.
    fn params(&self) -> &Params;
    /// The parameters, for loading and freezing.
    fn params_mut(&mut self) -> &mut Params;
    /// Input image size.
    fn input_size(&self) -> InputSize;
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
    /// Through `&self`, so a model borrowed by a training loop can be scored in between
    /// (the end-to-end junction stage's per-epoch validation).
    fn set_training(&self, _training: bool) {}
    /// Replaces every batch-norm layer's running statistics by the average of its batch
    /// means and unbiased variances over `batches` of images, each layer normalising with
    /// the batch's own statistics meanwhile (AdaBN, [`crate::train::adapt::adabn`]).
    /// Returns the number of layers re-estimated: 0 for models without batch norm.
    fn reestimate_norms(&mut self, _batches: &[Tensor]) -> Result<usize, ModelError> {
        Ok(0)
    }
}

/// The device to train and evaluate on: the first CUDA GPU when built with the `cuda`
/// feature and one is present, the CPU otherwise.
///
/// A `cuda` build loads CUDA's libraries when it first needs them (the vendored candle-core
/// sets cudarc's `dynamic-loading`, `vendor/README.md`), so the same binary starts on a
/// machine without them; cudarc panics on a library it cannot load, so the driver, cuBLAS
/// and cuRAND (what a candle CUDA device opens) are looked for first, and when one is
/// missing, or no GPU answers, the CPU is used and stderr says why, once.
pub fn device() -> Device {
    #[cfg(feature = "cuda")]
    match cuda_device() {
        Ok(d) => return d,
        Err(why) => {
            static SAID: std::sync::Once = std::sync::Once::new();
            SAID.call_once(|| eprintln!("simgap: built with CUDA, running on the CPU: {why}"));
        }
    }
    Device::Cpu
}

/// The first CUDA GPU, or why there is none to use.
#[cfg(feature = "cuda")]
fn cuda_device() -> Result<Device, String> {
    use candle_core::cuda_backend::cudarc::{cublas, curand, driver};
    // SAFETY: each call only tries to open the library (dlopen) and keeps it if it loads.
    let found = unsafe { [("the CUDA driver (libcuda)", driver::sys::is_culib_present()), ("cuBLAS (libcublas)", cublas::sys::is_culib_present()), ("cuRAND (libcurand)", curand::sys::is_culib_present())] };
    if let Some((lib, _)) = found.iter().find(|(_, present)| !present) {
        return Err(format!("{lib} was not found on the library path"));
    }
    // candle's CUDA errors carry a backtrace after their first line.
    Device::new_cuda(0).map_err(|e| format!("no usable GPU 0: {}", e.to_string().lines().next().unwrap_or_default()))
}

/// Tunes glibc's allocator for tensor work: large blocks stay in the heap instead of being
/// `mmap`ed and returned on every free, whose fresh pages the kernel must zero (measured:
/// ViL-T inference 3.3 → 5.4 images/s; see BENCHMARKS.md), and the heap's free top is never
/// handed back (`M_TRIM_THRESHOLD` at its largest: with 1 GiB, EfficientNet-Lite0's
/// inference at batch 16 shrank and regrew the heap on every pass, 44 → 124 images/s, the
/// peak resident memory unchanged). Call once, early, from the binary; a no-op elsewhere
/// than Linux/glibc.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before heavy allocation.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}

/// The model presets: `vil-t`, `vil-s`, `vil-b`, `vil-micro`, `vit-tiny`, `vit-micro`,
/// `resnet18`, `resnet-micro`, `convnext-atto`, `convnext-micro`, `efficientnet-lite0` …
/// `efficientnet-lite4`, `efficientnet-micro`.
pub const PRESETS: [&str; 16] = [
    "vil-t",
    "vil-s",
    "vil-b",
    "vil-micro",
    "vit-tiny",
    "vit-micro",
    "resnet18",
    "resnet-micro",
    "convnext-atto",
    "convnext-micro",
    "efficientnet-lite0",
    "efficientnet-lite1",
    "efficientnet-lite2",
    "efficientnet-lite3",
    "efficientnet-lite4",
    "efficientnet-micro",
];

/// Builds a preset for `classes` outputs at `size` input (a side or a [`InputSize`]),
/// initialised from `seed`.
pub fn build(preset: &str, classes: usize, size: impl Into<InputSize>, seed: u64, device: &Device) -> Result<Box<dyn ImageModel>, ModelError> {
    let size = size.into();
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
    if let Some(c) = efficientnet::EfficientNetConfig::preset(preset, classes, size) {
        return Ok(Box::new(efficientnet::EfficientNet::new(c, seed, device)?));
    }
    Err(ModelError::Config(format!("unknown model `{preset}` (presets: {})", PRESETS.join(", "))))
}
