//! Fitting the twin's camera to a real walk by analysis-by-synthesis: the twin is rendered
//! at the walk's poses with a candidate camera (offsets of the nominal poses and the
//! fisheye's focal length, centre and field of view), the renders and the real frames are
//! described by a frozen descriptor, and a coordinate search over the parameters maximises
//! how well each real frame picks out its own-pose render among the others (a contrastive
//! score, `objective`). Deterministic: the same frames, scene and start give the same
//! steps.

use super::score::cosine;
use super::{Descriptor, TwinError};
use crate::render::{Outputs, Renderer, View};
use crate::scene::{Lens, Pose};
use glam::Vec3;
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A candidate camera relative to the twin's: offsets of every nominal walk pose (in the
/// pose's own frame) and the lens.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraFit {
    /// Sideways offset, to the camera's right (m).
    pub lateral_m: f32,
    /// Height offset (m).
    pub height_m: f32,
    /// Offset along the walk (m).
    pub forward_m: f32,
    /// Extra yaw (degrees, positive turns left).
    pub yaw_deg: f32,
    /// Extra pitch (degrees, positive looks up).
    pub pitch_deg: f32,
    /// Extra roll (degrees).
    pub roll_deg: f32,
    /// Fisheye focal length (pixels per radian; the circle's radius is f · fov/2).
    pub focal_px: f32,
    /// Image-circle centre, column (px).
    pub cx: f32,
    /// Image-circle centre, row (px).
    pub cy: f32,
    /// Field of view of the circle (degrees).
    pub fov_deg: f32,
}

/// The parameters' names, in [`CameraFit::values`]' order.
pub const PARAMETERS: [&str; 10] = ["lateral_m", "height_m", "forward_m", "yaw_deg", "pitch_deg", "roll_deg", "focal_px", "cx", "cy", "fov_deg"];

/// The coordinate search's first steps, in [`PARAMETERS`]' order.
const STEPS: [f32; 10] = [0.15, 0.1, 0.3, 5.0, 3.0, 2.0, 6.0, 3.0, 3.0, 10.0];

impl CameraFit {
    /// No offsets and the camera's own fisheye; None for another lens model.
    pub fn of(view: &View) -> Option<Self> {
        match view.intrinsics.lens {
            Lens::Fisheye { f, cx, cy, fov_deg } => Some(CameraFit { lateral_m: 0.0, height_m: 0.0, forward_m: 0.0, yaw_deg: 0.0, pitch_deg: 0.0, roll_deg: 0.0, focal_px: f, cx, cy, fov_deg }),
            _ => None,
        }
    }

    /// `camera`'s mount on the rig (as offsets) and fisheye lens: what a twin renders
    /// through, relative to the nominal rig poses; None for another lens model.
    pub fn of_camera(camera: &crate::scene::CameraSpec) -> Option<Self> {
        let start = Self::of(&View::of(camera))?;
        let (yaw_deg, pitch_deg, roll_deg) = camera.mount.ypr_deg();
        let p = camera.mount.position;
        Some(CameraFit { lateral_m: p.x, height_m: p.y, forward_m: -p.z, yaw_deg, pitch_deg, roll_deg, ..start })
    }

    /// One line for reports: the mount's offsets and the lens.
    pub fn summary(&self) -> String {
        format!("{:.2} m right, {:.2} m up, {:.2} m along, yaw {:.1}°, pitch {:.1}°, roll {:.1}°, f {:.1} px/rad, centre ({:.1}, {:.1}), field {:.0}°", self.lateral_m, self.height_m, self.forward_m, self.yaw_deg, self.pitch_deg, self.roll_deg, self.focal_px, self.cx, self.cy, self.fov_deg)
    }

    /// The parameters as a vector.
    pub fn values(&self) -> [f32; 10] {
        [self.lateral_m, self.height_m, self.forward_m, self.yaw_deg, self.pitch_deg, self.roll_deg, self.focal_px, self.cx, self.cy, self.fov_deg]
    }

    /// The camera of a vector in [`CameraFit::values`]' order.
    pub(super) fn from_values(v: [f32; 10]) -> Self {
        CameraFit { lateral_m: v[0], height_m: v[1], forward_m: v[2], yaw_deg: v[3], pitch_deg: v[4], roll_deg: v[5], focal_px: v[6], cx: v[7], cy: v[8], fov_deg: v[9] }
    }

    /// The pose offsets as a mount in the nominal pose's own frame
    /// ([`crate::scene::CameraSpec::mount`]): right, up and forward, then the turn.
    pub fn mount(&self) -> Pose {
        Pose::from_ypr_deg(Vec3::new(self.lateral_m, self.height_m, -self.forward_m), self.yaw_deg, self.pitch_deg, self.roll_deg)
    }

    /// The fisheye lens.
    pub fn lens(&self) -> Lens {
        Lens::Fisheye { f: self.focal_px, cx: self.cx, cy: self.cy, fov_deg: self.fov_deg }
    }

    /// The view of nominal pose `pose` through `base` with this camera: from
    /// `pose.then(mount)`, through [`CameraFit::lens`].
    pub fn view(&self, base: &View, pose: &Pose) -> View {
        let mut intrinsics = base.intrinsics;
        intrinsics.lens = self.lens();
        View { pose: pose.then(&self.mount()), intrinsics, exposure_ev100: base.exposure_ev100 }
    }

    /// `camera` with this fit written in: its lens, and its mount followed by this one
    /// (the nominal poses the fit moved were already mounted).
    pub fn applied_to(&self, camera: &crate::scene::CameraSpec) -> crate::scene::CameraSpec {
        let mut out = camera.clone();
        out.intrinsics.lens = self.lens();
        out.mount = camera.mount.then(&self.mount());
        out
    }
}

/// One step of the search, for the log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Step {
    /// Evaluations so far.
    pub evaluation: usize,
    /// The parameter moved (`start` for the first evaluation).
    pub parameter: String,
    /// Its new value.
    pub value: f32,
    /// The objective after the move (`objective`: own similarity plus a soft margin).
    pub objective: f64,
}

/// What a fit found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fitted {
    /// The camera at the start (the twin's).
    pub start: CameraFit,
    /// The fitted camera.
    pub camera: CameraFit,
    /// The objective at the start and at the end.
    pub objective: [f64; 2],
    /// Every accepted move, in order.
    pub steps: Vec<Step>,
    /// Renders and descriptions made.
    pub evaluations: usize,
}

/// What `simgap twin fit` found, as written to `fit.json`: the parts that were fitted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TwinFit {
    /// The scene fitted.
    pub scene: PathBuf,
    /// The real walk's folder it was fitted to.
    pub real: PathBuf,
    /// The real frames used (indices in file-name order).
    pub frames: Vec<usize>,
    /// The camera fit, when the camera was fitted.
    pub camera: Option<Fitted>,
    /// The corridor's layout fit, when the layout was fitted.
    #[serde(default)]
    pub layout: Option<super::layout::LayoutFit>,
    /// The materials' fit, when the appearance was fitted.
    pub appearance: Option<super::appearance::AppearanceFit>,
    /// The photo-texture bake, when the texture was fitted.
    #[serde(default)]
    pub texture: Option<super::texture::TextureFit>,
    /// The walk's poses fitted frame by frame, when the trajectory was fitted (the bake is
    /// then from them).
    #[serde(default)]
    pub trajectory: Option<super::trajectory::TrajectoryFit>,
    /// The scene file with the fitted parts written in (`fitted.toml` beside `fit.json`):
    /// the walk camera's lens and mount, the materials' colours. Scoring or rendering it
    /// is scoring or rendering the fitted twin.
    pub fitted_scene: PathBuf,
}

impl TwinFit {
    /// Writes it as `path`, atomically.
    pub fn write(&self, path: &Path) -> Result<(), TwinError> {
        let text = serde_json::to_string_pretty(self).expect("plain values");
        super::write_file(path, |f| std::io::Write::write_all(f, text.as_bytes()))
    }
}

/// The temperature of the objective's softmax over renders (cosine similarities).
const TEMPERATURE: f64 = 0.02;

/// How much each real frame looks like its own-pose render, and how well it picks that
/// render out among all renders with `camera`: the mean over real frames i of
/// s_ii + τ·log softmax_j(s_ij / τ)|_{j=i}, s the cosine similarity of descriptors, τ
/// [`TEMPERATURE`] — the own similarity plus a soft margin s_ii − τ·log Σ_j e^{s_ij/τ} (≤ 0,
/// near 0 once the own render stands clearly first). Measured on the real corridor
/// (2026-12-24): the own similarity alone rose 0.481 → 0.532 on the reference walk while the
/// held-out walk's place top-1 stayed at 0.135 (the renders grew alike to every frame, not
/// to their own); the margin alone lifted that top-1 to 0.189 but saturates, so on a
/// synthetic walk it stopped halfway to the true pose.
fn objective(renderer: &mut Renderer, base: &View, poses: &[Pose], real: &[Vec<f32>], descriptor: &Descriptor, camera: &CameraFit) -> Result<f64, TwinError> {
    let mut images = Vec::with_capacity(poses.len());
    for pose in poses {
        let f = renderer.render(&camera.view(base, pose), Outputs::RGB)?;
        images.push(RgbImage::from_raw(f.width, f.height, f.rgb).ok_or_else(|| TwinError::Input("a render of the wrong size".into()))?);
    }
    Ok(contrastive(real, &descriptor.describe_images(&images)?))
}

/// The mean over real frames i of s_ii + τ·log softmax_j(s_ij / τ)|_{j=i}: `real[i]` and
/// `rendered[i]` describe real frame i and its own-pose render ([`objective`] says why).
pub(super) fn contrastive(real: &[Vec<f32>], rendered: &[Vec<f32>]) -> f64 {
    let mut total = 0.0;
    for (i, r) in real.iter().enumerate() {
        let logits: Vec<f64> = rendered.iter().map(|d| cosine(r, d) / TEMPERATURE).collect();
        let top = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let norm = top + logits.iter().map(|l| (l - top).exp()).sum::<f64>().ln();
        total += logits[i] * TEMPERATURE + TEMPERATURE * (logits[i] - norm);
    }
    total / real.len().max(1) as f64
}

/// The camera fit as a coordinate search ([`super::search`]): the renders at the walk's
/// poses through each candidate camera, scored by [`objective`].
struct CameraSearch<'a, L: FnMut(&Step)> {
    renderer: &'a mut Renderer,
    base: &'a View,
    poses: &'a [Pose],
    real: &'a [Vec<f32>],
    descriptor: &'a Descriptor,
    best: CameraFit,
    evaluations: usize,
    steps: Vec<Step>,
    log: L,
}

impl<L: FnMut(&Step)> super::search::Coordinates for CameraSearch<'_, L> {
    type Move = CameraFit;

    fn parameters(&self) -> usize {
        PARAMETERS.len()
    }

    fn moves(&mut self, k: usize, scale: f32) -> Result<Vec<(f64, CameraFit)>, TwinError> {
        let mut candidates = Vec::with_capacity(2);
        for sign in [1.0f32, -1.0] {
            let mut v = self.best.values();
            v[k] += sign * STEPS[k] * scale;
            let c = CameraFit::from_values(v);
            if c.focal_px <= 1.0 || c.fov_deg <= 10.0 || c.fov_deg > 360.0 {
                continue;
            }
            candidates.push((objective(self.renderer, self.base, self.poses, self.real, self.descriptor, &c)?, c));
            self.evaluations += 1;
        }
        Ok(candidates)
    }

    fn accept(&mut self, k: usize, objective: f64, c: CameraFit) {
        self.best = c;
        let s = Step { evaluation: self.evaluations, parameter: PARAMETERS[k].into(), value: c.values()[k], objective };
        (self.log)(&s);
        self.steps.push(s);
    }
}

/// Fits the camera: `poses[i]` is real frame i's nominal pose, `real[i]` its descriptor by
/// `descriptor` (at least two frames); `base` is the twin's view (a fisheye). A coordinate
/// search from `base` ([`super::search`]: every parameter one step up and down, the better
/// move kept when it raises the objective, the steps halved after a round with no move),
/// `rounds` rounds at most. `log` gets every accepted move.
pub fn fit_camera(renderer: &mut Renderer, base: &View, poses: &[Pose], real: &[Vec<f32>], descriptor: &Descriptor, rounds: usize, mut log: impl FnMut(&Step)) -> Result<Fitted, TwinError> {
    let start = CameraFit::of(base).ok_or_else(|| TwinError::Input("the camera fit needs a fisheye camera (`model = \"fisheye\"`)".into()))?;
    let first = objective(renderer, base, poses, real, descriptor, &start)?;
    let steps = vec![Step { evaluation: 1, parameter: "start".into(), value: 0.0, objective: first }];
    log(&steps[0]);
    let mut fit = CameraSearch { renderer, base, poses, real, descriptor, best: start, evaluations: 1, steps, log };
    let value = super::search::search(&mut fit, first, rounds)?;
    Ok(Fitted { start, camera: fit.best, objective: [first, value], steps: fit.steps, evaluations: fit.evaluations })
}
