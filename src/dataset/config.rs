//! Reading pose sets and randomisation profiles from TOML: the `[[pose_sets]]` and
//! `[[randomization]]` tables of a scene file, or a file of their own with the same
//! tables. Every error names the file, the line and the field.

use super::poses::{PoseSet, PoseSetKind};
use super::randomize::Profile;
use crate::scene::error::{LineIndex, SceneError};
use serde::de::DeserializeOwned;
use serde::Deserialize;
use std::ops::Range;
use std::path::{Path, PathBuf};
use toml::Spanned;

/// Largest config file read.
const MAX_CONFIG_BYTES: u64 = 16 << 20;

/// A number or `[lo, hi]` range from a config file (a single number means a fixed value).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum RangeDef {
    /// A fixed value.
    One(f64),
    /// Uniform in `[lo, hi]`.
    Two([f64; 2]),
}

/// A validated `[lo, hi]` range (`lo ≤ hi`, both finite).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Span(pub f32, pub f32);

impl Span {
    /// The range `[v, v]`.
    pub const fn fixed(v: f32) -> Self {
        Span(v, v)
    }

    /// A uniform draw from the range (its value when `lo == hi`, consuming no randomness).
    pub fn sample(&self, rng: &mut rand_pcg::Pcg64) -> f32 {
        use rand::Rng;
        if self.1 > self.0 {
            rng.random_range(self.0..=self.1)
        } else {
            self.0
        }
    }

    /// Whether `v` lies in the range (inclusive, with a little float slack).
    pub fn contains(&self, v: f32) -> bool {
        v >= self.0 - 1e-4 * self.0.abs().max(1.0) && v <= self.1 + 1e-4 * self.1.abs().max(1.0)
    }
}

/// What the tables of one file hold: the pose sets and profiles, by name, in file order.
#[derive(Debug, Clone, Default)]
pub struct DatasetConfig {
    /// Pose sets; the first is the default.
    pub pose_sets: Vec<PoseSet>,
    /// Randomisation profiles; the first is the default.
    pub profiles: Vec<Profile>,
}

#[derive(Deserialize)]
struct FileTables {
    #[serde(default)]
    pose_sets: Vec<Spanned<toml::Table>>,
    #[serde(default)]
    randomization: Vec<Spanned<toml::Table>>,
    #[serde(default)]
    ifc: Vec<toml::Table>,
}

/// Where a config table came from, for errors and relative paths.
pub struct Source<'a> {
    /// The file.
    pub file: &'a Path,
    /// The file's `[[ifc]]` scene elements, as written (for pose sets from IFC spaces).
    pub ifc: Vec<toml::Table>,
    /// IFC files read by its space pose sets (spaces and floor slabs), by path: read once
    /// however many pose sets use one.
    pub(in crate::dataset) ifc_floors: std::cell::RefCell<std::collections::HashMap<PathBuf, std::rc::Rc<crate::scene::ifc::Model>>>,
    text: &'a str,
    lines: LineIndex,
}

impl Source<'_> {
    /// An error at `span` of the file, about `field`.
    pub fn err(&self, span: &Range<usize>, field: &str, message: impl Into<String>) -> SceneError {
        SceneError { file: self.file.to_path_buf(), line: Some(self.lines.line(span.start)), field: Some(field.to_string()), message: message.into() }
    }

    /// The line of `key = ...` inside `span` (the table), or the table's own line.
    fn key_span(&self, span: &Range<usize>, key: &str) -> Range<usize> {
        let body = &self.text[span.clone()];
        let mut offset = 0;
        for line in body.split_inclusive('\n') {
            if line.trim_start().strip_prefix(key).is_some_and(|rest| rest.trim_start().starts_with('=')) {
                return span.start + offset..span.start + offset;
            }
            offset += line.len();
        }
        span.clone()
    }

    /// Deserialises `table` (at `span`, reported as `field`) into `T`, naming the key at
    /// fault on error.
    pub fn parse<T: DeserializeOwned>(&self, table: &toml::Table, span: &Range<usize>, field: &str) -> Result<T, SceneError> {
        T::deserialize(toml::Value::Table(table.clone())).map_err(|e| {
            let message = e.message().trim().to_string();
            let key = message.split('`').nth(1).filter(|k| table.contains_key(*k) || message.starts_with("unknown field")).map(str::to_string);
            let key_span = key.as_deref().map_or(span.clone(), |k| self.key_span(span, k));
            let field = key.map_or(field.to_string(), |k| format!("{field}.{k}"));
            self.err(&key_span, &field, message)
        })
    }

    /// Resolves `path` relative to the config file's folder.
    pub fn resolve(&self, path: &str) -> PathBuf {
        self.file.parent().unwrap_or(Path::new("")).join(path)
    }
}

/// Reads the pose sets and profiles of `path` (a scene file or a config file of its own).
pub fn load(path: &Path) -> Result<DatasetConfig, SceneError> {
    let meta = std::fs::metadata(path).map_err(|e| SceneError::file(path, format!("cannot read: {e}")))?;
    if meta.len() > MAX_CONFIG_BYTES {
        return Err(SceneError::file(path, format!("{} bytes, more than the {MAX_CONFIG_BYTES} allowed", meta.len())));
    }
    let text = std::fs::read_to_string(path).map_err(|e| SceneError::file(path, format!("cannot read: {e}")))?;
    parse(&text, path)
}

/// Parses config text as if it were the file `path`.
pub fn parse(text: &str, path: &Path) -> Result<DatasetConfig, SceneError> {
    let mut src = Source { file: path, ifc: Vec::new(), ifc_floors: Default::default(), text, lines: LineIndex::new(text) };
    let tables: FileTables = toml::from_str(text).map_err(|e| {
        let span = e.span().unwrap_or(0..0);
        src.err(&span, "pose_sets/randomization", e.message().trim())
    })?;
    src.ifc = tables.ifc;
    let mut config = DatasetConfig::default();
    for (k, t) in tables.pose_sets.iter().enumerate() {
        let set = PoseSet::from_table(&src, t.get_ref(), &t.span(), &format!("pose_sets[{k}]"))?;
        if config.pose_sets.iter().any(|s| s.name == set.name) {
            return Err(src.err(&t.span(), &format!("pose_sets[{k}].name"), format!("a pose set named `{}` already exists", set.name)));
        }
        config.pose_sets.push(set);
    }
    // Each profile's table after inheritance, for the profiles that extend it.
    let mut resolved: Vec<toml::Table> = Vec::new();
    for (k, t) in tables.randomization.iter().enumerate() {
        let field = format!("randomization[{k}]");
        let table = inherit(&src, t.get_ref(), &t.span(), &field, &config.profiles, &resolved)?;
        let profile = Profile::from_table(&src, &table, &t.span(), &field)?;
        if config.profiles.iter().any(|p| p.name == profile.name) {
            return Err(src.err(&t.span(), &format!("{field}.name"), format!("a profile named `{}` already exists", profile.name)));
        }
        config.profiles.push(profile);
        resolved.push(table);
    }
    Ok(config)
}

/// A `[[randomization]]` table with `extends = "NAME"` resolved: the named earlier profile's
/// factor tables, with this table's keys laid over them one level deep (a factor table
/// given here changes the keys it names and keeps the parent's others; `enabled = false`
/// switches the factor off). Profiles are resolved in file order, so a parent must come
/// first, which also rules out cycles.
fn inherit(src: &Source, table: &toml::Table, span: &Range<usize>, field: &str, earlier: &[Profile], resolved: &[toml::Table]) -> Result<toml::Table, SceneError> {
    let Some(parent) = table.get("extends") else { return Ok(table.clone()) };
    let at = src.key_span(span, "extends");
    let name = parent.as_str().ok_or_else(|| src.err(&at, &format!("{field}.extends"), "must be the name of an earlier [[randomization]] profile"))?;
    let Some(i) = earlier.iter().position(|p| p.name == name) else {
        let have: Vec<&str> = earlier.iter().map(|p| p.name.as_str()).collect();
        return Err(src.err(&at, &format!("{field}.extends"), format!("no earlier profile named `{name}` (earlier: {})", if have.is_empty() { "none".to_string() } else { have.join(", ") })));
    };
    let mut out = resolved[i].clone();
    out.remove("extends");
    for (key, value) in table.iter().filter(|(k, _)| *k != "extends") {
        match (out.get_mut(key), value) {
            (Some(toml::Value::Table(base)), toml::Value::Table(over)) => base.extend(over.clone()),
            _ => {
                out.insert(key.clone(), value.clone());
            }
        }
    }
    Ok(out)
}

/// Validates a range: finite, `lo ≤ hi`, within `[min, max]`.
pub fn span(src: &Source, table_span: &Range<usize>, field: &str, r: Option<RangeDef>, default: Span, min: f32, max: f32) -> Result<Span, SceneError> {
    let s = match r {
        None => return Ok(default),
        Some(RangeDef::One(v)) => Span(v as f32, v as f32),
        Some(RangeDef::Two([a, b])) => Span(a as f32, b as f32),
    };
    let key = field.rsplit('.').next().unwrap_or(field);
    let at = src.key_span(table_span, key);
    if !s.0.is_finite() || !s.1.is_finite() {
        return Err(src.err(&at, field, "must be finite numbers"));
    }
    if s.0 > s.1 {
        return Err(src.err(&at, field, format!("range [{}, {}] is reversed (lo > hi)", s.0, s.1)));
    }
    if s.0 < min || s.1 > max {
        return Err(src.err(&at, field, format!("range [{}, {}] must lie within [{min}, {max}]", s.0, s.1)));
    }
    Ok(s)
}

/// Picks the pose set `wanted` names, or the first one.
pub fn pick<'a, T>(items: &'a [T], name: impl Fn(&T) -> &str, wanted: Option<&str>, what: &str, file: &Path) -> Result<&'a T, SceneError> {
    match wanted {
        None => items.first().ok_or_else(|| SceneError::file(file, format!("has no {what}"))),
        Some(w) => items.iter().find(|t| name(t) == w).ok_or_else(|| {
            let have: Vec<&str> = items.iter().map(&name).collect();
            SceneError::file(file, format!("no {what} named `{w}` (have: {})", if have.is_empty() { "none".to_string() } else { have.join(", ") }))
        }),
    }
}

impl PoseSetKind {
    /// The `kind` names accepted in `[[pose_sets]]`.
    pub const KINDS: &'static str = "target, path, junction, walk, space, csv";
}

#[cfg(test)]
mod tests {
    use super::*;

    const PROFILES: &str = r#"
[[randomization]]
name = "base"
[randomization.lighting]
lamps_on = 0.5
[randomization.sensor]
exposure_ev = [-1, 1]
vignetting = 0.2

[[randomization]]
name = "child"
extends = "base"
[randomization.sensor]
exposure_ev = 0.5
bloom = [0.5, 1]
[randomization.weather]
fog = 0.3

[[randomization]]
name = "grandchild"
extends = "child"
[randomization.lighting]
enabled = false
"#;

    #[test]
    fn a_profile_extends_an_earlier_one_key_by_key() {
        let c = parse(PROFILES, Path::new("p.toml")).unwrap();
        let [base, child, grand] = &c.profiles[..] else { panic!("three profiles") };
        let (bs, cs) = (base.sensor.as_ref().unwrap(), child.sensor.as_ref().unwrap());
        // Overridden, added and inherited keys of one factor table.
        assert_eq!((cs.exposure_ev, cs.bloom, cs.vignetting), (Span::fixed(0.5), Span(0.5, 1.0), bs.vignetting));
        assert_eq!(child.lighting.as_ref().unwrap().lamps_on, 0.5);
        assert_eq!(child.weather.as_ref().unwrap().fog, 0.3);
        assert!(base.weather.is_none() && base.sensor.as_ref().unwrap().bloom == Span::fixed(0.0));
        // Two levels, and a factor switched off.
        assert!(grand.lighting.is_none() && grand.sensor == child.sensor && grand.name == "grandchild");
    }

    #[test]
    fn extending_a_missing_or_later_profile_is_an_error_naming_it() {
        let bad = "[[randomization]]\nname = \"a\"\nextends = \"b\"\n\n[[randomization]]\nname = \"b\"\n";
        let e = parse(bad, Path::new("p.toml")).unwrap_err().to_string();
        assert!(e.contains("p.toml") && e.contains("randomization[0].extends") && e.contains("no earlier profile named `b`"), "{e}");
        let e = parse("[[randomization]]\nname = \"a\"\nextends = 3\n", Path::new("p.toml")).unwrap_err().to_string();
        assert!(e.contains("must be the name"), "{e}");
    }
}
