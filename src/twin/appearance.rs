//! Fitting the twin's material colours to a real walk through the render's instance masks:
//! the twin is rendered at the walk's poses with its instance ids, every pixel that shows
//! one material (an element of a single material, away from the element's outline, inside
//! the real frame's image circle) pairs the real frame's colour with the render's, and each
//! material's base colour (its emitted luminance, for a lamp) is moved per channel until the
//! mean rendered linear colour over its pixels meets the mean real one: first by their
//! ratio, then by secant steps on the measured response (the render is not linear in the
//! base colour: the tone curve compresses bright colours, glass blends). Channels clipped
//! at white in either image are left out. Deterministic: no random draw.

use super::{TwinError, BORDER};
use crate::render::{Outputs, Renderer, View};
use crate::scene::color::srgb_to_linear;
use crate::scene::{Material, Scene};
use glam::Vec3;
use image::RgbImage;
use serde::{Deserialize, Serialize};

/// An 8-bit channel at or above this is clipped at white: it says nothing of the colour.
const CLIPPED: u8 = 254;

/// One update moves a value by at most a factor `MAX_GAIN` either way.
const MAX_GAIN: f32 = 3.0;

/// One material's fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MaterialFit {
    /// The material's name in the scene.
    pub name: String,
    /// Pixels that paired the material with a real colour, with the fitted values.
    pub pixels: usize,
    /// Its base colour (linear RGB) before and after.
    pub base_color: [[f32; 3]; 2],
    /// Its emitted luminance (linear RGB, nits) before and after; equal for a material that
    /// emits nothing.
    pub emissive: [[f32; 3]; 2],
    /// The mean real colour over those pixels (linear RGB).
    pub real_mean: [f32; 3],
    /// The mean rendered colour over the same pixels (linear RGB) with the fitted values.
    pub render_mean: [f32; 3],
}

/// What an appearance fit found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AppearanceFit {
    /// Every material of the scene, in the scene's order (untouched ones have no pixels).
    pub materials: Vec<MaterialFit>,
    /// Update iterations run.
    pub iterations: usize,
    /// Mean absolute difference of real and rendered linear colour over the paired pixels,
    /// with the twin's values and with the fitted ones.
    pub colour_error: [f64; 2],
}

impl AppearanceFit {
    /// The fitted base colours and emission applied to `materials` (the scene's, in order).
    pub fn apply(&self, materials: &[Material]) -> Vec<Material> {
        materials
            .iter()
            .zip(&self.materials)
            .map(|(m, f)| Material { base_color: Vec3::from(f.base_color[1]), emissive: Vec3::from(f.emissive[1]), ..m.clone() })
            .collect()
    }
}

/// The material each instance id shows (index by id; None for the background and for
/// elements of more than one material).
fn instance_materials(scene: &Scene) -> Vec<Option<usize>> {
    let mut table = vec![None; scene.elements.len() + 1];
    for e in &scene.elements {
        let mut ids = e.surfaces.iter().map(|(m, _)| *m);
        if let Some(first) = ids.next() {
            if ids.all(|m| m == first) {
                table[usize::from(e.instance)] = Some(first);
            }
        }
    }
    table
}

/// Sums of real and rendered linear colour per material over one iteration's pixels.
struct Sums {
    real: Vec<[f64; 3]>,
    render: Vec<[f64; 3]>,
    /// Samples per channel (a channel clipped at white in either image is left out).
    counts: Vec<[usize; 3]>,
    pixels: Vec<usize>,
    error: f64,
}

impl Sums {
    /// Material `m`'s mean real and rendered linear colour in channel `c` over its samples.
    fn means(&self, m: usize, c: usize) -> (f64, f64) {
        let k = self.counts[m][c].max(1) as f64;
        (self.real[m][c] / k, self.render[m][c] / k)
    }
}

/// Renders every view with instance ids and pairs the pixels (see the module's docs).
fn pair(renderer: &mut Renderer, views: &[View], real: &[RgbImage], table: &[Option<usize>], materials: usize) -> Result<Sums, TwinError> {
    let mut s = Sums { real: vec![[0.0; 3]; materials], render: vec![[0.0; 3]; materials], counts: vec![[0; 3]; materials], pixels: vec![0; materials], error: 0.0 };
    for (view, photo) in views.iter().zip(real) {
        let frame = renderer.render(view, Outputs { ids: true, ..Outputs::RGB })?;
        let (w, h) = (frame.width as usize, frame.height as usize);
        if (photo.width() as usize, photo.height() as usize) != (w, h) {
            return Err(TwinError::Input(format!("the real frames are {}×{} but the twin renders {w}×{h}: fit the camera at the frames' size", photo.width(), photo.height())));
        }
        let ids = frame.instance.as_deref().expect("asked for ids");
        for y in 1..h.saturating_sub(1) {
            for x in 1..w.saturating_sub(1) {
                let p = y * w + x;
                let id = ids[p];
                if id == 0 || [p - 1, p + 1, p - w, p + w].iter().any(|&q| ids[q] != id) {
                    continue;
                }
                let Some(m) = table.get(usize::from(id)).copied().flatten() else { continue };
                let r = photo.get_pixel(x as u32, y as u32).0;
                if r.iter().all(|&c| c < BORDER) {
                    continue;
                }
                for (c, (&real_byte, &rendered)) in r.iter().zip(&frame.rgb[3 * p..3 * p + 3]).enumerate() {
                    let real_lin = f64::from(srgb_to_linear(f32::from(real_byte) / 255.0));
                    let render_lin = f64::from(srgb_to_linear(f32::from(rendered) / 255.0));
                    s.error += (real_lin - render_lin).abs() / 3.0;
                    if real_byte < CLIPPED && rendered < CLIPPED {
                        s.real[m][c] += real_lin;
                        s.render[m][c] += render_lin;
                        s.counts[m][c] += 1;
                    }
                }
                s.pixels[m] += 1;
            }
        }
    }
    Ok(s)
}

/// Fits the materials of `scene` (the scene `renderer` renders) to the real frames:
/// `real[i]` was taken at `views[i]` (the fitted camera's views of the walk). `iterations`
/// updates (each renders every view once, and once more to measure the result); a
/// material seen in fewer than `min_pixels` pixels keeps its values. The renderer is left
/// with the fitted materials. `log` gets one line per pass.
pub fn fit_appearance(renderer: &mut Renderer, scene: &Scene, views: &[View], real: &[RgbImage], iterations: usize, min_pixels: usize, mut log: impl FnMut(String)) -> Result<AppearanceFit, TwinError> {
    if views.is_empty() || views.len() != real.len() {
        return Err(TwinError::Input(format!("the appearance fit needs one real frame per view ({} frames, {} views)", real.len(), views.len())));
    }
    let table = instance_materials(scene);
    let n = scene.materials.len();
    let mut current = scene.materials.clone();
    renderer.set_materials(&current)?;
    let mut first_error = None;
    let mut previous: Vec<[Option<(f32, f64)>; 3]> = vec![[None; 3]; n];
    let mut s;
    let mut it = 0;
    loop {
        s = pair(renderer, views, real, &table, n)?;
        let paired: usize = s.pixels.iter().sum();
        s.error /= paired.max(1) as f64;
        first_error.get_or_insert(s.error);
        log(format!("appearance after {it} updates: {paired} paired pixels, mean |real − render| {:.4} (linear)", s.error));
        if it == iterations {
            break;
        }
        for (m, mat) in current.iter_mut().enumerate() {
            if s.pixels[m] < min_pixels.max(1) {
                continue;
            }
            let emits = mat.emissive.max_element() > 0.0;
            let value = if emits { &mut mat.emissive } else { &mut mat.base_color };
            for c in 0..3 {
                let (b, (t, y)) = (value[c], s.means(m, c));
                if s.counts[m][c] == 0 || y <= 1e-9 {
                    continue;
                }
                // A secant step on the render's response to this value once two points are
                // known (the tone curve compresses bright colours, where the ratio crawls),
                // else the ratio; at most a factor MAX_GAIN either way.
                let step = match previous[m][c] {
                    Some((b0, y0)) if (y - y0).abs() > 1e-6 && (b - b0).abs() > 1e-7 && (y - y0) / f64::from(b - b0) > 0.0 => b + ((t - y) * f64::from(b - b0) / (y - y0)) as f32,
                    _ => b * (t / y) as f32,
                };
                previous[m][c] = Some((b, y));
                value[c] = step.clamp(b / MAX_GAIN, b * MAX_GAIN);
            }
            if !emits {
                mat.base_color = mat.base_color.clamp(Vec3::splat(0.005), Vec3::ONE);
            }
        }
        renderer.set_materials(&current)?;
        it += 1;
    }
    let materials = scene
        .materials
        .iter()
        .zip(&current)
        .enumerate()
        .map(|(m, (a, b))| {
            MaterialFit {
                name: a.name.clone(),
                pixels: s.pixels[m],
                base_color: [a.base_color.to_array(), b.base_color.to_array()],
                emissive: [a.emissive.to_array(), b.emissive.to_array()],
                real_mean: std::array::from_fn(|c| s.means(m, c).0 as f32),
                render_mean: std::array::from_fn(|c| s.means(m, c).1 as f32),
            }
        })
        .collect();
    Ok(AppearanceFit { materials, iterations, colour_error: [first_error.unwrap_or(s.error), s.error] })
}
