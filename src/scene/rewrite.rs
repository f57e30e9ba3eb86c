//! Writing a scene file with some materials' values replaced (a twin fitted to photos),
//! keeping everything else as written: comments, order, the other tables. The text is
//! edited in place at the spans the TOML parser reports, and relative paths to files that
//! exist (textures, meshes, IFC models, pose CSVs, texture pools) are rebased so the new
//! file can live in another folder. The result is loaded back before it is returned.

use super::color::linear_to_srgb;
use super::{Material, SceneError};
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

/// The text of the scene file `path` (its contents `text`) rewritten to be saved as `to`:
/// each of `materials` (by name, the fitted values of the file's materials) gets its base
/// colour and emitted luminance written (`base_color`, and `emissive_color` /
/// `emissive_nits` for a material that emits), and relative file paths are rebased from
/// `path`'s folder to `to`'s (which must exist). Errors name the file: text that does not
/// parse, a material the file does not define, or a result that does not load.
pub fn with_materials(text: &str, path: &Path, to: &Path, materials: &[Material]) -> Result<String, SceneError> {
    let doc = DeTable::parse(text).map_err(|e| SceneError::file(path, format!("not TOML: {}", e.message())))?;
    let canon = |p: &Path| std::fs::canonicalize(p).map_err(|e| SceneError::file(p, format!("cannot resolve the folder: {e}")));
    let dir = canon(path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new(".")))?;
    let to_dir = canon(to.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new(".")))?;
    let mut edits: Vec<(Range<usize>, String)> = Vec::new();
    for v in doc.get_ref().values() {
        rebase(v, &dir, &to_dir, &mut edits);
    }
    let defs: Vec<&DeTable> = match doc.get_ref().get("materials").map(Spanned::get_ref) {
        Some(DeValue::Array(a)) => a.iter().filter_map(|v| if let DeValue::Table(t) = v.get_ref() { Some(t) } else { None }).collect(),
        _ => Vec::new(),
    };
    for m in materials {
        let def = defs
            .iter()
            .find(|t| matches!(t.get("name").map(Spanned::get_ref), Some(DeValue::String(s)) if s.as_ref() == m.name))
            .ok_or_else(|| SceneError::file(path, format!("no `[[materials]]` named `{}` to write the fitted values into", m.name)))?;
        let name_end = def.get("name").expect("found by name").span().end;
        let mut set = |key: &str, value: String| match def.get(key) {
            Some(v) => edits.push((v.span(), value)),
            None => edits.push((name_end..name_end, format!("\n{key} = {value}"))),
        };
        set("base_color", triple(m.base_color.to_array().map(linear_to_srgb)));
        let nits = m.emissive.max_element();
        if nits > 0.0 {
            set("emissive_color", triple((m.emissive / nits).to_array().map(linear_to_srgb)));
            set("emissive_nits", format!("{nits:.3}"));
        }
    }
    edits.sort_by_key(|(r, _)| std::cmp::Reverse(r.start));
    let mut out = text.to_string();
    for (range, value) in edits {
        out.replace_range(range, &value);
    }
    super::load_str(&out, to)?;
    Ok(out)
}
