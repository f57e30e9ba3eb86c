//! Real photographs for evaluation, read where they are (never copied): the
//! place-recognition layout of `../shared/realdata/corridor` (`ref/` and `query/` walks,
//! `ground_truth.csv` with the matching reference frames of each query), an ImageFolder
//! tree (a folder per class), or a CSV of `path,class[,x,y,z,yaw,pitch,roll]` (the camera
//! pose in the scene's frame, metres and degrees, optional). Every image is checked to
//! decode; unreadable ones are reported by name and either skipped or fail the import.

use super::DatasetError;
use crate::scene::Pose;
use glam::Vec3;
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

/// Checks that `path` decodes as an image.
pub fn check_image(path: &Path) -> Result<(), String> {
    image::ImageReader::open(path).map_err(|e| e.to_string())?.with_guessed_format().map_err(|e| e.to_string())?.decode().map(|_| ()).map_err(|e| e.to_string())
}

fn sorted_images(dir: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| DatasetError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().and_then(|e| e.to_str()).is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png" | "bmp" | "tif" | "tiff" | "webp")))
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
            if let Err(e) = check_image(p) {
                match on_corrupt {
                    OnCorrupt::Fail => return Err(DatasetError::Output(format!("{}: cannot decode image: {e}", p.display()))),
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

/// Parses one CSV row `path,class[,x,y,z,yaw,pitch,roll]` (paths relative to `base`).
fn csv_row(line: &str, base: &Path) -> Result<(PathBuf, String, Option<Pose>), String> {
    let cells: Vec<&str> = line.split(',').map(str::trim).collect();
    let (Some(p), Some(c)) = (cells.first().filter(|p| !p.is_empty()), cells.get(1).filter(|c| !c.is_empty())) else {
        return Err("expected `path,class[,x,y,z,yaw,pitch,roll]`".into());
    };
    let pose = match cells.len() {
        2 => None,
        8 => {
            let v = cells[2..].iter().zip(["x", "y", "z", "yaw", "pitch", "roll"]).map(|(c, name)| c.parse::<f32>().ok().filter(|v| v.is_finite()).ok_or_else(|| format!("{name} `{c}` is not a number"))).collect::<Result<Vec<f32>, String>>()?;
            Some(Pose::from_ypr_deg(Vec3::new(v[0], v[1], v[2]), v[3], v[4], v[5]))
        }
        n => return Err(format!("{n} columns: expected 2 (path,class) or 8 (path,class,x,y,z,yaw,pitch,roll)")),
    };
    Ok((base.join(p), c.to_string(), pose))
}

impl LabelledSet {
    /// Whether `path` is one of the labelled layouts: a CSV file, or a folder with class
    /// subfolders.
    pub fn detect(path: &Path) -> bool {
        path.is_file() || std::fs::read_dir(path).is_ok_and(|mut d| d.any(|e| e.is_ok_and(|e| e.path().is_dir())))
    }

    /// Reads an ImageFolder tree (`DIR/<class>/*`) or a CSV file (a header line, then
    /// `path,class` or `path,class,x,y,z,yaw,pitch,roll` rows, paths relative to the CSV).
    pub fn open(path: &Path, on_corrupt: OnCorrupt) -> Result<Self, DatasetError> {
        let mut rows: Vec<(PathBuf, String, Option<Pose>)> = Vec::new();
        if path.is_file() {
            let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
            let base = path.parent().unwrap_or(Path::new(""));
            for (n, line) in text.lines().enumerate().skip(1).filter(|(_, l)| !l.trim().is_empty()) {
                rows.push(csv_row(line, base).map_err(|m| DatasetError::Output(format!("{}:{}: {m}", path.display(), n + 1)))?);
            }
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
            match check_image(&p) {
                Ok(()) => images.push(RealImage { path: p, class: classes.iter().position(|k| *k == c).expect("class listed"), pose }),
                Err(e) if on_corrupt == OnCorrupt::Fail => return Err(DatasetError::Output(format!("{}: cannot decode image: {e}", p.display()))),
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

    #[test]
    fn csv_rows_with_and_without_poses() {
        let base = Path::new("/data");
        let (p, c, pose) = csv_row("a/1.jpg, place003", base).unwrap();
        assert_eq!((p, c.as_str(), pose), (PathBuf::from("/data/a/1.jpg"), "place003", None));
        let (_, _, pose) = csv_row("1.jpg,place003,1.5,1.1,-4,90,0,0", base).unwrap();
        let pose = pose.unwrap();
        assert_eq!(pose.position, Vec3::new(1.5, 1.1, -4.0));
        // Yaw 90° looks down −X.
        assert!((pose.rotation * Vec3::NEG_Z - Vec3::NEG_X).length() < 1e-6);
        for (row, says) in [("1.jpg", "expected `path,class"), ("1.jpg,c,1,2,3", "5 columns"), ("1.jpg,c,1,2,x,0,0,0", "z `x` is not a number")] {
            let e = csv_row(row, base).unwrap_err();
            assert!(e.contains(says), "{row}: {e}");
        }
    }
}
