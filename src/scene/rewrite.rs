//! Writing a scene file with some materials' and cameras' values replaced (a twin fitted
//! to photos),
//! keeping everything else as written: comments, order, the other tables. The text is
//! edited in place at the spans the TOML parser reports, and relative paths to files that
//! exist (textures, meshes, IFC models, pose CSVs, texture pools) are rebased so the new
//! file can live in another folder. The result is loaded back before it is returned.

use super::color::linear_to_srgb;
use super::{CameraSpec, Lens, Material, SceneError};
use std::ops::Range;
use std::path::{Component, Path, PathBuf};
use toml::de::{DeTable, DeValue};
use toml::Spanned;

/// `path` relative to the folder `from` (both absolute, normalised by
/// [`std::fs::canonicalize`]); `path` itself when they share nothing below the root.
fn relative_to(path: &Path, from: &Path) -> PathBuf {
    let (p, f): (Vec<Component>, Vec<Component>) = (path.components().collect(), from.components().collect());
    let common = p.iter().zip(&f).take_while(|(a, b)| a == b).count();
    if p.iter().take(common).all(|c| matches!(c, Component::RootDir | Component::Prefix(_))) {
        return path.to_path_buf();
    }
    let mut out: PathBuf = f[common..].iter().map(|_| Component::ParentDir).collect();
    out.extend(&p[common..]);
    out
}

/// A TOML basic string for `s`.
fn quoted(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

/// Three numbers as a TOML array.
fn triple(c: [f32; 3]) -> String {
    format!("[{:.4}, {:.4}, {:.4}]", c[0], c[1], c[2])
}

/// Collects a replacement for every relative string value that names a file beside the
/// scene (`dir`), rebased from `dir` to `to_dir`.
fn rebase(value: &Spanned<DeValue>, dir: &Path, to_dir: &Path, edits: &mut Vec<(Range<usize>, String)>) {
    match value.get_ref() {
        DeValue::String(s) => {
            let p = Path::new(s.as_ref());
            if p.is_relative() && !s.is_empty() {
                if let Ok(abs) = std::fs::canonicalize(dir.join(p)) {
                    if abs.is_file() {
                        let new = relative_to(&abs, to_dir);
                        edits.push((value.span(), quoted(&new.to_string_lossy().replace('\\', "/"))));
                    }
                }
            }
        }
        DeValue::Array(items) => items.iter().for_each(|v| rebase(v, dir, to_dir, edits)),
        DeValue::Table(t) => t.values().for_each(|v| rebase(v, dir, to_dir, edits)),
        _ => {}
    }
}

/// One change to a scene file.
#[derive(Debug, Clone, PartialEq)]
pub enum Edit {
    /// Key `key` of the `[[table]]` entry whose `name` is `name` set to `value` (TOML
    /// text); a key the entry lacks is added after its `name`.
    Set {
        /// The array of tables (`materials`, `cameras`).
        table: &'static str,
        /// The entry's `name`.
        name: String,
        /// The key to set.
        key: &'static str,
        /// Its new value, as TOML.
        value: String,
    },
    /// A new `[[table]]` entry appended at the end of the file (`body`: its `key = value`
    /// lines).
    Append {
        /// The array of tables.
        table: &'static str,
        /// Its lines.
        body: String,
    },
    /// A `[table]` (not an array's entry) put at the end of the file, after a comment
    /// line; the file must not have one already.
    Table {
        /// The table's name (`photo_texture`).
        table: &'static str,
        /// A comment saying what it is (one line, without `#`).
        comment: String,
        /// Its `key = value` lines.
        body: String,
    },
}

/// The `[[table]]` entries of a parsed scene file, each with its `name` (when it has one).
fn entries<'d>(doc: &'d DeTable<'d>, table: &str) -> Vec<(Option<&'d str>, &'d DeTable<'d>)> {
    let Some(DeValue::Array(a)) = doc.get(table).map(Spanned::get_ref) else { return Vec::new() };
    a.iter()
        .filter_map(|v| if let DeValue::Table(t) = v.get_ref() { Some(t) } else { None })
        .map(|t| (t.get("name").and_then(|n| if let DeValue::String(s) = n.get_ref() { Some(s.as_ref()) } else { None }), t))
        .collect()
}

/// The names of the `[[table]]` entries of scene text `text` (none when it does not parse:
/// [`rewrite`] reports that).
fn defined(text: &str, table: &str) -> Vec<String> {
    let Ok(doc) = DeTable::parse(text) else { return Vec::new() };
    entries(doc.get_ref(), table).into_iter().filter_map(|(name, _)| name.map(str::to_string)).collect()
}

/// The edits that write each of `materials` (the fitted values of the scene's materials,
/// by name) into scene text `text`: base colour, and emitted colour and luminance for a
/// material that emits. A material the file does not define (one an IFC import made) gets
/// a `[[materials]]` entry of its own, which the import then uses in its place: its base
/// colour, roughness, metalness, opacity and emission (not a texture: imports make none).
pub fn material_edits(text: &str, materials: &[Material]) -> Vec<Edit> {
    let defined = defined(text, "materials");
    let mut out = Vec::new();
    for m in materials {
        let nits = m.emissive.max_element();
        let mut values = vec![("base_color", triple(m.base_color.to_array().map(linear_to_srgb)))];
        if nits > 0.0 {
            values.push(("emissive_color", triple((m.emissive / nits).to_array().map(linear_to_srgb))));
            values.push(("emissive_nits", format!("{nits:.3}")));
        }
        if defined.contains(&m.name) {
            out.extend(values.into_iter().map(|(key, value)| Edit::Set { table: "materials", name: m.name.clone(), key, value }));
        } else {
            values.extend([("roughness", format!("{:.3}", m.roughness)), ("metallic", format!("{:.3}", m.metallic)), ("opacity", format!("{:.3}", m.opacity))]);
            let body = std::iter::once(format!("name = {}", quoted(&m.name))).chain(values.into_iter().map(|(k, v)| format!("{k} = {v}"))).collect::<Vec<_>>().join("\n");
            out.push(Edit::Append { table: "materials", body });
        }
    }
    out
}

/// The edits that write `camera`'s lens and mount into its `[[cameras]]` entry: a fisheye's
/// `fov_deg`, `circle_px` (the diameter, f · fov) and `principal_px`, a pinhole's or a
/// radtan's `focal_px` and `principal_px` (and `distortion`), and `mount_offset_m` /
/// `mount_ypr_deg`.
pub fn camera_edits(camera: &CameraSpec) -> Vec<Edit> {
    let mut out = Vec::new();
    let mut set = |key: &'static str, value: String| out.push(Edit::Set { table: "cameras", name: camera.name.clone(), key, value });
    let pair = |a: f32, b: f32| format!("[{a:.3}, {b:.3}]");
    match camera.intrinsics.lens {
        Lens::Fisheye { f, cx, cy, fov_deg } => {
            set("fov_deg", format!("{fov_deg:.3}"));
            set("circle_px", format!("{:.3}", f * fov_deg.to_radians()));
            set("principal_px", pair(cx, cy));
        }
        Lens::Pinhole { fx, fy, cx, cy } => {
            set("focal_px", pair(fx, fy));
            set("principal_px", pair(cx, cy));
        }
        Lens::RadTan { fx, fy, cx, cy, k1, k2, p1, p2 } => {
            set("focal_px", pair(fx, fy));
            set("principal_px", pair(cx, cy));
            set("distortion", format!("[{k1}, {k2}, {p1}, {p2}]"));
        }
    }
    let (y, p, r) = camera.mount.ypr_deg();
    set("mount_offset_m", triple(camera.mount.position.to_array()));
    set("mount_ypr_deg", triple([y, p, r]));
    out
}

/// The text of the scene file `path` (its contents `text`) rewritten to be saved as `to`:
/// every edit of `edits` applied ([`material_edits`], [`camera_edits`]), relative file
/// paths rebased from `path`'s folder to `to`'s (which must exist), and `header` (one
/// comment line per line; may be empty) put first. Errors name the file: text that does
/// not parse, an entry the file does not define, or a result that does not load.
pub fn rewrite(text: &str, path: &Path, to: &Path, edits: &[Edit], header: &str) -> Result<String, SceneError> {
    let doc = DeTable::parse(text).map_err(|e| SceneError::file(path, format!("not TOML: {}", e.message())))?;
    let canon = |p: &Path| std::fs::canonicalize(p).map_err(|e| SceneError::file(p, format!("cannot resolve the folder: {e}")));
    let dir = canon(path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new(".")))?;
    let to_dir = canon(to.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new(".")))?;
    let mut spans: Vec<(Range<usize>, String)> = Vec::new();
    for v in doc.get_ref().values() {
        rebase(v, &dir, &to_dir, &mut spans);
    }
    let (mut appended, mut tables) = (String::new(), String::new());
    for e in edits {
        let (table, name, key, value) = match e {
            Edit::Set { table, name, key, value } => (table, name, key, value),
            Edit::Append { table, body } => {
                appended += &format!("\n[[{table}]]\n{body}\n");
                continue;
            }
            Edit::Table { table, comment, body } => {
                if doc.get_ref().contains_key(*table) {
                    return Err(SceneError::file(path, format!("the scene has a `[{table}]` already: write the new one into the scene it came from")));
                }
                tables += &format!("\n\n# {comment}\n[{table}]\n{body}\n");
                continue;
            }
        };
        let def = entries(doc.get_ref(), table)
            .into_iter()
            .find_map(|(n, t)| (n == Some(name.as_str())).then_some(t))
            .ok_or_else(|| SceneError::file(path, format!("no `[[{table}]]` named `{name}` to write the fitted values into")))?;
        match def.get(*key) {
            Some(v) => spans.push((v.span(), value.clone())),
            None => {
                let name_end = def.get("name").expect("found by name").span().end;
                spans.push((name_end..name_end, format!("\n{key} = {value}")));
            }
        }
    }
    // Later spans first, so earlier ones stay where the parser put them; of insertions at
    // one place the last goes in first, so they read in the edits' order.
    let mut spans: Vec<(usize, (Range<usize>, String))> = spans.into_iter().enumerate().collect();
    spans.sort_by_key(|(i, (r, _))| (std::cmp::Reverse(r.start), std::cmp::Reverse(*i)));
    let mut out = text.to_string();
    for (_, (range, value)) in spans {
        out.replace_range(range, &value);
    }
    if !appended.is_empty() {
        out = format!("{}\n\n# Materials an import made, with the fitted values (each replaces the one made).{appended}", out.trim_end());
    }
    if !tables.is_empty() {
        out = format!("{}{tables}", out.trim_end());
    }
    if !header.is_empty() {
        let lines: String = header.lines().map(|l| if l.is_empty() { "#\n".to_string() } else { format!("# {l}\n") }).collect();
        out = lines + &out;
    }
    super::load_str(&out, to)?;
    Ok(out)
}

/// A number of a `[[corridor]]` entry or of one of its `[[corridor.items]]` in scene text:
/// a value the layout fit (`twin::layout`) moves, and where [`with_corridor_numbers`]
/// writes another.
#[derive(Debug, Clone, PartialEq)]
pub struct CorridorNumber {
    /// The `[[corridor]]` entry, in file order.
    pub corridor: usize,
    /// Its item (`items[k]`), None for a key of the corridor itself.
    pub item: Option<usize>,
    /// The key: the corridor's `width`, `height` or `branch_at`; an item's `from` or `to`.
    pub key: &'static str,
    /// The item's wall (`left` or `right`); None for the corridor's keys.
    pub side: Option<String>,
    /// The value the text gives (the builder's default for a `width` or `height` it lacks).
    pub value: f32,
    /// Where the value is written: its span in the text, or, for a key the entry lacks, the
    /// end of the entry's `length` value, after which a line is inserted.
    at: Range<usize>,
    /// Whether the key is missing (inserted after `at`) rather than replaced at `at`.
    missing: bool,
}

impl CorridorNumber {
    /// Its key within its corridor: `width`, `items[3].from` …
    pub fn key_path(&self) -> String {
        match self.item {
            Some(k) => format!("items[{k}].{}", self.key),
            None => self.key.to_string(),
        }
    }

    /// Its name in the file: `corridor[0].width`, `corridor[0].items[3].from` …
    pub fn name(&self) -> String {
        format!("corridor[{}].{}", self.corridor, self.key_path())
    }
}

/// The plan frame of a `[[corridor]]` entry: where its main corridor starts and which way
/// it runs (`heading_deg`: 0° along −Z, 90° along −X).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorridorFrame {
    /// The corridor's start (m).
    pub origin: glam::Vec3,
    /// Its heading (degrees).
    pub heading_deg: f32,
}

impl CorridorFrame {
    /// The unit direction the main corridor runs along.
    pub fn direction(&self) -> glam::Vec3 {
        let h = self.heading_deg.to_radians();
        glam::Vec3::new(-h.sin(), 0.0, -h.cos())
    }

    /// How far along the main corridor the point `p` lies (m).
    pub fn along(&self, p: glam::Vec3) -> f32 {
        (p - self.origin).dot(self.direction())
    }
}

/// A number of a TOML value (an integer or a float).
fn number(v: &DeValue) -> Option<f32> {
    match v {
        DeValue::Integer(i) => i.as_str().parse::<f64>().ok().map(|x| x as f32),
        DeValue::Float(f) => f.as_str().parse::<f64>().ok().map(|x| x as f32),
        _ => None,
    }
}

/// Every `[[corridor]]` entry's frame, and the numbers of scene text `text` (the file
/// `path`, for errors) that lay out its corridors: each corridor's `width` and `height`
/// (with the builder's defaults where the text has none), its `branch_at` where the text
/// gives one, and every item's `from` and `to`. Errors name the file: text that does not
/// parse, a corridor without a numeric `length`, an item without numeric `from` / `to`.
pub fn corridor_numbers(text: &str, path: &Path) -> Result<(Vec<CorridorFrame>, Vec<CorridorNumber>), SceneError> {
    let doc = DeTable::parse(text).map_err(|e| SceneError::file(path, format!("not TOML: {}", e.message())))?;
    let (mut frames, mut out) = (Vec::new(), Vec::new());
    for (c, (_, def)) in entries(doc.get_ref(), "corridor").into_iter().enumerate() {
        let length = def.get("length").filter(|v| number(v.get_ref()).is_some()).ok_or_else(|| SceneError::file(path, format!("corridor[{c}] has no numeric `length`")))?;
        let origin = match def.get("origin").map(Spanned::get_ref) {
            Some(DeValue::Array(a)) if a.len() == 3 => glam::Vec3::from_array([0, 1, 2].map(|k| number(a[k].get_ref()).unwrap_or(0.0))),
            _ => glam::Vec3::ZERO,
        };
        frames.push(CorridorFrame { origin, heading_deg: def.get("heading_deg").and_then(|v| number(v.get_ref())).unwrap_or(0.0) });
        for (key, default) in [("width", Some(super::corridor::DEFAULT_WIDTH_M)), ("height", Some(super::corridor::DEFAULT_HEIGHT_M)), ("branch_at", None)] {
            match def.get(key) {
                Some(v) => {
                    let value = number(v.get_ref()).ok_or_else(|| SceneError::file(path, format!("corridor[{c}].{key} is not a number")))?;
                    out.push(CorridorNumber { corridor: c, item: None, key, side: None, value, at: v.span(), missing: false });
                }
                None => {
                    if let Some(value) = default {
                        out.push(CorridorNumber { corridor: c, item: None, key, side: None, value, at: length.span(), missing: true });
                    }
                }
            }
        }
        let Some(DeValue::Array(items)) = def.get("items").map(Spanned::get_ref) else { continue };
        for (k, item) in items.iter().enumerate() {
            let DeValue::Table(t) = item.get_ref() else { continue };
            let side = t.get("side").and_then(|s| if let DeValue::String(s) = s.get_ref() { Some(s.to_string()) } else { None });
            for key in ["from", "to"] {
                let v = t.get(key).ok_or_else(|| SceneError::file(path, format!("corridor[{c}].items[{k}] has no `{key}`")))?;
                let value = number(v.get_ref()).ok_or_else(|| SceneError::file(path, format!("corridor[{c}].items[{k}].{key} is not a number")))?;
                out.push(CorridorNumber { corridor: c, item: Some(k), key, side: side.clone(), value, at: v.span(), missing: false });
            }
        }
    }
    Ok((frames, out))
}

/// Scene text `text` (the one [`corridor_numbers`] read) with `values[k]` written for
/// `numbers[k]` (to the millimetre); everything else stays as written.
pub fn with_corridor_numbers(text: &str, numbers: &[CorridorNumber], values: &[f32]) -> String {
    let mut spans: Vec<(&CorridorNumber, f32)> = numbers.iter().zip(values.iter().copied()).collect();
    spans.sort_by_key(|(n, _)| std::cmp::Reverse(n.at.start));
    let mut out = text.to_string();
    for (n, v) in spans {
        if n.missing {
            out.insert_str(n.at.end, &format!("\n{} = {v:.3}", n.key));
        } else {
            out.replace_range(n.at.clone(), &format!("{v:.3}"));
        }
    }
    out
}
