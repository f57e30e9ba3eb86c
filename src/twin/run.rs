//! `simgap twin score`: the twin rendered at the poses of a real walk, scored by frozen
//! descriptors, written as `twin.json`, `twin.md`, `sheet.png` and the renders.

use super::score::{fidelity, Fidelity};
use super::sheet::{middle_frames, sheet};
use super::{Descriptor, TwinError};
use crate::dataset::real::{decode_image, sorted_images};
use crate::eval::vpr::centred;
use crate::render::{Outputs, Renderer, View};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What to score: a scene, its walk pose set and camera, the frames of a real walk.
pub struct WalkRequest<'a> {
    /// The scene file (its `[[pose_sets]]` give the walk's poses).
    pub scene: &'a Path,
    /// Where the real frames come from, for the report (a folder).
    pub real: &'a Path,
    /// The real walk's frames, in walk order ([`real_frames`] reads a folder's).
    pub frames: &'a [PathBuf],
    /// The walk pose set (`kind = "walk"`); None: the scene's first walk set.
    pub pose_set: Option<&'a str>,
    /// The camera to render through; None: the pose set's, else the scene's default.
    pub camera: Option<&'a str>,
    /// Places the walk is cut into (12 for the corridor).
    pub places: usize,
    /// Where the renders and results go.
    pub out: &'a Path,
}

/// The scores of one walk, one row per descriptor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TwinScore {
    /// The scene file.
    pub scene: PathBuf,
    /// The real frames' folder.
    pub real: PathBuf,
    /// The walk pose set used for the frames' poses.
    pub pose_set: String,
    /// The camera rendered through.
    pub camera: String,
    /// The camera's mount on the walk's rig (as offsets) and its lens, as rendered; None
    /// for a camera that is not a fisheye.
    pub rendered: Option<super::fit::CameraFit>,
    /// Fidelity per descriptor (`hog`, `lite0_block12` …).
    pub descriptors: Vec<(String, Fidelity)>,
}

/// The real frames of `dir`, sorted by name, all of one size: an error names the folder
/// when it has none and the first frame of another size.
pub fn real_frames(dir: &Path) -> Result<Vec<PathBuf>, TwinError> {
    let frames = sorted_images(dir).map_err(|e| TwinError::Input(format!("cannot read the real frames' folder: {e}")))?;
    let first = frames.first().ok_or_else(|| TwinError::Input(format!("{}: no image frames (PNG, JPEG …) in the folder", dir.display())))?;
    let size = image::image_dimensions(first).map_err(|e| TwinError::Input(format!("{}: {e}", first.display())))?;
    for f in &frames[1..] {
        let s = image::image_dimensions(f).map_err(|e| TwinError::Input(format!("{}: {e}", f.display())))?;
        if s != size {
            return Err(TwinError::Input(format!("{}: {}×{} pixels, but {} is {}×{}: a walk's frames must share one size", f.display(), s.0, s.1, first.display(), size.0, size.1)));
        }
    }
    Ok(frames)
}

/// A walk of the twin: the pose set's name, its nominal frames (pose, distance along the
/// walk in metres) and the camera to render through.
pub struct Walk<'s> {
    /// The walk pose set's name.
    pub pose_set: String,
    /// Its nominal frames ([`crate::dataset::poses::PoseSet::nominal_walk`]), each pose
    /// followed by the camera's mount.
    pub frames: Vec<(crate::scene::Pose, f32)>,
    /// The camera.
    pub camera: &'s crate::scene::CameraSpec,
}

/// The scene's walk pose set (by name, else its first walk set), its nominal frames, and
/// the camera to render through (by name, else the set's, else the scene's default).
pub fn walk_of<'s>(scene_path: &Path, scene: &'s crate::scene::Scene, pose_set: Option<&str>, camera: Option<&str>) -> Result<Walk<'s>, TwinError> {
    let config = crate::dataset::config::load(scene_path)?;
    let set = match pose_set {
        Some(name) => config.pose_sets.iter().find(|s| s.name == name).ok_or_else(|| TwinError::Input(format!("{}: no pose set named `{name}`", scene_path.display())))?,
        None => config.pose_sets.iter().find(|s| s.nominal_walk().is_some()).ok_or_else(|| TwinError::Input(format!("{}: no walk pose set (`kind = \"walk\"`) to give the real frames' poses", scene_path.display())))?,
    };
    let cam = match camera.or(set.camera.as_deref()) {
        Some(name) => scene.camera(name).ok_or_else(|| TwinError::Input(format!("{}: no camera named `{name}`", scene_path.display())))?,
        None => &scene.cameras[scene.default_camera],
    };
    // The rig's nominal poses, each followed by the camera's mount.
    let frames = set.clone().mounted(cam.mount).nominal_walk().ok_or_else(|| TwinError::Input(format!("{}: pose set `{}` is not a walk (`kind = \"walk\"`): it gives no frame-by-frame poses", scene_path.display(), set.name)))?;
    Ok(Walk { pose_set: set.name.clone(), frames, camera: cam })
}

/// Real frame i of `n` at walk frame ⌊i·(m − 1)/(n − 1)⌉ of `m` (the same frame when the
/// counts agree).
pub fn walk_index(i: usize, n: usize, m: usize) -> usize {
    if n <= 1 {
        0
    } else {
        ((i * (m - 1)) as f64 / (n - 1) as f64).round() as usize
    }
}

/// Renders the twin through `camera` at the nominal pose of each of `n` real frames of a walk
/// whose nominal frames are `walk` (real frame i at [`walk_index`]`(i, n, walk.len())`) into
/// `dir/0000000.png` …; returns the renders and each pose's distance along the walk (m).
/// `renderer` renders the scene.
pub fn render_walk(renderer: &mut Renderer, walk: &[(crate::scene::Pose, f32)], camera: &crate::scene::CameraSpec, n: usize, dir: &Path) -> Result<(Vec<image::RgbImage>, Vec<f32>), TwinError> {
    std::fs::create_dir_all(dir).map_err(|e| TwinError::Input(format!("{}: cannot create: {e}", dir.display())))?;
    let mut along = Vec::with_capacity(n);
    let mut renders = Vec::with_capacity(n);
    for i in 0..n {
        let (pose, s) = walk[walk_index(i, n, walk.len())];
        let view = View { pose, ..View::of(camera) };
        let frame = renderer.render(&view, Outputs::RGB)?;
        let img = image::RgbImage::from_raw(frame.width, frame.height, frame.rgb).ok_or_else(|| TwinError::Input("a render of the wrong size".into()))?;
        super::write_file(&dir.join(format!("{i:07}.png")), |f| img.write_to(f, image::ImageFormat::Png).map_err(std::io::Error::other))?;
        along.push(s);
        renders.push(img);
    }
    Ok((renders, along))
}

/// Renders the twin at the nominal pose of every real frame (real frame i of n at walk
/// frame ⌊i·(m − 1)/(n − 1)⌉ of the pose set's m, the same frame when the counts agree),
/// describes both with each of `descriptors` and scores them; writes `renders/`,
/// `twin.json`, `twin.md` and `sheet.png` into `req.out`. `renderer` renders the scene.
pub fn score_walk(req: &WalkRequest, renderer: &mut Renderer, descriptors: &[Descriptor], mut log: impl FnMut(String)) -> Result<TwinScore, TwinError> {
    let scene = crate::scene::load(req.scene)?;
    let Walk { pose_set: set_name, frames: walk, camera } = walk_of(req.scene, &scene, req.pose_set, req.camera)?;
    let frames = req.frames;
    if frames.is_empty() {
        return Err(TwinError::Input(format!("{}: no real frames to score", req.real.display())));
    }
    let n = frames.len();
    let (renders, along) = render_walk(renderer, &walk, camera, n, &req.out.join("renders"))?;
    log(format!("rendered the twin at {n} poses of `{set_name}` through `{}`", camera.name));
    // Each real frame decoded once, for every descriptor and the sheet.
    let real: Vec<image::RgbImage> = frames.iter().map(|f| decode_image(f).map(|i| i.to_rgb8()).map_err(TwinError::Input)).collect::<Result<_, _>>()?;
    let mut rows = Vec::new();
    for d in descriptors {
        let (r, t) = (d.describe_images(&real)?, d.describe_images(&renders)?);
        // As described, and each side less its own mean (what every real frame shares, and
        // what every render shares: the domain, not the place).
        for (name, f) in [(d.name(), fidelity(&r, &t, &along, req.places)), (format!("{}_centred", d.name()), fidelity(&centred(&r), &centred(&t), &along, req.places))] {
            log(format!("{name}: place top-1 {:.3}, within ±1 {:.3}, median error {:.2} m, own render first {:.3} ({:.3} beyond {} m)", f.place_top1, f.within_one_place, f.median_error_m, f.own_render_first, f.own_render_first_beyond_near, super::score::NEAR_M));
            rows.push((name, f));
        }
    }
    let pairs: Vec<_> = middle_frames(n, req.places).into_iter().map(|i| (real[i].clone(), renders[i].clone())).collect();
    let sheet_path = req.out.join("sheet.png");
    super::write_file(&sheet_path, |f| sheet(&pairs).write_to(f, image::ImageFormat::Png).map_err(std::io::Error::other))?;
    let score = TwinScore { scene: req.scene.to_path_buf(), real: req.real.to_path_buf(), pose_set: set_name, camera: camera.name.clone(), rendered: super::fit::CameraFit::of_camera(camera), descriptors: rows };
    let json = serde_json::to_string_pretty(&score).expect("plain values");
    for (name, text) in [("twin.json", json), ("twin.md", markdown(&score))] {
        super::write_file(&req.out.join(name), |f| std::io::Write::write_all(f, text.as_bytes()))?;
    }
    Ok(score)
}

/// The scores as a Markdown table.
pub fn markdown(s: &TwinScore) -> String {
    let mut out = format!(
        "# Twin fidelity\n\nScene `{}`, real frames `{}`, poses of `{}`, camera `{}`{}. Each real frame is placed by its nearest render (cosine similarity of frozen descriptors); chance is 1/places.\n\n| descriptor | frames | {} |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        s.scene.display(),
        s.real.display(),
        s.pose_set,
        s.camera,
        s.rendered.map(|c| format!(" ({})", c.summary())).unwrap_or_default(),
        super::Fidelity::HEADER
    );
    for (name, f) in &s.descriptors {
        out += &format!("| {name} | {} | {} |\n", f.frames, f.cells());
    }
    out += "\n`sheet.png`: one row per place (its middle frame): real frame | render at its pose | difference.\n";
    out
}

/// A part of the twin [`fit_walk`] fits (`--parts`, `[twin] fit`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Part {
    /// Pose offsets and the fisheye lens ([`super::fit`]).
    Camera,
    /// A `[[corridor]]`'s width, height, branch and where each item is along its walls
    /// ([`super::layout`]).
    Layout,
    /// The materials' base colours and lamps' luminance ([`super::appearance`]).
    Appearance,
    /// Photo textures baked from every frame of the walk ([`super::texture`]).
    Texture,
    /// Every frame's pose, fitted against a first bake of the photo textures; the textures
    /// are then baked again from the fitted poses ([`super::trajectory`]; needs `texture`).
    Trajectory,
}

/// What to fit ([`fit_walk`]), in this order: the camera, the layout, the appearance, the
/// trajectory and the texture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Parts {
    /// Pose offsets and the fisheye lens.
    pub camera: bool,
    /// The corridor's layout.
    #[serde(default)]
    pub layout: bool,
    /// The materials' colours.
    pub appearance: bool,
    /// Photo textures.
    pub texture: bool,
    /// The walk's poses frame by frame (with `texture` only).
    pub trajectory: bool,
}

impl Part {
    /// Its name in experiment files and on the command line (`camera`, `layout`,
    /// `appearance`, `texture`, `trajectory`).
    pub fn name(self) -> &'static str {
        match self {
            Part::Camera => "camera",
            Part::Layout => "layout",
            Part::Appearance => "appearance",
            Part::Texture => "texture",
            Part::Trajectory => "trajectory",
        }
    }
}

impl Parts {
    /// Whether these parts can be fitted together: the trajectory is fitted against photo
    /// textures, so it needs `texture`.
    pub fn check(&self) -> Result<(), String> {
        if self.trajectory && !self.texture {
            return Err("the trajectory is fitted against photo textures baked from the walk: fit `texture` with it".into());
        }
        Ok(())
    }

    /// The parts `list` names.
    pub fn of(list: &[Part]) -> Self {
        Parts { camera: list.contains(&Part::Camera), layout: list.contains(&Part::Layout), appearance: list.contains(&Part::Appearance), texture: list.contains(&Part::Texture), trajectory: list.contains(&Part::Trajectory) }
    }
}

/// The side of a photo-texture tile (m) unless one is asked for: 4 m, measured on the real
/// corridor as the best plain-descriptor fidelity (docs/twin.md, "Photo textures on the real
/// corridor").
pub const TILE_M: f32 = 4.0;

/// How to fit: every `every`-th real frame (the texture and the trajectory read every
/// frame), `rounds` rounds of the camera's search and of each frame's, `updates` updates of the materials, photo-texture tiles
/// of `tile_m` metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitSettings {
    /// The parts to fit.
    pub parts: Parts,
    /// Fit on every k-th real frame.
    pub every: usize,
    /// Rounds of the camera's coordinate search, and of each frame's in the trajectory's.
    pub rounds: usize,
    /// Updates of the materials.
    pub updates: usize,
    /// Side of a photo-texture tile (m).
    pub tile_m: f32,
}

/// Fits the twin to the real walk of `req` (its reference walk: never the walk it is
/// tested on) with `descriptor` as the camera's objective, and writes `fit.json` and
/// `fitted.toml` (the scene with the fitted parts written in: the walk camera's lens and
/// mount, the corridor's layout, the materials' colours) into `req.out`. `renderer` renders
/// the scene; it is left with the fitted layout and materials.
pub fn fit_walk(req: &WalkRequest, renderer: &mut Renderer, descriptor: &Descriptor, settings: FitSettings, mut log: impl FnMut(String)) -> Result<super::fit::TwinFit, TwinError> {
    if settings.every == 0 {
        return Err(TwinError::Input("fit on every k-th frame: k must be at least 1".into()));
    }
    settings.parts.check().map_err(TwinError::Input)?;
    let mut scene = crate::scene::load(req.scene)?;
    let Walk { frames: walk, camera, .. } = walk_of(req.scene, &scene, req.pose_set, req.camera)?;
    let camera = camera.clone();
    let n = req.frames.len();
    if n < 2 {
        return Err(TwinError::Input(format!("{}: a fit needs at least two real frames", req.real.display())));
    }
    let picked: Vec<usize> = (0..n).step_by(settings.every).collect();
    let poses: Vec<crate::scene::Pose> = picked.iter().map(|&i| walk[walk_index(i, n, walk.len())].0).collect();
    // The chosen frames, decoded once for the camera's objective and the materials.
    let photos: Vec<image::RgbImage> = picked.iter().map(|&i| decode_image(&req.frames[i]).map(|img| img.to_rgb8()).map_err(TwinError::Input)).collect::<Result<_, _>>()?;
    let base = View::of(&camera);
    // The fitted camera's view of nominal pose `p` (the twin's before the camera is fitted).
    let view_of = |fit: &super::fit::TwinFit, p: &crate::scene::Pose| fit.camera.as_ref().map_or(View { pose: *p, ..base }, |c| c.camera.view(&base, p));
    let mut text = std::fs::read_to_string(req.scene).map_err(|e| TwinError::Input(format!("{}: cannot read: {e}", req.scene.display())))?;
    if settings.parts.layout {
        // Refused before any part is fitted.
        super::layout::fittable(req.scene, &text, &scene)?;
    }
    let path = req.out.join("fitted.toml");
    let mut result = super::fit::TwinFit { scene: req.scene.to_path_buf(), real: req.real.to_path_buf(), frames: picked, camera: None, layout: None, appearance: None, texture: None, trajectory: None, fitted_scene: path.clone() };
    let mut edits = Vec::new();
    let real = if settings.parts.camera || settings.parts.layout { descriptor.describe_images(&photos)? } else { Vec::new() };
    if settings.parts.camera {
        let fitted = super::fit::fit_camera(renderer, &base, &poses, &real, descriptor, settings.rounds, |step| log(format!("camera evaluation {}: {} = {:.3} → objective {:.4}", step.evaluation, step.parameter, step.value, step.objective)))?;
        log(format!("camera fitted in {} evaluations: objective {:.4} → {:.4}", fitted.evaluations, fitted.objective[0], fitted.objective[1]));
        edits.extend(crate::scene::rewrite::camera_edits(&fitted.camera.applied_to(&camera)));
        result.camera = Some(fitted);
    }
    if settings.parts.layout {
        // Seen through the fitted camera when it was fitted first; the parts after it are
        // fitted on the fitted layout, and the scene file is written from its text.
        let views: Vec<View> = poses.iter().map(|p| view_of(&result, p)).collect();
        let adapter = renderer.adapter().name.clone();
        let (fit, fitted_text) = super::layout::fit_layout(&adapter, req.scene, &text, &scene, &views, &real, descriptor, settings.rounds, |step| log(format!("layout evaluation {}: {} = {:.3} → objective {:.4}", step.evaluation, step.parameter, step.value, step.objective)))?;
        log(format!("layout fitted in {} evaluations ({} renders): objective {:.4} → {:.4}; {}", fit.evaluations, fit.renders, fit.objective[0], fit.objective[1], fit.summary()));
        scene = crate::scene::load_str(&fitted_text, req.scene)?;
        *renderer = Renderer::new(crate::render::device::open(Some(&adapter))?, &scene)?;
        text = fitted_text;
        result.layout = Some(fit);
    }
    std::fs::create_dir_all(req.out).map_err(|e| TwinError::Input(format!("{}: cannot create: {e}", req.out.display())))?;
    if settings.parts.appearance {
        let views: Vec<View> = poses.iter().map(|p| view_of(&result, p)).collect();
        let fit = super::appearance::fit_appearance(renderer, &scene, &views, &photos, settings.updates, 50, &mut log)?;
        let seen: Vec<crate::scene::Material> = fit.apply(&scene.materials).into_iter().zip(&fit.materials).filter(|(m, f)| f.pixels > 0 && !m.photo).map(|(m, _)| m).collect();
        edits.extend(crate::scene::rewrite::material_edits(&text, &seen));
        log(format!("materials fitted: mean |real − render| {:.4} → {:.4} (linear)", fit.colour_error[0], fit.colour_error[1]));
        result.appearance = Some(fit);
    }
    if settings.parts.texture {
        // Every frame of the walk: more views of each surface average out people, glare and
        // the nominal poses' error.
        let mut frames: Vec<(View, image::RgbImage)> = req.frames.iter().enumerate().map(|(i, f)| Ok((view_of(&result, &walk[walk_index(i, n, walk.len())].0), decode_image(f).map(|img| img.to_rgb8()).map_err(TwinError::Input)?))).collect::<Result<_, TwinError>>()?;
        let current = result.appearance.as_ref().map_or_else(|| scene.materials.clone(), |a| a.apply(&scene.materials));
        let photo_table = |sha256: &str, poses: &str| crate::scene::rewrite::Edit::Table {
            table: "photo_texture",
            comment: format!("Photo textures baked from the {n} frames of {} at {poses} (the atlas's SHA-256 guards it).", req.real.display()),
            body: format!("atlas = \"photo-texture/atlas.json\"\nsha256 = \"{sha256}\""),
        };
        if settings.parts.trajectory {
            // Each pass bakes from the poses so far, as a scene of its own
            // (`trajectory/passK/`, kept for the record), and fits every frame's pose
            // against it, starting where the last pass left it.
            let nominal = frames.clone();
            let mut fit: Option<super::trajectory::TrajectoryFit> = None;
            for k in 0..super::trajectory::PASSES {
                let dir = req.out.join("trajectory").join(format!("pass{k}"));
                let baked = super::texture::bake(renderer, &scene, &current, &frames, settings.tile_m, &dir.join("photo-texture"), &mut log)?;
                let pass = dir.join("twin.toml");
                let poses = if k == 0 { "their nominal poses" } else { "the poses the last pass fitted" };
                let pass_edits: Vec<_> = edits.iter().cloned().chain([photo_table(&baked.sha256, poses)]).collect();
                let new = crate::scene::rewrite::rewrite(&text, req.scene, &pass, &pass_edits, &format!("The twin with photo textures baked from {poses}: what pass {k} of `simgap twin fit` fits each frame's pose against."))?;
                super::write_file(&pass, |f| std::io::Write::write_all(f, new.as_bytes()))?;
                // On the adapter `renderer` renders on.
                let mut against = Renderer::new(crate::render::device::open(Some(&renderer.adapter().name))?, &crate::scene::load(&pass)?)?;
                let (views, this) = super::trajectory::fit_trajectory(&mut against, &nominal, fit.as_ref().map(|f| f.frames.as_slice()), settings.rounds, &mut log)?;
                frames.iter_mut().zip(views).for_each(|((v, _), f)| *v = f);
                fit = Some(match fit {
                    None => this,
                    Some(earlier) => earlier.then(this),
                });
            }
            result.trajectory = fit;
        }
        let fit = super::texture::bake(renderer, &scene, &current, &frames, settings.tile_m, &req.out.join("photo-texture"), &mut log)?;
        edits.push(photo_table(&fit.sha256, if settings.parts.trajectory { "their fitted poses" } else { "the walk's poses" }));
        result.texture = Some(fit);
    }
    let fitted_parts: Vec<&str> = [(settings.parts.camera, "the camera's lens and mount"), (settings.parts.layout, "the corridor's layout"), (settings.parts.appearance, "the materials' colours"), (settings.parts.texture && !settings.parts.trajectory, "photo textures"), (settings.parts.trajectory, "photo textures from the walk's poses fitted frame by frame")].into_iter().filter_map(|(on, name)| on.then_some(name)).collect();
    let header = format!(
        "`{}` fitted to the real walk `{}` (one frame in {}: {} frames) by `simgap twin fit` (simgap {}): {}.\nfit.json beside this file holds every step. Generated: edit the original, not this file.",
        req.scene.display(),
        req.real.display(),
        settings.every,
        result.frames.len(),
        env!("CARGO_PKG_VERSION"),
        fitted_parts.join(" and ")
    );
    let new = crate::scene::rewrite::rewrite(&text, req.scene, &path, &edits, &header)?;
    super::write_file(&path, |f| std::io::Write::write_all(f, new.as_bytes()))?;
    log(format!("written {}", path.display()));
    result.write(&req.out.join("fit.json"))?;
    Ok(result)
}

#[cfg(test)]
mod tests {
    use super::Part;

    #[test]
    fn a_parts_name_is_how_experiment_files_and_the_command_line_spell_it() {
        for p in [Part::Camera, Part::Layout, Part::Appearance, Part::Texture, Part::Trajectory] {
            assert_eq!(serde_json::to_value(p).unwrap(), p.name());
            assert_eq!(<Part as clap::ValueEnum>::from_str(p.name(), false), Ok(p));
        }
    }
}
