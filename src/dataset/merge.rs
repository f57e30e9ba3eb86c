//! Joining shard folders into one dataset: the same configuration in each, every frame
//! exactly once, files linked (or copied) into place, one sorted manifest, and the COCO
//! annotations made again for the whole (when the run wrote them).

use super::manifest::{self, Record};
use super::run::{write_atomic_text, write_manifest, write_summary};
use super::writer::tar_name;
use super::DatasetError;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Links `from` to `to`, copying when a hard link is not possible (another filesystem).
fn link_or_copy(from: &Path, to: &Path) -> Result<(), DatasetError> {
    if let Some(parent) = to.parent() {
        std::fs::create_dir_all(parent).map_err(|e| DatasetError::io(parent, e))?;
    }
    if std::fs::hard_link(from, to).is_ok() {
        return Ok(());
    }
    let tmp = to.with_extension("merge.tmp");
    std::fs::copy(from, &tmp).and_then(|_| std::fs::rename(&tmp, to)).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        DatasetError::io(to, e)
    })
}

/// Merges the datasets in `dirs` (shards of one run) into `out`, which must be new or empty.
pub fn merge(dirs: &[PathBuf], out: &Path) -> Result<manifest::Counts, DatasetError> {
    if dirs.is_empty() {
        return Err(DatasetError::Output("merge needs at least one dataset folder".into()));
    }
    let mut config: Option<(PathBuf, String)> = None;
    let mut records: Vec<(usize, Record)> = Vec::new();
    for (k, dir) in dirs.iter().enumerate() {
        let run_path = dir.join(manifest::RUN);
        let text = std::fs::read_to_string(&run_path).map_err(|e| DatasetError::io(&run_path, e))?;
        match &config {
            None => config = Some((dir.clone(), text)),
            Some((first, c)) if c.trim() != text.trim() => {
                return Err(DatasetError::Output(format!("{} and {} were rendered with different configurations; only shards of one run can be merged", first.display(), dir.display())));
            }
            Some(_) => {}
        }
        if !dir.join(manifest::SUMMARY).exists() {
            return Err(DatasetError::Output(format!("{} is not finished (no {}); run it again with --resume first", dir.display(), manifest::SUMMARY)));
        }
        records.extend(manifest::read(&dir.join(manifest::MANIFEST))?.into_iter().map(|r| (k, r)));
    }
    let (_, config_text) = config.expect("at least one folder");
    records.sort_by_key(|(_, r)| r.id);
    if let Some(w) = records.windows(2).find(|w| w[0].1.id == w[1].1.id) {
        return Err(DatasetError::Output(format!("frame {} is in both {} and {}", w[0].1.id, dirs[w[0].0].display(), dirs[w[1].0].display())));
    }
    if let Some((i, _)) = records.iter().enumerate().find(|(i, (_, r))| r.id != *i as u64) {
        return Err(DatasetError::Output(format!("frame {i} is missing from every folder given; pass all the shards")));
    }
    std::fs::create_dir_all(out).map_err(|e| DatasetError::io(out, e))?;
    if std::fs::read_dir(out).map_err(|e| DatasetError::io(out, e))?.next().is_some() {
        return Err(DatasetError::Output(format!("{} is not empty; merge into a new folder", out.display())));
    }
    // Tars are renumbered in (folder, name) order.
    let mut tars: BTreeMap<(usize, String), String> = BTreeMap::new();
    for (k, r) in &records {
        for f in r.files.values() {
            if let Some(t) = &f.tar {
                let next = tars.len() as u32;
                tars.entry((*k, t.clone())).or_insert_with(|| tar_name(next));
            }
        }
    }
    for ((k, name), new) in &tars {
        link_or_copy(&dirs[*k].join(name), &out.join(new))?;
    }
    let mut merged = Vec::with_capacity(records.len());
    for (k, mut r) in records {
        for f in r.files.values_mut() {
            match &f.tar {
                Some(t) => f.tar = Some(tars[&(k, t.clone())].clone()),
                None => link_or_copy(&dirs[k].join(&f.path), &out.join(&f.path))?,
            }
        }
        merged.push(r);
    }
    write_atomic_text(&out.join(manifest::RUN), &config_text)?;
    // Shards of one run render one scene: one instance table for all.
    if dirs[0].join(manifest::INSTANCES).exists() {
        link_or_copy(&dirs[0].join(manifest::INSTANCES), &out.join(manifest::INSTANCES))?;
    }
    let summary: manifest::Summary = serde_json::from_str(&std::fs::read_to_string(dirs[0].join(manifest::SUMMARY)).map_err(|e| DatasetError::io(&dirs[0].join(manifest::SUMMARY), e))?).map_err(|e| DatasetError::Output(format!("{}: {e}", dirs[0].join(manifest::SUMMARY).display())))?;
    write_manifest(out, &merged)?;
    // COCO files are made again from the merged folder's masks (each shard's covers its
    // own frames only); the same bytes as one unsharded run's.
    let config_value: serde_json::Value = serde_json::from_str(&config_text).map_err(|e| DatasetError::Output(format!("{}: {e}", dirs[0].join(manifest::RUN).display())))?;
    if config_value["extras"]["coco"].as_bool() == Some(true) {
        super::coco::write(out)?;
    }
    write_summary(out, manifest::Counts::of(&merged), summary.config, summary.split_rule, dirs.len() as u32)
}
