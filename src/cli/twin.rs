//! `simgap twin score`: how much the twin looks like the place, without training.

use crate::model::InputSize;
use crate::twin::{self, Descriptor, WalkRequest};
use anyhow::{Context, Result};
use clap::Subcommand;
use std::path::PathBuf;

/// `simgap twin ...`.
#[derive(Debug, Subcommand)]
pub enum TwinAction {
    /// Render the twin at the pose of every frame of a real walk and score how well frozen
    /// features place each real frame among the renders (place top-1, within ±1 place,
    /// position error along the walk, own render first); writes twin.json, twin.md,
    /// sheet.png and the renders into OUT.
    Score {
        /// The scene file.
        scene: PathBuf,
        /// A folder of the real walk's frames (file-name order).
        #[arg(long)]
        real: PathBuf,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// The walk pose set giving the frames' poses (default: the scene's first walk set).
        #[arg(long)]
        poses: Option<String>,
        /// The camera to render through (default: the pose set's).
        #[arg(long)]
        camera: Option<String>,
        /// Places the walk is cut into.
        #[arg(long, default_value_t = 12)]
        places: usize,
        /// EfficientNet-Lite0 weights for the pretrained descriptor: `imagenet` (the file
        /// `./simgap.sh weights` installs) or a checkpoint path.
        #[arg(long, default_value = "imagenet")]
        weights: PathBuf,
        /// The block whose output the pretrained descriptor's grid pools (0–15).
        #[arg(long, default_value_t = 12)]
        block: usize,
        /// The pretrained descriptor's input size.
        #[arg(long, default_value = "224x168")]
        size: InputSize,
        /// HOG only (no pretrained descriptor).
        #[arg(long)]
        hog_only: bool,
    },
}

/// Runs `simgap twin ...`.
pub fn run(action: TwinAction, adapter: Option<&str>) -> Result<()> {
    match action {
        TwinAction::Score { scene, real, out, poses, camera, places, weights, block, size, hog_only } => {
            if places == 0 {
                anyhow::bail!("--places must be at least 1");
            }
            let mut descriptors = vec![Descriptor::Hog];
            if !hog_only {
                descriptors.push(Descriptor::backbone(&weights, block, size).with_context(|| "the pretrained descriptor (`--hog-only` scores without it)")?);
            }
            let s = crate::scene::load(&scene)?;
            let mut renderer = super::preview::open_renderer(&s, adapter)?;
            let req = WalkRequest { scene: &scene, real: &real, pose_set: poses.as_deref(), camera: camera.as_deref(), places, out: &out };
            let started = std::time::Instant::now();
            let score = twin::score_walk(&req, &mut renderer, &descriptors, |line| eprintln!("[{:>6.1} s] {line}", started.elapsed().as_secs_f64()))?;
            println!("{}", twin::run::markdown(&score));
            println!("written: {}", out.display());
            Ok(())
        }
    }
}
