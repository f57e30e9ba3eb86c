//! The headless wgpu renderer: device choice, scene upload, shadow and main passes, lens
//! remap, and a readback ring that keeps several frames in flight.
//!
//! Works unchanged on Mesa's lavapipe (CPU Vulkan) and on any GPU with a Vulkan driver.

pub mod device;
pub mod frame;
pub mod lens;
pub mod occlusion;
pub mod gpu_scene;
mod renderer;
pub mod tone;

pub use device::{list_adapters, Gpu};
pub use frame::{CameraRecord, Frame, Outputs};
pub use gpu_scene::Lighting;
pub use renderer::{Renderer, View, SHADERS};

/// What can go wrong in the renderer.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// No Vulkan adapter at all.
    #[error("no Vulkan adapter found: install Mesa's lavapipe (apt-get install mesa-vulkan-drivers libvulkan1) or a GPU driver")]
    NoAdapter,
    /// `--adapter` named nothing that exists.
    #[error("no adapter matches `{0}` (available: {1})")]
    AdapterNotFound(String, String),
    /// The device could not be created.
    #[error("cannot create the GPU device: {0}")]
    Device(String),
    /// A view asks for more than the device allows.
    #[error("{0}")]
    Limits(String),
    /// The device reported a validation or out-of-memory error.
    #[error("the GPU device reported an error: {0}")]
    Gpu(String),
    /// Mapping a readback buffer failed.
    #[error("reading the frame back from the GPU failed: {0}")]
    Readback(String),
}
