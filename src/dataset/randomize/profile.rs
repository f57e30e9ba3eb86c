//! A randomisation profile (`[[randomization]]`): which factors vary and over what ranges,
//! read from the scene file with every range checked.

use super::MAX_DISTRACTORS;
use crate::dataset::config::{span, Source, Span};
use crate::dataset::occlusion::OcclusionRanges;
use crate::dataset::sensor::SensorModel;
use crate::scene::error::SceneError;
use glam::Vec3;
use serde::{Deserialize, Serialize};
use std::ops::Range;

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
    pub(super) fn ranges(self) -> (Span, Span, Span, Span, f32) {
        match self {
            Preset::Day => (Span(25.0, 70.0), Span(40_000.0, 100_000.0), Span(0.7, 1.3), Span(5000.0, 6500.0), 0.0),
            Preset::Dusk => (Span(1.0, 8.0), Span(400.0, 4000.0), Span(0.03, 0.1), Span(2700.0, 3500.0), -4.0),
            Preset::Night => (Span(0.0, 0.0), Span(0.0, 0.0), Span(0.0005, 0.003), Span(2700.0, 4000.0), -8.0),
        }
    }

    /// The sky's dimming (a factor range) and tint at this time of day, as output colour
    /// after the preset's exposure: a dusk sky glows warm at about half the day sky's
    /// brightness, a night sky is a dim blue; None by day (the scene's own background).
    pub(super) fn sky(self) -> Option<(Span, Vec3)> {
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
    sun_azimuth_deg: Option<crate::dataset::config::RangeDef>,
    sun_elevation_deg: Option<crate::dataset::config::RangeDef>,
    sun_illuminance: Option<crate::dataset::config::RangeDef>,
    color_temperature_k: Option<crate::dataset::config::RangeDef>,
    ambient_scale: Option<crate::dataset::config::RangeDef>,
    lamps_on: Option<f64>,
    lamp_intensity: Option<crate::dataset::config::RangeDef>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MaterialsDef {
    enabled: Option<bool>,
    hue_deg: Option<crate::dataset::config::RangeDef>,
    saturation: Option<crate::dataset::config::RangeDef>,
    value: Option<crate::dataset::config::RangeDef>,
    roughness: Option<crate::dataset::config::RangeDef>,
    texture_swap: Option<f64>,
    pool: Option<Vec<String>>,
    uv_offset: Option<crate::dataset::config::RangeDef>,
    uv_scale: Option<crate::dataset::config::RangeDef>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraDef {
    enabled: Option<bool>,
    position_m: Option<crate::dataset::config::RangeDef>,
    yaw_deg: Option<crate::dataset::config::RangeDef>,
    pitch_deg: Option<crate::dataset::config::RangeDef>,
    roll_deg: Option<crate::dataset::config::RangeDef>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DistractorsDef {
    enabled: Option<bool>,
    count: Option<crate::dataset::config::RangeDef>,
    shapes: Option<Vec<Shape>>,
    min_distance: Option<f64>,
    max_distance: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct WeatherDef {
    enabled: Option<bool>,
    fog: Option<f64>,
    fog_density: Option<crate::dataset::config::RangeDef>,
    fog_color: Option<[f64; 3]>,
    wet: Option<f64>,
    rain: Option<f64>,
    rain_streaks: Option<crate::dataset::config::RangeDef>,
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
            let opt = |k: &str, r: Option<crate::dataset::config::RangeDef>, min: f32, max: f32| r.map(|r| span(src, sp, &f("lighting", k), Some(r), Span::fixed(0.0), min, max)).transpose();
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
