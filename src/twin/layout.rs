//! Fitting the twin's layout to a real walk by analysis-by-synthesis: the numbers that lay
//! out a `[[corridor]]` — its width and height, where its branch leaves, where each door,
//! window, panel and locker row begins and ends along its wall — are moved by a coordinate
//! search, the twin is rendered at the walk's poses for every candidate, and the
//! candidate is kept when real frames pick out their own-pose renders better (the camera
//! fit's contrastive objective, [`super::fit`]). Deterministic: the same frames, scene and
//! start give the same steps.
//!
//! A candidate is the scene text with other numbers written in
//! (`scene::rewrite::with_corridor_numbers`), loaded as any scene file, so the builder's
//! own checks (an item overlapping another, a branch that does not fit) refuse a bad one.
//! Moving one item's edge only changes what the frames near it see: only frames whose
//! camera is at most [`AHEAD_M`] before the edge or [`BEHIND_M`] past it (along the
//! corridor, in the direction it looks) are rendered again; the others keep their renders.
//! The objective is recomputed over every frame after each round, so the figure the fit
//! reports is exact.

use super::fit::{contrastive, Step};
use super::{Descriptor, TwinError};
use crate::render::{Lighting, Outputs, Renderer, View};
use crate::scene::rewrite::{corridor_numbers, with_corridor_numbers, CorridorFrame, CorridorNumber};
use crate::scene::{Light, Scene};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// How far ahead of a camera (m, along the corridor) a moved edge still counts as seen: at
/// 20 m a wall 1 m to the side lies 3° off the axis, a few pixels from the fisheye's centre.
pub const AHEAD_M: f32 = 20.0;

/// How far behind a camera (m) a moved edge still counts as seen: a fisheye of 190° sees
/// a wall 1 m to the side to about 0.1 m behind itself.
pub const BEHIND_M: f32 = 1.5;

/// Neighbouring items on one wall whose gap is at most this (m) share a boundary: the
/// search moves the one's end and the other's start together (a panel beside a window), so
/// neither move is refused as an overlap.
pub const TIED_GAP_M: f32 = 0.6;

/// The shortest item the search leaves (m).
const MIN_ITEM_M: f32 = 0.3;

/// One parameter of the search: numbers that move together by the same step.
#[derive(Debug, Clone, PartialEq)]
struct Parameter {
    /// Its name in the log (`corridor[0].width`, `corridor[0].right.shift`,
    /// `corridor[0].items[3].to+items[4].from`).
    name: String,
    /// The numbers it moves (indices into the corridor numbers).
    members: Vec<usize>,
    /// Its first step (m).
    step: f32,
    /// The corridor it belongs to and where along it the parameter sits (m), for a local
    /// one (an edge); None: it moves the whole layout and every frame is rendered again.
    local: Option<(usize, f32)>,
}

/// A number of the fitted layout: its name, its value at the start and fitted (m).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayoutValue {
    /// `corridor[c].width`, `corridor[c].items[k].from` …
    pub name: String,
    /// The scene's value.
    pub start: f32,
    /// The fitted value.
    pub fitted: f32,
}

/// What a layout fit found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayoutFit {
    /// Every number of the layout, at the start and fitted.
    pub values: Vec<LayoutValue>,
    /// The objective at the start and at the end (over every frame).
    pub objective: [f64; 2],
    /// Every accepted move, in order.
    pub steps: Vec<Step>,
    /// Candidates evaluated.
    pub evaluations: usize,
    /// Frames rendered for them (a full evaluation renders every frame).
    pub renders: usize,
}

impl LayoutFit {
    /// The numbers the fit moved, as one line for reports (`name start → fitted`).
    pub fn summary(&self) -> String {
        let moved: Vec<String> = self.values.iter().filter(|v| (v.fitted - v.start).abs() > 1e-4).map(|v| format!("{} {:.2} → {:.2}", v.name, v.start, v.fitted)).collect();
        if moved.is_empty() {
            "no number moved".into()
        } else {
            moved.join(", ")
        }
    }
}

/// Renders candidate layouts of one scene at fixed views without building a renderer for
/// each: the renderer holds the scene's materials, textures and pipelines with no
/// geometry, and each candidate's elements and lights are set on it
/// ([`Renderer::set_extra_elements`], [`Renderer::set_lighting`]), which renders the same
/// pixels as a renderer built for the candidate (tests/twin.rs checks it). A scene with a
/// sun is the exception — its shadow map is fitted to the geometry the renderer was built
/// with — and gets a renderer of its own per candidate.
pub struct LayoutRenderer {
    /// The renderer.
    renderer: Renderer,
    /// Whether each candidate needs a renderer of its own (a scene with a sun).
    rebuild: bool,
}

impl LayoutRenderer {
    /// A renderer on the adapter named `adapter` for candidate layouts of `scene` (their
    /// materials and textures must be the scene's).
    pub fn new(adapter: &str, scene: &Scene) -> Result<Self, TwinError> {
        let rebuild = scene.lights.iter().any(|l| matches!(l, Light::Sun { .. }));
        let empty = Scene { elements: Vec::new(), ..scene.clone() };
        let renderer = Renderer::new(crate::render::device::open(Some(adapter))?, if rebuild { scene } else { &empty })?;
        Ok(LayoutRenderer { renderer, rebuild })
    }

    /// `scene` (a candidate layout) rendered at `views`, in RGB.
    pub fn render(&mut self, scene: &Scene, views: &[View]) -> Result<Vec<RgbImage>, TwinError> {
        if self.rebuild {
            let adapter = self.renderer.adapter().name.clone();
            self.renderer = Renderer::new(crate::render::device::open(Some(&adapter))?, scene)?;
        } else {
            self.renderer.set_extra_elements(&scene.elements)?;
            self.renderer.set_lighting(Lighting::of(scene));
        }
        views
            .iter()
            .map(|v| {
                let f = self.renderer.render(v, Outputs::RGB)?;
                RgbImage::from_raw(f.width, f.height, f.rgb).ok_or_else(|| TwinError::Input("a render of the wrong size".into()))
            })
            .collect()
    }
}

/// The search's parameters over `numbers`: per corridor its width (0.2 m steps), height
/// (0.15 m) and branch (0.5 m), then per wall a shift of all its items (0.5 m), then every
/// boundary along the wall (0.3 m): an item's edge, or the end of one and the start of the
/// next where they are at most [`TIED_GAP_M`] apart.
fn parameters(numbers: &[CorridorNumber]) -> Vec<Parameter> {
    let mut out = Vec::new();
    let corridors = numbers.iter().map(|n| n.corridor + 1).max().unwrap_or(0);
    for c in 0..corridors {
        for (i, n) in numbers.iter().enumerate().filter(|(_, n)| n.corridor == c && n.item.is_none()) {
            let step = match n.key {
                "width" => 0.2,
                "height" => 0.15,
                _ => 0.5,
            };
            out.push(Parameter { name: n.name(), members: vec![i], step, local: None });
        }
        for side in ["left", "right"] {
            let on_side: Vec<usize> = (0..numbers.len()).filter(|&i| numbers[i].corridor == c && numbers[i].side.as_deref() == Some(side)).collect();
            if on_side.is_empty() {
                continue;
            }
            out.push(Parameter { name: format!("corridor[{c}].{side}.shift"), members: on_side.clone(), step: 0.5, local: None });
            // The edges in order along the wall (an item's `from` before its `to`).
            let mut edges = on_side;
            edges.sort_by(|&a, &b| numbers[a].value.total_cmp(&numbers[b].value).then((numbers[a].key == "from").cmp(&(numbers[b].key == "from")).reverse()));
            let mut k = 0;
            while k < edges.len() {
                let e = edges[k];
                let tied = numbers[e].key == "to" && edges.get(k + 1).is_some_and(|&n| numbers[n].key == "from" && numbers[n].value - numbers[e].value <= TIED_GAP_M);
                let members = if tied { vec![e, edges[k + 1]] } else { vec![e] };
                let at = members.iter().map(|&m| numbers[m].value).sum::<f32>() / members.len() as f32;
                let label = members.iter().map(|&m| numbers[m].key_path()).collect::<Vec<_>>().join("+");
                out.push(Parameter { name: format!("corridor[{c}].{label}"), members: members.clone(), step: 0.3, local: Some((c, at)) });
                k += members.len();
            }
        }
    }
    out
}

/// Whether a camera at `view` may see an edge moved within `range` (m along the corridor
/// `frame`): the edge lies at most [`AHEAD_M`] ahead of it or [`BEHIND_M`] behind it, in the
/// direction it looks along the corridor.
fn sees(frame: &CorridorFrame, view: &View, range: (f32, f32)) -> bool {
    let t = frame.along(view.pose.position);
    let forward = view.pose.rotation * glam::Vec3::NEG_Z;
    let (lo, hi) = if forward.dot(frame.direction()) >= 0.0 { (t - BEHIND_M, t + AHEAD_M) } else { (t - AHEAD_M, t + BEHIND_M) };
    range.0 <= hi && range.1 >= lo
}

/// Whether `values` keep every item at least [`MIN_ITEM_M`] long and the corridor's width
/// and height positive (the builder checks the rest when the candidate loads).
fn plausible(numbers: &[CorridorNumber], values: &[f32]) -> bool {
    numbers.iter().enumerate().all(|(i, n)| match (n.item, n.key) {
        (Some(k), "from") => numbers.iter().zip(values).find(|(m, _)| m.corridor == n.corridor && m.item == Some(k) && m.key == "to").is_none_or(|(_, to)| to - values[i] >= MIN_ITEM_M),
        (None, _) => values[i] > 0.0,
        _ => true,
    })
}

/// A candidate's objective and its renders' descriptors (every frame's, in order).
struct Evaluated {
    objective: f64,
    rendered: Vec<Vec<f32>>,
}

/// The search's state: the scene text, the numbers and the parameters moving them, the
/// real frames' descriptors, the best layout so far and its renders' descriptors.
struct Search<'a, L: FnMut(&Step)> {
    path: &'a Path,
    text: &'a str,
    frames: Vec<CorridorFrame>,
    numbers: Vec<CorridorNumber>,
    params: Vec<Parameter>,
    views: &'a [View],
    real: &'a [Vec<f32>],
    descriptor: &'a Descriptor,
    renderer: LayoutRenderer,
    best: Vec<f32>,
    rendered: Vec<Vec<f32>>,
    evaluations: usize,
    renders: usize,
    steps: Vec<Step>,
    log: L,
}

impl<L: FnMut(&Step)> Search<'_, L> {
    /// The objective of the layout `values` and the renders' descriptors it gives, with
    /// only the frames `which` rendered again (the others keep the current renders'); None when the
    /// candidate does not load (the builder refuses it).
    fn evaluate(&mut self, values: &[f32], which: &[usize]) -> Result<Option<Evaluated>, TwinError> {
        let Ok(scene) = crate::scene::load_str(&with_corridor_numbers(self.text, &self.numbers, values), self.path) else { return Ok(None) };
        let views: Vec<View> = which.iter().map(|&i| self.views[i]).collect();
        let images = self.renderer.render(&scene, &views)?;
        let described = self.descriptor.describe_images(&images)?;
        let mut rendered = self.rendered.clone();
        for (&i, d) in which.iter().zip(described) {
            rendered[i] = d;
        }
        self.evaluations += 1;
        self.renders += which.len();
        Ok(Some(Evaluated { objective: contrastive(self.real, &rendered), rendered }))
    }

    /// The frames a move of `p` by up to `step` may change: all for a global parameter.
    fn affected(&self, p: &Parameter, step: f32) -> Vec<usize> {
        (0..self.views.len()).filter(|&i| p.local.is_none_or(|(c, at)| sees(&self.frames[c], &self.views[i], (at - step, at + step)))).collect()
    }
}

impl<L: FnMut(&Step)> super::search::Coordinates for Search<'_, L> {
    /// The moved numbers and the renders' descriptors with them.
    type Move = (Vec<f32>, Vec<Vec<f32>>);

    fn parameters(&self) -> usize {
        self.params.len()
    }

    /// Only the frames that see the moved edge are rendered again.
    fn moves(&mut self, k: usize, scale: f32) -> Result<Vec<(f64, Self::Move)>, TwinError> {
        let step = self.params[k].step * scale;
        let which = self.affected(&self.params[k], step);
        let mut candidates = Vec::with_capacity(2);
        if which.is_empty() {
            return Ok(candidates);
        }
        for sign in [1.0f32, -1.0] {
            let mut v = self.best.clone();
            self.params[k].members.iter().for_each(|&m| v[m] += sign * step);
            if !plausible(&self.numbers, &v) {
                continue;
            }
            if let Some(e) = self.evaluate(&v, &which)? {
                candidates.push((e.objective, (v, e.rendered)));
            }
        }
        Ok(candidates)
    }

    fn accept(&mut self, k: usize, objective: f64, (v, rendered): Self::Move) {
        let p = &self.params[k];
        let s = Step { evaluation: self.evaluations, parameter: p.name.clone(), value: v[p.members[0]], objective };
        (self.best, self.rendered) = (v, rendered);
        (self.log)(&s);
        self.steps.push(s);
    }

    /// Every frame again: the renders kept by the local moves become the fitted layout's,
    /// and the objective exact.
    fn end_round(&mut self, _: f64) -> Result<f64, TwinError> {
        let (all, best) = ((0..self.views.len()).collect::<Vec<_>>(), self.best.clone());
        let e = self.evaluate(&best, &all)?.expect("an accepted layout loads");
        self.rendered = e.rendered;
        Ok(e.objective)
    }
}

/// The corridors' frames and layout numbers of scene text `text` (the file `path`; `scene`
/// is it loaded), or why its layout cannot be fitted: the scene has no `[[corridor]]`, or it
/// has photo textures (they are baked onto a layout: fit it first). `fit_walk` asks before
/// it fits anything.
pub fn fittable(path: &Path, text: &str, scene: &Scene) -> Result<(Vec<CorridorFrame>, Vec<CorridorNumber>), TwinError> {
    let (frames, numbers) = corridor_numbers(text, path)?;
    if frames.is_empty() {
        return Err(TwinError::Input(format!("{}: the layout fit moves a `[[corridor]]`'s width, height and items, and the scene has no `[[corridor]]`", path.display())));
    }
    if scene.materials.iter().any(|m| m.photo) {
        return Err(TwinError::Input(format!("{}: the scene has photo textures, which are baked onto its layout: fit the layout first (`--parts layout,texture` bakes onto the fitted one)", path.display())));
    }
    Ok((frames, numbers))
}

/// Fits the layout of the `[[corridor]]` entries of scene text `text` (the file `path`;
/// `scene` is it loaded) to real frames whose descriptors by `descriptor` are `real`,
/// seen from `views` (at least two). A coordinate search: each round tries every parameter
/// one step up and down and keeps the better move when it raises the objective; a round
/// with no move halves every step; `rounds` rounds at most. `adapter` names the adapter to
/// render on; `log` gets every accepted move. Returns the fit and the scene text with the
/// fitted numbers written in. A scene without a `[[corridor]]`, or with photo textures
/// (they are baked onto a layout: fit it first), is refused.
#[allow(clippy::too_many_arguments)]
pub fn fit_layout(adapter: &str, path: &Path, text: &str, scene: &Scene, views: &[View], real: &[Vec<f32>], descriptor: &Descriptor, rounds: usize, mut log: impl FnMut(&Step)) -> Result<(LayoutFit, String), TwinError> {
    let (frames, numbers) = fittable(path, text, scene)?;
    if views.len() < 2 || views.len() != real.len() {
        return Err(TwinError::Input(format!("{}: a layout fit needs at least two real frames, each with a view ({} frames, {} views)", path.display(), real.len(), views.len())));
    }
    let params = parameters(&numbers);
    let start: Vec<f32> = numbers.iter().map(|n| n.value).collect();
    let mut search = Search { path, text, frames, numbers, params, views, real, descriptor, renderer: LayoutRenderer::new(adapter, scene)?, best: start.clone(), rendered: vec![Vec::new(); views.len()], evaluations: 0, renders: 0, steps: Vec::new(), log: &mut log };
    let all: Vec<usize> = (0..views.len()).collect();
    let Evaluated { objective: first, rendered } = search.evaluate(&start, &all)?.ok_or_else(|| TwinError::Input(format!("{}: the scene's own layout does not load", path.display())))?;
    search.rendered = rendered;
    search.steps.push(Step { evaluation: 1, parameter: "start".into(), value: 0.0, objective: first });
    (search.log)(&search.steps[0]);
    let value = super::search::search(&mut search, first, rounds)?;
    let best = &search.best;
    let values = search.numbers.iter().zip(best).map(|(n, &fitted)| LayoutValue { name: n.name(), start: n.value, fitted }).collect();
    let fitted_text = with_corridor_numbers(text, &search.numbers, best);
    Ok((LayoutFit { values, objective: [first, value], steps: search.steps, evaluations: search.evaluations, renders: search.renders }, fitted_text))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn numbers(text: &str) -> Vec<CorridorNumber> {
        corridor_numbers(text, Path::new("t.toml")).unwrap().1
    }

    const CORRIDOR: &str = "[[corridor]]\nlength = 20\nheight = 2.7\nbranch_at = 10\n[[corridor.items]]\nkind = \"panel\"\nside = \"right\"\nfrom = 1\nto = 3\n[[corridor.items]]\nkind = \"door\"\nside = \"right\"\nfrom = 3.25\nto = 4.1\n[[corridor.items]]\nkind = \"door\"\nside = \"left\"\nfrom = 5\nto = 6\n";

    #[test]
    fn the_parameters_tie_close_edges_and_shift_each_wall() {
        let n = numbers(CORRIDOR);
        // width (the default, missing), height, branch_at, then the items' edges.
        assert_eq!(n.iter().map(|n| (n.key, n.value)).collect::<Vec<_>>(), [("width", 2.0), ("height", 2.7), ("branch_at", 10.0), ("from", 1.0), ("to", 3.0), ("from", 3.25), ("to", 4.1), ("from", 5.0), ("to", 6.0)]);
        let p = parameters(&n);
        let names: Vec<&str> = p.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(names, ["corridor[0].width", "corridor[0].height", "corridor[0].branch_at", "corridor[0].left.shift", "corridor[0].items[2].from", "corridor[0].items[2].to", "corridor[0].right.shift", "corridor[0].items[0].from", "corridor[0].items[0].to+items[1].from", "corridor[0].items[1].to"]);
        let tied = &p[8];
        assert_eq!((tied.members.clone(), tied.local), (vec![4, 5], Some((0, 3.125))));
        assert_eq!(p[6].members, vec![3, 4, 5, 6]);
        assert!(p[6].local.is_none() && p[0].local.is_none());
    }

    #[test]
    fn written_numbers_load_back_and_the_rest_of_the_text_stays() {
        let n = numbers(CORRIDOR);
        let mut v: Vec<f32> = n.iter().map(|n| n.value).collect();
        v[0] = 2.35;
        v[4] += 0.4;
        v[5] += 0.4;
        let text = with_corridor_numbers(CORRIDOR, &n, &v);
        assert!(text.contains("length = 20\nwidth = 2.350\nheight = 2.700") && text.contains("to = 3.400\n") && text.contains("from = 3.650\n"), "{text}");
        let again: Vec<f32> = numbers(&text).iter().map(|n| n.value).collect();
        assert!(again.iter().zip(&v).all(|(a, b)| (a - b).abs() < 1e-3), "{again:?}");
        assert_eq!(text.replace("width = 2.350\n", "").replace("2.700", "2.7").replace("3.400", "3").replace("3.650", "3.25").replace("4.100", "4.1").replace("1.000", "1").replace("5.000", "5").replace("6.000", "6").replace("10.000", "10"), CORRIDOR);
    }

    #[test]
    fn too_short_items_and_a_flat_corridor_are_not_tried() {
        let n = numbers(CORRIDOR);
        let v: Vec<f32> = n.iter().map(|n| n.value).collect();
        assert!(plausible(&n, &v));
        let mut short = v.clone();
        short[3] = 2.8; // the panel 1–3 m becomes 2.8–3 m
        assert!(!plausible(&n, &short));
        let mut flat = v;
        flat[1] = 0.0;
        assert!(!plausible(&n, &flat));
    }

    #[test]
    fn a_camera_sees_edges_ahead_of_it_and_just_beside_it() {
        let frame = CorridorFrame { origin: glam::Vec3::ZERO, heading_deg: 0.0 };
        let at = |t: f32, yaw: f32| View { pose: crate::scene::Pose::from_ypr_deg(glam::Vec3::new(0.0, 1.2, -t), yaw, 0.0, 0.0), intrinsics: crate::scene::Intrinsics { width: 4, height: 4, lens: crate::scene::Lens::Pinhole { fx: 2.0, fy: 2.0, cx: 2.0, cy: 2.0 } }, exposure_ev100: 8.0 };
        assert!(sees(&frame, &at(5.0, 0.0), (10.0, 10.5)) && sees(&frame, &at(5.0, 0.0), (4.0, 4.2)));
        assert!(!sees(&frame, &at(5.0, 0.0), (26.0, 27.0)) && !sees(&frame, &at(5.0, 0.0), (2.0, 3.0)));
        // Looking back along the corridor, behind is ahead.
        assert!(sees(&frame, &at(5.0, 180.0), (2.0, 3.0)) && !sees(&frame, &at(5.0, 180.0), (10.0, 10.5)));
    }
}
