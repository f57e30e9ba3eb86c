//! Fitting a real walk's trajectory frame by frame: each real frame's camera is moved from
//! its nominal pose (sideways, up, along the walk, yaw, pitch, roll; the lens stays the
//! walk's) until the twin's render there looks most like the photo. The twin it is fitted
//! against is the one with photo textures baked from the walk at the nominal poses
//! ([`super::texture`]), so a render at the right pose reproduces the photo; the bake is
//! then redone from the fitted poses and the poses fitted again against it, [`PASSES`]
//! times (`twin::run::fit_walk`), which puts each photo's pixels where that photo saw them:
//! the first bake, from the nominal poses, is smeared by their errors and pulls every fit
//! towards them. The similarity is the normalised cross-correlation of the
//! luminance at half resolution inside the real image circle ([`similarity`]): insensitive
//! to exposure, sharp enough to tell a degree of yaw. A coordinate search per frame, started
//! from the nominal pose or the previous frame's fit (whichever is more similar: a walk is
//! continuous), within [`LIMITS`] of the nominal pose. Deterministic: no random draw.

use super::fit::CameraFit;
use super::{TwinError, BORDER};
use crate::render::{Outputs, Renderer, View};
use image::RgbImage;
use serde::{Deserialize, Serialize};

/// The first steps of the search over the pose offsets, in [`super::fit::PARAMETERS`]'
/// order (right m, up m, along m, yaw °, pitch °, roll °).
const STEPS: [f32; 6] = [0.1, 0.05, 0.25, 3.0, 2.0, 1.5];

/// How far a frame may move from its nominal pose, per offset (same order and units).
pub const LIMITS: [f32; 6] = [0.6, 0.3, 1.5, 25.0, 12.0, 8.0];

/// Passes of bake and fit: measured on a synthetic walk turned by up to ±8° (the test in
/// `tests/twin.rs`).
pub const PASSES: usize = 2;

/// Fewer pixels than this inside both images and the similarity is −1 (nothing to compare).
const MIN_PIXELS: usize = 200;

/// What a trajectory fit found, as `fit.json` records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryFit {
    /// Each real frame's camera: its offsets from the frame's nominal pose (in that pose's
    /// own frame) and the walk's lens, in frame order.
    pub frames: Vec<CameraFit>,
    /// Per pass, the mean similarity of frame and render ([`similarity`]) at the poses the
    /// pass started from and at the ones it fitted (each pass against its own bake).
    pub similarity: Vec<[f64; 2]>,
    /// The mean and standard deviation of the fitted yaw offsets (degrees).
    pub yaw_deg: [f64; 2],
    /// The mean and standard deviation of the sideways offsets (m).
    pub lateral_m: [f64; 2],
    /// Renders made.
    pub evaluations: usize,
}

impl TrajectoryFit {
    /// This fit followed by a later pass `next`: its frames, both passes' similarities, the
    /// renders of both.
    pub fn then(mut self, next: TrajectoryFit) -> TrajectoryFit {
        self.similarity.extend(next.similarity);
        TrajectoryFit { similarity: self.similarity, evaluations: self.evaluations + next.evaluations, ..next }
    }
}

/// A frame reduced for comparison: luminance at half resolution, and where the real image
/// circle shows something (every pixel of the 2×2 block brighter than the border).
struct Half {
    luma: Vec<f32>,
    inside: Vec<bool>,
}

/// Halves `rgb` (`width` × `height`, sRGB bytes): each 2×2 block's mean luminance, and
/// whether none of its pixels is border-dark.
fn half(rgb: &[u8], width: u32, height: u32) -> Half {
    let (w, h) = ((width / 2) as usize, (height / 2) as usize);
    let mut luma = Vec::with_capacity(w * h);
    let mut inside = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let (mut sum, mut lit) = (0.0f32, true);
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let k = ((2 * y + dy) * width as usize + 2 * x + dx) * 3;
                let c = &rgb[k..k + 3];
                lit &= c.iter().any(|&v| v >= BORDER);
                sum += 0.299 * f32::from(c[0]) + 0.587 * f32::from(c[1]) + 0.114 * f32::from(c[2]);
            }
            luma.push(sum / 4.0);
            inside.push(lit);
        }
    }
    Half { luma, inside }
}

/// The normalised cross-correlation of two halved frames over the pixels inside both: 1
/// for frames equal up to brightness and contrast, −1 for inverted ones, −1 where fewer than
/// [`MIN_PIXELS`] pixels are inside both or either is flat.
fn similarity(a: &Half, b: &Half) -> f64 {
    let pairs: Vec<(f64, f64)> = a.luma.iter().zip(&b.luma).zip(a.inside.iter().zip(&b.inside)).filter(|(_, (i, j))| **i && **j).map(|((&u, &v), _)| (f64::from(u), f64::from(v))).collect();
    if pairs.len() < MIN_PIXELS {
        return -1.0;
    }
    let n = pairs.len() as f64;
    let (ma, mb) = (pairs.iter().map(|p| p.0).sum::<f64>() / n, pairs.iter().map(|p| p.1).sum::<f64>() / n);
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (u, v) in &pairs {
        ab += (u - ma) * (v - mb);
        aa += (u - ma) * (u - ma);
        bb += (v - mb) * (v - mb);
    }
    if aa <= 1e-9 || bb <= 1e-9 {
        return -1.0;
    }
    ab / (aa * bb).sqrt()
}

/// The six pose offsets of `c`.
fn offsets(c: &CameraFit) -> [f32; 6] {
    let v = c.values();
    [v[0], v[1], v[2], v[3], v[4], v[5]]
}

/// `c` with its pose offsets set to `o`.
fn with_offsets(c: CameraFit, o: [f32; 6]) -> CameraFit {
    let mut v = c.values();
    v[..6].copy_from_slice(&o);
    CameraFit::from_values(v)
}

/// Renders `candidates` of one frame (offsets from `nominal`) and returns each one's
/// similarity to `real`.
fn score(renderer: &mut Renderer, nominal: &View, candidates: &[CameraFit], real: &Half) -> Result<Vec<f64>, TwinError> {
    let views: Vec<View> = candidates.iter().map(|c| c.view(nominal, &nominal.pose)).collect();
    let mut out = vec![0.0; views.len()];
    renderer.render_batch(&views, Outputs::RGB, |i, f| {
        out[i] = similarity(real, &half(&f.rgb, f.width, f.height));
        Ok::<(), TwinError>(())
    })?;
    Ok(out)
}

/// One frame's pose offsets as a coordinate search ([`super::search`]) within [`LIMITS`],
/// both moves of an offset rendered in one batch.
struct FrameSearch<'a> {
    renderer: &'a mut Renderer,
    nominal: &'a View,
    real: &'a Half,
    best: CameraFit,
    evaluations: usize,
}

impl super::search::Coordinates for FrameSearch<'_> {
    type Move = CameraFit;

    fn parameters(&self) -> usize {
        STEPS.len()
    }

    fn moves(&mut self, k: usize, scale: f32) -> Result<Vec<(f64, CameraFit)>, TwinError> {
        let candidates: Vec<CameraFit> = [1.0f32, -1.0]
            .iter()
            .filter_map(|sign| {
                let mut o = offsets(&self.best);
                o[k] += sign * STEPS[k] * scale;
                (o[k].abs() <= LIMITS[k]).then(|| with_offsets(self.best, o))
            })
            .collect();
        let s = score(self.renderer, self.nominal, &candidates, self.real)?;
        self.evaluations += candidates.len();
        Ok(s.into_iter().zip(candidates).collect())
    }

    fn accept(&mut self, _: usize, _: f64, c: CameraFit) {
        self.best = c;
    }
}

/// One pass of the fit: every frame's pose. `walk[i]` is real frame i's nominal view (a
/// fisheye, mount and camera fit applied) and the frame (of the render's size); `from[i]`,
/// when given, the offsets the search starts from (an earlier pass's), else the nominal
/// pose; `renderer` renders the twin to compare with (the photo-textured one). `rounds`
/// rounds of the coordinate search per frame ([`super::search`]: every offset one step up
/// and down, the better move kept when it raises the similarity, the steps halved after a
/// round with no move). Returns the fitted views and the fit (its one pass); `log` gets a line
/// every tenth frame.
pub fn fit_trajectory(renderer: &mut Renderer, walk: &[(View, RgbImage)], from: Option<&[CameraFit]>, rounds: usize, mut log: impl FnMut(String)) -> Result<(Vec<View>, TrajectoryFit), TwinError> {
    let mut fitted = Vec::with_capacity(walk.len());
    let mut cameras: Vec<CameraFit> = Vec::with_capacity(walk.len());
    let (mut before, mut after, mut evaluations) = (0.0, 0.0, 0);
    for (i, (nominal, photo)) in walk.iter().enumerate() {
        if (photo.width(), photo.height()) != (nominal.intrinsics.width, nominal.intrinsics.height) {
            return Err(TwinError::Input(format!("real frame {i} is {}×{} but the twin renders {}×{}: fit at the frames' size", photo.width(), photo.height(), nominal.intrinsics.width, nominal.intrinsics.height)));
        }
        let zero = CameraFit::of(nominal).ok_or_else(|| TwinError::Input("the trajectory fit needs a fisheye camera (`model = \"fisheye\"`)".into()))?;
        let real = half(photo.as_raw(), photo.width(), photo.height());
        // Where the earlier pass left it (else the nominal pose), and the previous frame's
        // offsets.
        let first = from.and_then(|f| f.get(i)).map_or(zero, |c| with_offsets(zero, offsets(c)));
        let starts: Vec<CameraFit> = std::iter::once(first).chain(cameras.last().map(|c| with_offsets(zero, offsets(c)))).collect();
        let at_start = score(renderer, nominal, &starts, &real)?;
        evaluations += starts.len();
        before += at_start[0];
        let (value, best) = if at_start.len() > 1 && at_start[1] > at_start[0] { (at_start[1], starts[1]) } else { (at_start[0], starts[0]) };
        let mut frame = FrameSearch { renderer: &mut *renderer, nominal, real: &real, best, evaluations: 0 };
        let value = super::search::search(&mut frame, value, rounds)?;
        let best = frame.best;
        evaluations += frame.evaluations;
        after += value;
        if i % 10 == 0 {
            log(format!("trajectory frame {i}: similarity {:.3} → {value:.3}, {}", at_start[0], best.summary()));
        }
        fitted.push(best.view(nominal, &nominal.pose));
        cameras.push(best);
    }
    let n = walk.len().max(1) as f64;
    let spread = |f: fn(&CameraFit) -> f32| {
        let v: Vec<f64> = cameras.iter().map(|c| f64::from(f(c))).collect();
        let m = v.iter().sum::<f64>() / n;
        [m, (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n).sqrt()]
    };
    let fit = TrajectoryFit { similarity: vec![[before / n, after / n]], yaw_deg: spread(|c| c.yaw_deg), lateral_m: spread(|c| c.lateral_m), evaluations, frames: cameras };
    log(format!("trajectory fitted over {} frames in {evaluations} renders: similarity {:.3} → {:.3}; yaw {:+.1}° ± {:.1}°, sideways {:+.2} ± {:.2} m", walk.len(), fit.similarity[0][0], fit.similarity[0][1], fit.yaw_deg[0], fit.yaw_deg[1], fit.lateral_m[0], fit.lateral_m[1]));
    Ok((fitted, fit))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> Vec<u8> {
        (0..h).flat_map(|y| (0..w).map(move |x| (x, y))).flat_map(|(x, y)| f(x, y)).collect()
    }

    #[test]
    fn halving_averages_luminance_and_masks_the_border() {
        // A 4×2 frame: the left block grey 100, the right block with one black pixel.
        let rgb = frame(4, 2, |x, y| if x == 3 && y == 1 { [0, 0, 0] } else { [100, 100, 100] });
        let h = half(&rgb, 4, 2);
        assert_eq!(h.inside, vec![true, false]);
        assert!((h.luma[0] - 100.0).abs() < 1e-3 && (h.luma[1] - 75.0).abs() < 1e-3, "{:?}", h.luma);
    }

    #[test]
    fn similarity_is_the_correlation_inside_both_circles() {
        let (w, h) = (40, 40);
        let ramp = half(&frame(w, h, |x, _| [(50 + 3 * x) as u8; 3]), w, h);
        // The same ramp brighter and with more contrast: 1; inverted: −1.
        let brighter = half(&frame(w, h, |x, _| [(60 + 4 * x) as u8; 3]), w, h);
        let inverted = half(&frame(w, h, |x, _| [(200 - 3 * x) as u8; 3]), w, h);
        assert!((similarity(&ramp, &brighter) - 1.0).abs() < 1e-6);
        assert!((similarity(&ramp, &inverted) + 1.0).abs() < 1e-6);
        // A frame whose left half is border-dark is compared on the right half only, where
        // it equals the ramp: still 1 — the border does not count.
        let dark_left = half(&frame(w, h, |x, _| if x < 20 { [0; 3] } else { [(50 + 3 * x) as u8; 3] }), w, h);
        assert!((similarity(&ramp, &dark_left) - 1.0).abs() < 1e-6);
        // Hand-computed on four values: a = (0, 1, 2, 3), b = (0, 2, 1, 3): cov 4, var 5, 5.
        let a = Half { luma: [0.0, 1.0, 2.0, 3.0].repeat(MIN_PIXELS), inside: vec![true; 4 * MIN_PIXELS] };
        let b = Half { luma: [0.0, 2.0, 1.0, 3.0].repeat(MIN_PIXELS), inside: vec![true; 4 * MIN_PIXELS] };
        assert!((similarity(&a, &b) - 0.8).abs() < 1e-9, "{}", similarity(&a, &b));
        // Too few pixels inside both, or a flat frame: nothing to compare.
        let flat = half(&frame(w, h, |_, _| [90; 3]), w, h);
        assert_eq!(similarity(&ramp, &flat), -1.0);
        let small = Half { luma: vec![1.0; 10], inside: vec![true; 10] };
        assert_eq!(similarity(&small, &small), -1.0);
    }
}
