//! Reading a scene file: parse, validate with line-accurate errors, resolve assets
//! relative to the file, expand builders, and assign instance ids.

use super::bim::{Fixture, Opening, OpeningKind, Shape, Slab, Wall};
use super::camera::{Intrinsics, Lens, Pose};
use super::color::{kelvin_to_rgb, srgb_to_linear};
use super::error::LineIndex;
use super::schema::{self, v2, v3, Num, SceneFile};
use super::{corridor, import, junction, texture};
use super::{Ambient, CameraSpec, Element, Fog, Light, Material, MaterialId, Scene, SceneError, SemanticClass, Texture};
use glam::{Mat4, Quat, Vec2, Vec3};
use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use toml::Spanned;

/// Largest scene file accepted (bytes).
pub const MAX_SCENE_BYTES: u64 = 16 << 20;
/// Most elements in one scene (instance ids are 16-bit).
pub const MAX_ELEMENTS: usize = 60_000;
/// Most triangles in one scene.
pub const MAX_TRIANGLES: usize = 20_000_000;
/// Most point and spot lights (the renderer's light buffer).
pub const MAX_LIGHTS: usize = 64;
/// Most vertices in one polyline or polygon.
pub const MAX_POINTS: usize = 10_000;
/// Largest image side and pixel count a camera may ask for.
pub const MAX_SIDE: u64 = 8192;
const MAX_PIXELS: u64 = 4096 * 4096;

/// Loads and validates a scene file. Asset paths resolve relative to its folder.
pub fn load(path: &Path) -> Result<Scene, SceneError> {
    let meta = std::fs::metadata(path).map_err(|e| SceneError::file(path, format!("cannot read scene file: {e}")))?;
    if meta.len() > MAX_SCENE_BYTES {
        return Err(SceneError::file(path, format!("scene file is {} bytes, more than the {MAX_SCENE_BYTES} allowed", meta.len())));
    }
    let text = std::fs::read_to_string(path).map_err(|e| SceneError::file(path, format!("cannot read scene file: {e}")))?;
    load_str(&text, path)
}

/// Parses scene text as if it were the file `path` (used for errors and asset paths).
pub fn load_str(text: &str, path: &Path) -> Result<Scene, SceneError> {
    let lines = LineIndex::new(text);
    let file: SceneFile = toml::from_str(text).map_err(|e| {
        let span = e.span().unwrap_or(0..0);
        let line = lines.line(span.start);
        let field = text.lines().nth(line - 1).and_then(|l| l.split_once('=')).map(|(k, _)| k.trim().to_string()).filter(|k| !k.is_empty() && !k.starts_with('['));
        SceneError { file: path.to_path_buf(), line: Some(line), field, message: e.message().trim().to_string() }
    })?;
    let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
    let mut ctx = Ctx { file: path.to_path_buf(), dir, lines, material_ids: HashMap::new(), materials: Vec::new(), textures: Vec::new(), texture_ids: HashMap::new() };
    ctx.materials(&file.materials)?;
    let cameras = file.cameras.iter().map(|c| ctx.camera(c)).collect::<Result<Vec<_>, _>>()?;
    let (mut lights, ambient) = ctx.lights(&file.lights)?;
    let mut out = Collect::default();
    ctx.explicit_elements(&file, &mut out)?;
    for (k, c) in file.corridor.iter().enumerate() {
        let built = corridor::build(c.get_ref(), &ctx, c.span(), &format!("corridor[{k}]"))?;
        out.add_built(&ctx, c.span(), built)?;
    }
    for (k, j) in file.junction.iter().enumerate() {
        let built = junction::build(j.get_ref(), &ctx, j.span(), &format!("junction[{k}]"))?;
        out.add_built(&ctx, j.span(), built)?;
    }
    if let Some(def) = &file.photo_texture {
        ctx.photo_texture(def.get_ref(), &mut out.elements)?;
    }
    lights.append(&mut out.lights);
    let lamp_count = lights.iter().filter(|l| !matches!(l, Light::Sun { .. })).count();
    if lamp_count > MAX_LIGHTS {
        return Err(SceneError { file: ctx.file.clone(), line: None, field: Some("lights".into()), message: format!("{lamp_count} point/spot lights, more than the {MAX_LIGHTS} supported") });
    }
    if cameras.is_empty() {
        return Err(SceneError { file: ctx.file.clone(), line: None, field: Some("cameras".into()), message: "a scene needs at least one [[cameras]] entry".into() });
    }
    let default_camera = match &file.scene.default_camera {
        None => 0,
        Some(name) => cameras.iter().position(|c| c.name == *name.get_ref()).ok_or_else(|| ctx.err(name.span(), "scene.default_camera", format!("no camera named `{}`", name.get_ref())))?,
    };
    let fog = file.fog.as_ref().map(|f| {
        let d = f.get_ref();
        if d.density.0 < 0.0 {
            return Err(ctx.err(f.span(), "fog.density", "must not be negative"));
        }
        Ok(Fog { density: d.density.0, color: srgb3(&d.color) })
    }).transpose()?;
    Ok(Scene {
        name: file.scene.name.clone(),
        source: path.to_path_buf(),
        materials: ctx.materials,
        textures: ctx.textures,
        elements: out.elements,
        lights,
        ambient,
        fog,
        background: file.scene.background.as_ref().map(srgb3).unwrap_or(Vec3::new(0.6, 0.7, 0.85)),
        cameras,
        default_camera,
    })
}

fn srgb3(c: &schema::N3) -> Vec3 {
    Vec3::new(srgb_to_linear(c[0].0.clamp(0.0, 1.0)), srgb_to_linear(c[1].0.clamp(0.0, 1.0)), srgb_to_linear(c[2].0.clamp(0.0, 1.0)))
}

fn ypr(n: Option<&schema::N3>) -> Quat {
    let [y, p, r] = n.map(|n| [n[0].0, n[1].0, n[2].0]).unwrap_or([0.0; 3]);
    Pose::from_ypr_deg(Vec3::ZERO, y, p, r).rotation
}

/// What builders return: BIM values plus the lights they place.
#[derive(Debug, Default)]
pub struct Built {
    /// Walls with their names.
    pub walls: Vec<(String, Wall)>,
    /// Slabs with their names.
    pub slabs: Vec<(String, Slab)>,
    /// Fixtures with their names.
    pub fixtures: Vec<(String, Fixture)>,
    /// Lights placed by the builder.
    pub lights: Vec<Light>,
}

#[derive(Default)]
struct Collect {
    elements: Vec<Element>,
    lights: Vec<Light>,
    triangles: usize,
}

impl Collect {
    fn push(&mut self, ctx: &Ctx, span: Range<usize>, name: String, class: SemanticClass, surfaces: Vec<super::bim::Surface>) -> Result<(), SceneError> {
        if self.elements.len() >= MAX_ELEMENTS {
            return Err(ctx.err(span, &name, format!("more than {MAX_ELEMENTS} elements in one scene")));
        }
        self.triangles += surfaces.iter().map(|(_, m)| m.triangle_count()).sum::<usize>();
        if self.triangles > MAX_TRIANGLES {
            return Err(ctx.err(span, &name, format!("the scene exceeds {MAX_TRIANGLES} triangles")));
        }
        let instance = self.elements.len() as u16 + 1;
        self.elements.push(Element { name, class, instance, surfaces });
        Ok(())
    }

    fn add_wall(&mut self, ctx: &Ctx, span: Range<usize>, name: String, wall: &Wall) -> Result<(), SceneError> {
        wall.validate().map_err(|m| ctx.err(span.clone(), &name, m))?;
        let (surfaces, fills) = wall.build();
        self.push(ctx, span.clone(), name.clone(), SemanticClass::Wall, surfaces)?;
        for (k, (class, surface)) in fills.into_iter().enumerate() {
            self.push(ctx, span.clone(), format!("{name}.openings[{k}]"), class, vec![surface])?;
        }
        Ok(())
    }

    fn add_built(&mut self, ctx: &Ctx, span: Range<usize>, built: Built) -> Result<(), SceneError> {
        for (name, w) in &built.walls {
            self.add_wall(ctx, span.clone(), name.clone(), w)?;
        }
        for (name, s) in built.slabs {
            s.validate().map_err(|m| ctx.err(span.clone(), &name, m))?;
            self.push(ctx, span.clone(), name, s.class, vec![(s.material, s.build())])?;
        }
        for (name, f) in built.fixtures {
            self.push(ctx, span.clone(), name, f.class, vec![(f.material, f.build())])?;
        }
        self.lights.extend(built.lights);
        Ok(())
    }
}

/// Validation context: the file, its line index, and the materials resolved so far.
pub struct Ctx {
    file: PathBuf,
    dir: PathBuf,
    lines: LineIndex,
    material_ids: HashMap<String, MaterialId>,
    materials: Vec<Material>,
    textures: Vec<Texture>,
    texture_ids: HashMap<PathBuf, usize>,
}

impl Ctx {
    /// An error at byte span `span` of the scene file about `field`.
    pub fn err(&self, span: Range<usize>, field: &str, message: impl Into<String>) -> SceneError {
        SceneError { file: self.file.clone(), line: Some(self.lines.line(span.start)), field: Some(field.to_string()), message: message.into() }
    }

    /// Applies `[photo_texture]` ([`super::photo_texture`]) to the elements: the atlas file
    /// must exist and hash as the scene says, its pages as the atlas says.
    fn photo_texture(&mut self, def: &schema::PhotoTextureDef, elements: &mut [Element]) -> Result<(), SceneError> {
        let path = self.dir.join(def.atlas.get_ref());
        let bytes = std::fs::read(&path).map_err(|e| self.err(def.atlas.span(), "photo_texture.atlas", format!("cannot read {}: {e}", path.display())))?;
        let sha = super::photo_texture::sha256_hex(&bytes);
        if sha != *def.sha256.get_ref() {
            return Err(self.err(def.sha256.span(), "photo_texture.sha256", format!("{} has SHA-256 {sha}, not the {} this scene was written with: it changed since (fit the twin again)", path.display(), def.sha256.get_ref())));
        }
        let atlas: super::photo_texture::Atlas = serde_json::from_slice(&bytes).map_err(|e| SceneError { file: path.clone(), line: Some(e.line()), field: None, message: format!("not a photo-texture atlas: {e}") })?;
        atlas.validate().map_err(|m| SceneError::file(&path, m))?;
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let mut pages = Vec::with_capacity(atlas.pages.len());
        for (k, page) in atlas.pages.iter().enumerate() {
            let file = dir.join(&page.file);
            let bytes = std::fs::read(&file).map_err(|e| SceneError::file(&path, format!("pages[{k}]: cannot read {}: {e}", file.display())))?;
            if super::photo_texture::sha256_hex(&bytes) != page.sha256 {
                return Err(SceneError::file(&file, format!("pages[{k}] of {} changed since the atlas was written (SHA-256 differs): fit the twin again", path.display())));
            }
            let tex = texture::load_bytes(&file, &bytes)?;
            if (tex.image.width(), tex.image.height()) != (super::photo_texture::PAGE_PX, super::photo_texture::PAGE_PX) {
                return Err(SceneError::file(&file, format!("a photo-texture page must be {0}×{0} pixels, not {1}×{2}", super::photo_texture::PAGE_PX, tex.image.width(), tex.image.height())));
            }
            self.textures.push(tex);
            pages.push(self.textures.len() - 1);
        }
        super::photo_texture::apply(&atlas, &pages, elements, &mut self.materials);
        Ok(())
    }

    /// Resolves a material name used by `field` of the entry at `span`.
    pub fn material(&self, name: &str, span: Range<usize>, field: &str) -> Result<MaterialId, SceneError> {
        self.material_ids.get(name).copied().ok_or_else(|| {
            let mut known: Vec<&str> = self.material_ids.keys().map(String::as_str).collect();
            known.sort();
            self.err(span, field, format!("unknown material `{name}` (defined: {})", known.join(", ")))
        })
    }

    fn spanned_material(&self, s: &Spanned<String>, field: &str) -> Result<MaterialId, SceneError> {
        self.material(s.get_ref(), s.span(), field)
    }

    fn class(&self, s: Option<&Spanned<String>>, default: SemanticClass, field: &str) -> Result<SemanticClass, SceneError> {
        let Some(s) = s else { return Ok(default) };
        SemanticClass::from_name(s.get_ref()).ok_or_else(|| {
            let names: Vec<String> = SemanticClass::ALL.iter().map(|c| c.name()).collect();
            self.err(s.span(), field, format!("unknown class `{}` (one of: {})", s.get_ref(), names.join(", ")))
        })
    }

    fn points(&self, s: &Spanned<Vec<schema::N2>>, field: &str) -> Result<Vec<Vec2>, SceneError> {
        if s.get_ref().len() > MAX_POINTS {
            return Err(self.err(s.span(), field, format!("{} points, more than the {MAX_POINTS} allowed", s.get_ref().len())));
        }
        Ok(s.get_ref().iter().map(v2).collect())
    }

    fn texture(&mut self, path: &Spanned<String>, field: &str) -> Result<usize, SceneError> {
        let full = self.dir.join(path.get_ref());
        if let Some(id) = self.texture_ids.get(&full) {
            return Ok(*id);
        }
        if !full.is_file() {
            return Err(self.err(path.span(), field, format!("texture file {} does not exist", full.display())));
        }
        let tex = texture::load(&full).map_err(|e| self.err(path.span(), field, e.to_string()))?;
        self.textures.push(tex);
        self.texture_ids.insert(full, self.textures.len() - 1);
        Ok(self.textures.len() - 1)
    }

    fn unit(&self, n: &Option<Spanned<Num>>, default: f32, lo: f32, hi: f32, field: &str) -> Result<f32, SceneError> {
        match n {
            None => Ok(default),
            Some(s) if (lo..=hi).contains(&s.get_ref().0) => Ok(s.get_ref().0),
            Some(s) => Err(self.err(s.span(), field, format!("{} is outside [{lo}, {hi}]", s.get_ref().0))),
        }
    }

    fn materials(&mut self, defs: &[Spanned<schema::MaterialDef>]) -> Result<(), SceneError> {
        for (k, def) in defs.iter().enumerate() {
            let m = def.get_ref();
            let f = |name: &str| format!("materials[{k}].{name}");
            if self.material_ids.contains_key(m.name.get_ref()) {
                return Err(self.err(m.name.span(), &f("name"), format!("material `{}` is defined twice", m.name.get_ref())));
            }
            let texture = m.texture.as_ref().map(|t| self.texture(t, &f("texture"))).transpose()?;
            let base_color = match &m.base_color {
                Some(c) if c.get_ref().iter().all(|v| (0.0..=1.0).contains(&v.0)) => srgb3(c.get_ref()),
                Some(c) => return Err(self.err(c.span(), &f("base_color"), "components must be in [0, 1] (sRGB)")),
                None => Vec3::ONE,
            };
            let nits = self.unit(&m.emissive_nits, 0.0, 0.0, 1e6, &f("emissive_nits"))?;
            let material = Material {
                uv_offset: glam::Vec2::ZERO,
                name: m.name.get_ref().clone(),
                base_color,
                texture,
                roughness: self.unit(&m.roughness, 0.7, 0.0, 1.0, &f("roughness"))?.max(0.03),
                metallic: self.unit(&m.metallic, 0.0, 0.0, 1.0, &f("metallic"))?,
                emissive: m.emissive_color.as_ref().map(srgb3).unwrap_or(Vec3::ONE) * nits,
                uv_scale: m.uv_scale.as_ref().map(v2).unwrap_or(Vec2::ONE),
                opacity: self.unit(&m.opacity, 1.0, 0.01, 1.0, &f("opacity"))?,
                photo: false,
            };
            self.material_ids.insert(material.name.clone(), self.materials.len());
            self.materials.push(material);
        }
        Ok(())
    }

    /// Registers a material made by an importer (glTF/OBJ) and returns its id.
    pub fn add_material(&mut self, material: Material, texture: Option<Texture>) -> MaterialId {
        let mut material = material;
        if let Some(t) = texture {
            self.textures.push(t);
            material.texture = Some(self.textures.len() - 1);
        }
        self.materials.push(material);
        self.materials.len() - 1
    }

    fn camera(&self, def: &Spanned<schema::CameraDef>) -> Result<CameraSpec, SceneError> {
        let c = def.get_ref();
        let field = |n: &str| format!("cameras.{}.{n}", c.name);
        let [w, h] = *c.resolution.get_ref();
        if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE || w * h > MAX_PIXELS {
            return Err(self.err(c.resolution.span(), &field("resolution"), format!("{w}x{h} is not allowed (each side 1..={MAX_SIDE}, at most {MAX_PIXELS} pixels)")));
        }
        let (w, h) = (w as u32, h as u32);
        let model = c.model.as_ref().map(|m| m.get_ref().as_str()).unwrap_or("pinhole");
        let principal = c.principal_px.as_ref().map(v2).unwrap_or(Vec2::new(w as f32 / 2.0, h as f32 / 2.0));
        let focal = |default_hfov: f32| -> Result<Vec2, SceneError> {
            if let Some(f) = &c.focal_px {
                return Ok(v2(f));
            }
            let hfov = self.unit(&c.hfov_deg, default_hfov, 1.0, 170.0, &field("hfov_deg"))?;
            let fx = w as f32 / 2.0 / (hfov.to_radians() / 2.0).tan();
            Ok(Vec2::splat(fx))
        };
        let lens = match model {
            "pinhole" => {
                let f = focal(70.0)?;
                Lens::Pinhole { fx: f.x, fy: f.y, cx: principal.x, cy: principal.y }
            }
            "radtan" => {
                let f = focal(70.0)?;
                let [k1, k2, p1, p2] = c.distortion.map(|d| d.map(|n| n.0)).unwrap_or([0.0; 4]);
                Lens::RadTan { fx: f.x, fy: f.y, cx: principal.x, cy: principal.y, k1, k2, p1, p2 }
            }
            "fisheye" => {
                let fov = self.unit(&c.fov_deg, 180.0, 10.0, 200.0, &field("fov_deg"))?;
                let circle = self.unit(&c.circle_px, w.min(h) as f32, 1.0, 4.0 * MAX_SIDE as f32, &field("circle_px"))?;
                Lens::Fisheye { f: circle / 2.0 / (fov.to_radians() / 2.0), cx: principal.x, cy: principal.y, fov_deg: fov }
            }
            other => {
                let span = c.model.as_ref().map(|m| m.span()).unwrap_or(def.span());
                return Err(self.err(span, &field("model"), format!("unknown camera model `{other}` (pinhole, fisheye or radtan)")));
            }
        };
        let position = v3(&c.position);
        let pose = match (&c.look_at, &c.ypr_deg) {
            (Some(t), _) => Pose::look_at(position, v3(t)),
            (None, ypr_deg) => Pose { position, rotation: ypr(ypr_deg.as_ref()) },
        };
        let mount = Pose { position: c.mount_offset_m.as_ref().map_or(Vec3::ZERO, v3), rotation: ypr(c.mount_ypr_deg.as_ref()) };
        if mount.position.length() > 100.0 {
            return Err(self.err(def.span(), &field("mount_offset_m"), "a camera mount further than 100 m from its rig is not a mount"));
        }
        Ok(CameraSpec { name: c.name.clone(), intrinsics: Intrinsics { width: w, height: h, lens }, pose, exposure_ev100: c.exposure_ev100.map(|n| n.0).unwrap_or(9.0), mount })
    }

    fn lights(&self, defs: &[Spanned<schema::LightDef>]) -> Result<(Vec<Light>, Ambient), SceneError> {
        let mut lights = Vec::new();
        let mut ambient = Ambient { sky: Vec3::ZERO, ground: Vec3::ZERO };
        for (k, def) in defs.iter().enumerate() {
            let l = def.get_ref();
            let field = |n: &str| format!("lights[{k}].{n}");
            let color = match (&l.color, &l.color_temperature_k) {
                (Some(c), _) => srgb3(c),
                (None, Some(t)) if (1000.0..=40000.0).contains(&t.get_ref().0) => kelvin_to_rgb(t.get_ref().0),
                (None, Some(t)) => return Err(self.err(t.span(), &field("color_temperature_k"), "must be within 1000..=40000 K")),
                (None, None) => Vec3::ONE,
            };
            let positive = |n: &Option<Spanned<Num>>, default: Option<f32>, name: &str| -> Result<f32, SceneError> {
                match (n, default) {
                    (Some(s), _) if s.get_ref().0 >= 0.0 => Ok(s.get_ref().0),
                    (Some(s), _) => Err(self.err(s.span(), &field(name), "must not be negative")),
                    (None, Some(d)) => Ok(d),
                    (None, None) => Err(self.err(def.span(), &field(name), format!("a {} light needs `{name}`", l.kind.get_ref()))),
                }
            };
            let position = || l.position.as_ref().map(v3).ok_or_else(|| self.err(def.span(), &field("position"), "this light needs a position"));
            match l.kind.get_ref().as_str() {
                "sun" => {
                    let direction = match (&l.direction, l.azimuth_deg, l.elevation_deg) {
                        (Some(d), _, _) => {
                            let v = v3(d.get_ref());
                            if v.length() < 1e-6 {
                                return Err(self.err(d.span(), &field("direction"), "must not be zero"));
                            }
                            v.normalize()
                        }
                        (None, az, el) => sun_direction(az.map(|n| n.0).unwrap_or(135.0), el.map(|n| n.0).unwrap_or(45.0)),
                    };
                    lights.push(Light::Sun { direction, illuminance: positive(&l.illuminance, Some(100_000.0), "illuminance")?, color });
                }
                "ambient" => {
                    let e = positive(&l.illuminance, Some(10_000.0), "illuminance")?;
                    ambient.sky += l.sky.as_ref().map(srgb3).unwrap_or(color) * e;
                    ambient.ground += l.ground.as_ref().map(srgb3).unwrap_or(color * 0.3) * e;
                }
                "point" => {
                    let intensity = positive(&l.intensity, None, "intensity")?;
                    lights.push(Light::Point { position: position()?, intensity, color, range: positive(&l.range, Some(super::default_range(intensity)), "range")?.max(0.01) })
                }
                "spot" => {
                    let direction = l.direction.as_ref().map(|d| v3(d.get_ref())).unwrap_or(-Vec3::Y).normalize_or(-Vec3::Y);
                    let outer = positive(&l.outer_deg, Some(45.0), "outer_deg")?.min(89.0);
                    let intensity = positive(&l.intensity, None, "intensity")?;
                    lights.push(Light::Spot {
                        position: position()?,
                        direction,
                        intensity,
                        color,
                        range: positive(&l.range, Some(super::default_range(intensity)), "range")?.max(0.01),
                        inner_deg: l.inner_deg.map(|n| n.0).unwrap_or(outer * 0.7).clamp(0.0, outer),
                        outer_deg: outer,
                    })
                }
                other => return Err(self.err(l.kind.span(), &field("kind"), format!("unknown light kind `{other}` (sun, ambient, point or spot)"))),
            }
        }
        Ok((lights, ambient))
    }

    fn explicit_elements(&mut self, file: &SceneFile, out: &mut Collect) -> Result<(), SceneError> {
        for (k, def) in file.walls.iter().enumerate() {
            let w = def.get_ref();
            let name = format!("walls[{k}]");
            let both = w.material.as_ref();
            let side = |s: Option<&Spanned<String>>, which: &str| -> Result<MaterialId, SceneError> {
                let (s, field) = match (s, both) {
                    (Some(s), _) => (s, which),
                    (None, Some(b)) => (b, "material"),
                    (None, None) => return Err(self.err(def.span(), &format!("{name}.{which}"), "a wall needs `material` or `material_left` and `material_right`")),
                };
                self.spanned_material(s, &format!("{name}.{field}"))
            };
            let mut openings = Vec::new();
            for (j, o) in w.openings.iter().enumerate() {
                let od = o.get_ref();
                let kind = match od.kind.get_ref().as_str() {
                    "door" => OpeningKind::Door,
                    "window" => OpeningKind::Window,
                    other => return Err(self.err(od.kind.span(), &format!("{name}.openings[{j}].kind"), format!("unknown opening kind `{other}` (door or window)"))),
                };
                let fill = od.fill.as_ref().map(|f| self.spanned_material(f, &format!("{name}.openings[{j}].fill"))).transpose()?;
                openings.push(Opening { kind, offset: od.offset.0, width: od.width.0, height: od.height.0, sill: od.sill.map(|n| n.0).unwrap_or(0.0), fill });
            }
            let wall = Wall {
                points: self.points(&w.points, &format!("{name}.points"))?,
                base: w.base.map(|n| n.0).unwrap_or(0.0),
                height: w.height.0,
                thickness: w.thickness.map(|n| n.0).unwrap_or(0.15),
                material_left: side(w.material_left.as_ref(), "material_left")?,
                material_right: side(w.material_right.as_ref(), "material_right")?,
                openings,
            };
            out.add_wall(self, def.span(), name, &wall)?;
        }
        for (k, def) in file.slabs.iter().enumerate() {
            let s = def.get_ref();
            let name = format!("slabs[{k}]");
            let slab = Slab {
                polygon: self.points(&s.polygon, &format!("{name}.polygon"))?,
                elevation: s.elevation.0,
                thickness: s.thickness.map(|n| n.0).unwrap_or(0.2),
                class: self.class(s.class.as_ref(), SemanticClass::Floor, &format!("{name}.class"))?,
                material: self.spanned_material(&s.material, &format!("{name}.material"))?,
            };
            slab.validate().map_err(|m| self.err(s.polygon.span(), &format!("{name}.polygon"), m))?;
            out.push(self, def.span(), name, slab.class, vec![(slab.material, slab.build())])?;
        }
        for (k, def) in file.columns.iter().enumerate() {
            let c = def.get_ref();
            let name = format!("columns[{k}]");
            let shape = match (c.radius, &c.size) {
                (Some(r), None) if r.0 > 0.0 && c.height.0 > 0.0 => Shape::Cylinder { radius: r.0, height: c.height.0 },
                (None, Some(s)) if s[0].0 > 0.0 && s[1].0 > 0.0 && c.height.0 > 0.0 => Shape::Box(Vec3::new(s[0].0, c.height.0, s[1].0)),
                _ => return Err(self.err(def.span(), &name, "a column needs a positive height and exactly one of a positive `radius` or `size`")),
            };
            let p = v2(&c.position);
            let fixture = Fixture {
                class: SemanticClass::Column,
                shape,
                transform: Mat4::from_translation(Vec3::new(p.x, c.base.map(|n| n.0).unwrap_or(0.0), p.y)),
                material: self.spanned_material(&c.material, &format!("{name}.material"))?,
            };
            out.push(self, def.span(), name, SemanticClass::Column, vec![(fixture.material, fixture.build())])?;
        }
        for (k, def) in file.fixtures.iter().enumerate() {
            let f = def.get_ref();
            let name = format!("fixtures[{k}]");
            let size: Vec<f32> = f.size.as_ref().map(|s| s.get_ref().iter().map(|n| n.0).collect()).unwrap_or_default();
            let size_span = f.size.as_ref().map(|s| s.span()).unwrap_or(def.span());
            let shape = match f.shape.get_ref().as_str() {
                "box" if size.len() == 3 && size.iter().all(|v| *v > 0.0) => Shape::Box(Vec3::new(size[0], size[1], size[2])),
                "panel" if size.len() == 2 && size.iter().all(|v| *v > 0.0) => Shape::Panel(Vec2::new(size[0], size[1])),
                "cylinder" => match (f.radius, f.height) {
                    (Some(r), Some(h)) if r.0 > 0.0 && h.0 > 0.0 => Shape::Cylinder { radius: r.0, height: h.0 },
                    _ => return Err(self.err(def.span(), &format!("{name}.radius"), "a cylinder needs positive `radius` and `height`")),
                },
                "box" => return Err(self.err(size_span, &format!("{name}.size"), "a box needs `size = [w, h, d]`, all positive")),
                "panel" => return Err(self.err(size_span, &format!("{name}.size"), "a panel needs `size = [w, h]`, both positive")),
                other => return Err(self.err(f.shape.span(), &format!("{name}.shape"), format!("unknown shape `{other}` (box, cylinder or panel)"))),
            };
            let rotation = ypr(f.ypr_deg.as_ref());
            let transform = Mat4::from_rotation_translation(rotation, v3(&f.position));
            let class = self.class(f.class.as_ref(), SemanticClass::Fixture, &format!("{name}.class"))?;
            let fixture = Fixture { class, shape, transform, material: self.spanned_material(&f.material, &format!("{name}.material"))? };
            if let Some(light) = &f.light {
                let local = if matches!(shape, Shape::Panel(_)) { Vec3::Z * 0.05 } else { -Vec3::Y * 0.05 };
                out.lights.push(Light::Point {
                    position: transform.transform_point3(local),
                    intensity: light.intensity.0.max(0.0),
                    color: light.color_temperature_k.map(|t| kelvin_to_rgb(t.0)).unwrap_or(Vec3::ONE),
                    range: light.range.map(|n| n.0).unwrap_or_else(|| super::default_range(light.intensity.0)).max(0.01),
                });
            }
            out.push(self, def.span(), name, class, vec![(fixture.material, fixture.build())])?;
        }
        for (k, def) in file.meshes.iter().enumerate() {
            let m = def.get_ref();
            let name = format!("meshes[{k}]");
            let path = self.dir.join(m.path.get_ref());
            let override_material = m.material.as_ref().map(|s| self.spanned_material(s, &format!("{name}.material"))).transpose()?;
            let scale = m.scale.map(|n| n.0).unwrap_or(1.0);
            if scale <= 0.0 {
                return Err(self.err(def.span(), &format!("{name}.scale"), "must be positive"));
            }
            let transform = Mat4::from_scale_rotation_translation(Vec3::splat(scale), ypr(m.ypr_deg.as_ref()), m.position.as_ref().map(v3).unwrap_or(Vec3::ZERO));
            let mut surfaces = import::load_mesh(&path, self).map_err(|e| self.err(m.path.span(), &format!("{name}.path"), e.to_string()))?;
            for (material, mesh) in &mut surfaces {
                mesh.transform(transform);
                if let Some(o) = override_material {
                    *material = o;
                }
            }
            let class = self.class(m.class.as_ref(), SemanticClass::Object, &format!("{name}.class"))?;
            out.push(self, def.span(), name, class, surfaces)?;
        }
        for (k, def) in file.ifc.iter().enumerate() {
            self.add_ifc(out, def, &format!("ifc[{k}]"))?;
        }
        Ok(())
    }

    /// An `[[ifc]]` element: every building element of the file its own scene element
    /// (`ifc[k].IfcWall#123 <GlobalId>`), with its semantic class; each part's material is
    /// the scene material the `materials` table gives its IfcMaterial's name (the longest
    /// matching glob, case ignored), else its class, else the file's surface style for it
    /// (colour, transparency) with its class's finish, else its class's default; a material
    /// made so is replaced by the file's `[[materials]]` entry of the same name, if any.
    /// Every `IfcLightFixture` gets a point lamp under it; `[ifc.lamps]` adds a grid over
    /// named spaces.
    fn add_ifc(&mut self, out: &mut Collect, def: &Spanned<schema::IfcDef>, name: &str) -> Result<(), SceneError> {
        let d = def.get_ref();
        let path = self.dir.join(d.path.get_ref());
        let filter = super::ifc::Filter { storeys: d.storeys.clone(), skip: d.skip.clone(), only: Vec::new() };
        let model = super::ifc::read(&path, &filter).map_err(|e| self.err(d.path.span(), &format!("{name}.path"), e.to_string()))?;
        for (class, (n, why)) in &model.skipped {
            tracing::warn!("{}: {n} {class} without geometry ({why})", path.display());
        }
        // `[ifc.materials]`: semantic class → scene material, or IfcMaterial-name glob → scene material.
        let mut chosen: HashMap<SemanticClass, MaterialId> = HashMap::new();
        let mut by_name: Vec<(glob::Pattern, MaterialId)> = Vec::new();
        for (key, material) in &d.materials {
            let field = format!("{name}.materials.{key}");
            let id = self.spanned_material(material, &field)?;
            if let Some(c) = SemanticClass::from_name(key) {
                chosen.insert(c, id);
                continue;
            }
            let pattern = glob::Pattern::new(key).map_err(|e| self.err(material.span(), &field, format!("`{key}` is neither a semantic class nor an IfcMaterial name glob: {e}")))?;
            if !model.info.materials.keys().any(|m| pattern.matches_with(m, NO_CASE)) {
                let some: Vec<&str> = model.info.materials.keys().take(12).map(String::as_str).collect();
                return Err(self.err(material.span(), &field, format!("`{key}` is no semantic class and matches no IfcMaterial of the file (it has {}: {})", model.info.materials.len(), some.join(", "))));
            }
            by_name.push((pattern, id));
        }
        // Materials made here, by class and style (colours compared bit for bit).
        let mut made: HashMap<(SemanticClass, Option<[u32; 4]>), MaterialId> = HashMap::new();
        let transform = Mat4::from_rotation_translation(ypr(d.ypr_deg.as_ref()), d.position.as_ref().map(v3).unwrap_or(Vec3::ZERO));
        let file_name = path.file_name().unwrap_or_default().to_string_lossy().to_string();
        let fixture_intensity = d.fixture_intensity.map_or(300.0, |n| n.0);
        if fixture_intensity.is_nan() || fixture_intensity < 0.0 {
            return Err(self.err(def.span(), &format!("{name}.fixture_intensity"), "must be ≥ 0"));
        }
        for p in model.products.iter().filter(|p| p.class == SemanticClass::Light && fixture_intensity > 0.0) {
            // A lamp 5 cm under the fixture's body, at its plan centre.
            let bounds = p.parts.iter().filter_map(|part| part.mesh.bounds()).reduce(|a, b| (a.0.min(b.0), a.1.max(b.1)));
            if let Some((lo, hi)) = bounds {
                let at = Vec3::new((lo.x + hi.x) / 2.0, lo.y - 0.05, (lo.z + hi.z) / 2.0);
                out.lights.push(Light::Point { position: transform.transform_point3(at), intensity: fixture_intensity, color: Vec3::ONE, range: super::default_range(fixture_intensity).max(0.01) });
            }
        }
        for p in model.products {
            let element = p.element_name(name);
            let mut surfaces = Vec::with_capacity(p.parts.len());
            for part in p.parts {
                let key = part.style.map(|s| [s.color.x.to_bits(), s.color.y.to_bits(), s.color.z.to_bits(), s.opacity.to_bits()]);
                let n = made.len();
                // The most specific (longest) name glob that matches the part's material.
                let named = part.material.as_deref().and_then(|m| by_name.iter().filter(|(g, _)| g.matches_with(m, NO_CASE)).max_by_key(|(g, _)| g.as_str().len()).map(|(_, id)| *id));
                let material = match named.or_else(|| chosen.get(&p.class).copied()) {
                    Some(m) => m,
                    None => *made.entry((p.class, key)).or_insert_with(|| {
                        let mut m = super::ifc::default_material(&file_name, p.class);
                        if let Some(style) = part.style {
                            m.name = format!("{}#{n}", m.name);
                            m.base_color = style.color;
                            m.opacity = style.opacity;
                        }
                        // A `[[materials]]` entry of the file named like a material made
                        // here replaces it (a twin whose IFC colours were fitted to photos).
                        match self.material_ids.get(&m.name) {
                            Some(&id) => id,
                            None => self.add_material(m, None),
                        }
                    }),
                };
                let mut mesh = part.mesh;
                mesh.transform(transform);
                surfaces.push((material, mesh));
            }
            out.push(self, def.span(), element, p.class, surfaces)?;
        }
        if let Some(lamps) = &d.lamps {
            let l = lamps.get_ref();
            let field = format!("{name}.lamps");
            let pattern = glob::Pattern::new(&l.spaces).map_err(|e| self.err(lamps.span(), &format!("{field}.spaces"), format!("not a glob: {e}")))?;
            let (spacing, intensity, below) = (l.spacing.map_or(3.0, |n| n.0), l.intensity.map_or(300.0, |n| n.0), l.below_ceiling.map_or(0.1, |n| n.0));
            if !(spacing >= 0.5 && intensity > 0.0 && below >= 0.0) {
                return Err(self.err(lamps.span(), &field, "needs spacing ≥ 0.5 m, a positive intensity and below_ceiling ≥ 0"));
            }
            let spaces: Vec<_> = model.info.spaces.iter().filter(|s| filter.storeys.is_empty() || s.storey.as_ref().is_some_and(|t| filter.storeys.contains(t))).filter(|s| pattern.matches(&s.name) || pattern.matches(&s.long_name)).collect();
            if spaces.is_empty() {
                return Err(self.err(lamps.span(), &format!("{field}.spaces"), format!("no space of the file (on its storeys) is named `{}`", l.spaces)));
            }
            for s in spaces {
                for p in s.lamps(spacing, below) {
                    out.lights.push(Light::Point { position: transform.transform_point3(p), intensity, color: Vec3::ONE, range: super::default_range(intensity).max(0.01) });
                }
            }
        }
        Ok(())
    }
}

/// Glob matching of IfcMaterial names: case ignored.
const NO_CASE: glob::MatchOptions = glob::MatchOptions { case_sensitive: false, require_literal_separator: false, require_literal_leading_dot: false };

/// Unit vector towards the sun from compass azimuth (0° = north = −Z, 90° = east = +X)
/// and elevation above the horizon.
pub fn sun_direction(azimuth_deg: f32, elevation_deg: f32) -> Vec3 {
    let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
    Vec3::new(az.sin() * el.cos(), el.sin(), -az.cos() * el.cos())
}
