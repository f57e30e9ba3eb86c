//! Baking photo textures from a real walk ([`crate::scene::photo_texture`]): the twin's
//! surfaces take the colours the walk's photos show there. Every tile of every chart the
//! scene's faces reach is a grid of texels on its plane; each texel is projected into every
//! real frame through the frame's fitted view, kept where the twin's depth at that pixel
//! says the texel is what the camera saw (not hidden, facing the camera, inside the image
//! circle), and its albedo is the real radiance over the radiance the twin renders there
//! with every material white (the light as the twin renders it), both read through the
//! inverse of the renderer's tone curve ([`crate::render::tone`]), averaged over the frames with weight cos θ / d² (near, head-on
//! views count most). Texels no frame saw take their neighbours' colour; tiles no frame
//! saw are left out and keep their materials. Deterministic: no random draw.

use super::{TwinError, BORDER};
use crate::render::tone::aces_inverse3;
use crate::render::{Outputs, Renderer, View};
use crate::scene::color::{linear_to_srgb, srgb_to_linear};
use crate::scene::photo_texture::{self, Atlas, Page, Tile, TileKey, PAGE_PX, SLOTS, SLOT_PX};
use crate::scene::{Material, Scene};
use glam::{Mat4, Vec2, Vec3};
use image::{RgbImage, RgbaImage};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Frames farther than this from a texel (m) do not colour it.
const MAX_DISTANCE: f32 = 10.0;
/// Views more oblique than this (cosine of the angle to the face's normal) do not either.
const MIN_COS: f32 = 0.15;
/// A tile with fewer of its texels seen than this is left out.
const MIN_SEEN: f32 = 0.01;
/// Passes of filling unseen texels from their neighbours before the tile mean fills the rest.
const FILL_PASSES: usize = 24;

/// What a bake made, as `fit.json` records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TextureFit {
    /// The atlas file written (its pages beside it).
    pub atlas: PathBuf,
    /// Its SHA-256, as the fitted scene records it.
    pub sha256: String,
    /// Side of a tile (m).
    pub tile_m: f32,
    /// Real frames baked from.
    pub frames: usize,
    /// Tiles the scene's faces reach, and those baked (seen by some frame).
    pub tiles: [usize; 2],
    /// Of the baked tiles' texels, the share some frame saw.
    pub seen: f64,
    /// Atlas pages written.
    pub pages: usize,
}

/// One real frame ready to be sampled: where the camera was, how it projects, what the twin
/// showed there.
struct Sampled<'a> {
    camera_from_world: Mat4,
    position: Vec3,
    view: View,
    /// Camera-space z per pixel (the twin's).
    depth: Vec<f32>,
    /// The twin's radiance per pixel with every material white (its tone curve undone).
    white: Vec<Vec3>,
    photo: &'a RgbImage,
}

impl Sampled<'_> {
    /// The albedo estimate and weight of world point `p` on a face with normal `n`; None
    /// where this frame did not see it.
    fn sample(&self, p: Vec3, n: Vec3) -> Option<(Vec3, f32)> {
        let to = self.position - p;
        let d = to.length();
        if !(0.05..=MAX_DISTANCE).contains(&d) {
            return None;
        }
        let cos = n.dot(to) / d;
        if cos < MIN_COS {
            return None;
        }
        let pc = self.camera_from_world.transform_point3(p);
        let px = self.view.intrinsics.project(pc)?;
        let (w, h) = (self.view.intrinsics.width, self.view.intrinsics.height);
        if !(px.x >= 0.0 && px.y >= 0.0 && px.x < w as f32 && px.y < h as f32) {
            return None;
        }
        let (ix, iy) = (px.x as u32, px.y as u32);
        let k = (iy * w + ix) as usize;
        let z = self.depth[k];
        if !z.is_finite() || (-pc.z - z).abs() > 0.02 + 0.03 * d {
            return None;
        }
        if self.photo.get_pixel(ix, iy).0.iter().all(|&c| c < BORDER) {
            return None;
        }
        let white = self.white[k];
        if white.min_element() < 0.005 {
            return None;
        }
        let real = aces_inverse3(bilinear(self.photo, px));
        Some(((real / white).clamp(Vec3::ZERO, Vec3::ONE), cos / (d * d)))
    }
}

/// The linear colour of 8-bit sRGB `c` (its first three channels).
fn linear(c: &[u8]) -> Vec3 {
    Vec3::new(srgb_to_linear(f32::from(c[0]) / 255.0), srgb_to_linear(f32::from(c[1]) / 255.0), srgb_to_linear(f32::from(c[2]) / 255.0))
}

/// The linear colour of `img` at continuous pixel position `px` (pixel centres at +0.5).
fn bilinear(img: &RgbImage, px: Vec2) -> Vec3 {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let q = px - Vec2::splat(0.5);
    let (x0, y0) = (q.x.floor() as i64, q.y.floor() as i64);
    let (fx, fy) = (q.x - x0 as f32, q.y - y0 as f32);
    let at = |x: i64, y: i64| linear(&img.get_pixel(x.clamp(0, w - 1) as u32, y.clamp(0, h - 1) as u32).0);
    at(x0, y0).lerp(at(x0 + 1, y0), fx).lerp(at(x0, y0 + 1).lerp(at(x0 + 1, y0 + 1), fx), fy)
}

/// Bakes tile `key`'s texels ([`SLOT_PX`]², margins included) from `frames`; None when it
/// saw fewer than [`MIN_SEEN`] of them. Returns the texels and how many were seen.
fn bake_tile(key: TileKey, tile_m: f32, frames: &[Sampled]) -> Option<(Vec<Vec3>, usize)> {
    let n = key.chart.normal();
    let centre = key.chart.point(key.texel_uv(tile_m, SLOT_PX / 2, SLOT_PX / 2));
    let near: Vec<&Sampled> = frames.iter().filter(|f| f.position.distance(centre) <= MAX_DISTANCE + tile_m).collect();
    let side = SLOT_PX as usize;
    let mut texels: Vec<Option<Vec3>> = vec![None; side * side];
    let mut seen = 0;
    for y in 0..SLOT_PX {
        for x in 0..SLOT_PX {
            let p = key.chart.point(key.texel_uv(tile_m, x, y));
            let (mut sum, mut weight) = (Vec3::ZERO, 0.0f32);
            for f in &near {
                if let Some((albedo, w)) = f.sample(p, n) {
                    sum += albedo * w;
                    weight += w;
                }
            }
            if weight > 0.0 {
                texels[y as usize * side + x as usize] = Some(sum / weight);
                seen += 1;
            }
        }
    }
    if (seen as f32) < MIN_SEEN * (side * side) as f32 {
        return None;
    }
    fill(&mut texels, side);
    Some((texels.into_iter().map(|t| t.expect("filled")).collect(), seen))
}

/// Fills unseen texels: each pass gives every unseen texel with a seen neighbour (of 8)
/// their mean; after [`FILL_PASSES`] the rest take the mean of all seen ones.
fn fill(texels: &mut [Option<Vec3>], side: usize) {
    for _ in 0..FILL_PASSES {
        let before = texels.to_vec();
        let mut changed = false;
        for y in 0..side {
            for x in 0..side {
                if before[y * side + x].is_some() {
                    continue;
                }
                let (mut sum, mut k) = (Vec3::ZERO, 0);
                for (dx, dy) in [(-1i64, -1i64), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)] {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    if nx >= 0 && ny >= 0 && (nx as usize) < side && (ny as usize) < side {
                        if let Some(c) = before[ny as usize * side + nx as usize] {
                            sum += c;
                            k += 1;
                        }
                    }
                }
                if k > 0 {
                    texels[y * side + x] = Some(sum / k as f32);
                    changed = true;
                }
            }
        }
        if !changed {
            break;
        }
    }
    let seen: Vec<Vec3> = texels.iter().flatten().copied().collect();
    let mean = seen.iter().copied().sum::<Vec3>() / seen.len().max(1) as f32;
    texels.iter_mut().filter(|t| t.is_none()).for_each(|t| *t = Some(mean));
}

/// Bakes photo textures of `scene` (the scene `renderer` renders, its materials now
/// `current`) from the real frames of `walk`, each with the view it was taken at, into
/// `dir/atlas.json` and its pages (`page000.png` …), tiles of `tile_m` metres. The renderer
/// is left with `current`.
pub fn bake(renderer: &mut Renderer, scene: &Scene, current: &[Material], walk: &[(View, RgbImage)], tile_m: f32, dir: &Path, mut log: impl FnMut(String)) -> Result<TextureFit, TwinError> {
    if walk.is_empty() {
        return Err(TwinError::Input("the texture bake needs at least one real frame".into()));
    }
    if scene.materials.iter().any(|m| m.photo) {
        return Err(TwinError::Input(format!("{}: the scene already has photo textures (`[photo_texture]`): bake from the scene they were baked on", scene.source.display())));
    }
    photo_texture::check_tile_m(tile_m).map_err(TwinError::Input)?;
    let keys: Vec<TileKey> = photo_texture::tiles_of(&scene.elements, &scene.materials, tile_m).into_iter().collect();
    // The twin with every material white and untextured (emission kept): the light it
    // renders each pixel with.
    let white: Vec<Material> = current.iter().map(|m| Material { base_color: Vec3::ONE, texture: None, ..m.clone() }).collect();
    renderer.set_materials(&white)?;
    let rendered: Result<Vec<_>, _> = walk.iter().map(|(view, _)| renderer.render(view, Outputs { depth: true, ..Outputs::RGB })).collect();
    renderer.set_materials(current)?;
    let mut frames = Vec::with_capacity(walk.len());
    for ((view, photo), f) in walk.iter().zip(rendered?) {
        if (photo.width(), photo.height()) != (f.width, f.height) {
            return Err(TwinError::Input(format!("the real frames are {}×{} but the twin renders {}×{}: bake at the frames' size", photo.width(), photo.height(), f.width, f.height)));
        }
        let white = f.rgb.chunks_exact(3).map(|c| aces_inverse3(linear(c))).collect();
        frames.push(Sampled { camera_from_world: view.pose.world_from_camera().inverse(), position: view.pose.position, view: *view, depth: f.depth.expect("asked for depth"), white, photo });
    }
    log(format!("rendered the white twin at {} frames; baking {} tiles of {tile_m} m", frames.len(), keys.len()));
    let baked: Vec<Option<(Vec<Vec3>, usize)>> = keys.par_iter().map(|&k| bake_tile(k, tile_m, &frames)).collect();
    std::fs::create_dir_all(dir).map_err(|e| TwinError::Input(format!("{}: cannot create: {e}", dir.display())))?;
    let per_page = (SLOTS * SLOTS) as usize;
    let kept: Vec<(TileKey, Vec<Vec3>, usize)> = keys.iter().zip(baked).filter_map(|(k, b)| b.map(|(t, s)| (*k, t, s))).collect();
    let mut pages = Vec::new();
    let mut tiles = Vec::with_capacity(kept.len());
    for (p, chunk) in kept.chunks(per_page).enumerate() {
        let mut img = RgbaImage::from_pixel(PAGE_PX, PAGE_PX, image::Rgba([255; 4]));
        for (slot, (key, texels, _)) in chunk.iter().enumerate() {
            let (ox, oy) = ((slot as u32 % SLOTS) * SLOT_PX, (slot as u32 / SLOTS) * SLOT_PX);
            for (k, c) in texels.iter().enumerate() {
                let (x, y) = (k as u32 % SLOT_PX, k as u32 / SLOT_PX);
                let b = |v: f32| (linear_to_srgb(v.clamp(0.0, 1.0)) * 255.0).round() as u8;
                img.put_pixel(ox + x, oy + y, image::Rgba([b(c.x), b(c.y), b(c.z), 255]));
            }
            tiles.push(Tile { key: *key, page: p, slot: slot as u32 });
        }
        let file = format!("page{p:03}.png");
        let mut bytes = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png).map_err(|e| TwinError::Input(format!("cannot encode {file}: {e}")))?;
        super::write_file(&dir.join(&file), |f| std::io::Write::write_all(f, &bytes))?;
        pages.push(Page { file, sha256: photo_texture::sha256_hex(&bytes) });
    }
    let atlas = Atlas { tile_m, pages, tiles };
    let json = serde_json::to_string_pretty(&atlas).expect("plain values");
    let path = dir.join("atlas.json");
    super::write_file(&path, |f| std::io::Write::write_all(f, json.as_bytes()))?;
    let seen = kept.iter().map(|(_, _, s)| *s).sum::<usize>() as f64 / (kept.len().max(1) * (SLOT_PX * SLOT_PX) as usize) as f64;
    log(format!("baked {} of {} tiles ({:.0} % of their texels seen) into {} pages: {}", kept.len(), keys.len(), 100.0 * seen, atlas.pages.len(), path.display()));
    Ok(TextureFit { atlas: path, sha256: photo_texture::sha256_hex(json.as_bytes()), tile_m, frames: frames.len(), tiles: [keys.len(), kept.len()], seen, pages: atlas.pages.len() })
}
