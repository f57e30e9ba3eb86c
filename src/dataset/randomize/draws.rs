//! What one frame drew: the values recorded in the manifest, and the scene state it is
//! rendered with.

use super::profile::{Preset, Shape};
use crate::dataset::occlusion::OcclusionDraw;
use crate::dataset::sensor::SensorParams;
use crate::render::Lighting;
use crate::scene::{Element, Material, Pose};
use serde::Serialize;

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
