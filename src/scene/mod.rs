//! Scene descriptions: the TOML schema, BIM-style elements, procedural builders, glTF/OBJ
//! import, materials, lights, cameras and fog.
//!
//! Units are metres. Coordinates are glTF's: right-handed, +Y up; floor plans are given
//! as (x, z) pairs. A loaded [`Scene`] is plain geometry and parameters, ready for the
//! renderer; nothing here knows about GPUs.

pub mod bim;
pub mod camera;
pub mod color;
pub mod corridor;
pub mod error;
pub mod ifc;
pub mod import;
pub mod junction;
pub mod medial;
mod load;
pub mod mesh;
pub mod photo_texture;
pub mod polygon;
pub mod rewrite;
mod schema;
pub mod texgen;
pub mod texture;

pub use camera::{Intrinsics, Lens, Pose};
pub use error::SceneError;
pub use load::{load, load_str, sun_direction};
pub use mesh::Mesh;
pub use texture::Texture;

use glam::{Vec2, Vec3};
use serde::Serialize;

/// Index of a material in [`Scene::materials`].
pub type MaterialId = usize;

/// The semantic classes written to the semantic-id mask. The numeric value is the id;
/// 0 is background/sky. The table is fixed so masks from different scenes agree.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
#[repr(u16)]
pub enum SemanticClass {
    /// Nothing hit (sky, void).
    Background = 0,
    /// Walls.
    Wall = 1,
    /// Floor slabs.
    Floor = 2,
    /// Ceiling slabs.
    Ceiling = 3,
    /// Door leaves.
    Door = 4,
    /// Glazing.
    Window = 5,
    /// Columns.
    Column = 6,
    /// Generic fixtures (dispensers, extinguishers, shutters, benches).
    Fixture = 7,
    /// Light panels and luminaires.
    Light = 8,
    /// Signs.
    Sign = 9,
    /// Lockers and cabinets.
    Locker = 10,
    /// Road surface.
    Road = 11,
    /// Lane and crossing markings.
    LaneMarking = 12,
    /// Sidewalks.
    Sidewalk = 13,
    /// Kerbs.
    Kerb = 14,
    /// Building blocks and facades.
    Building = 15,
    /// Poles and posts.
    Pole = 16,
    /// Trees and plants.
    Vegetation = 17,
    /// Imported meshes without a more specific class.
    Object = 18,
    /// Distractor objects added by domain randomisation.
    Distractor = 19,
    /// Roofs and roof slabs (IFC).
    Roof = 20,
    /// Beams and structural members (IFC).
    Beam = 21,
    /// Stairs, stair flights and ramps (IFC).
    Stair = 22,
    /// Railings (IFC).
    Railing = 23,
    /// Curtain walls with their panels and mullions (IFC).
    CurtainWall = 24,
    /// Furniture (IFC furnishing elements).
    Furniture = 25,
    /// Building element proxies: whatever the exporter could not classify (IFC).
    Proxy = 26,
}

impl SemanticClass {
    /// Every class, in id order.
    pub const ALL: [SemanticClass; 27] = [
        Self::Background, Self::Wall, Self::Floor, Self::Ceiling, Self::Door, Self::Window, Self::Column,
        Self::Fixture, Self::Light, Self::Sign, Self::Locker, Self::Road, Self::LaneMarking, Self::Sidewalk,
        Self::Kerb, Self::Building, Self::Pole, Self::Vegetation, Self::Object, Self::Distractor, Self::Roof,
        Self::Beam, Self::Stair, Self::Railing, Self::CurtainWall, Self::Furniture, Self::Proxy,
    ];

    /// The id written to masks.
    pub fn id(self) -> u16 {
        self as u16
    }

    /// The snake_case name used in scene files.
    pub fn name(self) -> String {
        serde_json::to_value(self).ok().and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_default()
    }

    /// The class with mask id `id`, if any.
    pub fn from_id(id: u16) -> Option<Self> {
        Self::ALL.get(usize::from(id)).copied()
    }

    /// Looks a class up by its scene-file name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.name() == name)
    }
}

/// Surface appearance. Colours are linear RGB in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct Material {
    /// Name used by elements to refer to it.
    pub name: String,
    /// Base colour (multiplies the texture when there is one).
    pub base_color: Vec3,
    /// Index into [`Scene::textures`] of the base-colour texture (sRGB-encoded).
    pub texture: Option<usize>,
    /// Perceptual roughness in [0.03, 1].
    pub roughness: f32,
    /// Metalness in [0, 1].
    pub metallic: f32,
    /// Emitted luminance in cd/m² (nits), linear RGB.
    pub emissive: Vec3,
    /// Texture repeats per metre (or per UV unit for imported meshes).
    pub uv_scale: Vec2,
    /// Texture offset in repeats, added after scaling (moves the pattern on the surface).
    pub uv_offset: Vec2,
    /// Opacity in (0, 1]; below 1 the surface is blended (glass).
    pub opacity: f32,
    /// A photo texture's piece ([`photo_texture`]): its UVs address a slot of an atlas
    /// page, so randomisation never moves them or swaps its texture.
    pub photo: bool,
}

/// One renderable object: a wall, a slab, a door leaf, an imported mesh...
#[derive(Debug, Clone, PartialEq)]
pub struct Element {
    /// A readable name (`walls[0]`, `corridor[0].door[3]`).
    pub name: String,
    /// Its semantic class.
    pub class: SemanticClass,
    /// Its instance id, unique in the scene and stable across loads (1-based).
    pub instance: u16,
    /// Its geometry, one mesh per material.
    pub surfaces: Vec<bim::Surface>,
}

impl Element {
    /// Number of triangles over all surfaces.
    pub fn triangle_count(&self) -> usize {
        self.surfaces.iter().map(|(_, m)| m.triangle_count()).sum()
    }
}

/// A light source. Photometric units: lux for the sun and sky, candela for lamps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Light {
    /// A directional light with a shadow map.
    Sun {
        /// Unit vector pointing from the scene towards the sun.
        direction: Vec3,
        /// Illuminance on a surface facing the sun (lux).
        illuminance: f32,
        /// Linear RGB colour, unit luminance.
        color: Vec3,
    },
    /// A point light with inverse-square falloff, windowed to zero at `range`.
    Point { position: Vec3, intensity: f32, color: Vec3, range: f32 },
    /// A spot light: a point light limited to a cone with a smooth edge.
    Spot { position: Vec3, direction: Vec3, intensity: f32, color: Vec3, range: f32, inner_deg: f32, outer_deg: f32 },
}

/// Illuminance (lux) at which a lamp's default range ends: about 2 % of typical indoor
/// task lighting, so cutting the lamp off there changes little while keeping the number
/// of lamps each pixel evaluates small.
pub const RANGE_CUTOFF_LUX: f32 = 8.0;

/// The default range of a lamp of `intensity` candela: where its inverse-square
/// illuminance falls to [`RANGE_CUTOFF_LUX`] (at least 0.5 m).
pub fn default_range(intensity: f32) -> f32 {
    (intensity.max(0.0) / RANGE_CUTOFF_LUX).sqrt().max(0.5)
}

/// Hemisphere ambient light: sky illuminance from above, ground bounce from below (lux).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Ambient {
    /// Illuminance from the upper hemisphere, linear RGB.
    pub sky: Vec3,
    /// Illuminance from the lower hemisphere, linear RGB.
    pub ground: Vec3,
}

/// Exponential fog: a pixel at distance d blends to `color` by 1 − exp(−density·d).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Fog {
    /// Extinction per metre.
    pub density: f32,
    /// Fog colour as displayed (linear RGB in [0, 1], after tone mapping).
    pub color: Vec3,
}

/// A named camera of the scene file: lens, image size, pose and exposure.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CameraSpec {
    /// Name used by `--camera`.
    pub name: String,
    /// Lens and resolution.
    pub intrinsics: Intrinsics,
    /// Default pose.
    pub pose: Pose,
    /// Exposure value at ISO 100; pixel value = luminance / (1.2 · 2^ev100) before tone mapping.
    pub exposure_ev100: f32,
    /// Where the camera sits on the rig whose poses a pose set draws, in the rig pose's own
    /// frame (`mount_offset_m`, `mount_ypr_deg`; identity by default): every pose set that
    /// renders through this camera renders from `pose.then(mount)`. A camera fitted to a
    /// real walk (`simgap twin fit`) records its offset from the walk here.
    pub mount: Pose,
}

/// A loaded, validated scene: geometry, materials, lights and cameras.
#[derive(Debug, Clone)]
pub struct Scene {
    /// The scene's name.
    pub name: String,
    /// The file it came from.
    pub source: std::path::PathBuf,
    /// Materials, referenced by [`MaterialId`].
    pub materials: Vec<Material>,
    /// Decoded base-colour textures, referenced by [`Material::texture`].
    pub textures: Vec<Texture>,
    /// Renderable elements, in instance-id order.
    pub elements: Vec<Element>,
    /// Sun, point and spot lights.
    pub lights: Vec<Light>,
    /// Hemisphere ambient light.
    pub ambient: Ambient,
    /// Fog, when the scene has any.
    pub fog: Option<Fog>,
    /// Sky colour seen where nothing is hit (linear, after tone mapping).
    pub background: Vec3,
    /// The cameras; at least one.
    pub cameras: Vec<CameraSpec>,
    /// Index of the default camera.
    pub default_camera: usize,
}

impl Scene {
    /// Total triangle count.
    pub fn triangle_count(&self) -> usize {
        self.elements.iter().map(Element::triangle_count).sum()
    }

    /// World-space bounds of all geometry; `None` for an empty scene.
    pub fn bounds(&self) -> Option<(Vec3, Vec3)> {
        self.elements
            .iter()
            .flat_map(|e| e.surfaces.iter().filter_map(|(_, m)| m.bounds()))
            .reduce(|(a, b), (c, d)| (a.min(c), b.max(d)))
    }

    /// Looks a camera up by name.
    pub fn camera(&self, name: &str) -> Option<&CameraSpec> {
        self.cameras.iter().find(|c| c.name == name)
    }

    /// The element with instance id `instance`.
    pub fn element_by_instance(&self, instance: u16) -> Option<&Element> {
        self.elements.get(usize::from(instance).checked_sub(1)?)
    }
}
