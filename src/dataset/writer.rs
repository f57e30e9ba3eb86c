//! Writing frames: the `folder` layout (`images/<class>/<key>.png`, `depth/`, `normals/`,
//! `masks/`) or `webdataset` tar shards (`shard-000000.tar`, members `<key>.png`,
//! `<key>.depth.exr`, `<key>.json`...). Both append a manifest line only after a frame's
//! files are complete, so a killed run loses at most the frames in flight.

use super::manifest::{self, FileRecord, Record};
use super::DatasetError;
use crate::render::frame::write_atomic;
use serde::{Deserialize, Serialize};
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Output layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// Files in class folders.
    Folder,
    /// Tar shards readable by the Python `webdataset` package.
    Webdataset,
}

/// One encoded output of a frame: its name (`rgb`, `depth`...) and file suffix.
#[derive(Debug, Clone)]
pub struct Encoded {
    /// Output name.
    pub output: &'static str,
    /// File suffix without the key (`png`, `depth.exr`).
    pub suffix: &'static str,
    /// Bytes.
    pub bytes: Vec<u8>,
}

/// Folder of an output in the `folder` layout.
fn folder_of(output: &str) -> &'static str {
    match output {
        "rgb" => "images",
        "depth" => "depth",
        "normals" => "normals",
        _ => "masks",
    }
}

/// Where frames go.
pub enum Sink {
    /// The folder layout.
    Folder(FolderSink),
    /// Tar shards.
    Webdataset(TarSink),
}

/// The folder layout's writer.
pub struct FolderSink {
    dir: PathBuf,
    manifest: std::fs::File,
}

/// The webdataset writer: one open tar at a time, rotated at `max_bytes`.
pub struct TarSink {
    dir: PathBuf,
    manifest: std::fs::File,
    max_bytes: u64,
    next_index: u32,
    open: Option<(String, std::fs::File, u64)>,
}

fn open_manifest(dir: &Path) -> Result<std::fs::File, DatasetError> {
    let path = dir.join(manifest::MANIFEST);
    std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(|e| DatasetError::io(&path, e))
}

fn append_line(file: &mut std::fs::File, dir: &Path, record: &Record) -> Result<(), DatasetError> {
    let mut line = serde_json::to_vec(record).map_err(|e| DatasetError::Output(e.to_string()))?;
    line.push(b'\n');
    file.write_all(&line).map_err(|e| DatasetError::io(&dir.join(manifest::MANIFEST), e))
}

impl Sink {
    /// A writer into `dir` for `format`; `done` are the records kept from an earlier run
    /// (webdataset: their tars are cut back to the last complete frame and reopened).
    pub fn new(format: Format, dir: &Path, max_tar_bytes: u64, done: &[Record]) -> Result<Self, DatasetError> {
        let manifest = open_manifest(dir)?;
        Ok(match format {
            Format::Folder => Sink::Folder(FolderSink { dir: dir.to_path_buf(), manifest }),
            Format::Webdataset => {
                let mut sink = TarSink { dir: dir.to_path_buf(), manifest, max_bytes: max_tar_bytes, next_index: 0, open: None };
                sink.reopen(done)?;
                Sink::Webdataset(sink)
            }
        })
    }

    /// Writes a frame's files, then its manifest line (with file paths and hashes filled in).
    pub fn write(&mut self, mut record: Record, files: Vec<Encoded>) -> Result<Record, DatasetError> {
        match self {
            Sink::Folder(s) => {
                for f in &files {
                    let rel = format!("{}/{}/{}.{}", folder_of(f.output), record.class, record.key, f.suffix);
                    let path = s.dir.join(&rel);
                    if let Some(parent) = path.parent() {
                        std::fs::create_dir_all(parent).map_err(|e| DatasetError::io(parent, e))?;
                    }
                    write_atomic(&path, |file| file.write_all(&f.bytes)).map_err(|e| DatasetError::io(&path, e))?;
                    record.files.insert(f.output.to_string(), FileRecord { path: rel, tar: None, sha256: manifest::sha256_hex(&f.bytes), bytes: f.bytes.len() as u64 });
                }
                append_line(&mut s.manifest, &s.dir, &record)?;
            }
            Sink::Webdataset(s) => {
                for f in &files {
                    record.files.insert(f.output.to_string(), FileRecord { path: format!("{}.{}", record.key, f.suffix), tar: None, sha256: manifest::sha256_hex(&f.bytes), bytes: f.bytes.len() as u64 });
                }
                let json = serde_json::to_vec_pretty(&Record { files: Default::default(), tar_end: None, ..record.clone() }).map_err(|e| DatasetError::Output(e.to_string()))?;
                let (name, end) = s.append(&record.key, &files, &json)?;
                for f in record.files.values_mut() {
                    f.tar = Some(name.clone());
                }
                record.tar_end = Some(end);
                append_line(&mut s.manifest, &s.dir, &record)?;
            }
        }
        Ok(record)
    }

    /// Closes the open tar (end-of-archive blocks) and flushes the manifest.
    pub fn finish(&mut self) -> Result<(), DatasetError> {
        let (dir, manifest) = match self {
            Sink::Folder(s) => (&s.dir, &mut s.manifest),
            Sink::Webdataset(s) => {
                s.close()?;
                (&s.dir, &mut s.manifest)
            }
        };
        manifest.sync_data().map_err(|e| DatasetError::io(&dir.join(manifest::MANIFEST), e))
    }
}

/// Name of tar shard `i`.
pub fn tar_name(i: u32) -> String {
    format!("shard-{i:06}.tar")
}

impl TarSink {
    /// Cuts every tar back to its last complete frame; reopens the last for appending.
    fn reopen(&mut self, done: &[Record]) -> Result<(), DatasetError> {
        let mut ends: std::collections::BTreeMap<String, u64> = Default::default();
        for r in done {
            if let (Some(tar), Some(end)) = (r.files.values().next().and_then(|f| f.tar.clone()), r.tar_end) {
                let e = ends.entry(tar).or_default();
                *e = (*e).max(end);
            }
        }
        let last = ends.keys().filter_map(|n| n.strip_prefix("shard-")?.strip_suffix(".tar")?.parse::<u32>().ok()).max();
        self.next_index = last.map_or(0, |i| i + 1);
        // Tars after the last complete frame hold only frames that will be redone.
        for entry in std::fs::read_dir(&self.dir).map_err(|e| DatasetError::io(&self.dir, e))? {
            let name = entry.map_err(|e| DatasetError::io(&self.dir, e))?.file_name().to_string_lossy().into_owned();
            if name.starts_with("shard-") && name.ends_with(".tar") && !ends.contains_key(&name) {
                let p = self.dir.join(&name);
                std::fs::remove_file(&p).map_err(|e| DatasetError::io(&p, e))?;
            }
        }
        for (name, end) in &ends {
            let path = self.dir.join(name);
            let file = std::fs::OpenOptions::new().write(true).open(&path).map_err(|e| DatasetError::io(&path, e))?;
            file.set_len(*end).map_err(|e| DatasetError::io(&path, e))?;
            if Some(name) == ends.keys().last() {
                let mut file = file;
                file.seek(SeekFrom::End(0)).map_err(|e| DatasetError::io(&path, e))?;
                self.open = Some((name.clone(), file, *end));
            } else {
                drop(file);
                let mut file = std::fs::OpenOptions::new().append(true).open(&path).map_err(|e| DatasetError::io(&path, e))?;
                file.write_all(&[0u8; 1024]).map_err(|e| DatasetError::io(&path, e))?;
            }
        }
        Ok(())
    }

    fn close(&mut self) -> Result<(), DatasetError> {
        if let Some((name, mut file, _)) = self.open.take() {
            let path = self.dir.join(&name);
            file.write_all(&[0u8; 1024]).and_then(|_| file.sync_data()).map_err(|e| DatasetError::io(&path, e))?;
        }
        Ok(())
    }

    /// Appends a frame's members; returns the tar name and the end offset.
    fn append(&mut self, key: &str, files: &[Encoded], json: &[u8]) -> Result<(String, u64), DatasetError> {
        let size: u64 = files.iter().map(|f| 512 + (f.bytes.len() as u64).next_multiple_of(512)).sum::<u64>() + 512 + (json.len() as u64).next_multiple_of(512);
        if self.open.as_ref().is_some_and(|(_, _, at)| *at > 0 && at + size > self.max_bytes) {
            self.close()?;
        }
        if self.open.is_none() {
            let name = tar_name(self.next_index);
            self.next_index += 1;
            let path = self.dir.join(&name);
            let file = std::fs::File::create(&path).map_err(|e| DatasetError::io(&path, e))?;
            self.open = Some((name, file, 0));
        }
        let (name, file, at) = self.open.as_mut().expect("a tar is open");
        let path = self.dir.join(&*name);
        let mut buf = Vec::with_capacity(size as usize);
        let members = files.iter().map(|f| (format!("{key}.{}", f.suffix), f.bytes.as_slice())).chain(std::iter::once((format!("{key}.json"), json)));
        for (member, bytes) in members {
            let mut header = tar::Header::new_ustar();
            header.set_path(&member).map_err(|e| DatasetError::Output(format!("tar member {member}: {e}")))?;
            header.set_size(bytes.len() as u64);
            header.set_mode(0o644);
            header.set_mtime(0);
            header.set_entry_type(tar::EntryType::Regular);
            header.set_cksum();
            buf.extend_from_slice(header.as_bytes());
            buf.extend_from_slice(bytes);
            buf.resize(buf.len().next_multiple_of(512), 0);
        }
        file.write_all(&buf).map_err(|e| DatasetError::io(&path, e))?;
        *at += buf.len() as u64;
        Ok((name.clone(), *at))
    }
}

/// Checks that a record's files are complete on disk (size and hash).
pub fn is_complete(dir: &Path, record: &Record) -> bool {
    record.files.values().all(|f| match &f.tar {
        None => std::fs::read(dir.join(&f.path)).is_ok_and(|b| b.len() as u64 == f.bytes && manifest::sha256_hex(&b) == f.sha256),
        Some(tar) => std::fs::metadata(dir.join(tar)).is_ok_and(|m| record.tar_end.is_some_and(|end| m.len() >= end)),
    })
}
