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
}

/// Where a config table came from, for errors and relative paths.
pub struct Source<'a> {
    /// The file.
    pub file: &'a Path,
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
    let src = Source { file: path, text, lines: LineIndex::new(text) };
    let tables: FileTables = toml::from_str(text).map_err(|e| {
        let span = e.span().unwrap_or(0..0);
        src.err(&span, "pose_sets/randomization", e.message().trim())
    })?;
    let mut config = DatasetConfig::default();
    for (k, t) in tables.pose_sets.iter().enumerate() {
        let set = PoseSet::from_table(&src, t.get_ref(), &t.span(), &format!("pose_sets[{k}]"))?;
        if config.pose_sets.iter().any(|s| s.name == set.name) {
            return Err(src.err(&t.span(), &format!("pose_sets[{k}].name"), format!("a pose set named `{}` already exists", set.name)));
        }
        config.pose_sets.push(set);
    }
    for (k, t) in tables.randomization.iter().enumerate() {
        let profile = Profile::from_table(&src, t.get_ref(), &t.span(), &format!("randomization[{k}]"))?;
        if config.profiles.iter().any(|p| p.name == profile.name) {
            return Err(src.err(&t.span(), &format!("randomization[{k}].name"), format!("a profile named `{}` already exists", profile.name)));
        }
        config.profiles.push(profile);
    }
    Ok(config)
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
    pub const KINDS: &'static str = "target, path, junction, walk, csv";
}
