//! Real clips for junction recognition (a user's own junction videos, e.g. Mapillary
//! sequences): a folder per clip holding its frames (in file-name order) and `clips.csv`
//! naming each clip's junction and, optionally, its approach and exit arm:
//!
//! ```text
//! clip,junction,approach,exit
//! drive-001,elm-and-5th,0,2
//! drive-002,elm-and-5th,,
//! ```
//!
//! Every frame is decoded once to check it; a corrupt one fails the import naming the file,
//! or is left out and listed (a clip left with fewer than two frames is dropped and listed).

use super::real::{decode_image, is_image, OnCorrupt};
use super::DatasetError;
use std::path::{Path, PathBuf};

/// One real clip.
#[derive(Debug, Clone, PartialEq)]
pub struct RealClip {
    /// Its folder's name.
    pub name: String,
    /// The junction it traverses (as named in the CSV).
    pub junction: String,
    /// Approach and exit arm, when the CSV gives them.
    pub route: Option<(usize, usize)>,
    /// Its frames, in order.
    pub frames: Vec<PathBuf>,
}

/// A folder of real clips.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipFolder {
    /// Where it was read from.
    pub root: PathBuf,
    /// The clips, in CSV order.
    pub clips: Vec<RealClip>,
    /// The junctions, in order of first appearance.
    pub junctions: Vec<String>,
    /// Frames left out because they did not decode, and clips dropped for it.
    pub skipped: Vec<PathBuf>,
}

impl ClipFolder {
    /// Whether `dir` has the clip-folder layout (a `clips.csv`).
    pub fn detect(dir: &Path) -> bool {
        dir.join("clips.csv").is_file()
    }

    /// Reads the folder.
    pub fn open(dir: &Path, on_corrupt: OnCorrupt) -> Result<Self, DatasetError> {
        let csv = dir.join("clips.csv");
        let text = std::fs::read_to_string(&csv).map_err(|e| DatasetError::io(&csv, e))?;
        let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
        let header: Vec<String> = lines.next().map(|(_, l)| l.split(',').map(|c| c.trim().to_ascii_lowercase()).collect()).unwrap_or_default();
        if header.len() < 2 || header[0] != "clip" || header[1] != "junction" {
            return Err(DatasetError::Output(format!("{}:1: the header must start `clip,junction` (then optionally `approach,exit`)", csv.display())));
        }
        let (mut clips, mut junctions, mut skipped) = (Vec::<RealClip>::new(), Vec::<String>::new(), Vec::new());
        for (n, line) in lines {
            let bad = |m: String| DatasetError::Output(format!("{}:{}: {m}", csv.display(), n + 1));
            let cells: Vec<&str> = line.split(',').map(str::trim).collect();
            if cells.len() < 2 || cells[0].is_empty() || cells[1].is_empty() {
                return Err(bad("expected `clip,junction[,approach,exit]`".into()));
            }
            let arm = |k: usize| -> Result<Option<usize>, DatasetError> {
                match cells.get(k).filter(|c| !c.is_empty()) {
                    None => Ok(None),
                    Some(c) => c.parse().map(Some).map_err(|_| bad(format!("`{c}`: an arm is a whole number"))),
                }
            };
            let route = match (arm(2)?, arm(3)?) {
                (Some(a), Some(b)) => Some((a, b)),
                (None, None) => None,
                _ => return Err(bad("give both the approach and the exit arm, or neither".into())),
            };
            if clips.iter().any(|c| c.name == cells[0]) {
                return Err(bad(format!("clip `{}` is listed twice", cells[0])));
            }
            let folder = dir.join(cells[0]);
            if !folder.is_dir() {
                return Err(bad(format!("no folder `{}` for clip `{}`", folder.display(), cells[0])));
            }
            let mut frames: Vec<PathBuf> = std::fs::read_dir(&folder).map_err(|e| DatasetError::io(&folder, e))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| is_image(p)).collect();
            frames.sort();
            let mut kept = Vec::with_capacity(frames.len());
            for f in frames {
                match (decode_image(&f), on_corrupt) {
                    (Ok(_), _) => kept.push(f),
                    (Err(e), OnCorrupt::Fail) => return Err(DatasetError::Output(e)),
                    (Err(_), OnCorrupt::Skip) => skipped.push(f),
                }
            }
            if kept.len() < 2 {
                if on_corrupt == OnCorrupt::Skip {
                    skipped.push(folder);
                    continue;
                }
                return Err(bad(format!("clip `{}` has {} frames; a clip needs at least 2", cells[0], kept.len())));
            }
            if !junctions.iter().any(|j| j == cells[1]) {
                junctions.push(cells[1].to_string());
            }
            clips.push(RealClip { name: cells[0].to_string(), junction: cells[1].to_string(), route, frames: kept });
        }
        if clips.is_empty() {
            return Err(DatasetError::Output(format!("{}: no clips", csv.display())));
        }
        Ok(ClipFolder { root: dir.to_path_buf(), clips, junctions, skipped })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(path: &Path, v: u8) {
        image::RgbImage::from_pixel(8, 6, image::Rgb([v, 0, 255 - v])).save(path).unwrap();
    }

    fn folder(dir: &Path) {
        for (clip, frames) in [("a1", 3), ("a2", 2), ("b1", 3)] {
            std::fs::create_dir_all(dir.join(clip)).unwrap();
            for k in 0..frames {
                frame(&dir.join(clip).join(format!("{k:03}.png")), k as u8 * 40);
            }
        }
        std::fs::write(dir.join("clips.csv"), "clip,junction,approach,exit\n# a comment\na1,elm,0,2\na2,elm,,\nb1,oak,1,0\n").unwrap();
    }

    #[test]
    fn a_clip_folder_reads_its_clips_in_order() {
        let dir = tempfile::tempdir().unwrap();
        folder(dir.path());
        assert!(ClipFolder::detect(dir.path()));
        let f = ClipFolder::open(dir.path(), OnCorrupt::Fail).unwrap();
        assert_eq!(f.junctions, ["elm", "oak"]);
        assert_eq!(f.clips.iter().map(|c| (c.name.as_str(), c.junction.as_str(), c.route, c.frames.len())).collect::<Vec<_>>(), [("a1", "elm", Some((0, 2)), 3), ("a2", "elm", None, 2), ("b1", "oak", Some((1, 0)), 3)]);
        assert!(f.clips[0].frames.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn corrupt_frames_and_bad_lines_are_named() {
        let dir = tempfile::tempdir().unwrap();
        folder(dir.path());
        std::fs::write(dir.path().join("a2/001.png"), b"not a png").unwrap();
        let err = ClipFolder::open(dir.path(), OnCorrupt::Fail).unwrap_err().to_string();
        assert!(err.contains("a2/001.png") && err.contains("cannot decode"), "{err}");
        // Skipping leaves a2 with one frame: it is dropped, and both are listed.
        let f = ClipFolder::open(dir.path(), OnCorrupt::Skip).unwrap();
        assert_eq!(f.clips.iter().map(|c| c.name.as_str()).collect::<Vec<_>>(), ["a1", "b1"]);
        assert!(f.skipped.iter().any(|p| p.ends_with("a2/001.png")) && f.skipped.iter().any(|p| p.ends_with("a2")));
        for (csv, wanted) in [
            ("clip,junction\na1\n", "clips.csv:2: expected `clip,junction"),
            ("clip,junction\na1,elm\na1,elm\n", "clips.csv:3: clip `a1` is listed twice"),
            ("clip,junction\nzz,elm\n", "no folder"),
            ("clip,junction,approach,exit\na1,elm,0,\n", "both the approach and the exit"),
            ("clip,junction,approach,exit\na1,elm,x,1\n", "`x`: an arm is a whole number"),
            ("name,place\n", "clips.csv:1: the header"),
        ] {
            std::fs::write(dir.path().join("clips.csv"), csv).unwrap();
            let err = ClipFolder::open(dir.path(), OnCorrupt::Fail).unwrap_err().to_string();
            assert!(err.contains(wanted), "{csv}: {err}");
        }
    }
}
