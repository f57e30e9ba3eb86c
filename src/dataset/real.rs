//! Real photographs for evaluation, read where they are (never copied): the
//! place-recognition layout of `../shared/realdata/corridor` (`ref/` and `query/` walks,
//! `ground_truth.csv` with the matching reference frames of each query), an ImageFolder
//! tree (a folder per class), or a CSV whose header names `path`, `class` and optionally
//! the camera pose in the scene's frame ([`super::table`]: `x,y,z` in metres and
//! `yaw,pitch,roll` in degrees or `qx,qy,qz,qw`). Every image is checked to
//! decode; unreadable ones are reported by name and either skipped or fail the import.

use super::DatasetError;
use crate::scene::Pose;
use super::table::{PoseColumns, Table, TableError};
use std::path::{Path, PathBuf};

/// What to do with an image that does not decode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnCorrupt {
    /// Fail the import, naming the file.
    Fail,
    /// Leave it out and report it.
    Skip,
}

/// A place-recognition set: a reference walk, a query walk, and per query the indices
/// of the matching reference frames.
#[derive(Debug, Clone, PartialEq)]
pub struct PlaceSet {
    /// Folder it was read from.
    pub root: PathBuf,
    /// Reference frames, in walk order.
    pub references: Vec<PathBuf>,
    /// Query frames, in walk order.
    pub queries: Vec<PathBuf>,
    /// For each query, the indices into `references` that show the same place.
    pub matches: Vec<Vec<usize>>,
    /// Files left out because they did not decode.
    pub skipped: Vec<PathBuf>,
}

/// Decodes the image at `path` (format from its content, not its name); the error names
/// the file and what went wrong.
pub fn decode_image(path: &Path) -> Result<image::DynamicImage, String> {
    let fail = |e: &dyn std::fmt::Display| format!("{}: cannot decode image: {e}", path.display());
    image::ImageReader::open(path).map_err(|e| fail(&e))?.with_guessed_format().map_err(|e| fail(&e))?.decode().map_err(|e| fail(&e))
}

/// Whether `path` names an image this build can decode, judged by its extension: every
/// format whose `image` crate feature is enabled (PNG, JPEG, BMP, TIFF, WebP, GIF, PNM).
pub fn is_image(path: &Path) -> bool {
    image::ImageFormat::from_path(path).is_ok_and(|f| f.reading_enabled())
}

/// The images directly in `dir` (by [`is_image`]), sorted by path.
pub fn sorted_images(dir: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| DatasetError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| is_image(p))
        .collect();
    out.sort();
    Ok(out)
}

impl PlaceSet {
    /// Whether `dir` has the place-recognition layout.
    pub fn detect(dir: &Path) -> bool {
        dir.join("ref").is_dir() && dir.join("query").is_dir() && dir.join("ground_truth.csv").is_file()
    }

    /// Reads the layout; every image is decoded once to check it.
    pub fn open(dir: &Path, on_corrupt: OnCorrupt) -> Result<Self, DatasetError> {
        let references = sorted_images(&dir.join("ref"))?;
        let queries = sorted_images(&dir.join("query"))?;
        let gt_path = dir.join("ground_truth.csv");
        let text = std::fs::read_to_string(&gt_path).map_err(|e| DatasetError::io(&gt_path, e))?;
        let ref_index = |name: &str| references.iter().position(|r| r.ends_with(name));
        let mut matches = vec![Vec::new(); queries.len()];
        for (n, line) in text.lines().enumerate().skip(1).filter(|(_, l)| !l.trim().is_empty()) {
            let bad = |m: String| DatasetError::Output(format!("{}:{}: {m}", gt_path.display(), n + 1));
            let (q, refs) = line.split_once(',').ok_or_else(|| bad("expected `query,ref ref ...`".into()))?;
            let qi = queries.iter().position(|p| p.ends_with(q.trim())).ok_or_else(|| bad(format!("query `{}` is not in query/", q.trim())))?;
            for r in refs.split_whitespace() {
                matches[qi].push(ref_index(r).ok_or_else(|| bad(format!("reference `{r}` is not in ref/")))?);
            }
        }
        if references.is_empty() || queries.is_empty() {
            return Err(DatasetError::Output(format!("{}: ref/ and query/ must both hold images", dir.display())));
        }
        let mut skipped = Vec::new();
        for p in references.iter().chain(&queries) {
            if let Err(e) = decode_image(p) {
                match on_corrupt {
                    OnCorrupt::Fail => return Err(DatasetError::Output(e)),
                    OnCorrupt::Skip => skipped.push(p.clone()),
                }
            }
        }
        if !skipped.is_empty() {
            // Drop skipped frames, renumbering the matches.
            let keep_refs: Vec<usize> = (0..references.len()).filter(|i| !skipped.contains(&references[*i])).collect();
            let remap = |old: usize| keep_refs.iter().position(|k| *k == old);
            let keep_q: Vec<usize> = (0..queries.len()).filter(|i| !skipped.contains(&queries[*i])).collect();
            let new_matches = keep_q.iter().map(|q| matches[*q].iter().filter_map(|r| remap(*r)).collect()).collect();
            return Ok(PlaceSet { root: dir.to_path_buf(), references: keep_refs.iter().map(|i| references[*i].clone()).collect(), queries: keep_q.iter().map(|i| queries[*i].clone()).collect(), matches: new_matches, skipped });
        }
        Ok(PlaceSet { root: dir.to_path_buf(), references, queries, matches, skipped })
    }

    /// Place class of reference frame `i` when the walk is cut into `places` equal runs
    /// of frames (frame i → ⌊i · places / frames⌋); queries use the same mapping by index.
    pub fn place_of(i: usize, frames: usize, places: usize) -> usize {
        (i * places / frames.max(1)).min(places.saturating_sub(1))
    }
}

/// One labelled real photograph.
#[derive(Debug, Clone, PartialEq)]
pub struct RealImage {
    /// The image file, where it lies.
    pub path: PathBuf,
    /// Class index in [`LabelledSet::classes`].
    pub class: usize,
    /// The camera pose (CSV only, when given).
    pub pose: Option<Pose>,
}

/// A labelled real set from an ImageFolder tree or a CSV file.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelledSet {
    /// Class names (sorted).
    pub classes: Vec<String>,
    /// The readable images.
    pub images: Vec<RealImage>,
    /// Files left out because they did not decode.
    pub skipped: Vec<PathBuf>,
}

/// Reads a labelled CSV ([`super::table`]): `path` and `class` columns (paths relative
/// to `base`) and optionally the pose columns (`x,y,z` and `yaw,pitch,roll` or
/// `qx,qy,qz,qw`).
fn csv_rows(text: &str, base: &Path) -> Result<Vec<(PathBuf, String, Option<Pose>)>, TableError> {
    let table = Table::parse(text)?;
    let (path, class) = (table.require("path")?, table.require("class")?);
    let poses = PoseColumns::find(&table)?;
    table
        .rows()
        .iter()
        .map(|row| {
            let (p, c) = (row.cell(path), row.cell(class));
            if p.is_empty() || c.is_empty() {
                return Err(TableError { line: row.line, message: "`path` and `class` must not be empty".into() });
            }
            Ok((base.join(p), c.to_string(), poses.map(|cols| cols.read(&table, row)).transpose()?))
        })
        .collect()
}

impl LabelledSet {
    /// Whether `path` is one of the labelled layouts: a CSV file, or a folder with class
    /// subfolders.
    pub fn detect(path: &Path) -> bool {
        path.is_file() || std::fs::read_dir(path).is_ok_and(|mut d| d.any(|e| e.is_ok_and(|e| e.path().is_dir())))
    }

    /// Reads an ImageFolder tree (`DIR/<class>/*`) or a CSV file (a header naming `path`,
    /// `class` and optionally the pose columns; paths relative to the CSV).
    pub fn open(path: &Path, on_corrupt: OnCorrupt) -> Result<Self, DatasetError> {
        let mut rows: Vec<(PathBuf, String, Option<Pose>)> = Vec::new();
        if path.is_file() {
            let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
            rows = csv_rows(&text, path.parent().unwrap_or(Path::new(""))).map_err(|e| DatasetError::Output(format!("{}:{}: {}", path.display(), e.line, e.message)))?;
        } else {
            let mut dirs: Vec<PathBuf> = std::fs::read_dir(path).map_err(|e| DatasetError::io(path, e))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
            dirs.sort();
            for d in dirs {
                let class = d.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                rows.extend(sorted_images(&d)?.into_iter().map(|p| (p, class.clone(), None)));
            }
        }
        let mut classes: Vec<String> = rows.iter().map(|r| r.1.clone()).collect();
        classes.sort();
        classes.dedup();
        let mut images = Vec::new();
        let mut skipped = Vec::new();
        for (p, c, pose) in rows {
            match decode_image(&p) {
                Ok(_) => images.push(RealImage { path: p, class: classes.iter().position(|k| *k == c).expect("class listed"), pose }),
                Err(e) if on_corrupt == OnCorrupt::Fail => return Err(DatasetError::Output(e)),
                Err(_) => skipped.push(p),
            }
        }
        if images.is_empty() {
            return Err(DatasetError::Output(format!("{}: no readable images", path.display())));
        }
        Ok(LabelledSet { classes, images, skipped })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    #[test]
    fn csv_rows_with_and_without_poses() {
        let base = Path::new("/data");
        let rows = csv_rows("path,class\na/1.jpg, place003\n", base).unwrap();
        assert_eq!(rows, vec![(PathBuf::from("/data/a/1.jpg"), "place003".to_string(), None)]);
        let rows = csv_rows("class,path,x,y,z,yaw,pitch,roll\nplace003,1.jpg,1.5,1.1,-4,90,0,0\n", base).unwrap();
        let pose = rows[0].2.unwrap();
        assert_eq!(pose.position, Vec3::new(1.5, 1.1, -4.0));
        // Yaw 90° looks down −X.
        assert!((pose.rotation * Vec3::NEG_Z - Vec3::NEG_X).length() < 1e-6);
        for (text, line, says) in [
            ("path\n1.jpg\n", 1, "`class` column"),
            ("path,class\n1.jpg,c\n2.jpg,\n", 3, "must not be empty"),
            ("path,class,x,y,z\n1.jpg,c,1,2,3\n", 1, "pose columns"),
            ("path,class,x,y,z,yaw,pitch,roll\n1.jpg,c,1,2,x,0,0,0\n", 2, "column `z`: `x` is not a finite number"),
        ] {
            let e = csv_rows(text, base).unwrap_err();
            assert!(e.line == line && e.message.contains(says), "{text}: {e:?}");
        }
    }

    #[test]
    fn every_enabled_format_is_listed_and_read() {
        let dir = tempfile::tempdir().unwrap();
        let class = dir.path().join("hall");
        std::fs::create_dir(&class).unwrap();
        let img = image::RgbImage::from_fn(8, 6, |x, y| image::Rgb([x as u8 * 30, y as u8 * 40, 90]));
        for ext in ["png", "jpg", "bmp", "tif", "webp", "gif", "ppm"] {
            img.save(class.join(format!("a.{ext}"))).unwrap();
        }
        std::fs::write(class.join("notes.txt"), "not an image").unwrap();
        std::fs::write(class.join("broken.png"), "not a png").unwrap();
        let set = LabelledSet::open(dir.path(), OnCorrupt::Skip).unwrap();
        assert_eq!(set.images.len(), 7, "{:?}", set.images);
        assert_eq!(set.skipped, vec![class.join("broken.png")]);
        let e = LabelledSet::open(dir.path(), OnCorrupt::Fail).unwrap_err().to_string();
        assert!(e.contains("broken.png") && e.contains("cannot decode image"), "{e}");
    }
}
