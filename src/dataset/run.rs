//! Rendering a training set: plans frames from the pose set, draws each frame's
//! randomisation, renders with one renderer per job, applies the sensor model, and
//! streams the files to the writer. Frame `i` depends only on `(seed, i)`, so shards,
//! resumed runs and any `--jobs` produce the same files.

use super::collide::Collider;
use super::manifest::{self, ClipRecord, Counts, PoseRecord, Record, Summary, Tally};
use std::collections::BTreeMap;
use std::io::Write;
use super::poses::PoseSet;
use super::randomize::{Profile, Randomizer};
use super::rng::frame_seed;
use super::writer::{self, Encoded, Format, Sink};
use super::{sensor, DatasetError, Shard};
use crate::render::{self, Outputs, Renderer, View};
use crate::scene::{CameraSpec, Intrinsics, Scene};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;

/// Frames a worker takes at a time (rendered as one batch, several in flight).
const CHUNK: u64 = 6;
/// Default largest tar shard (~1 GB).
pub const DEFAULT_TAR_BYTES: u64 = 1 << 30;

/// Which outputs besides RGB are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct Extras {
    /// `depth/` (EXR).
    pub depth: bool,
    /// `normals/` (PNG).
    pub normals: bool,
    /// `masks/` (semantic and instance 16-bit PNGs).
    pub masks: bool,
    /// `coco/instances_<split>.json`: COCO instance annotations made from the masks at the
    /// end of the run (needs `masks`; see [`super::coco`]). Left out of `run.json` when off,
    /// so the configuration of a dataset without it reads as before.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub coco: bool,
}

/// Everything that decides the content of a dataset (hashed into `run.json`).
#[derive(Debug, Clone, Serialize)]
pub struct RunConfig {
    /// simgap's version.
    pub simgap_version: &'static str,
    /// The scene file.
    pub scene: PathBuf,
    /// SHA-256 of the scene file.
    pub scene_sha256: String,
    /// The pose set.
    pub pose_set: PoseSet,
    /// The randomisation profile (`None`: none).
    pub profile: Option<Profile>,
    /// Dataset seed.
    pub seed: u64,
    /// Camera intrinsics every frame uses.
    pub intrinsics: Intrinsics,
    /// The camera's exposure (EV at ISO 100) before randomisation.
    pub exposure_ev100: f32,
    /// Outputs besides RGB.
    pub extras: Extras,
    /// Output layout.
    pub format: Format,
    /// Train/val/test fractions.
    pub splits: [f32; 3],
    /// MSAA samples of the RGB image.
    pub msaa: u32,
    /// Largest tar shard (webdataset).
    pub max_tar_bytes: u64,
}

/// A request to render a dataset.
pub struct Job<'a> {
    /// The loaded scene.
    pub scene: Scene,
    /// The scene file's text (hashed into the configuration).
    pub scene_text: &'a str,
    /// Pose set to render.
    pub pose_set: PoseSet,
    /// Randomisation profile.
    pub profile: Option<Profile>,
    /// Dataset seed.
    pub seed: u64,
    /// Image size override.
    pub size: Option<(u32, u32)>,
    /// Outputs besides RGB.
    pub extras: Extras,
    /// Layout.
    pub format: Format,
    /// Train/val/test fractions (sum 1).
    pub splits: [f32; 3],
    /// Which part of the frames this run renders.
    pub shard: Shard,
    /// Keep the complete frames already in `out` and render the rest.
    pub resume: bool,
    /// Render workers (each with its own device).
    pub jobs: usize,
    /// MSAA samples.
    pub msaa: u32,
    /// Largest tar shard.
    pub max_tar_bytes: u64,
    /// Adapter selector.
    pub adapter: Option<String>,
    /// Output folder (a sharded run writes into `out/shard-IIII-of-NNNN`).
    pub out: PathBuf,
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// The folder written.
    pub dir: PathBuf,
    /// Frames rendered by this run.
    pub rendered: u64,
    /// Frames kept from an earlier run.
    pub kept: u64,
    /// Counts of the whole folder.
    pub counts: Counts,
    /// Seconds spent.
    pub seconds: f64,
    /// Adapter name.
    pub adapter: String,
    /// The COCO files written (empty without `coco`).
    pub coco: Vec<super::coco::Written>,
}

/// The statement of the split rule written to `dataset.json`.
pub fn split_rule(set: &PoseSet, fractions: [f32; 3]) -> String {
    let unit = match &set.kind {
        super::poses::PoseSetKind::Junction(_) | super::poses::PoseSetKind::Walk(_) => "whole clips (traversals)".to_string(),
        super::poses::PoseSetKind::Explicit(rows) if rows.iter().any(|r| r.clip.is_some()) => "whole clips".to_string(),
        _ => format!("cells of a {} m grid of camera positions", set.split_cell),
    };
    format!("{unit} are assigned to train/val/test with probabilities {:?} by a hash of (seed, cell or clip), so no position cell and no clip is in two splits", fractions)
}

fn camera_of<'a>(scene: &'a Scene, set: &PoseSet) -> Result<&'a CameraSpec, DatasetError> {
    match &set.camera {
        None => Ok(&scene.cameras[scene.default_camera]),
        Some(name) => scene.camera(name).ok_or_else(|| DatasetError::Poses(format!("pose set `{}` names camera `{name}`, which the scene does not have", set.name))),
    }
}

/// One frame ready to render: its record (without files) and view and setup.
struct Planned {
    record: Record,
    view: View,
    setup: super::randomize::FrameSetup,
}

fn plan(id: u64, cfg: &RunConfig, collider: &Collider, randomizer: &Randomizer) -> Result<Planned, DatasetError> {
    let set = &cfg.pose_set;
    let fp = set.frame(cfg.seed, id, collider)?;
    // A clip's first frame anchors its per-clip draws (frames of a clip are consecutive).
    let clip = match &fp.clip {
        Some(c) if randomizer.profile().per_clip => Some((c.id, if c.index == 0 { fp.pose } else { set.frame(cfg.seed, id - c.index, collider)?.pose })),
        _ => None,
    };
    let setup = randomizer.draw(cfg.seed, id, fp.pose, clip);
    let view = View { pose: setup.pose, intrinsics: cfg.intrinsics, exposure_ev100: cfg.exposure_ev100 + setup.ev_offset };
    let (yaw, pitch, roll) = setup.pose.ypr_deg();
    let record = Record {
        id,
        key: format!("{id:07}"),
        class: fp.class,
        class_index: fp.class_index,
        split: set.split_of(cfg.seed, &fp.split_key, cfg.splits).to_string(),
        split_unit: fp.split_key,
        clip: fp.clip.map(|c| ClipRecord { id: c.id, index: c.index, name: c.name }),
        pose: PoseRecord { position: setup.pose.position.to_array(), quaternion_xyzw: setup.pose.rotation.to_array(), ypr_deg: [yaw, pitch, roll] },
        camera: serde_json::to_value(render::CameraRecord::new(cfg.intrinsics, setup.pose)).map_err(|e| DatasetError::Output(e.to_string()))?,
        exposure_ev100: view.exposure_ev100,
        pose_draws: fp.drawn,
        rejected_draws: fp.rejected,
        randomization: serde_json::to_value(&setup.draws).map_err(|e| DatasetError::Output(e.to_string()))?,
        frame_seed: frame_seed(cfg.seed, id),
        files: Default::default(),
        tar_end: None,
    };
    Ok(Planned { record, view, setup })
}

/// Encodes the outputs the configuration asks for.
fn encode(frame: &render::Frame, extras: Extras) -> Result<Vec<Encoded>, DatasetError> {
    let mut out = Vec::new();
    for (suffix, bytes) in frame.encode().map_err(|e| DatasetError::Output(format!("encoding a frame: {e}")))? {
        let output = match suffix {
            "png" => "rgb",
            "depth.exr" if extras.depth => "depth",
            "normals.png" if extras.normals => "normals",
            "semantic.png" if extras.masks => "semantic",
            "instance.png" if extras.masks => "instance",
            _ => continue,
        };
        out.push(Encoded { output, suffix, bytes });
    }
    Ok(out)
}

/// One worker: renders chunks of `pending` until none are left or `stop` is set.
#[allow(clippy::too_many_arguments)]
fn worker(scene: &Scene, cfg: &RunConfig, adapter: Option<&str>, used: &std::sync::Mutex<String>, pending: &[u64], next: &AtomicU64, stop: &AtomicBool, collider: &Collider, randomizer: &Randomizer, tx: mpsc::SyncSender<Result<(Record, Vec<Encoded>), DatasetError>>) {
    let run = || -> Result<(), DatasetError> {
        let gpu = render::device::open(adapter)?;
        *used.lock().unwrap_or_else(|p| p.into_inner()) = render::device::describe(&gpu.info);
        let mut renderer = Renderer::new(gpu, scene)?;
        renderer.set_msaa(cfg.msaa)?;
        // Ambient occlusion is computed from depth and normals, rendered for it when asked.
        let occluder = randomizer.profile().occlusion.is_some().then(|| render::occlusion::Occluder::new(&cfg.intrinsics));
        let occluded = occluder.is_some();
        let outputs = Outputs { depth: cfg.extras.depth || occluded, normals: cfg.extras.normals || occluded, ids: cfg.extras.masks };
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(());
            }
            let start = next.fetch_add(CHUNK, Ordering::Relaxed);
            if start >= pending.len() as u64 {
                return Ok(());
            }
            let ids = &pending[start as usize..(start + CHUNK).min(pending.len() as u64) as usize];
            let planned = ids.iter().map(|id| plan(*id, cfg, collider, randomizer)).collect::<Result<Vec<_>, _>>()?;
            renderer.render_each(
                planned.len(),
                outputs,
                |r, i| {
                    let s = &planned[i].setup;
                    r.set_lighting(s.lighting.clone());
                    r.set_materials(&s.materials)?;
                    r.set_extra_elements(&s.extras)?;
                    Ok::<_, DatasetError>(planned[i].view)
                },
                |i, mut frame| {
                    if let (Some(o), Some(occluder)) = (&planned[i].setup.draws.occlusion, &occluder) {
                        occluder.apply(&mut frame, o.strength, o.radius_m);
                        frame.depth = frame.depth.filter(|_| cfg.extras.depth);
                        frame.normals = frame.normals.filter(|_| cfg.extras.normals);
                    }
                    if let Some(params) = &planned[i].setup.draws.sensor {
                        sensor::apply(params, frame.width, frame.height, &mut frame.rgb).map_err(DatasetError::Output)?;
                    }
                    let files = encode(&frame, cfg.extras)?;
                    tx.send(Ok((planned[i].record.clone(), files))).map_err(|_| DatasetError::Output("the writer stopped".into()))
                },
            )?;
        }
    };
    if let Err(e) = run() {
        let _ = tx.send(Err(e));
    }
}

fn config_json(cfg: &RunConfig) -> Result<serde_json::Value, DatasetError> {
    serde_json::to_value(cfg).map_err(|e| DatasetError::Output(e.to_string()))
}

/// Prepares `out` for a run: checks an earlier run's configuration and keeps its
/// complete frames (rewriting the manifest without the rest).
fn prepare_dir(dir: &Path, config: &serde_json::Value, resume: bool) -> Result<Vec<Record>, DatasetError> {
    std::fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
    let run_path = dir.join(manifest::RUN);
    let config_text = serde_json::to_string_pretty(config).map_err(|e| DatasetError::Output(e.to_string()))?;
    match std::fs::read_to_string(&run_path) {
        Ok(existing) => {
            if !resume {
                return Err(DatasetError::Output(format!("{} already holds a dataset; pass --resume to finish it, or choose another --out", dir.display())));
            }
            if existing.trim() != config_text.trim() {
                return Err(DatasetError::Output(format!("{} was made with a different configuration (scene, pose set, profile, seed, size, outputs or format differ; see {}); use another --out", dir.display(), run_path.display())));
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let busy = std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))?.next().is_some();
            if busy {
                return Err(DatasetError::Output(format!("{} is not empty and holds no simgap dataset; choose an empty or new --out", dir.display())));
            }
            write_atomic_text(&run_path, &config_text)?;
        }
        Err(e) => return Err(DatasetError::io(&run_path, e)),
    }
    let manifest_path = dir.join(manifest::MANIFEST);
    let mut kept: Vec<Record> = manifest::read(&manifest_path)?.into_iter().filter(|r| writer::is_complete(dir, r)).collect();
    kept.sort_by_key(|r| r.id);
    kept.dedup_by_key(|r| r.id);
    write_manifest(dir, &kept)?;
    Ok(kept)
}

/// Writes `text` to `path` atomically, as a dataset error naming the file.
pub(super) fn write_atomic_text(path: &Path, text: &str) -> Result<(), DatasetError> {
    crate::render::frame::write_atomic(path, |f| std::io::Write::write_all(f, text.as_bytes())).map_err(|e| DatasetError::io(path, e))
}

/// Writes `records` as the manifest (atomically), one line each, sorted by id.
pub fn write_manifest(dir: &Path, records: &[Record]) -> Result<(), DatasetError> {
    let mut text = String::new();
    for r in records {
        text += &serde_json::to_string(r).map_err(|e| DatasetError::Output(e.to_string()))?;
        text.push('\n');
    }
    write_atomic_text(&dir.join(manifest::MANIFEST), &text)
}

/// The manifest holds two id-sorted runs: the `kept` records of an earlier run, then the
/// new ones. Merges them into one sorted file (streaming both, so memory stays flat) and
/// counts the records.
fn finish_manifest(dir: &Path, kept: usize) -> Result<Counts, DatasetError> {
    let path = dir.join(manifest::MANIFEST);
    let mut tally = Tally::default();
    let mut earlier = manifest::stream(&path)?.take(kept).peekable();
    let mut later = manifest::stream(&path)?.skip(kept).peekable();
    let tmp = dir.join(".manifest.jsonl.sorting");
    let mut out = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(|e| DatasetError::io(&tmp, e))?);
    loop {
        let take_earlier = match (earlier.peek(), later.peek()) {
            (None, None) => break,
            (Some(Ok(a)), Some(Ok(b))) => a.id < b.id,
            (Some(_), None) => true,
            (None, Some(_)) => false,
            (Some(Err(_)), _) => true,
            (_, Some(Err(_))) => false,
        };
        let record = if take_earlier { earlier.next() } else { later.next() }.expect("peeked")?;
        tally.add(&record);
        let mut line = serde_json::to_vec(&record).map_err(|e| DatasetError::Output(e.to_string()))?;
        line.push(b'\n');
        out.write_all(&line).map_err(|e| DatasetError::io(&tmp, e))?;
    }
    out.into_inner().map_err(|e| DatasetError::io(&tmp, e.into_error()))?.sync_data().map_err(|e| DatasetError::io(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| DatasetError::io(&path, e))?;
    Ok(tally.finish())
}

/// Writes `dataset.json`.
pub fn write_summary(dir: &Path, counts: Counts, config: serde_json::Value, split_rule: String, shards: u32) -> Result<Counts, DatasetError> {
    let summary = Summary { counts: counts.clone(), config, split_rule, shards };
    write_atomic_text(&dir.join(manifest::SUMMARY), &serde_json::to_string_pretty(&summary).map_err(|e| DatasetError::Output(e.to_string()))?)?;
    Ok(counts)
}

/// Renders the frames of `job`'s shard into its folder. `progress(done, total)` is called
/// after each frame is written.
pub fn render(job: Job, mut progress: impl FnMut(u64, u64)) -> Result<Outcome, DatasetError> {
    let started = std::time::Instant::now();
    let mut scene = job.scene;
    let camera = camera_of(&scene, &job.pose_set)?.clone();
    let intrinsics = match job.size {
        Some((w, h)) => camera.intrinsics.resized(w, h),
        None => camera.intrinsics,
    };
    let randomizer = Randomizer::new(&mut scene, job.profile.clone().unwrap_or_default())?;
    let cfg = RunConfig {
        simgap_version: env!("CARGO_PKG_VERSION"),
        scene: scene.source.clone(),
        scene_sha256: manifest::sha256_hex(job.scene_text.as_bytes()),
        pose_set: job.pose_set.mounted(camera.mount),
        profile: job.profile,
        seed: job.seed,
        intrinsics,
        exposure_ev100: camera.exposure_ev100,
        extras: job.extras,
        format: job.format,
        splits: job.splits,
        msaa: job.msaa,
        max_tar_bytes: job.max_tar_bytes,
    };
    if cfg.extras.coco && !cfg.extras.masks {
        return Err(DatasetError::Output("COCO annotations are made from the instance and semantic masks: ask for the masks too".into()));
    }
    let config = config_json(&cfg)?;
    let dir = if job.shard.count > 1 { job.out.join(job.shard.folder()) } else { job.out.clone() };
    let kept = prepare_dir(&dir, &config, job.resume)?;
    if cfg.extras.masks {
        let table = serde_json::to_string_pretty(&manifest::instances(&scene)).map_err(|e| DatasetError::Output(e.to_string()))?;
        write_atomic_text(&dir.join(manifest::INSTANCES), &table)?;
    }
    let range = job.shard.range(cfg.pose_set.len());
    let done: std::collections::HashSet<u64> = kept.iter().map(|r| r.id).collect();
    let pending: Vec<u64> = range.clone().filter(|i| !done.contains(i)).collect();
    let total = range.end - range.start;
    let mut sink = Sink::new(cfg.format, &dir, cfg.max_tar_bytes, &kept)?;
    let collider = Collider::new(&scene);
    let jobs = job.jobs.clamp(1, 64);
    let next = AtomicU64::new(0);
    let stop = AtomicBool::new(false);
    let (tx, rx) = mpsc::sync_channel(2 * jobs * CHUNK as usize);
    let mut written = 0u64;
    let adapter = std::sync::Mutex::new(String::new());
    let result = std::thread::scope(|s| -> Result<(), DatasetError> {
        for _ in 0..jobs {
            let tx = tx.clone();
            let (scene, cfg, pending, next, stop, collider, randomizer, used) = (&scene, &cfg, &pending, &next, &stop, &collider, &randomizer, &adapter);
            let selector = job.adapter.as_deref();
            s.spawn(move || worker(scene, cfg, selector, used, pending, next, stop, collider, randomizer, tx));
        }
        drop(tx);
        progress(kept.len() as u64, total);
        // Frames are written in id order: workers finish chunks out of order, so early
        // arrivals wait here (at most a few chunks per worker). The manifest and the tars
        // then grow in id order, and a kill loses only frames not yet written.
        let mut waiting: BTreeMap<u64, (Record, Vec<Encoded>)> = BTreeMap::new();
        let mut order = pending.iter().copied().peekable();
        for msg in rx {
            let step = msg.and_then(|(record, files)| {
                waiting.insert(record.id, (record, files));
                while let Some((record, files)) = order.peek().and_then(|id| waiting.remove(id)) {
                    order.next();
                    sink.write(record, files)?;
                    written += 1;
                    progress(kept.len() as u64 + written, total);
                }
                Ok(())
            });
            if let Err(e) = step {
                stop.store(true, Ordering::Relaxed);
                return Err(e);
            }
        }
        Ok(())
    });
    result?;
    sink.finish()?;
    if written < pending.len() as u64 {
        return Err(DatasetError::Output(format!("{} of {} frames were rendered; the workers stopped early", written, pending.len())));
    }
    let counts = finish_manifest(&dir, kept.len())?;
    // From the masks on disk, after every frame and before dataset.json marks the folder
    // finished: the annotations cover exactly the kept and the new frames.
    let coco = if cfg.extras.coco { super::coco::write(&dir)? } else { Vec::new() };
    write_summary(&dir, counts.clone(), config, split_rule(&cfg.pose_set, cfg.splits), 1)?;
    Ok(Outcome { dir, rendered: written, kept: kept.len() as u64, counts, seconds: started.elapsed().as_secs_f64(), adapter: adapter.into_inner().unwrap_or_else(|p| p.into_inner()), coco })
}
