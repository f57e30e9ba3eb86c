//! Real photographs for evaluation, read where they are (never copied): the
//! place-recognition layout of `../shared/realdata/corridor` (`ref/` and `query/` walks,
//! `ground_truth.csv` with the matching reference frames of each query), an ImageFolder
//! tree (a folder per class), or a CSV of `path,class`. Every image is checked to decode;
//! unreadable ones are reported by name and either skipped or fail the import.

use super::DatasetError;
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

/// A labelled real set from an ImageFolder tree or a `path,class` CSV.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelledSet {
    /// Class names (sorted).
    pub classes: Vec<String>,
    /// (image, class index).
    pub images: Vec<(PathBuf, usize)>,
    /// Files left out because they did not decode.
    pub skipped: Vec<PathBuf>,
}

impl LabelledSet {
    /// Reads an ImageFolder tree (`DIR/<class>/*`) or a CSV file (`path,class`, paths
    /// relative to the CSV).
    pub fn open(path: &Path, on_corrupt: OnCorrupt) -> Result<Self, DatasetError> {
        let mut pairs: Vec<(PathBuf, String)> = Vec::new();
        if path.is_file() {
            let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
            let base = path.parent().unwrap_or(Path::new(""));
            for (n, line) in text.lines().enumerate().skip(1).filter(|(_, l)| !l.trim().is_empty()) {
                let mut cells = line.split(',').map(str::trim);
                let (Some(p), Some(c)) = (cells.next(), cells.next()) else {
                    return Err(DatasetError::Output(format!("{}:{}: expected `path,class`", path.display(), n + 1)));
                };
                pairs.push((base.join(p), c.to_string()));
            }
        } else {
            let mut dirs: Vec<PathBuf> = std::fs::read_dir(path).map_err(|e| DatasetError::io(path, e))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
            dirs.sort();
            for d in dirs {
                let class = d.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                pairs.extend(sorted_images(&d)?.into_iter().map(|p| (p, class.clone())));
            }
        }
        let mut classes: Vec<String> = pairs.iter().map(|(_, c)| c.clone()).collect();
        classes.sort();
        classes.dedup();
        let mut images = Vec::new();
        let mut skipped = Vec::new();
        for (p, c) in pairs {
            match check_image(&p) {
                Ok(()) => images.push((p, classes.iter().position(|k| *k == c).expect("class listed"))),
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
