//! Training sets from scene files: pose sets, seeded domain randomisation, the sensor
//! model, writers (folder and webdataset), manifests, COCO annotations, shards, merge and
//! resume.
//!
//! Reads what `scene` and `render` produce; nothing here reaches further down the chain.
//! Frame `i` of a dataset depends only on `(seed, i)` (see [`rng`]).

pub mod coco;
pub mod collide;
pub mod config;
pub mod manifest;
pub mod merge;
pub mod occlusion;
pub mod pairs;
pub mod poses;
pub mod randomize;
pub mod real;
pub mod real_clips;
pub mod rng;
pub mod run;
pub mod sensor;
pub mod sensor_fit;
pub mod table;
pub mod writer;

pub use poses::PoseSet;
pub use randomize::Profile;
pub use run::{render, Extras, Job, Outcome};
pub use writer::Format;

use std::path::{Path, PathBuf};

/// What can go wrong while making a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A scene or config file problem (names the file, line and field).
    #[error(transparent)]
    Config(#[from] crate::scene::SceneError),
    /// Rendering failed.
    #[error(transparent)]
    Render(#[from] crate::render::RenderError),
    /// A pose set cannot produce a frame.
    #[error("{0}")]
    Poses(String),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The output folder is not usable as asked.
    #[error("{0}")]
    Output(String),
}

impl DatasetError {
    /// An I/O error about `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        DatasetError::Io { path: path.to_path_buf(), source }
    }
}

/// Which part of a dataset's frames a run renders: shard `index` of `count`, a
/// contiguous block of frame ids (so the frames of a clip stay together and in order).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Shard {
    /// From 0.
    pub index: u32,
    /// At least 1.
    pub count: u32,
}

impl Shard {
    /// The whole dataset.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// Parses `i/N`.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (i, n) = s.split_once('/').ok_or_else(|| format!("`{s}`: expected i/N, e.g. 0/4, or `auto`"))?;
        let (index, count) = (i.trim().parse::<u32>().map_err(|_| format!("`{i}` is not a shard index"))?, n.trim().parse::<u32>().map_err(|_| format!("`{n}` is not a shard count"))?);
        if count == 0 || index >= count {
            return Err(format!("shard {index}/{count}: need 0 ≤ i < N"));
        }
        Ok(Shard { index, count })
    }

    /// The shard the scheduler assigned: Kubernetes Indexed Jobs
    /// (`JOB_COMPLETION_INDEX`, `JOB_COMPLETIONS`) or Slurm job arrays
    /// (`SLURM_ARRAY_TASK_ID`, `SLURM_ARRAY_TASK_COUNT`, less `SLURM_ARRAY_TASK_MIN`).
    pub fn from_env(get: impl Fn(&str) -> Option<String>) -> Result<Self, String> {
        let num = |k: &str| get(k).map(|v| v.trim().parse::<u32>().map_err(|_| format!("{k}=`{v}` is not a whole number"))).transpose();
        if let (Some(i), Some(n)) = (num("JOB_COMPLETION_INDEX")?, num("JOB_COMPLETIONS")?) {
            return Shard::parse(&format!("{i}/{n}"));
        }
        if let (Some(i), Some(n)) = (num("SLURM_ARRAY_TASK_ID")?, num("SLURM_ARRAY_TASK_COUNT")?) {
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            return Shard::parse(&format!("{}/{n}", i.saturating_sub(min)));
        }
        Err("--shard auto: set JOB_COMPLETION_INDEX and JOB_COMPLETIONS (Kubernetes Indexed Job) or SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT (Slurm array)".into())
    }

    /// The frame ids of this shard out of `total`.
    pub fn range(&self, total: u64) -> std::ops::Range<u64> {
        let (i, n) = (u64::from(self.index), u64::from(self.count));
        total * i / n..total * (i + 1) / n
    }

    /// The sub-folder a sharded run writes into.
    pub fn folder(&self) -> String {
        format!("shard-{:04}-of-{:04}", self.index, self.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_every_frame_once() {
        for total in [0u64, 1, 7, 100, 1001] {
            let mut seen = Vec::new();
            for i in 0..4 {
                seen.extend(Shard { index: i, count: 4 }.range(total));
            }
            assert_eq!(seen, (0..total).collect::<Vec<_>>());
        }
    }

    #[test]
    fn shard_from_scheduler_environment() {
        let env = |pairs: &'static [(&'static str, &'static str)]| move |k: &str| pairs.iter().find(|(n, _)| *n == k).map(|(_, v)| v.to_string());
        assert_eq!(Shard::from_env(env(&[("JOB_COMPLETION_INDEX", "2"), ("JOB_COMPLETIONS", "5")])), Ok(Shard { index: 2, count: 5 }));
        assert_eq!(Shard::from_env(env(&[("SLURM_ARRAY_TASK_ID", "4"), ("SLURM_ARRAY_TASK_COUNT", "4"), ("SLURM_ARRAY_TASK_MIN", "1")])), Ok(Shard { index: 3, count: 4 }));
        assert!(Shard::from_env(env(&[])).is_err());
        assert!(Shard::parse("4/4").is_err());
        assert!(Shard::parse("x").is_err());
    }
}
