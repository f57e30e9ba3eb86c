//! COCO "instances" annotations of a training set (`simgap render --with masks,coco`): one
//! file per split, `coco/instances_<split>.json` (`train`, `val`, `test`, each written even
//! when its split has no frame), in the layout pycocotools reads.
//!
//! - `images`: one per frame of the split; `id` is the frame id (the manifest's `id`),
//!   `file_name` the RGB image's path relative to the dataset folder (the image root; in the
//!   webdataset layout the tar member, with the tar in `tar`), `width`, `height`.
//! - `categories`: every semantic class but background, `id` the class's id in the semantic
//!   masks, `name` its scene-file name. The table is fixed, so files from different scenes
//!   agree.
//! - `annotations`: one per instance id visible in a frame's instance mask: `segmentation`
//!   as uncompressed RLE ([`Rle`]), `area` (pixels), `bbox` (`[x, y, w, h]`, pixels),
//!   `iscrowd` 0, `category_id` (the semantic id of its pixels), `image_id`, `id` (from 1,
//!   in frame then instance order within a file), and beside COCO's fields `instance_id` (the
//!   id in the mask), `element` (the scene element's name, from `instances.json`;
//!   distractors `distractor<k>` as in the frame's randomisation record) and, for elements
//!   imported from IFC, `ifc_global_id`.
//!
//! The files are made from what is on disk — the manifest, the instance table and each
//! frame's 16-bit masks — after a run's last frame is written and before its `dataset.json`
//! (which marks a folder finished), and again by `simgap merge` for the merged folder. So
//! they always describe exactly the frames the folder holds: a resumed run rewrites them over
//! the kept and the new frames, every shard folder has its own, and shards merged give the
//! same bytes as one unsharded run. Each file is written atomically, streamed (one frame's
//! masks in memory at a time; the image list is kept until the end, so `images` follows
//! `annotations` in the file).

use super::manifest::{self, Instance, Record};
use super::DatasetError;
use crate::render::frame::write_atomic;
use crate::scene::SemanticClass;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The folder of the COCO files inside a dataset folder.
pub const FOLDER: &str = "coco";
/// The splits a COCO file is written for, each always (an empty split gives a file with
/// no images).
pub const SPLITS: [&str; 3] = ["train", "val", "test"];

/// The path of split `split`'s COCO file relative to the dataset folder:
/// `coco/instances_<split>.json`.
pub fn relative_path(split: &str) -> String {
    format!("{FOLDER}/instances_{split}.json")
}

/// A binary mask as COCO's uncompressed run-length encoding, as pycocotools reads it
/// (`pycocotools.mask.frPyObjects`, `decode`): `size` is `[height, width]`; `counts` are
/// the lengths of alternating runs of outside and inside pixels in column-major order
/// (down each column, columns left to right), starting with an outside run (0 when the
/// first pixel is inside) and summing to `height × width`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rle {
    /// `[height, width]`.
    pub size: [u32; 2],
    /// Run lengths, outside first.
    pub counts: Vec<u32>,
}

impl Rle {
    /// The mask, row-major from the top-left (`true` inside). Runs past the image's
    /// pixels are cut off; pixels the counts do not reach are outside.
    pub fn decode(&self) -> Vec<bool> {
        let [h, w] = self.size.map(|v| v as usize);
        let mut mask = vec![false; h * w];
        let mut p = 0usize;
        for (k, &n) in self.counts.iter().enumerate() {
            let end = (p + n as usize).min(h * w);
            if k % 2 == 1 {
                for q in p..end {
                    mask[(q % h) * w + q / h] = true;
                }
            }
            p = end;
        }
        mask
    }
}

/// One instance visible in a frame, found from its masks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Region {
    /// Its id in the instance mask.
    pub instance: u16,
    /// The semantic id of its pixels (the most common one, should they ever differ; ties
    /// to the lower id).
    pub class_id: u16,
    /// Its pixel count.
    pub area: u64,
    /// `[x, y, width, height]` of the smallest pixel-aligned box holding it, in pixels
    /// (what pycocotools' `toBbox` gives for its mask).
    pub bbox: [u32; 4],
    /// Its pixels.
    pub rle: Rle,
}

/// An instance's region while the pixels are walked in column-major order.
struct Growing {
    instance: u16,
    classes: Vec<(u16, u64)>,
    area: u64,
    x: [u32; 2],
    y: [u32; 2],
    counts: Vec<u32>,
    /// Pixels the counts cover so far.
    covered: u64,
    /// The open run of inside pixels, `start..end` in column-major positions.
    start: u64,
    end: u64,
}

impl Growing {
    fn close_run(&mut self) {
        if self.end > self.start {
            self.counts.push((self.start - self.covered) as u32);
            self.counts.push((self.end - self.start) as u32);
            self.covered = self.end;
        }
    }
}

/// Every instance of a frame's instance mask (ids other than 0), in id order, with the
/// class its pixels have in the semantic mask. Both masks are row-major, `width × height`.
pub fn regions(width: u32, height: u32, semantic: &[u16], instance: &[u16]) -> Result<Vec<Region>, String> {
    let (w, h) = (width as usize, height as usize);
    if semantic.len() != w * h || instance.len() != w * h {
        return Err(format!("masks of {} and {} pixels for a {width}×{height} image", semantic.len(), instance.len()));
    }
    let mut slot = vec![u32::MAX; usize::from(u16::MAX) + 1];
    let mut open: Vec<Growing> = Vec::new();
    for x in 0..w {
        for y in 0..h {
            let i = y * w + x;
            let id = instance[i];
            if id == 0 {
                continue;
            }
            let p = (x * h + y) as u64;
            let k = &mut slot[usize::from(id)];
            if *k == u32::MAX {
                *k = open.len() as u32;
                open.push(Growing { instance: id, classes: Vec::new(), area: 0, x: [x as u32; 2], y: [y as u32; 2], counts: Vec::new(), covered: 0, start: p, end: p });
            }
            let g = &mut open[*k as usize];
            if g.end == p {
                g.end += 1;
            } else {
                g.close_run();
                (g.start, g.end) = (p, p + 1);
            }
            g.area += 1;
            g.x[1] = x as u32;
            g.y = [g.y[0].min(y as u32), g.y[1].max(y as u32)];
            match g.classes.iter_mut().find(|(c, _)| *c == semantic[i]) {
                Some((_, n)) => *n += 1,
                None => g.classes.push((semantic[i], 1)),
            }
        }
    }
    let total = (w * h) as u64;
    let mut out: Vec<Region> = open
        .into_iter()
        .map(|mut g| {
            g.close_run();
            if g.covered < total {
                g.counts.push((total - g.covered) as u32);
            }
            let class_id = g.classes.iter().max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0))).map_or(0, |c| c.0);
            Region { instance: g.instance, class_id, area: g.area, bbox: [g.x[0], g.y[0], g.x[1] - g.x[0] + 1, g.y[1] - g.y[0] + 1], rle: Rle { size: [height, width], counts: g.counts } }
        })
        .collect();
    out.sort_by_key(|r| r.instance);
    Ok(out)
}

/// A COCO category: one semantic class.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Category {
    /// The class's id in the semantic masks.
    pub id: u16,
    /// Its scene-file name (`wall`, `door`...).
    pub name: String,
}

/// The categories of every COCO file: each semantic class but background, in id order.
pub fn categories() -> Vec<Category> {
    SemanticClass::ALL.iter().filter(|c| **c != SemanticClass::Background).map(|c| Category { id: c.id(), name: c.name() }).collect()
}

/// A COCO image: one frame.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Image {
    /// The frame id (the manifest's `id`).
    pub id: u64,
    /// The RGB image: its path relative to the dataset folder, or its tar member.
    pub file_name: String,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// The tar shard holding `file_name` (webdataset layout).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tar: Option<String>,
}

/// A COCO annotation: one instance visible in one frame.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Annotation {
    /// From 1 within a file, in frame then instance order.
    pub id: u64,
    /// The frame's id.
    pub image_id: u64,
    /// The semantic class id of its pixels.
    pub category_id: u16,
    /// Its pixels.
    pub segmentation: Rle,
    /// Pixel count.
    pub area: u64,
    /// `[x, y, width, height]` in pixels.
    pub bbox: [u32; 4],
    /// Always 0: every annotation is one object.
    pub iscrowd: u8,
    /// The instance id in the frame's instance mask.
    pub instance_id: u16,
    /// The scene element's name (`instances.json`), or `distractor<k>`.
    pub element: String,
    /// The IFC GlobalId of an element imported from an IFC file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ifc_global_id: Option<String>,
}

/// One COCO file written.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Written {
    /// The split.
    pub split: &'static str,
    /// Its path relative to the dataset folder.
    pub path: String,
    /// Images (frames) in it.
    pub images: u64,
    /// Annotations in it.
    pub annotations: u64,
}

/// Writes `coco/instances_<split>.json` for each split of the dataset in `dir` (folder or
/// webdataset layout) from its manifest, instance table and masks, each file atomically.
/// A folder without masks is an error and nothing is written.
pub fn write(dir: &Path) -> Result<Vec<Written>, DatasetError> {
    let table_path = dir.join(manifest::INSTANCES);
    let table_text = std::fs::read_to_string(&table_path).map_err(|e| DatasetError::Output(format!("{}: {e}; COCO annotations are made from the masks, and a dataset rendered with masks has this instance table", table_path.display())))?;
    let table: Vec<Instance> = serde_json::from_str(&table_text).map_err(|e| DatasetError::Output(format!("{}: {e}", table_path.display())))?;
    let names: HashMap<u16, &str> = table.iter().map(|i| (i.id, i.name.as_str())).collect();
    let folder = dir.join(FOLDER);
    std::fs::create_dir_all(&folder).map_err(|e| DatasetError::io(&folder, e))?;
    let mut written = Vec::with_capacity(SPLITS.len());
    for split in SPLITS {
        let rel = relative_path(split);
        let path = dir.join(&rel);
        let mut failure: Option<DatasetError> = None;
        let mut counts = (0, 0);
        let result = write_atomic(&path, |file| match write_split(dir, split, &names, file, &path) {
            Ok(c) => {
                counts = c;
                Ok(())
            }
            Err(e) => {
                let message = e.to_string();
                failure = Some(e);
                Err(std::io::Error::other(message))
            }
        });
        if let Some(e) = failure {
            return Err(e);
        }
        result.map_err(|e| DatasetError::io(&path, e))?;
        written.push(Written { split, path: rel, images: counts.0, annotations: counts.1 });
    }
    Ok(written)
}

/// Streams one split's COCO file into `file`; returns its image and annotation counts.
fn write_split(dir: &Path, split: &str, names: &HashMap<u16, &str>, file: &mut std::fs::File, path: &Path) -> Result<(u64, u64), DatasetError> {
    let io = |e: std::io::Error| DatasetError::io(path, e);
    let json = |e: serde_json::Error| DatasetError::Output(format!("{}: {e}", path.display()));
    let mut out = BufWriter::new(file);
    let info = serde_json::json!({ "description": "simgap render: instance annotations from the semantic and instance masks", "version": env!("CARGO_PKG_VERSION"), "split": split });
    write!(out, "{{\"info\":{info},\"licenses\":[],\"categories\":[").map_err(io)?;
    for (k, c) in categories().iter().enumerate() {
        out.write_all(if k == 0 { b"\n" } else { b",\n" }).map_err(io)?;
        serde_json::to_writer(&mut out, c).map_err(json)?;
    }
    out.write_all(b"\n],\"annotations\":[").map_err(io)?;
    let mut images = Vec::new();
    let mut tars = TarMembers::default();
    let mut annotations = 0u64;
    for record in manifest::stream(&dir.join(manifest::MANIFEST))? {
        let record = record?;
        if record.split != split {
            continue;
        }
        let (width, height, semantic) = read_mask(dir, &record, "semantic", &mut tars)?;
        let (w, h, instance) = read_mask(dir, &record, "instance", &mut tars)?;
        if (w, h) != (width, height) {
            return Err(DatasetError::Output(format!("frame {}: its semantic mask is {width}×{height}, its instance mask {w}×{h}", record.key)));
        }
        let found = regions(width, height, &semantic, &instance).map_err(|e| DatasetError::Output(format!("frame {}: {e}", record.key)))?;
        for region in found {
            let element = element_name(names, &record, region.instance);
            let ifc_global_id = crate::scene::ifc::global_id_of(&element).map(str::to_owned);
            annotations += 1;
            let a = Annotation { id: annotations, image_id: record.id, category_id: region.class_id, segmentation: region.rle, area: region.area, bbox: region.bbox, iscrowd: 0, instance_id: region.instance, element, ifc_global_id };
            out.write_all(if annotations == 1 { b"\n" } else { b",\n" }).map_err(io)?;
            serde_json::to_writer(&mut out, &a).map_err(json)?;
        }
        let rgb = record.files.get("rgb").ok_or_else(|| DatasetError::Output(format!("frame {}: no RGB image in the manifest", record.key)))?;
        images.push(Image { id: record.id, file_name: rgb.path.clone(), width, height, tar: rgb.tar.clone() });
    }
    out.write_all(b"\n],\"images\":[").map_err(io)?;
    for (k, image) in images.iter().enumerate() {
        out.write_all(if k == 0 { b"\n" } else { b",\n" }).map_err(io)?;
        serde_json::to_writer(&mut out, image).map_err(json)?;
    }
    out.write_all(b"\n]}\n").map_err(io)?;
    out.flush().map_err(io)?;
    Ok((images.len() as u64, annotations))
}

/// The scene element of instance `id` in a frame: the instance table's name, or for a
/// distractor (ids after the scene's) `distractor<k>`, its place in the frame's draws.
fn element_name(names: &HashMap<u16, &str>, record: &Record, id: u16) -> String {
    if let Some(name) = names.get(&id) {
        return (*name).to_owned();
    }
    let drawn = record.randomization.get("distractors").and_then(|d| d.as_array());
    match drawn.and_then(|d| d.iter().position(|x| x.get("instance").and_then(|i| i.as_u64()) == Some(u64::from(id)))) {
        Some(k) => format!("distractor{k}"),
        None => format!("instance{id}"),
    }
}

/// Reads and decodes a frame's 16-bit mask (`semantic` or `instance`): (width, height,
/// row-major ids).
fn read_mask(dir: &Path, record: &Record, output: &str, tars: &mut TarMembers) -> Result<(u32, u32, Vec<u16>), DatasetError> {
    let file = record.files.get(output).ok_or_else(|| DatasetError::Output(format!("frame {}: no {output} mask in the manifest; COCO annotations are made from the masks (render with masks)", record.key)))?;
    let (bytes, shown) = match &file.tar {
        None => {
            let path = dir.join(&file.path);
            (std::fs::read(&path).map_err(|e| DatasetError::io(&path, e))?, path)
        }
        Some(tar) => (tars.read(dir, tar, &file.path)?, dir.join(tar).join(&file.path)),
    };
    match image::load_from_memory_with_format(&bytes, image::ImageFormat::Png) {
        Ok(image::DynamicImage::ImageLuma16(mask)) => Ok((mask.width(), mask.height(), mask.into_raw())),
        Ok(_) => Err(DatasetError::Output(format!("{}: not a 16-bit grey mask", shown.display()))),
        Err(e) => Err(DatasetError::Output(format!("{}: {e}", shown.display()))),
    }
}

/// Members of one tar shard at a time, by name: (offset, size) of each member's data.
/// Frames are read in id order, so each tar is indexed once per file written.
#[derive(Default)]
struct TarMembers {
    open: Option<OpenTar>,
}

/// A tar shard's name, its open file and its member index.
type OpenTar = (String, std::fs::File, HashMap<String, (u64, u64)>);

impl TarMembers {
    /// The bytes of `member` of `dir/tar`.
    fn read(&mut self, dir: &Path, tar: &str, member: &str) -> Result<Vec<u8>, DatasetError> {
        let path: PathBuf = dir.join(tar);
        let io = |e: std::io::Error| DatasetError::io(&path, e);
        if self.open.as_ref().is_none_or(|(name, _, _)| name != tar) {
            let file = std::fs::File::open(&path).map_err(io)?;
            let mut index = HashMap::new();
            let mut archive = tar::Archive::new(&file);
            for entry in archive.entries_with_seek().map_err(io)? {
                let entry = entry.map_err(io)?;
                let name = entry.path().map_err(io)?.to_string_lossy().into_owned();
                index.insert(name, (entry.raw_file_position(), entry.size()));
            }
            self.open = Some((tar.to_owned(), file, index));
        }
        let (_, file, index) = self.open.as_mut().expect("a tar is open");
        let &(at, size) = index.get(member).ok_or_else(|| DatasetError::Output(format!("{}: no member {member}", path.display())))?;
        let mut bytes = vec![0; size as usize];
        file.seek(SeekFrom::Start(at)).and_then(|_| file.read_exact(&mut bytes)).map_err(io)?;
        Ok(bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regions_of_a_small_mask_by_hand() {
        // 3 wide, 2 high, row-major:
        //   1 1 0
        //   0 1 2
        // Column-major positions: (0,0)=0 (0,1)=1 (1,0)=2 (1,1)=3 (2,0)=4 (2,1)=5.
        // Instance 1 is in 0, 2, 3: runs 0 out, 1 in, 1 out, 2 in, 2 out.
        // Instance 2 is in 5: 5 out, 1 in.
        let instance = [1, 1, 0, 0, 1, 2];
        let semantic = [4, 4, 0, 0, 4, 7];
        let r = regions(3, 2, &semantic, &instance).unwrap();
        assert_eq!(r.len(), 2);
        assert_eq!((r[0].instance, r[0].class_id, r[0].area, r[0].bbox), (1, 4, 3, [0, 0, 2, 2]));
        assert_eq!(r[0].rle, Rle { size: [2, 3], counts: vec![0, 1, 1, 2, 2] });
        assert_eq!((r[1].instance, r[1].class_id, r[1].area, r[1].bbox), (2, 7, 1, [2, 1, 1, 1]));
        assert_eq!(r[1].rle.counts, vec![5, 1]);
        for region in &r {
            assert_eq!(region.rle.counts.iter().map(|&c| u64::from(c)).sum::<u64>(), 6);
            let decoded = region.rle.decode();
            assert_eq!(decoded, instance.iter().map(|&i| i == region.instance).collect::<Vec<_>>());
        }
        assert!(regions(3, 3, &semantic, &instance).is_err());
        assert!(regions(3, 2, &[0; 6], &[0; 6]).unwrap().is_empty(), "background only");
    }

    #[test]
    fn categories_are_the_semantic_classes_without_background() {
        let c = categories();
        assert_eq!(c.len(), SemanticClass::ALL.len() - 1);
        assert_eq!((c[0].id, c[0].name.as_str()), (1, "wall"));
        assert!(c.iter().any(|c| c.id == SemanticClass::Distractor.id() && c.name == "distractor"));
    }
}
