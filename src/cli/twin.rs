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
        /// Render through the camera a `simgap twin fit` found (its `fit.json`).
        #[arg(long)]
        fit: Option<PathBuf>,
    },
    /// Fit the twin's camera (pose offsets, fisheye focal length, centre and field of
    /// view) to a real reference walk by analysis-by-synthesis, maximising each real
    /// frame's similarity to the render at its pose plus a soft margin over the other
    /// renders; writes OUT/fit.json and, with --test, scores a held-out walk with the twin's
    /// and the fitted camera.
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
        /// Rounds of the coordinate search.
        #[arg(long, default_value_t = 6)]
        rounds: usize,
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
        TwinAction::Score { walk: WalkArgs { scene, real, out, poses, camera, places }, weights, block, size, hog_only, fit } => {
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
            let fit = fit.map(|p| -> Result<twin::fit::CameraFit> { let f: twin::fit::Fitted = serde_json::from_str(&std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?).with_context(|| format!("{}: not a `simgap twin fit` fit.json", p.display()))?; Ok(f.camera) }).transpose()?;
            let req = WalkRequest { scene: &scene, real: &real, frames: &frames, pose_set: poses.as_deref(), camera: camera.as_deref(), places, fit: fit.as_ref(), out: &out };
            let started = std::time::Instant::now();
            let score = twin::score_walk(&req, &mut renderer, &descriptors, |line| eprintln!("[{:>6.1} s] {line}", started.elapsed().as_secs_f64()))?;
            println!("{}", twin::run::markdown(&score));
            println!("written: {}", out.display());
            Ok(())
        }
        TwinAction::Fit { walk: WalkArgs { scene, real, out, poses, camera, places }, test, every, rounds, hog, weights } => {
            if every == 0 || places == 0 {
                anyhow::bail!("--every and --places must be at least 1");
            }
            // HOG, and the network once when the objective or the held-out scores need it.
            let mut descriptors = vec![Descriptor::Hog];
            if !hog || test.is_some() {
                descriptors.push(Descriptor::backbone(&weights, 12, InputSize { width: 224, height: 168 })?);
            }
            let descriptor = &descriptors[if hog { 0 } else { 1 }];
            let s = crate::scene::load(&scene)?;
            let twin::run::Walk { frames: walk, camera: cam, .. } = twin::run::walk_of(&scene, &s, poses.as_deref(), camera.as_deref())?;
            let frames = twin::run::real_frames(&real)?;
            let picked: Vec<usize> = (0..frames.len()).step_by(every).collect();
            let poses_fit: Vec<crate::scene::Pose> = picked.iter().map(|&i| walk[twin::run::walk_index(i, frames.len(), walk.len())].0).collect();
            let chosen: Vec<PathBuf> = picked.iter().map(|&i| frames[i].clone()).collect();
            let real_desc = descriptor.describe(&chosen)?;
            let mut renderer = super::preview::open_renderer(&s, adapter)?;
            let started = std::time::Instant::now();
            let fitted = twin::fit::fit_camera(&mut renderer, &crate::render::View::of(cam), &poses_fit, &real_desc, descriptor, rounds, |step| {
                eprintln!("[{:>6.1} s] evaluation {}: {} = {:.3} → objective {:.4}", started.elapsed().as_secs_f64(), step.evaluation, step.parameter, step.value, step.objective)
            })?;
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let fit_path = out.join("fit.json");
            crate::render::frame::write_atomic(&fit_path, |f| std::io::Write::write_all(f, serde_json::to_string_pretty(&fitted).expect("plain values").as_bytes())).with_context(|| format!("writing {}", fit_path.display()))?;
            println!("fitted on {} of {} frames in {} evaluations ({:.0} s): objective {:.4} → {:.4}", picked.len(), frames.len(), fitted.evaluations, started.elapsed().as_secs_f64(), fitted.objective[0], fitted.objective[1]);
            println!("camera: {:?}", fitted.camera);
            if let Some(test) = test {
                let test_frames = twin::run::real_frames(&test)?;
                for (name, fit) in [("twin", None), ("fitted", Some(&fitted.camera))] {
                    let dir = out.join(format!("test-{name}"));
                    let req = WalkRequest { scene: &scene, real: &test, frames: &test_frames, pose_set: poses.as_deref(), camera: camera.as_deref(), places, fit, out: &dir };
                    let score = twin::score_walk(&req, &mut renderer, &descriptors, |line| eprintln!("[{:>6.1} s] {name}: {line}", started.elapsed().as_secs_f64()))?;
                    println!("{}", twin::run::markdown(&score));
                }
            }
            println!("written: {}", fit_path.display());
            Ok(())
        }
    }
}
