//! Domain randomisation: a profile says which factors vary and over what ranges; for
//! each frame, [`Randomizer::draw`] draws every enabled factor from the frame's own
//! generator and returns both the values drawn (recorded in the manifest) and the scene
//! state to render with (lights, materials, extra objects, camera pose, exposure).
//!
//! Factors: lighting (day / dusk / night presets, sun azimuth, elevation, illuminance,
//! colour temperature, lamps on/off and intensity, ambient), materials (hue, saturation,
//! value, roughness, texture swaps from a pool, UV offset and scale), camera jitter,
//! distractors (boxes, cylinders and human-sized capsules on floors), weather (fog, wet
//! floors, rain streaks) and the sensor model (see [`super::sensor`]).
//!
//! One file per concern: [`profile`] (what a profile holds and how it is read), [`draws`]
//! (what one frame drew), and the draws of lighting, materials and distractors in their own
//! files beside [`Randomizer`] here.

mod distractors;
pub mod draws;
mod lighting;
mod materials;
pub mod profile;

pub use draws::{CameraDraw, DistractorDraw, Draws, FrameSetup, LightingDraw, MaterialDraw, WeatherDraw};
pub use materials::shift_hsv;
pub use profile::{CameraRanges, DistractorRanges, LightingRanges, MaterialRanges, Preset, Profile, Retexture, Shape, WeatherRanges};

use super::collide::Collider;
use super::rng::stream;
use super::sensor::SensorParams;
use crate::render::Lighting;
use crate::scene::error::SceneError;
use crate::scene::{Fog, Material, Pose, Scene, SemanticClass};
use glam::{Vec2, Vec3};
use rand::Rng;
use rand_pcg::Pcg64;

/// Distractor materials added to the scene (their colours are drawn per frame).
pub const DISTRACTOR_MATERIALS: usize = 8;
/// Most distractors per frame.
pub const MAX_DISTRACTORS: u32 = 32;

/// Draws frames' setups for one scene and profile.
pub struct Randomizer {
    profile: Profile,
    base_lighting: Lighting,
    base_materials: Vec<Material>,
    /// The textures a material may be swapped to (index into the scene's, file name):
    /// every one but the photo-texture pages.
    swap_pool: Vec<(usize, String)>,
    /// Index of the first distractor material.
    distractor_material: usize,
    /// Next free instance id (distractors take the ids from here on).
    first_instance: u16,
    /// Upward-facing triangles of floor-like elements, with cumulative areas.
    floors: Vec<([Vec3; 3], f32)>,
    collider: Collider,
}

impl Randomizer {
    /// Prepares `scene` for `profile`: adds the pool textures and the distractor materials
    /// to it (so the renderer is built with them) and indexes its floors.
    pub fn new(scene: &mut Scene, profile: Profile) -> Result<Self, SceneError> {
        if let Some(m) = &profile.materials {
            for path in &m.pool {
                let t = crate::scene::texture::load(path)?;
                scene.textures.push(t);
            }
        }
        for r in &profile.retexture {
            let Some(m) = scene.materials.iter().position(|m| m.name == r.material) else {
                let have: Vec<&str> = scene.materials.iter().map(|m| m.name.as_str()).collect();
                return Err(SceneError::file(&r.texture, format!("profile `{}` retextures material `{}`, which the scene does not have (have: {})", profile.name, r.material, have.join(", "))));
            };
            scene.textures.push(crate::scene::texture::load(&r.texture)?);
            scene.materials[m].texture = Some(scene.textures.len() - 1);
            if let Some([u, v]) = r.uv_scale {
                scene.materials[m].uv_scale = Vec2::new(u, v);
            }
        }
        let distractor_material = scene.materials.len();
        if profile.distractors.is_some() {
            for k in 0..DISTRACTOR_MATERIALS {
                scene.materials.push(Material { name: format!("distractor{k}"), base_color: Vec3::splat(0.5), texture: None, roughness: 0.6, metallic: 0.0, emissive: Vec3::ZERO, uv_scale: Vec2::ONE, uv_offset: Vec2::ZERO, opacity: 1.0, photo: false });
            }
        }
        let floor_like = [SemanticClass::Floor, SemanticClass::Road, SemanticClass::Sidewalk];
        let mut floors = Vec::new();
        let mut total = 0.0;
        for e in scene.elements.iter().filter(|e| floor_like.contains(&e.class)) {
            for (_, m) in &e.surfaces {
                for t in m.indices.chunks_exact(3) {
                    let tri = [m.positions[t[0] as usize], m.positions[t[1] as usize], m.positions[t[2] as usize]];
                    let n = (tri[1] - tri[0]).cross(tri[2] - tri[0]);
                    if n.y > 0.0 && n.normalize().y > 0.9 {
                        total += n.length() / 2.0;
                        floors.push((tri, total));
                    }
                }
            }
        }
        Ok(Randomizer {
            base_lighting: Lighting::of(scene),
            swap_pool: scene
                .textures
                .iter()
                .enumerate()
                .filter(|(k, _)| !scene.materials.iter().any(|m| m.photo && m.texture == Some(*k)))
                .map(|(k, t)| (k, t.path.file_name().map_or_else(|| t.path.display().to_string(), |n| n.to_string_lossy().into_owned())))
                .collect(),
            distractor_material,
            first_instance: scene.elements.iter().map(|e| e.instance).max().unwrap_or(0).saturating_add(1),
            floors,
            collider: Collider::new(scene),
            base_materials: scene.materials.clone(),
            profile,
        })
    }

    /// The profile in use.
    pub fn profile(&self) -> &Profile {
        &self.profile
    }

    /// Draws frame `index`'s setup from `(seed, index)`, starting from `pose`. `clip` is
    /// the frame's clip and the pose of the clip's first frame: with [`Profile::per_clip`]
    /// the scene draws come from `(seed, clip)` and distractors are placed around that
    /// first pose, so they stand still while the camera drives past.
    pub fn draw(&self, seed: u64, index: u64, pose: Pose, clip: Option<(u64, Pose)>) -> FrameSetup {
        let mut frame_rng = stream(seed, index, "randomize");
        let (mut clip_rng, anchor) = match clip.filter(|_| self.profile.per_clip) {
            Some((id, first)) => (Some(stream(seed, id, "randomize-clip")), first),
            None => (None, pose),
        };
        // The stream of the scene draws: the clip's, else the frame's own.
        fn scene<'r>(clip: &'r mut Option<Pcg64>, frame: &'r mut Pcg64) -> &'r mut Pcg64 {
            clip.as_mut().unwrap_or(frame)
        }
        let mut lighting = self.base_lighting.clone();
        let mut materials = self.base_materials.clone();
        let mut draws = Draws::default();
        let mut ev_offset = 0.0;
        let mut pose = pose;
        if let Some(l) = &self.profile.lighting {
            let d = self.draw_lighting(l, scene(&mut clip_rng, &mut frame_rng), &mut lighting);
            ev_offset = d.ev_offset;
            draws.lighting = Some(d);
        }
        if let Some(m) = &self.profile.materials {
            draws.materials = Some(self.draw_materials(m, scene(&mut clip_rng, &mut frame_rng), &mut materials));
        }
        if let Some(c) = &self.profile.camera {
            let offset = Vec3::new(c.position_m.sample(&mut frame_rng), c.position_m.sample(&mut frame_rng), c.position_m.sample(&mut frame_rng));
            let ypr = [c.yaw_deg.sample(&mut frame_rng), c.pitch_deg.sample(&mut frame_rng), c.roll_deg.sample(&mut frame_rng)];
            let original = pose.position;
            let jittered = Pose { position: original + offset, rotation: pose.rotation * Pose::from_ypr_deg(Vec3::ZERO, ypr[0], ypr[1], ypr[2]).rotation };
            // Keep the unjittered position when the offset would enter geometry.
            pose = if self.collider.is_free(jittered.position, 0.05) { jittered } else { Pose { position: original, ..jittered } };
            draws.camera = Some(CameraDraw { position: (pose.position - original).to_array(), ypr_deg: ypr });
        }
        let mut extras = Vec::new();
        if let Some(d) = &self.profile.distractors {
            let around = if clip_rng.is_some() { anchor } else { pose };
            let placed = self.draw_distractors(d, scene(&mut clip_rng, &mut frame_rng), around, &mut materials, &mut extras);
            draws.distractors = Some(placed);
        }
        if let Some(w) = &self.profile.weather {
            let rng = scene(&mut clip_rng, &mut frame_rng);
            let fog_density = if rng.random::<f32>() < w.fog { w.fog_density.sample(rng) } else { 0.0 };
            if fog_density > 0.0 {
                // Fog is lit by the sky: dim and tinted as the sky at dusk and night.
                let sky = draws.lighting.as_ref().and_then(|l| l.sky).map_or(Vec3::ONE, Vec3::from_array);
                lighting.fog = Some(Fog { density: fog_density, color: w.fog_color * sky });
            }
            let wet = rng.random::<f32>() < w.wet;
            if wet {
                for m in materials.iter_mut().filter(|m| ["carpet", "asphalt", "concrete", "floor", "road", "sidewalk"].iter().any(|k| m.name.contains(k))) {
                    m.roughness = (m.roughness * 0.3).max(0.05);
                    m.base_color *= 0.75;
                }
            }
            let rain_streaks = if rng.random::<f32>() < w.rain { w.rain_streaks.sample(rng).round() as u32 } else { 0 };
            draws.weather = Some(WeatherDraw { fog_density, wet, rain_streaks });
        }
        if let Some(s) = &self.profile.sensor {
            let mut sensor_rng = stream(seed, index, "sensor");
            let mut params = s.draw(&mut sensor_rng);
            params.rain_streaks = draws.weather.as_ref().map_or(0, |w| w.rain_streaks);
            draws.sensor = Some(params);
        } else if let Some(w) = draws.weather.as_ref().filter(|w| w.rain_streaks > 0) {
            draws.sensor = Some(SensorParams { rain_streaks: w.rain_streaks, ..SensorParams::identity() });
        }
        if let Some(o) = &self.profile.occlusion {
            draws.occlusion = Some(o.draw(&mut stream(seed, index, "occlusion")));
        }
        FrameSetup { lighting, materials, extras, pose, ev_offset, draws }
    }
}
