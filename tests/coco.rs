//! COCO instance annotations (`simgap render --with masks,coco`): every annotation checked
//! against the 16-bit masks read back (area, box, class, and its RLE decoded by hand), the
//! files read by pycocotools where it is installed, the webdataset layout, a resumed run,
//! and a COCO request without masks refused.

mod common;
use common::*;
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;
use std::process::{Command, Output};

fn simgap(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_simgap")).args(args).env("XDG_RUNTIME_DIR", std::env::temp_dir()).output().expect("run simgap")
}

fn ok(args: &[&str]) -> Output {
    let out = simgap(args);
    assert!(out.status.success(), "simgap {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    out
}

fn corridor() -> String {
    scenes_dir().join("office_corridor.toml").display().to_string()
}

fn p(dir: &Path) -> String {
    dir.display().to_string()
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

fn records(dir: &Path) -> Vec<Value> {
    std::fs::read_to_string(dir.join("manifest.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

/// 24 frames of the corridor (two per place, the default profile's distractors) with masks
/// and COCO annotations, at 64×48.
fn render(dir: &Path, extra: &[&str]) -> Output {
    ok(&[&["render", &corridor(), "--per-class", "2", "--size", "64x48", "--seed", "3", "--with", "masks,coco", "--out", &p(dir)], extra].concat())
}

fn mask(dir: &Path, record: &Value, output: &str) -> (u32, u32, Vec<u16>) {
    let m = image::open(dir.join(record["files"][output]["path"].as_str().unwrap())).unwrap();
    assert!(matches!(m, image::DynamicImage::ImageLuma16(_)), "{output} masks are 16-bit grey");
    let m = m.into_luma16();
    (m.width(), m.height(), m.into_raw())
}

/// Uncompressed COCO RLE decoded by hand: runs alternate outside/inside from outside, over
/// the pixels in column-major order. Returns the row-major mask.
fn decode_rle(segmentation: &Value) -> (u32, u32, Vec<bool>) {
    let (h, w) = (segmentation["size"][0].as_u64().unwrap() as usize, segmentation["size"][1].as_u64().unwrap() as usize);
    let counts: Vec<usize> = segmentation["counts"].as_array().expect("uncompressed counts are a list").iter().map(|c| c.as_u64().unwrap() as usize).collect();
    assert_eq!(counts.iter().sum::<usize>(), h * w, "the runs cover every pixel once");
    assert!(counts.iter().skip(1).all(|&c| c > 0), "no empty run after the first: {counts:?}");
    let mut column_major = Vec::with_capacity(h * w);
    for (k, &n) in counts.iter().enumerate() {
        column_major.extend(std::iter::repeat_n(k % 2 == 1, n));
    }
    let mut mask = vec![false; h * w];
    for x in 0..w {
        for y in 0..h {
            mask[y * w + x] = column_major[x * h + y];
        }
    }
    (w as u32, h as u32, mask)
}

#[test]
fn coco_annotations_match_the_masks_read_back() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let out = render(&dir, &[]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("coco/instances_train.json"), "the run names its COCO files: {stdout}");
    let recs = records(&dir);
    assert_eq!(recs.len(), 24);
    let by_id: HashMap<u64, &Value> = recs.iter().map(|r| (r["id"].as_u64().unwrap(), r)).collect();
    let table: Vec<Value> = serde_json::from_value(json(&dir.join("instances.json"))).unwrap();
    let names: HashMap<u64, &str> = table.iter().map(|e| (e["id"].as_u64().unwrap(), e["name"].as_str().unwrap())).collect();
    let (mut images_seen, mut annotations, mut distractors) = (BTreeSet::new(), 0, 0);
    for split in ["train", "val", "test"] {
        let coco = json(&dir.join(format!("coco/instances_{split}.json")));
        // Categories: every semantic class but background, by its mask id.
        let cats = coco["categories"].as_array().unwrap();
        assert_eq!(cats.len(), simgap::scene::SemanticClass::ALL.len() - 1);
        for c in cats {
            let class = simgap::scene::SemanticClass::from_id(c["id"].as_u64().unwrap() as u16).unwrap();
            assert_eq!(c["name"].as_str().unwrap(), class.name());
        }
        // Images: the split's frames, ids the frame ids.
        let images = coco["images"].as_array().unwrap();
        let expected: Vec<u64> = recs.iter().filter(|r| r["split"] == split).map(|r| r["id"].as_u64().unwrap()).collect();
        assert_eq!(images.iter().map(|i| i["id"].as_u64().unwrap()).collect::<Vec<_>>(), expected, "{split}: one image per frame, in id order");
        for image in images {
            let r = by_id[&image["id"].as_u64().unwrap()];
            assert_eq!(image["file_name"], r["files"]["rgb"]["path"]);
            assert!(dir.join(image["file_name"].as_str().unwrap()).is_file());
            assert_eq!((image["width"].as_u64(), image["height"].as_u64()), (Some(64), Some(48)));
            images_seen.insert(image["id"].as_u64().unwrap());
        }
        // Annotations: grouped by frame, checked against the masks.
        let mut per_image: BTreeMap<u64, Vec<&Value>> = BTreeMap::new();
        let anns = coco["annotations"].as_array().unwrap();
        for (k, a) in anns.iter().enumerate() {
            assert_eq!(a["id"].as_u64().unwrap(), k as u64 + 1, "annotation ids count from 1");
            per_image.entry(a["image_id"].as_u64().unwrap()).or_default().push(a);
        }
        assert!(per_image.keys().all(|id| expected.contains(id)), "{split}: annotations only of its own frames");
        for &id in &expected {
            let r = by_id[&id];
            let (w, h, instance) = mask(&dir, r, "instance");
            let (_, _, semantic) = mask(&dir, r, "semantic");
            // Every instance id of the mask, by brute force: pixels, box, class.
            let mut truth: BTreeMap<u16, (u64, [u32; 4], BTreeSet<u16>)> = BTreeMap::new();
            for y in 0..h {
                for x in 0..w {
                    let i = (y * w + x) as usize;
                    if instance[i] == 0 {
                        continue;
                    }
                    let t = truth.entry(instance[i]).or_insert((0, [x, y, x, y], BTreeSet::new()));
                    t.0 += 1;
                    t.1 = [t.1[0].min(x), t.1[1].min(y), t.1[2].max(x), t.1[3].max(y)];
                    t.2.insert(semantic[i]);
                }
            }
            let got = per_image.remove(&id).unwrap_or_default();
            assert_eq!(got.iter().map(|a| a["instance_id"].as_u64().unwrap() as u16).collect::<Vec<_>>(), truth.keys().copied().collect::<Vec<_>>(), "frame {id}: one annotation per visible instance, in id order");
            for a in got {
                let inst = a["instance_id"].as_u64().unwrap() as u16;
                let (area, [x0, y0, x1, y1], classes) = &truth[&inst];
                assert_eq!(a["area"].as_u64().unwrap(), *area, "frame {id} instance {inst}: area");
                let bbox: Vec<u64> = a["bbox"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
                assert_eq!(bbox, [*x0, *y0, x1 - x0 + 1, y1 - y0 + 1].map(u64::from), "frame {id} instance {inst}: bbox");
                assert_eq!(classes.len(), 1, "an instance has one class");
                assert_eq!(a["category_id"].as_u64().unwrap(), u64::from(*classes.first().unwrap()));
                assert_eq!(a["iscrowd"], 0);
                let (rw, rh, decoded) = decode_rle(&a["segmentation"]);
                assert_eq!((rw, rh), (w, h), "size is [height, width]");
                assert!(decoded.iter().zip(&instance).all(|(&d, &i)| d == (i == inst)), "frame {id} instance {inst}: the RLE decodes to the mask");
                match names.get(&u64::from(inst)) {
                    Some(name) => assert_eq!(a["element"].as_str().unwrap(), *name),
                    None => {
                        // A distractor: the class, and its name from the frame's draws.
                        assert_eq!(a["category_id"].as_u64().unwrap(), u64::from(simgap::scene::SemanticClass::Distractor.id()));
                        let k = r["randomization"]["distractors"].as_array().unwrap().iter().position(|d| d["instance"].as_u64() == Some(u64::from(inst))).expect("a drawn distractor");
                        assert_eq!(a["element"].as_str().unwrap(), format!("distractor{k}"));
                        distractors += 1;
                    }
                }
                assert!(a.get("ifc_global_id").is_none(), "a scene without IFC elements has no GlobalIds");
                annotations += 1;
            }
        }
    }
    assert_eq!(images_seen.len(), 24, "every frame is in one split's file");
    assert!(annotations > 24 * 5, "a corridor view shows walls, floor, ceiling, lights and doors: {annotations} annotations");
    assert!(distractors > 0, "some distractor is visible in 24 frames");

    // A resume rewrites the files over the kept and the re-rendered frames: one frame's mask
    // lost and the COCO files damaged give back the same bytes.
    let before: Vec<Vec<u8>> = ["train", "val", "test"].iter().map(|s| std::fs::read(dir.join(format!("coco/instances_{s}.json"))).unwrap()).collect();
    std::fs::remove_file(dir.join(recs[5]["files"]["instance"]["path"].as_str().unwrap())).unwrap();
    std::fs::write(dir.join("coco/instances_train.json"), "{").unwrap();
    let out = render(&dir, &["--resume"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("1 frames rendered (23 kept"), "{}", String::from_utf8_lossy(&out.stdout));
    let after: Vec<Vec<u8>> = ["train", "val", "test"].iter().map(|s| std::fs::read(dir.join(format!("coco/instances_{s}.json"))).unwrap()).collect();
    assert!(before == after, "the resumed run's COCO files equal the first run's");
    assert!(std::fs::read_dir(dir.join("coco")).unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().ends_with(".tmp")), "no temporary file left");

    // The webdataset layout gives the same annotations, its images named by tar member.
    let wds = tmp.path().join("wds");
    render(&wds, &["--format", "webdataset", "--tar-bytes", "70000"]);
    for split in ["train", "val", "test"] {
        let (a, b) = (json(&dir.join(format!("coco/instances_{split}.json"))), json(&wds.join(format!("coco/instances_{split}.json"))));
        assert_eq!(a["annotations"], b["annotations"], "{split}");
        for (fi, wi) in a["images"].as_array().unwrap().iter().zip(b["images"].as_array().unwrap()) {
            assert_eq!((fi["id"].clone(), fi["width"].clone(), fi["height"].clone()), (wi["id"].clone(), wi["width"].clone(), wi["height"].clone()));
            assert_eq!(wi["file_name"].as_str().unwrap(), format!("{:07}.png", wi["id"].as_u64().unwrap()));
            assert!(wds.join(wi["tar"].as_str().unwrap()).is_file());
        }
    }
}

/// pycocotools (PyPI) reads the files and decodes every RLE to the instance mask PNG's
/// pixels of that instance, with the same area and box. Skipped, saying why, where
/// `python3` cannot import pycocotools, numpy and PIL (`pip install pycocotools pillow`).
#[test]
fn pycocotools_decodes_every_annotation_to_the_mask_pngs() {
    let have = Command::new("python3").args(["-c", "import pycocotools.mask, pycocotools.coco, numpy, PIL"]).output();
    match &have {
        Ok(o) if o.status.success() => {}
        Ok(o) => {
            eprintln!("skipped: python3 cannot import pycocotools, numpy and PIL (pip install pycocotools pillow): {}", String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or(""));
            return;
        }
        Err(e) => {
            eprintln!("skipped: no python3 ({e})");
            return;
        }
    }
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    render(&dir, &[]);
    let total: usize = ["train", "val", "test"].iter().map(|s| json(&dir.join(format!("coco/instances_{s}.json")))["annotations"].as_array().unwrap().len()).sum();
    let script = r#"
import json, os, sys
import numpy as np
from PIL import Image
from pycocotools import mask as maskUtils
from pycocotools.coco import COCO
root = sys.argv[1]
records = {}
with open(os.path.join(root, "manifest.jsonl")) as f:
    for line in f:
        r = json.loads(line)
        records[r["id"]] = r
checked = 0
images = 0
for split in ("train", "val", "test"):
    coco = COCO(os.path.join(root, "coco", "instances_" + split + ".json"))
    for image_id in coco.getImgIds():
        info = coco.loadImgs(image_id)[0]
        r = records[image_id]
        assert info["file_name"] == r["files"]["rgb"]["path"], info
        instance = np.array(Image.open(os.path.join(root, r["files"]["instance"]["path"])))
        assert instance.dtype == np.uint16 and instance.shape == (info["height"], info["width"]), (instance.dtype, instance.shape)
        ids = set(int(v) for v in np.unique(instance)) - {0}
        anns = coco.loadAnns(coco.getAnnIds(imgIds=[image_id]))
        assert sorted(a["instance_id"] for a in anns) == sorted(ids), (image_id, ids)
        for a in anns:
            rle = maskUtils.frPyObjects(a["segmentation"], info["height"], info["width"])
            m = maskUtils.decode(rle)
            truth = (instance == a["instance_id"]).astype(np.uint8)
            assert m.shape == truth.shape and (m == truth).all(), (image_id, a["instance_id"])
            assert (coco.annToMask(a) == truth).all(), (image_id, a["instance_id"])
            assert int(maskUtils.area(rle)) == a["area"] == int(truth.sum()), (image_id, a["instance_id"])
            assert [int(v) for v in maskUtils.toBbox(rle)] == a["bbox"], (maskUtils.toBbox(rle), a["bbox"])
            assert a["category_id"] in coco.cats and a["iscrowd"] == 0
            checked += 1
        images += 1
print(images, checked)
"#;
    let out = Command::new("python3").args(["-c", script, &p(&dir)]).output().unwrap();
    assert!(out.status.success(), "python: {}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(String::from_utf8_lossy(&out.stdout).lines().last().unwrap_or("").trim(), format!("24 {total}"));
    assert!(total > 0);
}

#[test]
fn coco_without_masks_is_refused_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("never");
    for with in ["coco", "depth,coco"] {
        let out = simgap(&["render", &corridor(), "--per-class", "1", "--size", "32x24", "--with", with, "--out", &p(&dir)]);
        assert!(!out.status.success(), "--with {with} should fail");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--with masks,coco"), "--with {with}: {err}");
        assert!(!dir.exists(), "--with {with} wrote output");
    }
    let out = simgap(&["render", &corridor(), "--with", "masks,cocoa", "--out", &p(&dir)]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--with cocoa: expected depth, normals, masks or coco"), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(!dir.exists());
}
