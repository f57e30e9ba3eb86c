//! The junction experiment's two throughputs on this machine: clips rendered per second
//! (a 3-way and a 4-way junction of the set, every route twice, 8-frame clips at 64 × 48,
//! the `day_and_night` profile, through the dataset writer as the workbench renders them)
//! and clip pairs trained per second (Siamese training of the BiLSTM and the mLSTM,
//! hidden 250, on seeded random 8 × 64 frame features — the CI encoder's width — batches
//! of 32 pairs, 2 epochs over 512 pairs; the BiLSTM on 12-frame clips too, the paper-scale
//! run's length).
//!
//! `XDG_RUNTIME_DIR=/tmp cargo bench --bench junctions` (figures recorded in BENCHMARKS.md).

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::Rng;
use simgap::dataset::pairs::{sample, ClipMeta};
use simgap::dataset::{self, config, Extras, Format, Job, Shard};
use simgap::model::bilstm::BiLstm;
use simgap::model::temporal::{ClipEncoder, MlstmClip};
use simgap::train::clips::{init_seeded, train, trainable, Plan, SiameseConfig};
use simgap::workbench::junctions::set::{scene_text, Junction};
use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

fn render(dir: &Path) -> (f64, u64) {
    let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/junction_set.toml"));
    let base = std::fs::read_to_string(path).unwrap();
    let (mut seconds, mut clips) = (0.0, 0);
    for (k, (arms, arms_deg)) in [(3u32, vec![85.0, 160.0, 272.0]), (4, vec![6.0, 95.0, 182.0, 268.0])].into_iter().enumerate() {
        let j = Junction { name: format!("j{k}"), split: "train".into(), arms, arms_deg, lanes: 2, lane_width: 3.3, sidewalk_width: 3.5, building_height: [8.0, 24.0], traffic_lights: true, seed: 11 + k as u64 };
        let text = scene_text(&base, "drives", &j, 8, 2, [0.7, 1.0]).unwrap();
        let scene = simgap::scene::load_str(&text, path).unwrap();
        let cfg = config::parse(&text, path).unwrap();
        let set = cfg.pose_sets.iter().find(|s| s.name == "drives").unwrap().clone();
        let profile = cfg.profiles.iter().find(|p| p.name == "day_and_night").cloned();
        clips += set.clip_count().unwrap();
        let job = Job { scene, scene_text: &text, pose_set: set, profile, seed: 1, size: Some((64, 48)), extras: Extras::default(), format: Format::Folder, splits: [0.8, 0.1, 0.1], shard: Shard::ALL, resume: false, jobs: 1, msaa: 1, max_tar_bytes: dataset::run::DEFAULT_TAR_BYTES, adapter: None, out: dir.join(&j.name) };
        let t = Instant::now();
        dataset::render(job, |_, _| {}).unwrap();
        seconds += t.elapsed().as_secs_f64();
    }
    (seconds, clips)
}

fn pairs_per_second(kind: &str, frames: usize) -> f64 {
    let mut rng = simgap::dataset::rng::stream(5, 0, "bench-clips");
    let (mut meta, mut data) = (Vec::new(), HashMap::new());
    for id in 0..128u64 {
        let v: Vec<f32> = (0..frames * 64).map(|_| rng.random_range(-1.0..1.0)).collect();
        data.insert(id, Tensor::from_vec(v, (frames, 64), &Device::Cpu).unwrap());
        meta.push(ClipMeta { id, junction: (id % 8) as usize, route: (0, 1), split: "train".into() });
    }
    let pairs: Vec<_> = sample(&meta, 1.0, Some(256), 1).unwrap();
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    let net: Box<dyn ClipEncoder> = if kind == "bilstm" { Box::new(BiLstm::new(vb, 64, 250).unwrap()) } else { Box::new(MlstmClip::new(vb, 64, 250).unwrap()) };
    init_seeded(&map, 1).unwrap();
    let config = SiameseConfig { epochs: 2, batch: 32, ..SiameseConfig::default() };
    let t = Instant::now();
    train(net.as_ref(), trainable(&map), &data, &Plan::Shuffled(&pairs), &config).unwrap();
    (pairs.len() * config.epochs) as f64 / t.elapsed().as_secs_f64()
}

fn main() {
    let dir = tempfile::tempdir().unwrap();
    let (seconds, clips) = render(dir.path());
    println!("{{\"what\":\"render junction clips (64x48, 8 frames, day_and_night)\",\"clips\":{clips},\"seconds\":{seconds:.2},\"clips_per_s\":{:.2}}}", clips as f64 / seconds);
    for (kind, frames) in [("bilstm", 8), ("mlstm", 8), ("bilstm", 12)] {
        println!("{{\"what\":\"Siamese training, {kind} hidden 250, T {frames}, F 64, batch 32\",\"pairs_per_s\":{:.0}}}", pairs_per_second(kind, frames));
    }
}
