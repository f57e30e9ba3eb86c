//! The manifest: one JSON line per frame (`manifest.jsonl`), and the dataset summary
//! (`dataset.json`) with counts per class and split and the resolved configuration.

use super::DatasetError;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::Path;

/// Manifest file name.
pub const MANIFEST: &str = "manifest.jsonl";
/// Summary file name.
pub const SUMMARY: &str = "dataset.json";
/// Resolved-configuration file name (written first; a resumed run must match it).
pub const RUN: &str = "run.json";
/// Instance-table file name (written with masks): what each instance id of the masks is.
pub const INSTANCES: &str = "instances.json";

/// One scene element of the instance masks: its id, name (an IFC element's name carries its
/// STEP id and GlobalId, `ifc[0].IfcWall#123 <GlobalId>`) and semantic class. Distractors
/// added by randomisation take the ids after the scene's.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Instance {
    /// The id written to the instance masks.
    pub id: u16,
    /// The element's name in the scene.
    pub name: String,
    /// Its semantic class's name.
    pub class: String,
    /// Its semantic class's id in the semantic masks.
    pub class_id: u16,
}

/// The instance table of a scene's elements, in id order.
pub fn instances(scene: &crate::scene::Scene) -> Vec<Instance> {
    scene.elements.iter().map(|e| Instance { id: e.instance, name: e.name.clone(), class: e.class.name(), class_id: e.class.id() }).collect()
}

/// One written file of a frame.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileRecord {
    /// Path relative to the dataset folder (folder format), or member name in `tar`.
    pub path: String,
    /// The tar shard holding it (webdataset format).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tar: Option<String>,
    /// SHA-256 of the content, hex.
    pub sha256: String,
    /// Size in bytes.
    pub bytes: u64,
}

/// A frame's sequence membership.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClipRecord {
    /// Traversal id.
    pub id: u64,
    /// Frame number within it.
    pub index: u64,
    /// Traversal name.
    pub name: String,
}

/// The camera pose in three spellings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseRecord {
    /// Position (m, world).
    pub position: [f32; 3],
    /// World-from-camera rotation as a unit quaternion (x, y, z, w).
    pub quaternion_xyzw: [f32; 4],
    /// Yaw, pitch, roll (degrees; glTF camera axes, see README).
    pub ypr_deg: [f32; 3],
}

/// One manifest line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// Frame index in the whole dataset.
    pub id: u64,
    /// File key (`000123`): zero-padded id, no dots.
    pub key: String,
    /// Class label.
    pub class: String,
    /// Class index.
    pub class_index: usize,
    /// `train`, `val` or `test`.
    pub split: String,
    /// The leakage unit the split was assigned to (`cell:x:y:z` of the pose before
    /// camera jitter, or `clip:N`); every frame of a unit is in the same split.
    pub split_unit: String,
    /// Sequence membership.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip: Option<ClipRecord>,
    /// Camera pose.
    pub pose: PoseRecord,
    /// Intrinsics, lens, K and world-from-camera (see `render::CameraRecord`).
    pub camera: serde_json::Value,
    /// Exposure the frame was rendered with (EV at ISO 100).
    pub exposure_ev100: f32,
    /// Values the pose set drew.
    pub pose_draws: serde_json::Value,
    /// Pose draws rejected because the camera was inside or too close to geometry.
    pub rejected_draws: u32,
    /// Values of every randomisation factor drawn for the frame.
    pub randomization: serde_json::Value,
    /// The frame's seed (every draw of the frame comes from it).
    pub frame_seed: u64,
    /// Files by output (`rgb`, `depth`, `normals`, `semantic`, `instance`).
    pub files: BTreeMap<String, FileRecord>,
    /// End offset of the frame's last member in its tar (webdataset format).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tar_end: Option<u64>,
}

pub use crate::scene::photo_texture::sha256_hex;

/// Reads a manifest, skipping a last line cut short by a kill (no trailing newline or
/// not valid JSON). Any other bad line is an error naming its line number.
pub fn read(path: &Path) -> Result<Vec<Record>, DatasetError> {
    let file = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(DatasetError::io(path, e)),
    };
    let mut out = Vec::new();
    let mut reader = std::io::BufReader::new(file);
    let mut line = String::new();
    let mut n = 0;
    loop {
        line.clear();
        let got = reader.read_line(&mut line).map_err(|e| DatasetError::io(path, e))?;
        if got == 0 {
            break;
        }
        n += 1;
        let complete = line.ends_with('\n');
        match serde_json::from_str::<Record>(line.trim_end()) {
            Ok(r) if complete => out.push(r),
            _ if !complete => break, // the line a killed run was writing
            Err(e) => return Err(DatasetError::Output(format!("{}:{n}: not a manifest record: {e}", path.display()))),
            Ok(_) => unreachable!(),
        }
    }
    Ok(out)
}

/// Counts per class and split.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Counts {
    /// Frames in all.
    pub frames: u64,
    /// Frames per class.
    pub per_class: BTreeMap<String, u64>,
    /// Frames per split.
    pub per_split: BTreeMap<String, u64>,
    /// Frames per class and split (`class/split`).
    pub per_class_split: BTreeMap<String, u64>,
    /// Distinct clips per split.
    pub clips_per_split: BTreeMap<String, u64>,
}

impl Counts {
    /// Tallies `records`.
    pub fn of(records: &[Record]) -> Self {
        let mut c = Tally::default();
        records.iter().for_each(|r| c.add(r));
        c.finish()
    }
}

/// Counts built one record at a time (memory grows with classes and clips, not frames).
#[derive(Debug, Default)]
pub struct Tally {
    counts: Counts,
    clips: BTreeMap<String, std::collections::BTreeSet<u64>>,
}

impl Tally {
    /// Counts one record.
    pub fn add(&mut self, r: &Record) {
        let c = &mut self.counts;
        c.frames += 1;
        *c.per_class.entry(r.class.clone()).or_default() += 1;
        *c.per_split.entry(r.split.clone()).or_default() += 1;
        *c.per_class_split.entry(format!("{}/{}", r.class, r.split)).or_default() += 1;
        if let Some(clip) = &r.clip {
            self.clips.entry(r.split.clone()).or_default().insert(clip.id);
        }
    }

    /// The counts.
    pub fn finish(mut self) -> Counts {
        self.counts.clips_per_split = self.clips.into_iter().map(|(k, v)| (k, v.len() as u64)).collect();
        self.counts
    }
}

/// Streams the records of a manifest one at a time (the caller's memory stays flat).
pub fn stream(path: &Path) -> Result<impl Iterator<Item = Result<Record, DatasetError>>, DatasetError> {
    let file = std::fs::File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let path = path.to_path_buf();
    Ok(std::io::BufReader::new(file).lines().enumerate().map(move |(n, line)| {
        let line = line.map_err(|e| DatasetError::io(&path, e))?;
        serde_json::from_str::<Record>(&line).map_err(|e| DatasetError::Output(format!("{}:{}: not a manifest record: {e}", path.display(), n + 1)))
    }))
}

/// `dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Counts.
    pub counts: Counts,
    /// The resolved configuration (as in `run.json`).
    pub config: serde_json::Value,
    /// How splits are assigned, in words.
    pub split_rule: String,
    /// Shards merged into this folder (1 for an unsharded run).
    pub shards: u32,
}
