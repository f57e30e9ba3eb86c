//! The junction experiment end to end on a tiny set: six 3-way junctions (two per split),
//! one traversal of each route, 3-frame clips at 32 × 24; every stage runs and then is
//! cached, Table I holds the hand-counted pairs, the report holds every table and figure,
//! clips keep their lighting from frame to frame, and bad experiment files are refused.

use simgap::workbench::junctions::{self, experiment::JunctionsExperiment, JunctionResults, JunctionStage};
use std::path::Path;

fn experiment(dir: &Path, extra: &str) -> std::path::PathBuf {
    let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/junction_set.toml");
    let text = format!(
        r#"[experiment]
name = "tiny-junctions"
kind = "junctions"

[junctions]
scene = "{}"
pose_set = "drives"
splits = [2, 2, 2]
four_way = 0.0
lanes = [1, 1]
seed = 3

[render]
size = [32, 24]
frames = 3
traversals = 1
seed = 2

[[lighting]]
name = "day and night"
profile = "day_and_night"

[encoder]
model = "resnet-micro"
size = 32
epochs = 1
batch = 8

[temporal]
models = ["bilstm", "mlstm"]
hidden = 8
epochs = 2
batch = 16
spread_seeds = [5]

[baseline]
frame_pairs = 40
epochs = 1
hidden = 16
width = 8

[[gates]]
lighting = "day and night"
scenario = "all"
method = "bilstm"
metric = "auc"
min = 0.0

[[gates]]
lighting = "day and night"
scenario = "all"
method = "siamese-cnn"
metric = "accuracy"
min = 1.01
{extra}"#,
        scene.display()
    );
    let path = dir.join("tiny.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn run(exp: &JunctionsExperiment, out: &Path) -> (JunctionResults, Vec<String>) {
    let mut log = Vec::new();
    let r = junctions::run(exp, out, None, |l| log.push(l)).unwrap();
    (r, log)
}

#[test]
fn a_tiny_junction_experiment_runs_every_stage_and_reports_every_table() {
    let dir = tempfile::tempdir().unwrap();
    let path = experiment(dir.path(), "[end_to_end]\nmodels = [\"bilstm\"]\nepochs = 1\nbatch = 64\n");
    let exp = JunctionsExperiment::load(&path).unwrap();
    let out = dir.path().join("out");
    let (r, log) = run(&exp, &out);
    assert_eq!(r.junctions.len(), 6);
    assert!(r.junctions.iter().all(|j| j.arms == 3 && j.lanes == 1));
    let l = &r.lighting[0];
    // 6 routes of a 3-way junction × 1 traversal = 6 clips of 3 frames per junction.
    assert_eq!((l.clips, l.frames), (36, 108));
    // Table I by hand: per split 12 clips; positives 2 × C(6, 2) = 30, of which 2 × 6
    // share an arm driven the same way (3 share the approach, 3 the exit); negatives at
    // ratio 1 from the C(12, 2) − 30 = 36 there are: 30.
    let (scenario, all) = &l.table1[0];
    assert_eq!(scenario.name(), "all");
    for split in ["train", "val", "test"] {
        let c = all[split];
        assert_eq!((c.clips, c.positives, c.positives_overlapping, c.negatives), (12, 30, 12, 30), "{split}");
    }
    // The overlap scenario keeps only overlapping positives (those whose views overlap
    // enough too) and every negative.
    let overlap = &l.table1[1].1;
    assert!(overlap["test"].positives <= 12 && overlap["test"].negatives == 30);
    // Table II: both clip models, the BiLSTM trained end to end with the encoder, and the
    // baseline on both scenarios; the test pairs of a row are all counted; the fixed θ
    // only for the clip models.
    assert_eq!(l.rows.iter().map(|r| r.method.as_str()).collect::<Vec<_>>(), ["bilstm", "bilstm-e2e", "mlstm", "siamese-cnn"].repeat(2));
    for row in &l.rows {
        let c = row.validated.counts;
        let scenario_test = &l.table1[usize::from(row.scenario.name() == "overlap")].1["test"];
        assert_eq!(c.true_positive + c.false_negative, scenario_test.positives, "{}", row.method);
        assert_eq!(c.true_negative + c.false_positive, scenario_test.negatives, "{}", row.method);
        assert_eq!(row.fixed.is_some(), row.method != "siamese-cnn");
        assert!((0.0..=1.0).contains(&row.auc) && !row.roc.is_empty());
        let hist = row.histogram.positives.iter().sum::<usize>() + row.histogram.negatives.iter().sum::<usize>();
        assert_eq!(hist, scenario_test.positives + scenario_test.negatives);
    }
    // Relations of the test positives (all scenario): 3-way routes pair as 3 reversed,
    // 6 shared-arm and 6 opposite-arm pairs per junction.
    let rel: Vec<(String, usize)> = l.rows[0].relations.iter().map(|(r, n, _)| (serde_json::to_string(r).unwrap(), *n)).collect();
    assert_eq!(rel, [("\"reversed\"".to_string(), 6), ("\"shared_arm\"".to_string(), 12), ("\"opposite_arm\"".to_string(), 12)]);
    assert_eq!(l.retrieval.iter().map(|(m, _)| m.as_str()).collect::<Vec<_>>(), ["bilstm", "bilstm-e2e", "mlstm", "siamese-cnn"]);
    // End to end: the tuned encoder is saved beside the clip model, and its distances are
    // not the greedy model's.
    assert!(out.join("temporal-day-and-night/all-bilstm-e2e/encoder.safetensors").exists());
    assert_ne!(l.rows[1].roc, l.rows[0].roc);
    assert_eq!(l.rows[1].losses.len(), 1);
    // The spread: each greedy clip model's row holds its seed 0 figures and seed 5's.
    for row in l.rows.iter().filter(|r| r.method != "siamese-cnn" && !r.method.ends_with("-e2e")) {
        assert_eq!(row.spread.iter().map(|f| f.seed).collect::<Vec<_>>(), [0, 5]);
        assert_eq!(row.spread[0].auc, row.auc);
    }
    // Gates: the reachable one passes, the impossible one fails.
    assert_eq!(r.gates.iter().map(|g| g.3).collect::<Vec<_>>(), [true, false]);
    // The report holds every table and figure.
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    for heading in ["## Junction set", "### Table I", "### Table II", "### Spread over the clip models' seeds", "### Recall per route relation", "### Clip retrieval", "published Table II", "70.95", "## Gates"] {
        assert!(md.contains(heading), "report.md lacks {heading}");
    }
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("ROC") && html.contains("distance histogram") && html.contains("data:image/png") && html.contains("<polyline"), "report.html lacks a figure");
    let back: JunctionResults = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(junctions::report::markdown(&back), md);
    assert!(log.iter().any(|l| l.contains("running")));
    // A clip keeps its lighting from frame to frame (per-clip draws); clips differ.
    let manifest = std::fs::read_to_string(out.join("render-day-and-night/j00/data/manifest.jsonl")).unwrap();
    let records: Vec<serde_json::Value> = manifest.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let lighting = |k: usize| records[k]["randomization"]["lighting"].clone();
    let clip = |k: usize| records[k]["clip"]["id"].as_u64().unwrap();
    for k in 1..records.len() {
        if clip(k) == clip(k - 1) {
            assert_eq!(lighting(k), lighting(k - 1), "frame {k}");
            assert_ne!(records[k]["randomization"]["camera"], records[k - 1]["randomization"]["camera"], "camera jitter stays per frame");
        }
    }
    assert!((1..records.len()).any(|k| lighting(k) != lighting(0)));
    // A clip runs from before the junction to after it: 24 m out, 24 m out.
    let at = |k: usize| { let p = &records[k]["pose"]["position"]; (p[0].as_f64().unwrap().powi(2) + p[2].as_f64().unwrap().powi(2)).sqrt() };
    assert!((at(0) - 24.0).abs() < 1.5 && (at(2) - 24.0).abs() < 1.5 && at(1) < 8.0, "{} {} {}", at(0), at(1), at(2));
    let first_weights: std::collections::HashMap<&str, Vec<u8>> = ["all-bilstm-e2e/encoder.safetensors", "all-bilstm-e2e/weights.safetensors"]
        .into_iter()
        .map(|name| (name, std::fs::read(out.join("temporal-day-and-night").join(name)).unwrap()))
        .collect();
    // A rerun finds every stage cached and gives the same figures.
    let (again, log) = run(&exp, &out);
    assert!(log.iter().all(|l| !l.contains(": running")), "{log:?}");
    assert_eq!(again.lighting, r.lighting);
    // `--from temporal` retrains the clip models and the baseline only.
    let mut log = Vec::new();
    let retrained = junctions::run(&exp, &out, Some(JunctionStage::Temporal), |l| log.push(l)).unwrap();
    let ran: Vec<&String> = log.iter().filter(|l| l.ends_with(": running")).collect();
    // Two clip models × two scenarios × two seeds, the BiLSTM end to end per scenario,
    // and the baseline.
    assert!(ran.iter().all(|l| l.contains("train bilstm") || l.contains("train mlstm") || l.contains("Siamese-CNN")) && ran.len() == 11, "{ran:?}");
    // Trained again from the same seeds, every model (the encoder tuned end to end too)
    // gives the same figures bit for bit: only the measured throughput may differ.
    assert_eq!(retrained.lighting.len(), r.lighting.len());
    for (again, first) in retrained.lighting.iter().zip(&r.lighting) {
        assert_eq!(again.rows, first.rows);
        assert_eq!(again.retrieval, first.retrieval);
        assert_eq!(again.samples, first.samples);
    }
    for name in ["all-bilstm-e2e/encoder.safetensors", "all-bilstm-e2e/weights.safetensors"] {
        let file = out.join("temporal-day-and-night").join(name);
        assert_eq!(std::fs::read(&file).unwrap(), first_weights[name], "{}", file.display());
    }
    // Early stopping on validation (and weight decay): the clip models train again, each
    // greedy row names the epoch it kept — the best of its reported validation AUCs — and
    // the report says so; renders, encoder and features stay cached.
    let text = std::fs::read_to_string(&path).unwrap().replace("spread_seeds = [5]", "spread_seeds = [5]\nselect = \"validation\"\nweight_decay = 0.01");
    std::fs::write(&path, text).unwrap();
    let (selected, log) = run(&JunctionsExperiment::load(&path).unwrap(), &out);
    let ran: Vec<&String> = log.iter().filter(|l| l.ends_with(": running")).collect();
    assert!(ran.iter().all(|l| l.contains("train bilstm") || l.contains("train mlstm")) && ran.len() == 10, "{ran:?}");
    for row in &selected.lighting[0].rows {
        match row.method.as_str() {
            "bilstm" | "mlstm" => {
                let k = row.kept.as_ref().unwrap_or_else(|| panic!("{}: no kept epoch", row.method));
                assert_eq!(k.val_auc.len(), 2);
                assert!(k.val_auc.iter().all(|a| *a <= k.val_auc[k.epoch - 1]) && k.val_auc[..k.epoch - 1].iter().all(|a| *a < k.val_auc[k.epoch - 1]), "{k:?}");
            }
            _ => assert!(row.kept.is_none(), "{}", row.method),
        }
    }
    assert!(junctions::report::markdown(&selected).contains("Epochs kept on validation"));
    // `spread_models` limits the spread seeds to the models it names: the runs it keeps
    // are cached (it is not in any stage's hash), the mLSTM rows lose their seed-5 figures.
    let text = std::fs::read_to_string(&path).unwrap().replace("spread_seeds = [5]", "spread_seeds = [5]\nspread_models = [\"bilstm\"]");
    std::fs::write(&path, text).unwrap();
    let (narrowed, log) = run(&JunctionsExperiment::load(&path).unwrap(), &out);
    assert!(log.iter().all(|l| !l.contains(": running")), "{log:?}");
    for (row, before) in narrowed.lighting[0].rows.iter().zip(&selected.lighting[0].rows) {
        let seeds: Vec<u64> = row.spread.iter().map(|f| f.seed).collect();
        match row.method.as_str() {
            "bilstm" => assert_eq!((seeds, &row.spread), (vec![0, 5], &before.spread)),
            "mlstm" => assert_eq!((seeds, &row.spread[0]), (vec![0], &before.spread[0])),
            _ => assert!(row.spread.is_empty(), "{}", row.method),
        }
    }
    // A contrastive term on the frame encoder: it trains from a manifest whose frames carry
    // their poses, each junction moved 10 km along x so that no radius below that joins two of them;
    // the encoder and everything after it run again, the renders stay cached.
    let text = std::fs::read_to_string(&path).unwrap().replace("batch = 8\n", "batch = 8\ncontrastive = { weight = 0.5, temperature = 0.1, radius_m = 5.0 }\n");
    std::fs::write(&path, text).unwrap();
    let (_, log) = run(&JunctionsExperiment::load(&path).unwrap(), &out);
    assert!(log.iter().any(|l| l == "train frame encoder (day and night): running") && log.iter().all(|l| !(l.starts_with("render") && l.ends_with("running"))), "{log:?}");
    let manifest = std::fs::read_to_string(out.join("encoder-day-and-night/data/manifest.jsonl")).unwrap();
    let records: Vec<serde_json::Value> = manifest.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let train_frames = records.iter().filter(|r| r["split"] == "train").count();
    assert!(train_frames > 0 && train_frames < records.len(), "both splits: {train_frames} of {}", records.len());
    for r in &records {
        let (x, z) = (r["pose"]["position"][0].as_f64().unwrap(), r["pose"]["position"][2].as_f64().unwrap());
        let junction: f64 = r["class"].as_str().unwrap().trim_start_matches('j').parse().unwrap();
        assert!((x - 10_000.0 * junction).abs() < 60.0 && z.abs() < 60.0, "{r}");
        assert!(std::path::Path::new(r["files"]["rgb"]["path"].as_str().unwrap()).is_file(), "{r}");
    }
}

#[test]
fn bad_junction_experiments_are_refused_with_the_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let path = experiment(dir.path(), "");
    let text = std::fs::read_to_string(&path).unwrap();
    for (from, to, wanted) in [
        ("models = [\"bilstm\", \"mlstm\"]", "models = [\"gru\"]", "unknown model `gru`"),
        ("splits = [2, 2, 2]", "splits = [2, 0, 2]", "at least one junction per split"),
        ("metric = \"auc\"", "metric = \"speed\"", "metric one of"),
        ("frames = 3", "frames = 1", "frames ≥ 2"),
        ("seed = 3", "seed = 3\nlanes_typo = 1", "unknown field `lanes_typo`"),
        ("seed = 3", "seed = 3\narm_jitter_deg = 30", "arm_jitter_deg 30 (0 to 14)"),
        ("min = 1.01", "min = 1.01\n[end_to_end]\nmodels = [\"gru\"]", "end_to_end.models: `gru` is not one of temporal.models"),
        ("min = 1.01", "min = 1.01\n[end_to_end]\ngroups = { junctions = 1, clips = 4 }", "end_to_end.groups: at least 2 junctions and 2 clips of each a step, not 1 and 4"),
        ("spread_seeds = [5]", "spread_seeds = [5]\npositive_weight = 2.0\n[end_to_end]\ngroups = { junctions = 2, clips = 2 }", "it does not take [temporal] positive_weight"),
        ("min = 1.01", "min = 1.01\n[end_to_end]\nencoder_lr = 0.0", "end_to_end: epochs, batch, lr and encoder_lr must be positive"),
        ("method = \"bilstm\"", "method = \"mlstm-e2e\"", "method a temporal model"),
        ("spread_seeds = [5]", "spread_seeds = [5]\nweight_decay = -0.1", "temporal.weight_decay: -0.1 is not in [0, 1)"),
        ("spread_seeds = [5]", "spread_seeds = [5]\nselect = \"best\"", "unknown variant `best`"),
        ("spread_seeds = [5]", "spread_seeds = [5]\nspread_models = [\"gru\"]", "temporal.spread_models: `gru` is not one of temporal.models"),
        ("batch = 8\n", "batch = 8\ncontrastive = { weight = 1.0, temperature = 0.0, radius_m = 5.0 }\n", "encoder.contrastive.temperature = 0: needs a temperature > 0"),
    ] {
        std::fs::write(&path, text.replace(from, to)).unwrap();
        let err = JunctionsExperiment::load(&path).unwrap_err().to_string();
        assert!(err.contains("tiny.toml") && err.contains(wanted), "{to}: {err}");
    }
    // A junction file is not read as a corridor experiment, and the kind is checked.
    std::fs::write(&path, &text).unwrap();
    assert_eq!(simgap::workbench::experiment::Header::kind_of(&path).unwrap(), "junctions");
    std::fs::write(&path, text.replace("kind = \"junctions\"", "kind = \"tunnels\"")).unwrap();
    assert!(simgap::workbench::experiment::Header::kind_of(&path).unwrap_err().to_string().contains("the kinds are"));
}

#[test]
fn real_clips_are_verified_and_retrieved_with_the_rendered_models() {
    let dir = tempfile::tempdir().unwrap();
    let real = dir.path().join("real");
    for (clip, v) in [("a1", 10u8), ("a2", 20), ("b1", 200), ("b2", 210)] {
        std::fs::create_dir_all(real.join(clip)).unwrap();
        for k in 0..3u8 {
            image::RgbImage::from_pixel(32, 24, image::Rgb([v, v.wrapping_add(k * 5), 255 - v])).save(real.join(clip).join(format!("{k}.png"))).unwrap();
        }
    }
    std::fs::write(real.join("b2/1.png"), b"broken").unwrap();
    std::fs::write(real.join("clips.csv"), "clip,junction,approach,exit\na1,A,0,1\na2,A,1,0\nb1,B,,\nb2,B,,\n").unwrap();
    // A corrupt frame fails the run before anything is rendered, naming the file ...
    let exp = JunctionsExperiment::load(&experiment(dir.path(), "[real_clips]\ndata = \"real\"\n")).unwrap();
    let out = dir.path().join("out");
    let err = junctions::run(&exp, &out, None, |_| {}).unwrap_err().to_string();
    assert!(err.contains("b2/1.png") && err.contains("cannot decode"), "{err}");
    assert!(!out.join("render-day-and-night").exists());
    // ... or, with skip_corrupt, is left out and listed.
    // The BiLSTM trained end to end (in steps of both train junctions' 3 clips, its epoch
    // kept on validation) is measured on the real clips too, with its own encoder.
    let exp = JunctionsExperiment::load(&experiment(dir.path(), "[real_clips]\ndata = \"real\"\nskip_corrupt = true\n[end_to_end]\nmodels = [\"bilstm\"]\nepochs = 2\ngroups = { junctions = 2, clips = 3 }\nselect = \"validation\"\n")).unwrap();
    let r = junctions::run(&exp, &out, None, |_| {}).unwrap();
    let e2e: Vec<_> = r.lighting[0].rows.iter().filter(|r| r.method == "bilstm-e2e").collect();
    assert_eq!(e2e.len(), 2, "both scenarios");
    for row in e2e {
        let kept = row.kept.as_ref().expect("the e2e row names its kept epoch");
        assert_eq!(kept.val_auc.len(), 2);
        assert!(kept.val_auc.iter().all(|a| (0.0..=1.0).contains(a)));
        // The kept epoch is the best-scoring one, the earliest of ties.
        let best = kept.val_auc.iter().cloned().fold(f64::MIN, f64::max);
        assert_eq!(kept.epoch, 1 + kept.val_auc.iter().position(|a| *a == best).unwrap());
    }
    // Batch statistics (the default) move the encoder's running statistics; with
    // `running_statistics` they stay the greedy encoder's bit for bit while its weights and
    // batch-norm affines still train, and the slower encoder_lr moves its weights less.
    let tensors = |p: &std::path::Path| candle_core::safetensors::load(p, &candle_core::Device::Cpu).unwrap();
    let greedy = tensors(&out.join("encoder-day-and-night/run/last.safetensors"));
    let tuned_file = out.join("temporal-day-and-night/all-bilstm-e2e/encoder.safetensors");
    let moved = |a: &std::collections::HashMap<String, candle_core::Tensor>, name: &str| -> f32 {
        (&a[name] - &greedy[name]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
    };
    let batch_stats = tensors(&tuned_file);
    assert!(moved(&batch_stats, "bn1.running_mean") > 0.0, "batch statistics update the running mean");
    let with_running = |extra: &str| {
        let exp = JunctionsExperiment::load(&experiment(dir.path(), &format!("[real_clips]\ndata = \"real\"\nskip_corrupt = true\n[end_to_end]\nmodels = [\"bilstm\"]\nepochs = 2\ngroups = {{ junctions = 2, clips = 3 }}\nselect = \"validation\"\nrunning_statistics = true\n{extra}"))).unwrap();
        junctions::run(&exp, &out, None, |_| {}).unwrap();
        tensors(&tuned_file)
    };
    let running = with_running("");
    for name in greedy.keys().filter(|n| n.contains("running_")) {
        assert_eq!(moved(&running, name), 0.0, "{name} stays the greedy encoder's");
    }
    let slower = with_running("encoder_lr = 1e-6\n");
    for name in ["conv1.weight", "bn1.weight"] {
        assert!(moved(&running, name) > 0.0, "{name} trains");
        assert!(moved(&slower, name) < moved(&running, name), "{name}: a slower encoder_lr moves it less");
    }
    let real = r.lighting[0].real.as_ref().expect("the real clips are measured");
    // Two junctions of two clips: 2 positives, and at ratio 1 two of the 4 negatives.
    assert_eq!((real.clips, real.junctions, real.pairs), (4, 2, [2, 2]));
    assert!(real.skipped.iter().any(|p| p.ends_with("b2/1.png")));
    assert_eq!(real.rows.iter().map(|r| r.method.as_str()).collect::<Vec<_>>(), ["bilstm", "bilstm-e2e", "mlstm", "siamese-cnn"]);
    assert_ne!(real.rows[1].histogram.edges, real.rows[0].histogram.edges, "the tuned models give other real distances");
    for row in &real.rows {
        let c = row.validated.counts;
        assert_eq!((c.true_positive + c.false_negative, c.true_negative + c.false_positive), (2, 2));
    }
    // a1–a2 give their arms (the same route driven back: reversed); b1–b2 do not.
    assert_eq!(real.rows[0].relations.iter().map(|(r, n, _)| (serde_json::to_string(r).unwrap(), *n)).collect::<Vec<_>>(), [("\"reversed\"".to_string(), 1)]);
    assert_eq!(real.retrieval.len(), 4);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("### Real clips") && md.contains("Skipped (cannot decode)"), "{md}");
}
