//! Twin fidelity: how much the digital twin looks like the place, measured without
//! training. The twin is rendered at the pose of every frame of a real walk, real frames
//! and renders are described by frozen features (HOG, and the ImageNet EfficientNet-Lite0's
//! grid of a chosen block), and each real frame is placed by its nearest render: place
//! top-1, within ±1 place, position error along the walk, and whether a frame's own-pose
//! render is more similar to it than every other place's renders ([`score`]). A sheet of
//! real frame | render | difference per place shows what differs ([`sheet`]). The camera
//! is fitted to a reference walk by analysis-by-synthesis ([`fit`]), and so is a corridor's
//! layout ([`layout`]: its width, height and where each item is), the materials' colours
//! through the render's instance masks ([`appearance`]; `scene::rewrite` writes them into a
//! scene file), and the walk's photos are baked onto the twin's surfaces as photo textures
//! ([`texture`], `crate::scene::photo_texture`), from the walk's poses fitted frame by frame
//! against a first bake ([`trajectory`]); a fitted scene scores, renders and trains
//! as any other.
//!
//! The room sits above evaluation and the models (it uses both) and below the workbench.

pub mod appearance;
pub mod describe;
pub mod fit;
pub mod layout;
pub mod run;
pub mod score;
mod search;
pub mod sheet;
pub mod texture;
pub mod trajectory;

pub use describe::Descriptor;
pub use run::{score_walk, TwinScore, WalkRequest};
pub use score::{fidelity, Fidelity};

/// Real pixels darker than this (8-bit, every channel) are outside the real lens's image
/// circle (its dark border): they pair with nothing and colour nothing.
const BORDER: u8 = 10;

/// Writes `path` atomically through `write` ([`crate::render::frame::write_atomic`]); the
/// error names the file.
fn write_file(path: &std::path::Path, write: impl FnOnce(&mut std::fs::File) -> std::io::Result<()>) -> Result<(), TwinError> {
    crate::render::frame::write_atomic(path, write).map_err(|e| TwinError::Input(format!("{}: cannot write: {e}", path.display())))
}

/// What can go wrong scoring a twin.
#[derive(Debug, thiserror::Error)]
pub enum TwinError {
    /// The scene or its pose sets.
    #[error(transparent)]
    Scene(#[from] crate::scene::SceneError),
    /// Rendering.
    #[error(transparent)]
    Render(#[from] crate::render::RenderError),
    /// The descriptor model or its weights.
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
    /// Bad input: the message names the file or folder and the problem.
    #[error("{0}")]
    Input(String),
}
