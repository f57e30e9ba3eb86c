//! `simgap twin score`: how much the twin looks like the place, without training.

use crate::model::InputSize;
use crate::twin::{self, Descriptor, WalkRequest};
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use std::path::PathBuf;

/// What both `twin` commands take: the scene and its walk, the real frames, the output.
#[derive(Debug, Args)]
pub struct WalkArgs {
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
    /// The camera to render through, or to start the fit from (default: the pose set's).
    #[arg(long)]
    camera: Option<String>,
    /// Places the walk is cut into.
    #[arg(long, default_value_t = 12)]
    places: usize,
}

/// `simgap twin ...`.
#[derive(Debug, Subcommand)]
pub enum TwinAction {
    /// Render the twin at the pose of every frame of a real walk and score how well frozen
    /// features place each real frame among the renders (place top-1, within ±1 place,
    /// position error along the walk, own render first); writes twin.json, twin.md,
    /// sheet.png and the renders into OUT.
    Score {
        /// The scene, the real walk and where the results go.
        #[command(flatten)]
        walk: WalkArgs,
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
    /// Fit the twin to a real reference walk by analysis-by-synthesis: the camera (pose
    /// offsets, fisheye focal length, centre and field of view) and a corridor's layout,
    /// maximising each real frame's similarity to the render at its pose plus a soft
    /// margin over the other renders, then the materials' colours through the render's
    /// instance masks, photo textures and the walk's trajectory; writes OUT/fit.json,
    /// OUT/fitted.toml (the scene with the fitted parts written in: score or render it as
    /// any scene) and, with
    /// --test, scores a held-out walk with the twin and with the fitted twin.
    Fit {
        /// The scene, the real reference walk (never the held-out walk) and where the
        /// results go.
        #[command(flatten)]
        walk: WalkArgs,
        /// A held-out walk to score before and after the fit (e.g. the query walk).
        #[arg(long)]
        test: Option<PathBuf>,
        /// Fit on every k-th real frame.
        #[arg(long, default_value_t = 3)]
        every: usize,
        /// Rounds of the camera's and the layout's coordinate searches, and of each
        /// frame's (`trajectory`).
        #[arg(long, default_value_t = 6)]
        rounds: usize,
        /// Updates of the materials' colours.
        #[arg(long, default_value_t = 6)]
        updates: usize,
        /// What to fit (`camera`, `layout`, `appearance`, `trajectory`, `texture`; fitted
        /// in that order; `layout` moves a `[[corridor]]`'s width, height, branch and
        /// items; `trajectory` fits every frame's pose against a first bake of the texture
        /// and bakes again from the fitted poses, so it needs `texture`).
        #[arg(long, value_delimiter = ',', default_value = "camera,appearance")]
        parts: Vec<twin::run::Part>,
        /// Side of a photo-texture tile in metres (`--parts texture`).
        #[arg(long, default_value_t = twin::run::TILE_M)]
        tile_m: f32,
        /// The descriptor the objective compares: the pretrained grid (default) or HOG.
        #[arg(long)]
        hog: bool,
        /// EfficientNet-Lite0 weights (`imagenet` or a path).
        #[arg(long, default_value = "imagenet")]
        weights: PathBuf,
    },
}

/// Runs `simgap twin ...`.
pub fn run(action: TwinAction, adapter: Option<&str>) -> Result<()> {
    match action {
        TwinAction::Score { walk: WalkArgs { scene, real, out, poses, camera, places }, weights, block, size, hog_only } => {
            if places == 0 {
                anyhow::bail!("--places must be at least 1");
            }
            let mut descriptors = vec![Descriptor::Hog];
            if !hog_only {
                descriptors.push(Descriptor::backbone(&weights, block, size).with_context(|| "the pretrained descriptor (`--hog-only` scores without it)")?);
            }
            let s = crate::scene::load(&scene)?;
            let frames = twin::run::real_frames(&real)?;
            let mut renderer = super::preview::open_renderer(&s, adapter)?;
            let req = WalkRequest { scene: &scene, real: &real, frames: &frames, pose_set: poses.as_deref(), camera: camera.as_deref(), places, out: &out };
            let started = std::time::Instant::now();
            let score = twin::score_walk(&req, &mut renderer, &descriptors, |line| eprintln!("[{:>6.1} s] {line}", started.elapsed().as_secs_f64()))?;
            println!("{}", twin::run::markdown(&score));
            println!("written: {}", out.display());
            Ok(())
        }
        TwinAction::Fit { walk: WalkArgs { scene, real, out, poses, camera, places }, test, every, rounds, updates, parts, tile_m, hog, weights } => {
            if places == 0 {
                anyhow::bail!("--places must be at least 1");
            }
            // HOG, and the network once when the objective or the held-out scores need it.
            let mut descriptors = vec![Descriptor::Hog];
            if !hog || test.is_some() {
                descriptors.push(Descriptor::backbone(&weights, 12, InputSize { width: 224, height: 168 })?);
            }
            let descriptor = &descriptors[if hog { 0 } else { 1 }];
            let s = crate::scene::load(&scene)?;
            let frames = twin::run::real_frames(&real)?;
            let mut renderer = super::preview::open_renderer(&s, adapter)?;
            let started = std::time::Instant::now();
            let settings = twin::run::FitSettings { parts: twin::run::Parts::of(&parts), every, rounds, updates, tile_m };
            let req = WalkRequest { scene: &scene, real: &real, frames: &frames, pose_set: poses.as_deref(), camera: camera.as_deref(), places, out: &out };
            let result = twin::run::fit_walk(&req, &mut renderer, descriptor, settings, |line| eprintln!("[{:>6.1} s] {line}", started.elapsed().as_secs_f64()))?;
            if let Some(c) = &result.camera {
                println!("camera: {:?}", c.camera);
            }
            if let Some(l) = &result.layout {
                println!("layout: {}", l.summary());
            }
            if let Some(test) = test {
                let test_frames = twin::run::real_frames(&test)?;
                // The twin as it was (the fit left `renderer` with the fitted layout and
                // materials), then the fitted scene as a user would load it.
                let mut twin_renderer = super::preview::open_renderer(&s, adapter)?;
                let fitted = crate::scene::load(&result.fitted_scene)?;
                let mut fitted_renderer = super::preview::open_renderer(&fitted, adapter)?;
                for (name, r, scene_file) in [("twin", &mut twin_renderer, &scene), ("fitted", &mut fitted_renderer, &result.fitted_scene)] {
                    let dir = out.join(format!("test-{name}"));
                    let req = WalkRequest { scene: scene_file, real: &test, frames: &test_frames, pose_set: poses.as_deref(), camera: camera.as_deref(), places, out: &dir };
                    let score = twin::score_walk(&req, r, &descriptors, |line| eprintln!("[{:>6.1} s] {name}: {line}", started.elapsed().as_secs_f64()))?;
                    println!("{}", twin::run::markdown(&score));
                }
            }
            println!("written: {}", out.join("fit.json").display());
            Ok(())
        }
    }
}
