//! Screen-space ambient occlusion, applied to a rendered frame on the CPU from its depth
//! and normal outputs: creases where walls meet the floor and the ceiling, door reveals
//! and the space under furniture receive less of the surrounding light, which the
//! forward renderer's hemisphere ambient does not know. Works for every lens (the
//! fisheye included) because it reconstructs camera-space points along the lens's own
//! per-pixel rays ([`RayTable`], from [`Intrinsics::unproject`]) rather than assuming a
//! pinhole; an [`Occluder`] holds them, so a training-set run computes them once.
//!
//! Per pixel: the camera-space point P and normal N; samples Q on a disc of `radius_m`
//! metres around P (in pixels, `radius_m · f / distance`), on a fixed spiral rotated per
//! pixel by interleaved-gradient noise (deterministic, no randomness); occlusion is the
//! mean of `max(0, N·(Q−P)/|Q−P| − bias) · (1 − (|Q−P|/radius_m)²)` (doubled, since only
//! the half of the disc on an occluder's side can occlude), blurred over 3×3
//! pixels, and linear light is scaled by `1 − strength · occlusion`. A flat wall has no
//! occlusion; the inside of a right-angled corner about half of the samples' worth.

use super::frame::Frame;
use super::lens::RayTable;
use crate::scene::camera::Intrinsics;
use crate::scene::color::{linear_to_srgb, srgb_to_linear};
use glam::{Vec2, Vec3, Vec4};

/// Samples per pixel.
pub const SAMPLES: usize = 16;
/// Angle (as cosine) below which a sample does not occlude: keeps slightly bent or
/// tessellated flat surfaces from darkening themselves.
pub const BIAS: f32 = 0.15;

/// Screen-space ambient occlusion for frames of one lens and image size: the lens's
/// per-pixel rays and focal length, computed once.
pub struct Occluder {
    /// Unit camera-space ray per pixel (w = 0 outside the lens's image).
    rays: Vec<Vec4>,
    /// Focal length (pixels per unit tangent, or per radian for the fisheye).
    focal: f32,
    /// Image size the rays are for.
    size: (u32, u32),
}

impl Occluder {
    /// The occluder for frames taken through `k`.
    pub fn new(k: &Intrinsics) -> Self {
        Occluder { rays: RayTable::new(k).rays, focal: k.k_matrix()[0][0], size: (k.width, k.height) }
    }

    /// The ambient occlusion of a frame as a factor in [0, 1] per pixel (1: unoccluded),
    /// from its depth and normals; `None` when the frame lacks either or is of another size.
    pub fn occlusion(&self, frame: &Frame, radius_m: f32) -> Option<Vec<f32>> {
        let (depth, normals) = (frame.depth.as_ref()?, frame.normals.as_ref()?);
        if (frame.width, frame.height) != self.size {
            return None;
        }
        Some(occlusion(depth, normals, &self.rays, self.focal, (frame.width as usize, frame.height as usize), radius_m))
    }

    /// Darkens `frame`'s RGB by its ambient occlusion ([`Self::occlusion`]) at `strength`
    /// (0: no change, 1: the full occlusion), in linear light. Returns false, changing
    /// nothing, when the frame has no depth or normals.
    pub fn apply(&self, frame: &mut Frame, strength: f32, radius_m: f32) -> bool {
        let Some(ao) = self.occlusion(frame, radius_m) else { return false };
        for (px, a) in frame.rgb.chunks_exact_mut(3).zip(&ao) {
            let scale = (1.0 - strength * (1.0 - a)).clamp(0.0, 1.0);
            if scale < 1.0 {
                for v in px {
                    *v = (linear_to_srgb(srgb_to_linear(*v as f32 / 255.0) * scale) * 255.0).round() as u8;
                }
            }
        }
        true
    }
}

/// The occlusion factor per pixel of a w × h frame from its depth (camera-space z) and
/// encoded normals, along `rays`.
fn occlusion(depth: &[f32], normals: &[u8], rays: &[Vec4], f: f32, (w, h): (usize, usize), radius_m: f32) -> Vec<f32> {
    // Camera-space points (glTF axes: the camera looks down −Z), None where nothing was hit.
    let points: Vec<Option<Vec3>> = rays
        .iter()
        .zip(depth)
        .map(|(r, z)| {
            let ray = r.truncate();
            (r.w > 0.0 && z.is_finite() && -ray.z > 0.05).then(|| ray * (z / -ray.z))
        })
        .collect();
    let spiral: Vec<Vec2> = (0..SAMPLES)
        .map(|s| {
            let t = (s as f32 + 0.5) / SAMPLES as f32;
            let a = s as f32 * 2.399_963; // the golden angle
            Vec2::new(a.cos(), a.sin()) * t.sqrt()
        })
        .collect();
    let mut occ = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let Some(p) = points[i] else { continue };
            let n = Vec3::new(normals[i * 3] as f32, normals[i * 3 + 1] as f32, normals[i * 3 + 2] as f32) / 127.5 - Vec3::ONE;
            let n = n.normalize_or_zero();
            let r_px = (radius_m * f / p.length().max(1e-3)).clamp(1.0, 24.0);
            // Interleaved gradient noise (Jimenez 2014): a per-pixel rotation of the spiral.
            let turn = (52.982_918 * (0.067_110_56 * x as f32 + 0.005_837_15 * y as f32).fract()).fract() * std::f32::consts::TAU;
            let (s, c) = turn.sin_cos();
            let mut sum = 0.0;
            for o in &spiral {
                let d = Vec2::new(o.x * c - o.y * s, o.x * s + o.y * c) * r_px;
                let (qx, qy) = ((x as f32 + d.x).round() as i64, (y as f32 + d.y).round() as i64);
                if qx < 0 || qy < 0 || qx >= w as i64 || qy >= h as i64 {
                    continue;
                }
                let Some(q) = points[qy as usize * w + qx as usize] else { continue };
                let v = q - p;
                let dist = v.length();
                if dist < 1e-4 || dist > radius_m {
                    continue;
                }
                sum += (n.dot(v) / dist - BIAS).max(0.0) * (1.0 - (dist / radius_m).powi(2));
            }
            // Only the half of the disc on an occluder's side can occlude: normalised so
            // that a sample set fully inside a crease reads 1.
            occ[i] = (2.0 * sum / SAMPLES as f32).min(1.0);
        }
    }
    // 3×3 blur of the occlusion over pixels that saw something.
    let mut out = vec![1.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            if points[y * w + x].is_none() {
                continue;
            }
            let (mut s, mut n) = (0.0, 0.0);
            for yy in y.saturating_sub(1)..(y + 2).min(h) {
                for xx in x.saturating_sub(1)..(x + 2).min(w) {
                    if points[yy * w + xx].is_some() {
                        s += occ[yy * w + xx];
                        n += 1.0;
                    }
                }
            }
            out[y * w + x] = 1.0 - s / n;
        }
    }
    out
}


#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::CameraRecord;
    use crate::scene::camera::Pose;

    /// A pinhole frame of a synthetic scene given as camera-space depth and normal per
    /// pixel (`scene(ray)` → (z, normal)).
    fn frame(k: &Intrinsics, scene: impl Fn(Vec3) -> (f32, Vec3)) -> Frame {
        let (w, h) = (k.width as usize, k.height as usize);
        let mut depth = Vec::new();
        let mut normals = Vec::new();
        for i in 0..w * h {
            let ray = k.unproject(Vec2::new((i % w) as f32 + 0.5, (i / w) as f32 + 0.5)).unwrap();
            let (z, n) = scene(ray);
            depth.push(z);
            normals.extend(((n + Vec3::ONE) * 127.5).to_array().map(|v| v.round().clamp(0.0, 255.0) as u8));
        }
        Frame { width: k.width, height: k.height, rgb: vec![180; w * h * 3], depth: Some(depth), normals: Some(normals), semantic: None, instance: None, camera: CameraRecord::new(*k, Pose::from_ypr_deg(Vec3::ZERO, 0.0, 0.0, 0.0)) }
    }

    #[test]
    fn a_flat_wall_is_unoccluded_and_a_corner_is_darkened_near_its_crease() {
        let k = Intrinsics::pinhole_hfov(64, 48, 90.0);
        // A wall facing the camera 2 m away: z = 2 everywhere, normal +Z (towards the camera).
        let occluder = Occluder::new(&k);
        let wall = frame(&k, |_| (2.0, Vec3::Z));
        let ao = occluder.occlusion(&wall, 0.5).unwrap();
        assert!(ao.iter().all(|a| *a > 0.999), "a flat wall occludes itself: min {}", ao.iter().cloned().fold(1.0, f32::min));
        // A concave corner: the wall x = 0.5 (normal −X) meets the back wall z = 2 at x = 0.5.
        let corner = frame(&k, |ray| {
            let t_back = 2.0 / -ray.z;
            let hit = ray * t_back;
            if hit.x < 0.5 {
                (2.0, Vec3::Z)
            } else {
                let t = 0.5 / ray.x;
                let p = ray * t;
                (-p.z, Vec3::NEG_X)
            }
        });
        let ao = occluder.occlusion(&corner, 0.5).unwrap();
        // The crease projects to u = cx + fx·0.5/2 = 32 + 32·0.25 = 40.
        let row = 24 * 64;
        let near = ao[row + 39];
        let far = ao[row + 20];
        assert!(near < 0.9, "next to the crease: {near}");
        assert!(far > 0.99, "1.3 m from the crease (beyond the 0.5 m radius): {far}");
        // Applied, only the pixels near the crease darken.
        let mut img = corner.clone();
        assert!(occluder.apply(&mut img, 1.0, 0.5));
        assert!(img.rgb[(row + 39) * 3] < 173 && img.rgb[(row + 20) * 3] == 180, "{} {}", img.rgb[(row + 39) * 3], img.rgb[(row + 20) * 3]);
        // Strength 0 changes nothing; a frame without depth is left alone.
        let mut same = corner.clone();
        occluder.apply(&mut same, 0.0, 0.5);
        assert_eq!(same.rgb, corner.rgb);
        let mut bare = Frame { depth: None, ..corner.clone() };
        assert!(!occluder.apply(&mut bare, 1.0, 0.5));
    }
}
