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

use super::collide::Collider;
use super::config::{span, Source, Span};
use super::rng::stream;
use super::occlusion::{OcclusionDraw, OcclusionRanges};
use super::sensor::{SensorModel, SensorParams};
use crate::render::Lighting;
use crate::scene::color::kelvin_to_rgb;
use crate::scene::error::SceneError;
use crate::scene::{Element, Fog, Light, Material, Mesh, Pose, Scene, SemanticClass};
use glam::{Mat4, Vec2, Vec3};
use rand::Rng;
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use std::ops::Range;

/// Distractor materials added to the scene (their colours are drawn per frame).
pub const DISTRACTOR_MATERIALS: usize = 8;
/// Most distractors per frame.
pub const MAX_DISTRACTORS: u32 = 32;

/// A randomisation profile: each factor is `None` when switched off.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Profile {
    /// Name (unique in its file).
    pub name: String,
    /// Lighting.
    pub lighting: Option<LightingRanges>,
    /// Materials.
    pub materials: Option<MaterialRanges>,
    /// Camera jitter.
    pub camera: Option<CameraRanges>,
    /// Distractor objects.
    pub distractors: Option<DistractorRanges>,
    /// Weather.
    pub weather: Option<WeatherRanges>,
    /// The sensor model.
    pub sensor: Option<SensorModel>,
    /// Screen-space ambient occlusion ([`super::occlusion`]).
    pub occlusion: Option<OcclusionRanges>,
    /// Materials given another texture for every frame (`[[randomization.retexture]]`):
    /// a twin change such as ceiling tiles, measured as a profile against the scene's own.
    pub retexture: Vec<Retexture>,
    /// Scene draws per clip (`per_clip = true`): every frame of a clip (a traversal of a
    /// junction, a walk) shares its lighting, materials, distractors and weather, drawn
    /// from (seed, clip), as a video does; camera jitter, the sensor and occlusion stay
    /// per frame. Frames outside clips draw per frame as usual.
    pub per_clip: bool,
}

/// `[[randomization.retexture]]`: the scene material `material` drawn with `texture` at
/// `uv_scale` (repeats per metre) in every frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Retexture {
    /// Name of a material of the scene.
    pub material: String,
    /// The texture file (relative to the profile's file when read; resolved here).
    pub texture: std::path::PathBuf,
    /// UV scale; default: the material's own.
    pub uv_scale: Option<[f32; 2]>,
}

/// A lighting preset: sun and ambient ranges typical of a time of day.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// High sun, bright sky.
    Day,
    /// Low warm sun, dim sky.
    Dusk,
    /// No sun, faint sky, lamps on.
    Night,
}

impl Preset {
    /// (sun elevation°, sun illuminance lux, ambient scale, colour temperature K, EV offset).
    fn ranges(self) -> (Span, Span, Span, Span, f32) {
        match self {
            Preset::Day => (Span(25.0, 70.0), Span(40_000.0, 100_000.0), Span(0.7, 1.3), Span(5000.0, 6500.0), 0.0),
            Preset::Dusk => (Span(1.0, 8.0), Span(400.0, 4000.0), Span(0.03, 0.1), Span(2700.0, 3500.0), -4.0),
            Preset::Night => (Span(0.0, 0.0), Span(0.0, 0.0), Span(0.0005, 0.003), Span(2700.0, 4000.0), -8.0),
        }
    }

    /// The sky's dimming (a factor range) and tint at this time of day, as output colour
    /// after the preset's exposure: a dusk sky glows warm at about half the day sky's
    /// brightness, a night sky is a dim blue; None by day (the scene's own background).
    fn sky(self) -> Option<(Span, Vec3)> {
        match self {
            Preset::Day => None,
            Preset::Dusk => Some((Span(0.35, 0.7), Vec3::new(1.0, 0.72, 0.55))),
            Preset::Night => Some((Span(0.02, 0.06), Vec3::new(0.45, 0.55, 1.0))),
        }
    }
}

/// `[randomization.lighting]`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LightingRanges {
    /// Presets to draw from (empty: keep the scene's time of day).
    pub presets: Vec<Preset>,
    /// Sun azimuth (degrees).
    pub sun_azimuth_deg: Option<Span>,
    /// Sun elevation (degrees), overriding the preset's.
    pub sun_elevation_deg: Option<Span>,
    /// Sun illuminance (lux), overriding the preset's.
    pub sun_illuminance: Option<Span>,
    /// Colour temperature of the sun and lamps (K).
    pub color_temperature_k: Option<Span>,
    /// Factor on the scene's ambient light, overriding the preset's.
    pub ambient_scale: Option<Span>,
    /// Probability that the lamps are on.
    pub lamps_on: f32,
    /// Factor on every lamp's intensity.
    pub lamp_intensity: Span,
}

/// `[randomization.materials]`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MaterialRanges {
    /// Hue shift (degrees).
    pub hue_deg: Span,
    /// Saturation factor.
    pub saturation: Span,
    /// Value (brightness) factor.
    pub value: Span,
    /// Roughness factor.
    pub roughness: Span,
    /// Probability that a textured material swaps its texture for another from the pool.
    pub texture_swap: f32,
    /// Extra texture files for the pool (the scene's own textures are always in it).
    pub pool: Vec<std::path::PathBuf>,
    /// UV offset (repeats, both axes).
    pub uv_offset: Span,
    /// UV scale factor.
    pub uv_scale: Span,
}

/// `[randomization.camera]`: offsets added to each pose.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraRanges {
    /// Position offset per axis (m).
    pub position_m: Span,
    /// Yaw offset (degrees).
    pub yaw_deg: Span,
    /// Pitch offset (degrees).
    pub pitch_deg: Span,
    /// Roll offset (degrees).
    pub roll_deg: Span,
}

/// Distractor shapes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shape {
    /// A box 0.2–1.0 m on a side.
    Box,
    /// A cylinder (bins, bollards).
    Cylinder,
    /// A human-sized capsule (about 1.5–1.9 m tall).
    Capsule,
    /// A standing person (1.55–1.95 m): legs, torso, arms, neck and head in human
    /// proportions, one clothing colour.
    Person,
}

/// `[randomization.distractors]`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DistractorRanges {
    /// How many per frame (whole numbers).
    pub count: Span,
    /// Shapes to draw from.
    pub shapes: Vec<Shape>,
    /// Closest a distractor may stand to the camera (m).
    pub min_distance: f32,
    /// Farthest a distractor may stand from the camera (m).
    pub max_distance: f32,
}

/// `[randomization.weather]`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WeatherRanges {
    /// Probability of fog.
    pub fog: f32,
    /// Fog density per metre.
    pub fog_density: Span,
    /// Fog colour (linear RGB, as displayed).
    pub fog_color: Vec3,
    /// Probability of wet floors (lower roughness, darker base colour).
    pub wet: f32,
    /// Probability of rain streaks (drawn by the sensor stage).
    pub rain: f32,
    /// Streaks per image when raining.
    pub rain_streaks: Span,
}

/// Every value drawn for one frame, as recorded in the manifest.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Draws {
    /// Lighting values, when lighting is randomised.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lighting: Option<LightingDraw>,
    /// Per-material values, when materials are randomised.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub materials: Option<Vec<MaterialDraw>>,
    /// Camera offsets, when jittered.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraDraw>,
    /// Distractors placed (empty when off or none drawn).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub distractors: Option<Vec<DistractorDraw>>,
    /// Weather, when randomised.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub weather: Option<WeatherDraw>,
    /// Sensor-model parameters, when the sensor model is on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sensor: Option<SensorParams>,
    /// Ambient occlusion, when on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub occlusion: Option<OcclusionDraw>,
}

/// Drawn lighting.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LightingDraw {
    /// Preset drawn, if any.
    pub preset: Option<Preset>,
    /// Sun azimuth and elevation (degrees) and illuminance (lux), when the scene has a sun.
    pub sun: Option<[f32; 3]>,
    /// Colour temperature (K), when drawn.
    pub color_temperature_k: Option<f32>,
    /// Ambient factor.
    pub ambient_scale: f32,
    /// Lamps on or off.
    pub lamps_on: bool,
    /// Lamp intensity factor.
    pub lamp_intensity: f32,
    /// Exposure offset applied with the preset (EV).
    pub ev_offset: f32,
    /// The factor (per channel) on the background and fog colours at dusk or night.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sky: Option<[f32; 3]>,
}

/// Drawn material change.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MaterialDraw {
    /// Material name.
    pub material: String,
    /// Hue shift (degrees), saturation and value factors.
    pub hsv: [f32; 3],
    /// Roughness factor.
    pub roughness: f32,
    /// Texture file name after a swap, when swapped.
    pub texture: Option<String>,
    /// UV offset and scale factor.
    pub uv: [f32; 3],
}

/// Drawn camera offsets.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraDraw {
    /// Position offset (m).
    pub position: [f32; 3],
    /// Yaw, pitch, roll offsets (degrees).
    pub ypr_deg: [f32; 3],
}

/// One distractor placed.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DistractorDraw {
    /// Shape.
    pub shape: Shape,
    /// Foot position (m).
    pub position: [f32; 3],
    /// Size (m): box extents, or radius, height, 0.
    pub size: [f32; 3],
    /// Yaw (degrees).
    pub yaw_deg: f32,
    /// Linear RGB colour.
    pub color: [f32; 3],
    /// Instance id in the instance mask.
    pub instance: u16,
}

/// Drawn weather.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WeatherDraw {
    /// Fog density (0: no fog).
    pub fog_density: f32,
    /// Wet floors.
    pub wet: bool,
    /// Rain streaks drawn (0: no rain).
    pub rain_streaks: u32,
}

/// Everything one frame is rendered with.
#[derive(Debug, Clone)]
pub struct FrameSetup {
    /// Lights, ambient and fog.
    pub lighting: Lighting,
    /// The material table (scene materials, then distractor materials).
    pub materials: Vec<Material>,
    /// Distractor elements.
    pub extras: Vec<Element>,
    /// The camera pose after jitter.
    pub pose: Pose,
    /// Exposure offset (EV) to add to the camera's.
    pub ev_offset: f32,
    /// What was drawn.
    pub draws: Draws,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ProfileDef {
    name: String,
    /// Resolved by [`super::config`] before the profile is read.
    #[serde(rename = "extends")]
    _extends: Option<serde::de::IgnoredAny>,
    lighting: Option<toml::Table>,
    materials: Option<toml::Table>,
    camera: Option<toml::Table>,
    distractors: Option<toml::Table>,
    weather: Option<toml::Table>,
    sensor: Option<toml::Table>,
    occlusion: Option<toml::Table>,
    retexture: Option<Vec<Retexture>>,
    per_clip: Option<bool>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LightingDef {
    enabled: Option<bool>,
    presets: Option<Vec<Preset>>,
    sun_azimuth_deg: Option<super::config::RangeDef>,
    sun_elevation_deg: Option<super::config::RangeDef>,
    sun_illuminance: Option<super::config::RangeDef>,
    color_temperature_k: Option<super::config::RangeDef>,
    ambient_scale: Option<super::config::RangeDef>,
    lamps_on: Option<f64>,
    lamp_intensity: Option<super::config::RangeDef>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MaterialsDef {
    enabled: Option<bool>,
    hue_deg: Option<super::config::RangeDef>,
    saturation: Option<super::config::RangeDef>,
    value: Option<super::config::RangeDef>,
    roughness: Option<super::config::RangeDef>,
    texture_swap: Option<f64>,
    pool: Option<Vec<String>>,
    uv_offset: Option<super::config::RangeDef>,
    uv_scale: Option<super::config::RangeDef>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraDef {
    enabled: Option<bool>,
    position_m: Option<super::config::RangeDef>,
    yaw_deg: Option<super::config::RangeDef>,
    pitch_deg: Option<super::config::RangeDef>,
    roll_deg: Option<super::config::RangeDef>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DistractorsDef {
    enabled: Option<bool>,
    count: Option<super::config::RangeDef>,
    shapes: Option<Vec<Shape>>,
    min_distance: Option<f64>,
    max_distance: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct WeatherDef {
    enabled: Option<bool>,
    fog: Option<f64>,
    fog_density: Option<super::config::RangeDef>,
    fog_color: Option<[f64; 3]>,
    wet: Option<f64>,
    rain: Option<f64>,
    rain_streaks: Option<super::config::RangeDef>,
}

/// A probability in [0, 1].
fn probability(src: &Source, sp: &Range<usize>, field: &str, p: Option<f64>, default: f32) -> Result<f32, SceneError> {
    match p {
        None => Ok(default),
        Some(p) if (0.0..=1.0).contains(&p) => Ok(p as f32),
        Some(p) => Err(src.err(sp, field, format!("is a probability; {p} is not in [0, 1]"))),
    }
}

impl Profile {
    /// Reads one `[[randomization]]` table.
    pub fn from_table(src: &Source, table: &toml::Table, sp: &Range<usize>, field: &str) -> Result<Self, SceneError> {
        let d: ProfileDef = src.parse(table, sp, field)?;
        let f = |section: &str, key: &str| format!("{field}.{section}.{key}");
        let on = |e: Option<bool>| e.unwrap_or(true);
        let mut p = Profile { name: d.name, per_clip: d.per_clip.unwrap_or(false), ..Default::default() };
        if let Some(t) = &d.lighting {
            let l: LightingDef = src.parse(t, sp, &format!("{field}.lighting"))?;
            let opt = |k: &str, r: Option<super::config::RangeDef>, min: f32, max: f32| r.map(|r| span(src, sp, &f("lighting", k), Some(r), Span::fixed(0.0), min, max)).transpose();
            p.lighting = on(l.enabled).then_some(LightingRanges {
                presets: l.presets.unwrap_or_default(),
                sun_azimuth_deg: opt("sun_azimuth_deg", l.sun_azimuth_deg, -720.0, 720.0)?,
                sun_elevation_deg: opt("sun_elevation_deg", l.sun_elevation_deg, -10.0, 90.0)?,
                sun_illuminance: opt("sun_illuminance", l.sun_illuminance, 0.0, 200_000.0)?,
                color_temperature_k: opt("color_temperature_k", l.color_temperature_k, 1000.0, 20_000.0)?,
                ambient_scale: opt("ambient_scale", l.ambient_scale, 0.0, 100.0)?,
                lamps_on: probability(src, sp, &f("lighting", "lamps_on"), l.lamps_on, 1.0)?,
                lamp_intensity: span(src, sp, &f("lighting", "lamp_intensity"), l.lamp_intensity, Span::fixed(1.0), 0.0, 100.0)?,
            });
        }
        if let Some(t) = &d.materials {
            let m: MaterialsDef = src.parse(t, sp, &format!("{field}.materials"))?;
            let pool = m.pool.unwrap_or_default().iter().map(|p| src.resolve(p)).collect();
            p.materials = on(m.enabled).then_some(MaterialRanges {
                hue_deg: span(src, sp, &f("materials", "hue_deg"), m.hue_deg, Span::fixed(0.0), -180.0, 180.0)?,
                saturation: span(src, sp, &f("materials", "saturation"), m.saturation, Span::fixed(1.0), 0.0, 4.0)?,
                value: span(src, sp, &f("materials", "value"), m.value, Span::fixed(1.0), 0.0, 4.0)?,
                roughness: span(src, sp, &f("materials", "roughness"), m.roughness, Span::fixed(1.0), 0.0, 10.0)?,
                texture_swap: probability(src, sp, &f("materials", "texture_swap"), m.texture_swap, 0.0)?,
                pool,
                uv_offset: span(src, sp, &f("materials", "uv_offset"), m.uv_offset, Span::fixed(0.0), -100.0, 100.0)?,
                uv_scale: span(src, sp, &f("materials", "uv_scale"), m.uv_scale, Span::fixed(1.0), 0.01, 100.0)?,
            });
        }
        if let Some(t) = &d.camera {
            let c: CameraDef = src.parse(t, sp, &format!("{field}.camera"))?;
            p.camera = on(c.enabled).then_some(CameraRanges {
                position_m: span(src, sp, &f("camera", "position_m"), c.position_m, Span::fixed(0.0), -10.0, 10.0)?,
                yaw_deg: span(src, sp, &f("camera", "yaw_deg"), c.yaw_deg, Span::fixed(0.0), -180.0, 180.0)?,
                pitch_deg: span(src, sp, &f("camera", "pitch_deg"), c.pitch_deg, Span::fixed(0.0), -89.0, 89.0)?,
                roll_deg: span(src, sp, &f("camera", "roll_deg"), c.roll_deg, Span::fixed(0.0), -180.0, 180.0)?,
            });
        }
        if let Some(t) = &d.distractors {
            let c: DistractorsDef = src.parse(t, sp, &format!("{field}.distractors"))?;
            let min_distance = c.min_distance.unwrap_or(0.8) as f32;
            let max_distance = c.max_distance.unwrap_or(8.0) as f32;
            if !(0.0..=1e3).contains(&min_distance) || !(min_distance..=1e4).contains(&max_distance) {
                return Err(src.err(sp, &f("distractors", "max_distance"), "need 0 ≤ min_distance ≤ max_distance"));
            }
            p.distractors = on(c.enabled).then_some(DistractorRanges {
                count: span(src, sp, &f("distractors", "count"), c.count, Span(0.0, 3.0), 0.0, MAX_DISTRACTORS as f32)?,
                shapes: c.shapes.filter(|s| !s.is_empty()).unwrap_or(vec![Shape::Box, Shape::Cylinder, Shape::Capsule]),
                min_distance,
                max_distance,
            });
        }
        if let Some(t) = &d.weather {
            let w: WeatherDef = src.parse(t, sp, &format!("{field}.weather"))?;
            let c = w.fog_color.unwrap_or([0.7, 0.72, 0.75]);
            p.weather = on(w.enabled).then_some(WeatherRanges {
                fog: probability(src, sp, &f("weather", "fog"), w.fog, 0.0)?,
                fog_density: span(src, sp, &f("weather", "fog_density"), w.fog_density, Span(0.01, 0.05), 0.0, 10.0)?,
                fog_color: Vec3::new(c[0] as f32, c[1] as f32, c[2] as f32).clamp(Vec3::ZERO, Vec3::ONE),
                wet: probability(src, sp, &f("weather", "wet"), w.wet, 0.0)?,
                rain: probability(src, sp, &f("weather", "rain"), w.rain, 0.0)?,
                rain_streaks: span(src, sp, &f("weather", "rain_streaks"), w.rain_streaks, Span(50.0, 200.0), 0.0, 10_000.0)?,
            });
        }
        if let Some(t) = &d.sensor {
            p.sensor = SensorModel::from_table(src, t, sp, &format!("{field}.sensor"))?;
        }
        for (k, r) in d.retexture.unwrap_or_default().into_iter().enumerate() {
            if r.uv_scale.is_some_and(|s| s.iter().any(|v| !v.is_finite() || *v <= 0.0 || *v > 1e3)) {
                return Err(src.err(sp, &format!("{field}.retexture[{k}].uv_scale"), "must be two numbers in (0, 1000]"));
            }
            p.retexture.push(Retexture { texture: src.resolve(&r.texture.to_string_lossy()), ..r });
        }
        if let Some(t) = &d.occlusion {
            p.occlusion = OcclusionRanges::from_table(src, t, sp, &format!("{field}.occlusion"))?;
        }
        Ok(p)
    }
}

/// Draws frames' setups for one scene and profile.
pub struct Randomizer {
    profile: Profile,
    base_lighting: Lighting,
    base_materials: Vec<Material>,
    texture_names: Vec<String>,
    /// Index of the first distractor material.
    distractor_material: usize,
    /// Next free instance id (distractors take the ids from here on).
    first_instance: u16,
    /// Upward-facing triangles of floor-like elements, with cumulative areas.
    floors: Vec<([Vec3; 3], f32)>,
    collider: Collider,
}


/// Hue rotation, saturation and value scaling of a linear RGB colour (in HSV space).
pub fn shift_hsv(c: Vec3, hue_deg: f32, saturation: f32, value: f32) -> Vec3 {
    let (max, min) = (c.max_element(), c.min_element());
    let delta = max - min;
    let mut h = if delta <= 1e-6 {
        0.0
    } else if max == c.x {
        60.0 * ((c.y - c.z) / delta).rem_euclid(6.0)
    } else if max == c.y {
        60.0 * ((c.z - c.x) / delta + 2.0)
    } else {
        60.0 * ((c.x - c.y) / delta + 4.0)
    };
    let s = if max <= 1e-6 { 0.0 } else { delta / max };
    h = (h + hue_deg).rem_euclid(360.0);
    let (s, v) = ((s * saturation).clamp(0.0, 1.0), (max * value).clamp(0.0, 1.0));
    let cc = v * s;
    let x = cc * (1.0 - ((h / 60.0).rem_euclid(2.0) - 1.0).abs());
    let m = v - cc;
    let (r, g, b) = match (h / 60.0) as u32 {
        0 => (cc, x, 0.0),
        1 => (x, cc, 0.0),
        2 => (0.0, cc, x),
        3 => (0.0, x, cc),
        4 => (x, 0.0, cc),
        _ => (cc, 0.0, x),
    };
    Vec3::new(r + m, g + m, b + m)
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
                scene.materials.push(Material { name: format!("distractor{k}"), base_color: Vec3::splat(0.5), texture: None, roughness: 0.6, metallic: 0.0, emissive: Vec3::ZERO, uv_scale: Vec2::ONE, uv_offset: Vec2::ZERO, opacity: 1.0 });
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
            texture_names: scene.textures.iter().map(|t| t.path.file_name().map_or_else(|| t.path.display().to_string(), |n| n.to_string_lossy().into_owned())).collect(),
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

    fn draw_lighting(&self, l: &LightingRanges, rng: &mut Pcg64, lighting: &mut Lighting) -> LightingDraw {
        let preset = (!l.presets.is_empty()).then(|| l.presets[rng.random_range(0..l.presets.len())]);
        let (pe, pi, pa, pt, ev) = preset.map_or((None, None, None, None, 0.0), |p| {
            let (e, i, a, t, ev) = p.ranges();
            (Some(e), Some(i), Some(a), Some(t), ev)
        });
        let azimuth = l.sun_azimuth_deg.map(|s| s.sample(rng));
        let elevation = l.sun_elevation_deg.or(pe).map(|s| s.sample(rng));
        let illuminance = l.sun_illuminance.or(pi).map(|s| s.sample(rng));
        let temperature = l.color_temperature_k.or(pt).map(|s| s.sample(rng));
        let ambient_scale = l.ambient_scale.or(pa).map_or(1.0, |s| s.sample(rng));
        let lamps_on = preset == Some(Preset::Night) || rng.random::<f32>() < l.lamps_on;
        let lamp_intensity = l.lamp_intensity.sample(rng);
        let mut sun = None;
        let has_sun = lighting.lights.iter().any(|x| matches!(x, Light::Sun { .. }));
        lighting.lights.retain_mut(|light| match light {
            Light::Sun { direction, illuminance: lux, color } => {
                let (az0, el0) = (direction.x.atan2(-direction.z).to_degrees(), direction.y.clamp(-1.0, 1.0).asin().to_degrees());
                let (az, el) = (azimuth.unwrap_or(az0), elevation.unwrap_or(el0));
                *direction = crate::scene::sun_direction(az, el.max(0.5));
                *lux = illuminance.unwrap_or(*lux);
                if let Some(t) = temperature {
                    *color = kelvin_to_rgb(t);
                }
                sun = Some([az, el, *lux]);
                *lux > 0.0 && el > 0.0
            }
            Light::Point { intensity, color, range, .. } | Light::Spot { intensity, color, range, .. } => {
                *intensity *= lamp_intensity;
                *range *= lamp_intensity.max(0.0).sqrt();
                if let Some(t) = temperature {
                    *color = kelvin_to_rgb(t);
                }
                lamps_on && *intensity > 0.0
            }
        });
        lighting.ambient.sky *= ambient_scale;
        lighting.ambient.ground *= ambient_scale;
        // Drawn last, and only at dusk and night, so day draws are what they always were.
        let sky = preset.and_then(Preset::sky).map(|(dim, tint)| tint * dim.sample(rng));
        if let Some(f) = sky {
            lighting.background *= f;
            if let Some(fog) = &mut lighting.fog {
                fog.color *= f;
            }
        }
        LightingDraw { preset, sun, color_temperature_k: temperature, ambient_scale, lamps_on, lamp_intensity, ev_offset: if has_sun { ev } else { 0.0 }, sky: sky.map(|f| f.to_array()) }
    }

    fn draw_materials(&self, m: &MaterialRanges, rng: &mut Pcg64, materials: &mut [Material]) -> Vec<MaterialDraw> {
        let mut out = Vec::new();
        for mat in materials.iter_mut().take(self.distractor_material) {
            let hsv = [m.hue_deg.sample(rng), m.saturation.sample(rng), m.value.sample(rng)];
            let roughness = m.roughness.sample(rng);
            let swap = mat.texture.is_some() && rng.random::<f32>() < m.texture_swap && self.texture_names.len() > 1;
            let texture = swap.then(|| rng.random_range(0..self.texture_names.len()));
            let uv = [m.uv_offset.sample(rng), m.uv_offset.sample(rng), m.uv_scale.sample(rng)];
            if mat.emissive.max_element() <= 0.0 {
                mat.base_color = shift_hsv(mat.base_color, hsv[0], hsv[1], hsv[2]);
            }
            mat.roughness = (mat.roughness * roughness).clamp(0.03, 1.0);
            if let Some(t) = texture {
                mat.texture = Some(t);
            }
            mat.uv_offset = Vec2::new(uv[0], uv[1]);
            mat.uv_scale *= uv[2];
            out.push(MaterialDraw { material: mat.name.clone(), hsv, roughness, texture: texture.map(|t| self.texture_names[t].clone()), uv });
        }
        out
    }

    fn draw_distractors(&self, d: &DistractorRanges, rng: &mut Pcg64, pose: Pose, materials: &mut [Material], extras: &mut Vec<Element>) -> Vec<DistractorDraw> {
        let count = d.count.sample(rng).round() as u32;
        let mut placed = Vec::new();
        let Some(&(_, total)) = self.floors.last() else { return placed };
        for k in 0..count.min(MAX_DISTRACTORS) {
            let shape = d.shapes[rng.random_range(0..d.shapes.len())];
            let size = match shape {
                Shape::Box => Vec3::new(rng.random_range(0.2..1.0), rng.random_range(0.2..1.0), rng.random_range(0.2..1.0)),
                Shape::Cylinder => Vec3::new(rng.random_range(0.1..0.4), rng.random_range(0.3..1.2), 0.0),
                Shape::Capsule => Vec3::new(rng.random_range(0.18..0.28), rng.random_range(1.5..1.9), 0.0),
                // Build (girth relative to an average build), height.
                Shape::Person => Vec3::new(rng.random_range(0.85..1.2), rng.random_range(1.55..1.95), 0.0),
            };
            let yaw = rng.random_range(0.0..360.0f32);
            let color = shift_hsv(Vec3::new(0.6, 0.3, 0.2), rng.random_range(0.0..360.0), rng.random_range(0.3..1.3), rng.random_range(0.3..1.5));
            // A point on the floors, uniform by area, near the camera and clear of it.
            let mut foot = None;
            for _ in 0..32 {
                let r = rng.random_range(0.0..total);
                let (tri, _) = self.floors[self.floors.partition_point(|(_, c)| *c < r).min(self.floors.len() - 1)];
                let (mut u, mut v) = (rng.random::<f32>(), rng.random::<f32>());
                if u + v > 1.0 {
                    (u, v) = (1.0 - u, 1.0 - v);
                }
                let p = tri[0] + (tri[1] - tri[0]) * u + (tri[2] - tri[0]) * v;
                let dist = Vec2::new(p.x - pose.position.x, p.z - pose.position.z).length();
                if dist >= d.min_distance && dist <= d.max_distance {
                    foot = Some(p);
                    break;
                }
            }
            let Some(foot) = foot else { continue };
            let mesh = distractor_mesh(shape, size, foot, yaw);
            let material = self.distractor_material + (k as usize % DISTRACTOR_MATERIALS);
            materials[material].base_color = color;
            let instance = self.first_instance.saturating_add(k as u16);
            extras.push(Element { name: format!("distractor{k}"), class: SemanticClass::Distractor, instance, surfaces: vec![(material, mesh)] });
            placed.push(DistractorDraw { shape, position: foot.to_array(), size: size.to_array(), yaw_deg: yaw, color: color.to_array(), instance });
        }
        placed
    }
}

/// A standing person `height` metres tall, facing −Z, feet at the origin; `build` scales
/// widths and depths (1: average). Proportions as fractions of the height: legs to 0.47,
/// torso 0.47–0.82 and 0.2 wide, arms beside it, head 0.86–1.0.
fn person(build: f32, height: f32) -> Mesh {
    let (h, b) = (height, build);
    let part = |x0: f32, x1: f32, y0: f32, y1: f32, depth: f32| Mesh::cuboid(Vec3::new(x0 * h * b, y0 * h, -depth * h * b / 2.0), Vec3::new(x1 * h * b, y1 * h, depth * h * b / 2.0));
    let mut m = part(-0.095, -0.01, 0.0, 0.47, 0.08);
    for p in [part(0.01, 0.095, 0.0, 0.47, 0.08), part(-0.1, 0.1, 0.46, 0.82, 0.11), part(-0.15, -0.1, 0.45, 0.81, 0.06), part(0.1, 0.15, 0.45, 0.81, 0.06)] {
        m.append(&p);
    }
    let mut neck = Mesh::cylinder(0.03 * h * b, 0.05 * h, 8);
    neck.transform(Mat4::from_translation(Vec3::Y * 0.82 * h));
    let mut head = Mesh::cylinder(0.05 * h, 0.14 * h, 12);
    head.transform(Mat4::from_translation(Vec3::Y * 0.86 * h));
    m.append(&neck);
    m.append(&head);
    m
}

/// The mesh of a distractor standing at `foot`.
fn distractor_mesh(shape: Shape, size: Vec3, foot: Vec3, yaw_deg: f32) -> Mesh {
    let mut mesh = match shape {
        Shape::Box => Mesh::box_on_floor(size),
        Shape::Cylinder => Mesh::cylinder(size.x, size.y, 16),
        Shape::Capsule => {
            // A cylinder with a hemispherical cap of the same radius on top, sitting on a
            // slightly narrower base: human-sized and cheap.
            let mut m = Mesh::cylinder(size.x, size.y - size.x, 16);
            let mut head = Mesh::cylinder(size.x * 0.7, size.x * 1.2, 12);
            head.transform(Mat4::from_translation(Vec3::new(0.0, size.y - size.x * 1.2, 0.0)));
            m.append(&head);
            m
        }
        Shape::Person => person(size.x, size.y),
    };
    mesh.transform(Mat4::from_translation(foot + Vec3::Y * 0.002) * Mat4::from_rotation_y(yaw_deg.to_radians()));
    mesh
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dusk_and_night_dim_and_tint_the_sky_and_fog_and_day_keeps_them() {
        let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/t.toml"));
        let text = |preset: &str| format!("[scene]\nname = \"t\"\nbackground = [0.6, 0.7, 0.9]\n[[materials]]\nname = \"m\"\n[[cameras]]\nname = \"c\"\nmodel = \"pinhole\"\nresolution = [8, 8]\nhfov_deg = 90\nposition = [0, 1.5, 0]\n[[lights]]\nkind = \"sun\"\nazimuth_deg = 100\nelevation_deg = 40\n[[randomization]]\nname = \"p\"\n[randomization.lighting]\npresets = [\"{preset}\"]\n[randomization.weather]\nfog = 1.0\n");
        for (preset, dim, tint) in [("day", None, Vec3::ONE), ("dusk", Some((0.35, 0.7)), Vec3::new(1.0, 0.72, 0.55)), ("night", Some((0.02, 0.06)), Vec3::new(0.45, 0.55, 1.0))] {
            let t = text(preset);
            let mut scene = crate::scene::load_str(&t, path).unwrap();
            let background = scene.background;
            let profile = crate::dataset::config::parse(&t, path).unwrap().profiles.remove(0);
            let r = Randomizer::new(&mut scene, profile).unwrap();
            for index in 0..20 {
                let f = r.draw(3, index, Pose::from_ypr_deg(Vec3::new(0.0, 1.5, 0.0), 0.0, 0.0, 0.0), None);
                let fog = f.lighting.fog.expect("fog = 1").color;
                let sky = f.draws.lighting.as_ref().unwrap().sky;
                match dim {
                    None => {
                        assert_eq!((f.lighting.background, sky), (background, None));
                        assert_eq!(fog, Vec3::new(0.7, 0.72, 0.75));
                    }
                    Some((lo, hi)) => {
                        // The same factor on every channel of both, within the preset's range.
                        let factor = Vec3::from_array(sky.unwrap());
                        let k = factor.x / tint.x;
                        assert!(k >= lo - 1e-6 && k <= hi + 1e-6, "{preset}: {k}");
                        assert!((factor - tint * k).abs().max_element() < 1e-6);
                        assert!((f.lighting.background - background * factor).abs().max_element() < 1e-6);
                        assert!((fog - Vec3::new(0.7, 0.72, 0.75) * factor).abs().max_element() < 1e-6);
                    }
                }
            }
        }
    }

    #[test]
    fn hsv_shift_keeps_grey_grey_and_rotates_hue() {
        let grey = shift_hsv(Vec3::splat(0.4), 120.0, 1.0, 1.0);
        assert!((grey - Vec3::splat(0.4)).abs().max_element() < 1e-5);
        let red_to_green = shift_hsv(Vec3::new(0.8, 0.0, 0.0), 120.0, 1.0, 1.0);
        assert!((red_to_green - Vec3::new(0.0, 0.8, 0.0)).abs().max_element() < 1e-5, "{red_to_green}");
        let darker = shift_hsv(Vec3::new(0.8, 0.4, 0.2), 0.0, 1.0, 0.5);
        assert!((darker - Vec3::new(0.4, 0.2, 0.1)).abs().max_element() < 1e-5, "{darker}");
    }

    #[test]
    fn a_person_has_human_proportions_and_stands_on_its_foot_point() {
        let foot = Vec3::new(2.0, 0.5, -3.0);
        let m = distractor_mesh(Shape::Person, Vec3::new(1.0, 1.8, 0.0), foot, 90.0);
        let (lo, hi) = m.bounds().unwrap();
        assert!((lo.y - 0.502).abs() < 1e-4 && (hi.y - (0.502 + 1.8)).abs() < 1e-4, "{lo} {hi}");
        // 0.3 h wide across the arms, 0.11 h deep; yawed 90°, the width lies along z.
        let (dx, dz) = (hi.x - lo.x, hi.z - lo.z);
        assert!((dz - 0.3 * 1.8).abs() < 0.01 && (dx - 0.11 * 1.8).abs() < 0.01, "{dx} × {dz}");
        assert!(((lo.x + hi.x) / 2.0 - foot.x).abs() < 1e-3 && ((lo.z + hi.z) / 2.0 - foot.z).abs() < 1e-3);
        // A broader build is wider but not taller.
        let (blo, bhi) = distractor_mesh(Shape::Person, Vec3::new(1.2, 1.8, 0.0), Vec3::ZERO, 0.0).bounds().unwrap();
        assert!(((bhi.x - blo.x) - 1.2 * 0.3 * 1.8).abs() < 0.01 && (bhi.y - blo.y - 1.8).abs() < 0.01);
    }
}
