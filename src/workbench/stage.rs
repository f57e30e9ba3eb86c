//! The stage cache every experiment kind shares: a stage runs into its own folder and
//! records the hash of its inputs (`DIR/<stage>/stage.json`); a rerun with the same hash
//! skips it, so a killed or edited experiment redoes only what changed.

use super::{io, WorkbenchError};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::path::{Path, PathBuf};

/// One stage's record (`DIR/<stage>/stage.json`): the hash of its inputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StageRecord {
    hash: String,
}

/// SHA-256 of a JSON value's text.
pub(crate) fn hash_of(v: &serde_json::Value) -> String {
    crate::dataset::manifest::sha256_hex(v.to_string().as_bytes())
}

/// Creates the output folder `out` and returns it canonical: the stage keys hold paths
/// under it (the renders a recipe trains on), so they must not depend on how `--out` was
/// spelled or which directory the run started from.
pub(crate) fn out_folder(out: &Path) -> Result<PathBuf, WorkbenchError> {
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    std::fs::canonicalize(out).map_err(|e| io(out, e))
}

/// The stages of one run of an experiment: where they write, where progress goes, and
/// which ran in this run.
pub(crate) struct Stages<'a> {
    /// The experiment's output folder.
    pub out: &'a Path,
    /// Progress lines.
    pub log: &'a mut dyn FnMut(String),
    /// Stage folders run so far in this run.
    ran: HashSet<PathBuf>,
}

impl<'a> Stages<'a> {
    /// The stages of a run into `out`, logging to `log`.
    pub fn new(out: &'a Path, log: &'a mut dyn FnMut(String)) -> Self {
        Stages { out, log, ran: HashSet::new() }
    }

    /// Runs `work` into `out/<dir>` unless its `stage.json` records the same input hash
    /// and `force` is false (a stage that already ran in this run is never forced again).
    /// The folder is emptied first and the record written last, so a stage killed half-way
    /// runs again. Returns whether the stage ran.
    pub fn run(&mut self, dir: &str, label: &str, force: bool, hash: &str, work: impl FnOnce(&Path, &mut dyn FnMut(String)) -> Result<(), WorkbenchError>) -> Result<bool, WorkbenchError> {
        let dir = self.out.join(dir);
        let record = dir.join("stage.json");
        let cached = std::fs::read_to_string(&record).ok().and_then(|t| serde_json::from_str::<StageRecord>(&t).ok()).is_some_and(|r| r.hash == hash);
        if cached && (!force || self.ran.contains(&dir)) {
            (self.log)(format!("{label}: cached ({})", &hash[..12]));
            return Ok(false);
        }
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(|e| io(&dir, e))?;
        }
        std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
        (self.log)(format!("{label}: running"));
        work(&dir, self.log)?;
        std::fs::write(&record, serde_json::to_string(&StageRecord { hash: hash.to_string() }).expect("serialisable")).map_err(|e| io(&record, e))?;
        self.ran.insert(dir);
        Ok(true)
    }
}

/// An ImageFolder of symbolic links to the chosen frames (the images stay where they
/// are): `dir/<class>/<link name>` for each `(image, class index, link name)`, with a
/// folder for every class (empty ones too, so a head keeps every class).
pub(crate) fn link_folder(dir: &Path, frames: &[(PathBuf, usize, String)], classes: &[String]) -> Result<(), WorkbenchError> {
    for class in classes {
        let class_dir = dir.join(class);
        std::fs::create_dir_all(&class_dir).map_err(|e| io(&class_dir, e))?;
    }
    for (p, c, name) in frames {
        let class_dir = dir.join(&classes[*c]);
        let target = std::fs::canonicalize(p).map_err(|e| io(p, e))?;
        let link = class_dir.join(name);
        #[cfg(unix)]
        std::os::unix::fs::symlink(&target, &link).map_err(|e| io(&link, e))?;
        #[cfg(not(unix))]
        std::fs::copy(&target, &link).map_err(|e| io(&link, e))?;
    }
    Ok(())
}
