//! `kind = "explicit"`: poses read from a CSV file, one frame per row.

use super::MAX_FRAMES;
use crate::dataset::table::{PoseColumns, Table, TableError};
use crate::scene::error::SceneError;
use crate::scene::Pose;
use serde::Serialize;

/// One row of a CSV pose file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExplicitPose {
    /// Class label (the pose set's name when the file has no `class` column).
    pub class: String,
    /// Clip id, when the file has a `clip` column.
    pub clip: Option<u64>,
    /// The pose.
    pub pose: Pose,
}

/// Reads a CSV pose file ([`crate::dataset::table`]): a header naming the pose columns (`x,y,z`
/// and either `qx,qy,qz,qw` or `yaw,pitch,roll` in degrees), with optional `class` and
/// `clip` columns.
pub fn read_csv(path: &std::path::Path, default_class: &str) -> Result<Vec<ExplicitPose>, SceneError> {
    let text = std::fs::read_to_string(path).map_err(|e| SceneError::file(path, format!("cannot read pose file: {e}")))?;
    let at = |e: TableError| SceneError { file: path.to_path_buf(), line: Some(e.line), field: None, message: e.message };
    let table = Table::parse(&text).map_err(at)?;
    let columns = PoseColumns::find(&table).map_err(at)?.ok_or_else(|| at(TableError { line: 1, message: "header must name x,y,z and either qx,qy,qz,qw or yaw,pitch,roll".into() }))?;
    let (class_col, clip_col) = (table.column("class"), table.column("clip"));
    let mut rows = Vec::new();
    for row in table.rows() {
        let bad = |message: String| at(TableError { line: row.line, message });
        let pose = columns.read(&table, row).map_err(at)?;
        let class = class_col.map_or(default_class, |i| row.cell(i)).to_string();
        if class.is_empty() || class.contains(['/', '\\', '.']) {
            return Err(bad(format!("class `{class}` must be non-empty and contain no `/`, `\\` or `.`")));
        }
        let clip = match clip_col {
            Some(i) => Some(row.cell(i).parse::<u64>().map_err(|_| bad(format!("clip `{}` is not a whole number", row.cell(i))))?),
            None => None,
        };
        rows.push(ExplicitPose { class, clip, pose });
        if rows.len() as u64 > MAX_FRAMES {
            return Err(bad(format!("more than {MAX_FRAMES} rows")));
        }
    }
    if rows.is_empty() {
        return Err(SceneError::file(path, "no poses after the header"));
    }
    Ok(rows)
}
