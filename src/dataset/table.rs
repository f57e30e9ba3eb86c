//! Header-driven CSV tables, read with the `csv` crate (quoted cells, `#` comment lines,
//! blank lines skipped, cells trimmed). The pose files of explicit pose sets and the
//! labelled real-photo lists share this reader and one set of pose columns: `x,y,z` in
//! metres and either `qx,qy,qz,qw` (a unit quaternion) or `yaw,pitch,roll` in degrees.

use crate::scene::Pose;
use glam::{Quat, Vec3};

/// A CSV text read whole: the header's column names (lower case) and the data rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    columns: Vec<String>,
    rows: Vec<Row>,
}

/// One data row, with the line it starts on (1-based) for error messages.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// Line of the text the row starts on.
    pub line: usize,
    cells: Vec<String>,
}

/// A problem at one line of a table (line 1 is the header).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TableError {
    /// The line, 1-based.
    pub line: usize,
    /// What is wrong there.
    pub message: String,
}

impl TableError {
    fn at(line: usize, message: impl Into<String>) -> Self {
        TableError { line, message: message.into() }
    }
}

impl Table {
    /// Parses `text`: a header line, then rows with as many cells as the header has names.
    pub fn parse(text: &str) -> Result<Self, TableError> {
        let mut reader = csv::ReaderBuilder::new().comment(Some(b'#')).trim(csv::Trim::All).flexible(true).from_reader(text.as_bytes());
        // A record's position is where the reader stood before it skipped the blank and
        // comment lines in front of the record, so its line is found from the text.
        let line_at = |p: &csv::Position| {
            let before = text.get(..p.byte() as usize).unwrap_or(text);
            let skipped = text[before.len()..].split_inclusive('\n').take_while(|l| l.trim().is_empty() || l.trim_start().starts_with('#')).count();
            1 + before.matches('\n').count() + skipped
        };
        let line_of = |e: &csv::Error| e.position().map_or(0, line_at);
        let header = reader.headers().map_err(|e| TableError::at(line_of(&e), e.to_string()))?;
        let columns: Vec<String> = header.iter().map(str::to_lowercase).collect();
        if columns.iter().all(String::is_empty) {
            return Err(TableError::at(1, "empty file (expected a header line naming the columns)"));
        }
        let mut rows = Vec::new();
        for record in reader.records() {
            let record = record.map_err(|e| TableError::at(line_of(&e), e.to_string()))?;
            let line = record.position().map_or(0, line_at);
            if record.len() != columns.len() {
                return Err(TableError::at(line, format!("{} values, the header has {}", record.len(), columns.len())));
            }
            rows.push(Row { line, cells: record.iter().map(str::to_string).collect() });
        }
        Ok(Table { columns, rows })
    }

    /// Index of the column named `name` (lower case), if the header has it.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }

    /// Index of a column the table must have.
    pub fn require(&self, name: &str) -> Result<usize, TableError> {
        self.column(name).ok_or_else(|| TableError::at(1, format!("the header must name a `{name}` column (it has {})", self.columns.join(","))))
    }

    /// The data rows, in order.
    pub fn rows(&self) -> &[Row] {
        &self.rows
    }

    /// Cell `i` of `row` as a finite number.
    pub fn number(&self, row: &Row, i: usize) -> Result<f32, TableError> {
        let cell = row.cell(i);
        cell.parse::<f32>().ok().filter(|v| v.is_finite()).ok_or_else(|| TableError::at(row.line, format!("column `{}`: `{cell}` is not a finite number", self.columns[i])))
    }
}

impl Row {
    /// The text of cell `i`.
    pub fn cell(&self, i: usize) -> &str {
        &self.cells[i]
    }
}

/// Where a table keeps camera poses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PoseColumns {
    position: [usize; 3],
    rotation: Rotation,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Rotation {
    Quaternion([usize; 4]),
    YawPitchRoll([usize; 3]),
}

const POSE_NAMES: [&str; 10] = ["x", "y", "z", "qx", "qy", "qz", "qw", "yaw", "pitch", "roll"];

impl PoseColumns {
    /// The pose columns of `table`: `None` when it names none of them, an error when it
    /// names only part of a pose.
    pub fn find(table: &Table) -> Result<Option<Self>, TableError> {
        if POSE_NAMES.iter().all(|n| table.column(n).is_none()) {
            return Ok(None);
        }
        let all = |names: &[&str]| names.iter().map(|n| table.column(n)).collect::<Option<Vec<usize>>>();
        let incomplete = || TableError::at(1, "pose columns must be x,y,z and either qx,qy,qz,qw or yaw,pitch,roll");
        let p = all(&["x", "y", "z"]).ok_or_else(incomplete)?;
        let rotation = match (all(&["qx", "qy", "qz", "qw"]), all(&["yaw", "pitch", "roll"])) {
            (Some(q), _) => Rotation::Quaternion([q[0], q[1], q[2], q[3]]),
            (None, Some(r)) => Rotation::YawPitchRoll([r[0], r[1], r[2]]),
            (None, None) => return Err(incomplete()),
        };
        Ok(Some(PoseColumns { position: [p[0], p[1], p[2]], rotation }))
    }

    /// The pose in `row`; a quaternion must have unit length (within 1 %).
    pub fn read(&self, table: &Table, row: &Row) -> Result<Pose, TableError> {
        let n = |i: usize| table.number(row, i);
        let position = Vec3::new(n(self.position[0])?, n(self.position[1])?, n(self.position[2])?);
        Ok(match self.rotation {
            Rotation::Quaternion([x, y, z, w]) => {
                let q = Quat::from_xyzw(n(x)?, n(y)?, n(z)?, n(w)?);
                if (q.length() - 1.0).abs() > 1e-2 {
                    return Err(TableError::at(row.line, format!("quaternion has length {:.4}, expected 1", q.length())));
                }
                Pose { position, rotation: q.normalize() }
            }
            Rotation::YawPitchRoll([y, p, r]) => Pose::from_ypr_deg(position, n(y)?, n(p)?, n(r)?),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_names_columns_and_rows_keep_their_lines() {
        let t = Table::parse("# poses\nPath, Class ,x\n\n\"a,b.jpg\",north,1.5\n# note\nc.jpg,south,2\n").unwrap();
        assert_eq!((t.column("path"), t.column("class"), t.column("qw")), (Some(0), Some(1), None));
        let rows: Vec<(usize, &str, f32)> = t.rows().iter().map(|r| (r.line, r.cell(0), t.number(r, 2).unwrap())).collect();
        assert_eq!(rows, vec![(4, "a,b.jpg", 1.5), (6, "c.jpg", 2.0)]);
        let e = Table::parse("a,b\n1,2\n1,2,3\n").unwrap_err();
        assert_eq!((e.line, e.message.as_str()), (3, "3 values, the header has 2"));
        assert_eq!(Table::parse("").unwrap_err().line, 1);
        let e = t.require("kind").unwrap_err();
        assert!(e.message.contains("`kind`") && e.message.contains("path,class,x"), "{}", e.message);
        let t = Table::parse("x\ninf\n").unwrap();
        assert!(t.number(&t.rows()[0], 0).unwrap_err().message.contains("`inf` is not a finite number"));
    }

    #[test]
    fn poses_from_either_rotation_and_partial_sets_refused() {
        let t = Table::parse("x,y,z,yaw,pitch,roll\n1.5,1.1,-4,90,0,0\n").unwrap();
        let pose = PoseColumns::find(&t).unwrap().unwrap().read(&t, &t.rows()[0]).unwrap();
        assert_eq!(pose.position, Vec3::new(1.5, 1.1, -4.0));
        // Yaw 90° looks down −X.
        assert!((pose.rotation * Vec3::NEG_Z - Vec3::NEG_X).length() < 1e-6);
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let t = Table::parse(&format!("qw,qx,qy,qz,x,y,z\n{h},0,{h},0,0,0,0\n1,1,0,0,0,0,0\n")).unwrap();
        let cols = PoseColumns::find(&t).unwrap().unwrap();
        assert!((cols.read(&t, &t.rows()[0]).unwrap().rotation * Vec3::NEG_Z - Vec3::NEG_X).length() < 1e-6);
        assert!(cols.read(&t, &t.rows()[1]).unwrap_err().message.contains("length 1.4142"));
        assert_eq!(PoseColumns::find(&Table::parse("path,class\na,b\n").unwrap()).unwrap(), None);
        for header in ["x,y,z", "x,y,yaw,pitch,roll", "x,y,z,qx,qy,qz"] {
            assert!(PoseColumns::find(&Table::parse(header).unwrap()).is_err(), "{header}");
        }
    }
}
