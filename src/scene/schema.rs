//! The serde shape of a scene file. Every table rejects unknown keys and every number
//! must be finite, so a typo or a `nan` is reported at its line. Semantic checks
//! (unknown material, bad polygon) happen in `load`, using the spans kept here.

use serde::{de, Deserialize, Deserializer};
use toml::Spanned;

/// A finite number from the scene file (an integer or a float; not nan or inf).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Num(pub f32);

impl<'de> Deserialize<'de> for Num {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let v = f64::deserialize(d)?;
        if !v.is_finite() {
            return Err(de::Error::custom("must be a finite number (nan and inf are not allowed)"));
        }
        if v.abs() > 1e7 {
            return Err(de::Error::custom(format!("{v} is out of range (|x| ≤ 1e7)")));
        }
        Ok(Num(v as f32))
    }
}

/// `[x, y, z]` of finite numbers.
pub type N3 = [Num; 3];
/// `[x, z]` (plan) or `[w, h]` of finite numbers.
pub type N2 = [Num; 2];

/// Converts a `[Num; 3]` to a vector.
pub fn v3(n: &N3) -> glam::Vec3 {
    glam::Vec3::new(n[0].0, n[1].0, n[2].0)
}

/// Converts a `[Num; 2]` to a vector.
pub fn v2(n: &N2) -> glam::Vec2 {
    glam::Vec2::new(n[0].0, n[1].0)
}

/// The whole file.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneFile {
    pub scene: Header,
    #[serde(default)]
    pub materials: Vec<Spanned<MaterialDef>>,
    #[serde(default)]
    pub cameras: Vec<Spanned<CameraDef>>,
    #[serde(default)]
    pub lights: Vec<Spanned<LightDef>>,
    pub fog: Option<Spanned<FogDef>>,
    #[serde(default)]
    pub walls: Vec<Spanned<WallDef>>,
    #[serde(default)]
    pub slabs: Vec<Spanned<SlabDef>>,
    #[serde(default)]
    pub columns: Vec<Spanned<ColumnDef>>,
    #[serde(default)]
    pub fixtures: Vec<Spanned<FixtureDef>>,
    #[serde(default)]
    pub meshes: Vec<Spanned<MeshDef>>,
    #[serde(default)]
    pub ifc: Vec<Spanned<IfcDef>>,
    #[serde(default)]
    pub corridor: Vec<Spanned<super::corridor::CorridorDef>>,
    #[serde(default)]
    pub junction: Vec<Spanned<super::junction::JunctionDef>>,
    pub photo_texture: Option<Spanned<PhotoTextureDef>>,
    /// Training-set pose sets: read and validated by `dataset::config`, skipped here.
    #[serde(rename = "pose_sets")]
    pub _pose_sets: Option<de::IgnoredAny>,
    /// Domain-randomisation profiles: read and validated by `dataset::config`.
    #[serde(rename = "randomization")]
    pub _randomization: Option<de::IgnoredAny>,
}

/// `[scene]`: name, default camera, background colour.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Header {
    pub name: String,
    pub default_camera: Option<Spanned<String>>,
    /// sRGB colour shown where no geometry is hit.
    pub background: Option<N3>,
}

/// `[photo_texture]`: the atlas a twin fit baked from a real walk
/// (`super::photo_texture`), and the SHA-256 it had when the scene was written.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhotoTextureDef {
    pub atlas: Spanned<String>,
    pub sha256: Spanned<String>,
}

/// `[[materials]]`. Colours are sRGB-encoded [0, 1] (as a colour picker gives them).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaterialDef {
    pub name: Spanned<String>,
    pub base_color: Option<Spanned<N3>>,
    pub texture: Option<Spanned<String>>,
    pub roughness: Option<Spanned<Num>>,
    pub metallic: Option<Spanned<Num>>,
    pub emissive_color: Option<N3>,
    pub emissive_nits: Option<Spanned<Num>>,
    pub uv_scale: Option<N2>,
    pub opacity: Option<Spanned<Num>>,
}

/// `[[cameras]]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraDef {
    pub name: String,
    pub model: Option<Spanned<String>>,
    pub resolution: Spanned<[u64; 2]>,
    pub hfov_deg: Option<Spanned<Num>>,
    pub focal_px: Option<N2>,
    pub principal_px: Option<N2>,
    pub fov_deg: Option<Spanned<Num>>,
    pub circle_px: Option<Spanned<Num>>,
    pub distortion: Option<[Num; 4]>,
    pub position: N3,
    pub ypr_deg: Option<N3>,
    pub look_at: Option<N3>,
    pub exposure_ev100: Option<Num>,
    pub mount_offset_m: Option<N3>,
    pub mount_ypr_deg: Option<N3>,
}

/// `[[lights]]`; `kind` is sun, ambient, point or spot.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightDef {
    pub kind: Spanned<String>,
    pub azimuth_deg: Option<Num>,
    pub elevation_deg: Option<Num>,
    pub direction: Option<Spanned<N3>>,
    pub illuminance: Option<Spanned<Num>>,
    pub color_temperature_k: Option<Spanned<Num>>,
    pub color: Option<N3>,
    pub sky: Option<N3>,
    pub ground: Option<N3>,
    pub position: Option<N3>,
    pub intensity: Option<Spanned<Num>>,
    pub range: Option<Spanned<Num>>,
    pub inner_deg: Option<Num>,
    pub outer_deg: Option<Spanned<Num>>,
}

/// `[fog]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FogDef {
    pub density: Num,
    pub color: N3,
}

/// `[[walls]]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WallDef {
    pub points: Spanned<Vec<N2>>,
    pub height: Num,
    pub thickness: Option<Num>,
    pub base: Option<Num>,
    pub material: Option<Spanned<String>>,
    pub material_left: Option<Spanned<String>>,
    pub material_right: Option<Spanned<String>>,
    #[serde(default)]
    pub openings: Vec<Spanned<OpeningDef>>,
}

/// `[[walls.openings]]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpeningDef {
    pub kind: Spanned<String>,
    pub offset: Num,
    pub width: Num,
    pub height: Num,
    pub sill: Option<Num>,
    pub fill: Option<Spanned<String>>,
}

/// `[[slabs]]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlabDef {
    pub polygon: Spanned<Vec<N2>>,
    pub elevation: Num,
    pub thickness: Option<Num>,
    pub class: Option<Spanned<String>>,
    pub material: Spanned<String>,
}

/// `[[columns]]`: round (`radius`) or rectangular (`size`).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColumnDef {
    pub position: N2,
    pub height: Num,
    pub radius: Option<Num>,
    pub size: Option<N2>,
    pub base: Option<Num>,
    pub material: Spanned<String>,
}

/// `[[fixtures]]`: a box, cylinder or panel with a class, optionally emitting light.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FixtureDef {
    pub shape: Spanned<String>,
    pub size: Option<Spanned<Vec<Num>>>,
    pub radius: Option<Num>,
    pub height: Option<Num>,
    pub position: N3,
    pub ypr_deg: Option<N3>,
    pub class: Option<Spanned<String>>,
    pub material: Spanned<String>,
    pub light: Option<FixtureLightDef>,
}

/// A point light attached to a fixture, 5 cm in front of it.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FixtureLightDef {
    pub intensity: Num,
    pub range: Option<Num>,
    pub color_temperature_k: Option<Num>,
}

/// `[[ifc]]`: an IFC building model placed with a transform, optionally only some storeys,
/// without some IFC classes, and with scene materials for some semantic classes.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IfcDef {
    pub path: Spanned<String>,
    pub position: Option<N3>,
    pub ypr_deg: Option<N3>,
    #[serde(default)]
    pub storeys: Vec<String>,
    #[serde(default)]
    pub skip: Vec<String>,
    /// Semantic class name → scene material name.
    #[serde(default)]
    pub materials: std::collections::BTreeMap<String, Spanned<String>>,
    pub lamps: Option<Spanned<IfcLampsDef>>,
    /// Candela of the point lamp put under every `IfcLightFixture` (0: none).
    pub fixture_intensity: Option<Num>,
}

/// `[ifc.lamps]`: a grid of ceiling lamps over the spaces whose name or long name matches
/// `spaces` (a glob, e.g. `Flur*`).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IfcLampsDef {
    pub spaces: String,
    pub spacing: Option<Num>,
    pub intensity: Option<Num>,
    pub below_ceiling: Option<Num>,
}

/// `[[meshes]]`: a glTF 2.0 or OBJ file placed with a transform.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeshDef {
    pub path: Spanned<String>,
    pub position: Option<N3>,
    pub ypr_deg: Option<N3>,
    pub scale: Option<Num>,
    pub class: Option<Spanned<String>>,
    pub material: Option<Spanned<String>>,
}
