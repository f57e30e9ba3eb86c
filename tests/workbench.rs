//! The workbench end to end on tiny inputs: every stage runs and is cached, a changed
//! setting reruns only its dependants, the report holds every table, real data without
//! the layout or with corrupt files is handled as the experiment says.

mod common;
use simgap::workbench::{self, experiment::Experiment, Stage};
use std::path::Path;

/// A fake place-recognition set: two 24-frame walks of flat colour frames (place k has
/// its own colour, so the walks are learnable), and the ±2-frame ground truth.
fn fake_walks(dir: &Path) {
    for walk in ["ref", "query"] {
        std::fs::create_dir_all(dir.join(walk)).unwrap();
        for i in 0..24u32 {
            let place = i / 2;
            let img = image::RgbImage::from_fn(40, 30, |x, _| image::Rgb([(place * 20) as u8, (x * 6) as u8, 255 - (place * 20) as u8]));
            img.save(dir.join(walk).join(format!("{i:07}.jpg"))).unwrap();
        }
    }
    let mut gt = String::from("query,ref_matches\n");
    for q in 0..24i32 {
        let refs: Vec<String> = (q - 2..=q + 2).filter(|r| (0..24).contains(r)).map(|r| format!("ref/{r:07}.jpg")).collect();
        gt += &format!("query/{q:07}.jpg,{}\n", refs.join(" "));
    }
    std::fs::write(dir.join("ground_truth.csv"), gt).unwrap();
}

/// A labelled real set as a CSV with poses: 24 flat-colour photos, two per place, posed
/// at the place's stretch of the corridor (x, y, z, yaw, pitch, roll).
fn fake_labelled(dir: &Path) -> std::path::PathBuf {
    std::fs::create_dir_all(dir.join("img")).unwrap();
    let mut csv = String::from("path,class,x,y,z,yaw,pitch,roll\n");
    for i in 0..24u32 {
        let place = i / 2;
        let img = image::RgbImage::from_fn(40, 30, |x, _| image::Rgb([(place * 20) as u8, (x * 6) as u8, 255 - (place * 20) as u8]));
        img.save(dir.join(format!("img/{i:03}.png"))).unwrap();
        let z = -0.6 - (place as f32 + 0.5) * 38.8 / 12.0;
        csv += &format!("img/{i:03}.png,place{place:03},0.1,1.1,{z},0,0,0\n");
    }
    let path = dir.join("labels.csv");
    std::fs::write(&path, csv).unwrap();
    path
}

fn experiment(dir: &Path, real: &str, ft_epochs: u64) -> Experiment {
    let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/office_corridor.toml");
    let text = format!(
        r#"
[experiment]
name = "tiny"
[render]
scene = "{}"
pose_set = "places"
profile = "none"
per_class = 3
size = [48, 36]
[train]
model = "vil-micro"
size = 32
epochs = 1
spread_seeds = [5]
[real]
data = "{real}"
places = 12
[held_out]
profile = "held_out"
per_class = 1
seed = 7
[finetune]
fractions = [0.5]
freeze = 1
epochs = {ft_epochs}
lr = 1e-3
every_seed = true
[gates]
synthetic_top1 = 0.0
real_class_means_top1 = 0.0
{}
[compare]
models = ["resnet-micro"]
[ablation]
factors = ["fisheye"]
lens_camera = "pinhole"
[test_renders]
per_class = 1
seed = 11
[[levers]]
name = "More renders"
render = {{ per_class = 4 }}
train = {{ crop = [1, 1] }}
[[levers]]
name = "More renders, last epoch"
render = {{ per_class = 4 }}
train = {{ crop = [1, 1], weights = "last" }}
{}
[[levers]]
name = "Main runs, last epoch"
train = {{ weights = "last" }}
"#,
        scene.display(),
        if Path::new(real).join("ref").is_dir() { "levers = { CORAL = 0.0 }" } else { "" },
        // With walks to adapt to, an FDA lever towards the unlabelled reference walk.
        if Path::new(real).join("ref").is_dir() { "[[levers]]\nname = \"FDA\"\ntrain = { adapt = { method = \"fda\", beta = 0.1, target = \"real/ref\" } }\n[[levers]]\nname = \"CORAL\"\ntrain = { align = { method = \"coral\", weight = 10.0, target = \"real/ref\" } }\n" } else { "" }
    );
    let path = dir.join("exp.toml");
    std::fs::write(&path, text).unwrap();
    Experiment::load(&path).unwrap()
}

#[test]
fn stages_run_cache_and_rerun_only_what_changed() {
    let tmp = tempfile::tempdir().unwrap();
    let real = tmp.path().join("real");
    fake_walks(&real);
    let out = tmp.path().join("out");
    let mut log = Vec::new();
    let r = workbench::run(&experiment(tmp.path(), real.to_str().unwrap(), 1), &out, None, |l| log.push(l)).unwrap();
    assert!(log.iter().any(|l| l == "render: running") && log.iter().any(|l| l == "train: running"), "{log:?}");
    assert!(r.target.starts_with("real photographs"));
    let before = r.before.as_ref().expect("real figures before fine-tuning");
    assert_eq!(before.vpr.as_ref().unwrap().queries, 24);
    assert_eq!(before.vpr_grid.as_ref().unwrap().queries, 24, "grid descriptors are measured too");
    assert_eq!(before.vpr_grid_centred.as_ref().unwrap().queries, 24, "and centred per walk");
    let control = r.untrained.as_ref().expect("the untrained control");
    assert!(control.vpr.is_some() && control.vpr_grid.is_some() && control.vpr_grid_centred.is_some());
    assert!(r.centred_baselines.as_ref().is_some_and(|c| c.iter().all(|f| f.queries == 24)), "SAD and HOG centred per walk");
    assert_eq!(before.classification.samples, 48, "every ref and query frame");
    assert_eq!(r.after.len(), 1);
    assert_eq!(r.after[0].1.classification.samples, 24, "the held-out query walk");
    // `every_seed`: the spread seed's model is fine-tuned the same way, in its own folder.
    assert_eq!(r.after_seeds.len(), 1);
    assert_eq!((r.after_seeds[0].0, r.after_seeds[0].1.len()), (5, 1));
    assert!(out.join("finetune-50-seed-5/run/last.safetensors").is_file());
    assert!(r.domain_gap.is_some(), "gap between renders and the real frames");
    assert!(r.held_out.is_none(), "real data present: no held-out synthetic target");
    assert_eq!(r.comparison.len(), 2, "the main model and resnet-micro");
    assert_eq!(r.comparison[1].model, "resnet-micro");
    assert!(r.comparison.iter().all(|c| c.target.is_some() && c.target_recall_at_1.is_some() && c.parameters > 0 && !c.training.is_empty()));
    // The spread: the main recipe again with seed 5, and mean ± sd over both runs.
    assert_eq!(r.spread.len(), 1);
    assert_eq!(r.spread[0].seed, Some(5));
    assert!(r.spread[0].target_grid_recall_at_1.is_some());
    let (a, b) = (r.comparison[0].synthetic.top1, r.spread[0].synthetic.top1);
    let (mean, sd) = ((a + b) / 2.0, (a - b).abs() / std::f64::consts::SQRT_2);
    let md_spread = format!("| mean ± sd | {mean:.3} ± {sd:.3} |");
    assert_eq!(r.ablation.len(), 1);
    assert_eq!(r.ablation[0].without.as_deref(), Some("fisheye"));
    assert!(log.iter().any(|l| l == "render without fisheye: running"), "{log:?}");
    // The test renders: every class at a new seed, measured for every model.
    let fresh = r.test_renders.as_ref().expect("test renders");
    assert_eq!(fresh.samples, 12, "one frame of each of the 12 places");
    assert!(r.comparison.iter().chain(&r.spread).chain(&r.ablation).all(|c| c.test_renders_top1.is_some() && c.domain_gap.is_some()), "every row: test renders and its own domain gap");
    assert_eq!(r.comparison[0].test_renders_top1, Some(fresh.top1));
    // The query walk classified by the test renders' class means, for every model.
    let means = before.prototypes.as_ref().expect("the query walk by the test renders' class means");
    assert_eq!((means.by_reference.samples, means.by_walk.samples), (24, 24), "the query walk, both centrings");
    assert_eq!(means.self_labelled.as_ref().map(|c| c.samples), Some(24), "and self-labelled on the reference walk");
    assert_eq!(r.comparison[0].target_prototypes.as_ref(), Some(means));
    assert!(r.comparison.iter().chain(&r.spread).all(|c| c.target_prototypes.is_some()) && control.prototypes.is_some());
    let tuned = r.after[0].1.prototypes.as_ref().expect("and after fine-tuning");
    let [with_real] = &tuned.with_real[..] else { panic!("fine-tuned: the labelled reference frames make class means") };
    assert_eq!((with_real.frames, with_real.joined.samples, with_real.real_only.samples), (12, 24, 24), "every other reference frame (50 %), the query walk classified");
    assert!(means.with_real.is_empty(), "renders only: no real label");
    // The control: the same labelled frames' class means, without render or training.
    let control_means = control.prototypes.as_ref().expect("the control's class means");
    assert_eq!(control_means.with_real.iter().map(|w| w.frames).collect::<Vec<_>>(), [12], "one set per fraction");
    // The fake walks' frames depend on the place alone: each query frame is the image of a
    // labelled reference frame of its place, so the real class means place every one.
    assert_eq!(with_real.real_only.top1, 1.0, "{:?}", with_real.real_only.confusion);
    assert_eq!(with_real.joined_self_labelled.as_ref().map(|c| c.samples), Some(24), "and self-labelled on the rest of the reference walk");
    let gate = r.gates.iter().find(|g| g.0.starts_with("real query walk by the renders' class means")).expect("the class-means gate");
    assert_eq!(gate.1, means.by_reference.top1, "the strict figure is gated");
    // The lever: its own render (4 per class), no cropping, both seeds of the main recipe.
    assert_eq!(r.levers.len(), 5);
    let lever = &r.levers[0];
    // A lever with the main recipe measures the main runs (here their last weights):
    // nothing trained again.
    assert!(log.iter().any(|l| l.starts_with("train lever Main runs, last epoch seed 0: cached")), "{log:?}");
    assert!(log.iter().any(|l| l.starts_with("train lever Main runs, last epoch seed 5: cached")), "{log:?}");
    assert!(!out.join("train-lever-main-runs--last-epoch-seed-0").exists() && !out.join("train-lever-main-runs--last-epoch-seed-5").exists());
    // The second lever measures the same runs' last weights: no render or training of its own.
    assert!(log.iter().any(|l| l.starts_with("train lever More renders, last epoch seed 5: cached")), "{log:?}");
    assert!(!out.join("render-lever-more-renders--last-epoch").exists() && !out.join("train-lever-more-renders--last-epoch-seed-0").exists());
    assert_eq!(r.levers[1].runs.len(), 2);
    assert_eq!(lever.changes, "render.per_class = 4; train.crop = [1, 1]");
    assert_eq!(lever.runs.iter().map(|c| c.seed).collect::<Vec<_>>(), [Some(0), Some(5)]);
    assert_eq!(std::fs::read_to_string(out.join("render-lever-more-renders/data/manifest.jsonl")).unwrap().lines().count(), 48);
    let recipe: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("train-lever-more-renders-seed-5/run/recipe.json")).unwrap()).unwrap();
    assert!(recipe["augment"]["crop_scale"].is_null() && recipe["seed"] == 5, "{recipe}");
    let main_recipe: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("train/run/recipe.json")).unwrap()).unwrap();
    assert_eq!(main_recipe["augment"]["crop_scale"], serde_json::json!([0.6, 1.0]), "the main recipe keeps the paper's crop");
    let (a, b) = (lever.runs[0].synthetic.top1, lever.runs[1].synthetic.top1);
    let md_lever = format!("| More renders | render.per_class = 4; train.crop = [1, 1] | none | {:.3} ± {:.3} |", (a + b) / 2.0, (a - b).abs() / std::f64::consts::SQRT_2);
    // The adaptation lever: FDA towards the unlabelled reference walk (its path resolved
    // against the experiment file), on the main render; the table says what it saw.
    let fda = &r.levers[2];
    assert!(fda.runs.iter().all(|c| c.real_data.as_deref() == Some("FDA to unlabelled real/ref")), "{:?}", fda.runs[0].real_data);
    assert!(r.comparison.iter().chain(&r.levers[0].runs).all(|c| c.real_data.as_deref() == Some("none")));
    let fda_recipe: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("train-lever-fda-seed-5/run/recipe.json")).unwrap()).unwrap();
    assert_eq!(fda_recipe["adapt"]["target"].as_str().map(Path::new), Some(real.join("ref").as_path()), "{fda_recipe}");
    assert_eq!(fda_recipe["adapt"]["method"], "fda");
    assert!(!out.join("render-lever-fda").exists(), "an adaptation lever trains on the main render");
    assert!(main_recipe.get("adapt").is_none() && main_recipe.get("align").is_none(), "no adaptation: the recipe (and its hash) as before");
    // The feature-level lever: CORAL on a batch of reference frames at every step.
    let coral = &r.levers[3];
    assert!(coral.runs.iter().all(|c| c.real_data.as_deref() == Some("CORAL to unlabelled real/ref") && c.train_seconds > 0.0), "{:?}", coral.runs[0].real_data);
    let coral_recipe: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("train-lever-coral-seed-0/run/recipe.json")).unwrap()).unwrap();
    assert_eq!(coral_recipe["align"]["target"].as_str().map(Path::new), Some(real.join("ref").as_path()), "{coral_recipe}");
    let gate = r.gates.iter().find(|g| g.0 == "lever `CORAL`: real Recall@1 grid, mean over seeds").expect("the lever gate");
    let mean = coral.runs.iter().map(|c| c.target_grid_recall_at_1.unwrap()).sum::<f64>() / 2.0;
    assert!((gate.1 - mean).abs() < 1e-12 && gate.3, "{gate:?}");
    // Sequence matching, its own protocol, for every descriptor.
    let [pooled, grid] = before.vpr_sequence.as_ref().expect("sequence figures");
    assert!(pooled.queries == 24 && grid.queries == 24);
    assert_eq!(r.comparison[0].target_grid_sequence_recall_at_1, Some(grid.recall_at[0]));
    assert_eq!(r.comparison[0].target_grid_auc_pr, Some(before.vpr_grid.as_ref().unwrap().auc_pr));
    assert!(r.sequence_baselines.as_ref().is_some_and(|b| b.iter().all(|f| f.queries == 24)) && control.vpr_sequence.is_some());
    let pinhole = std::fs::read_to_string(out.join("render-no-fisheye/data/manifest.jsonl")).unwrap();
    assert!(pinhole.lines().all(|l| l.contains("\"model\":\"pinhole\"")), "the ablation renders through the pinhole");
    // The sample grid: one synthetic test image and one query frame per place that has one.
    let real_cells: Vec<_> = r.samples.iter().filter(|s| s.domain == "real").collect();
    assert_eq!(real_cells.len(), 12, "a real frame per place");
    assert!(real_cells.iter().all(|s| s.path.starts_with(&real)), "real samples are read where they lie");
    let synthetic_cells = r.samples.iter().filter(|s| s.domain == "synthetic").count();
    assert!((1..=12).contains(&synthetic_cells));
    // The scatter: every synthetic test embedding and every real frame.
    assert_eq!(r.scatter.iter().filter(|p| p.domain == "real").count(), 48);
    assert_eq!(r.scatter.len(), 48 + r.synthetic_test.samples);
    let sad = r.sad_baseline.as_ref().unwrap();
    assert!(sad.recall_at[0] > 0.9, "flat colours per place: SAD finds the place ({})", sad.recall_at[0]);
    for name in ["metrics.json", "report.md", "report.html"] {
        assert!(out.join(name).is_file(), "{name}");
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains(&md_spread), "{md_spread} in\n{md}");
    assert!(md.contains(&md_lever), "{md_lever} in\n{md}");
    assert!(md.contains("| FDA | train.adapt = {") && md.contains("| FDA to unlabelled real/ref |"), "{md}");
    // The three protocols list the `[compare]` model beside the main one, with its figures.
    let other = &r.comparison[1];
    let row = format!("| resnet-micro beside it, renders only | 1 | {:.3} |", other.target.as_ref().unwrap().top1);
    assert!(md.contains(&row), "{row} in\n{md}");
    // The headline: the better single-image descriptor against the control, SAD and HybridNet.
    let best = before.vpr.as_ref().unwrap().recall_at[0].max(before.vpr_grid.as_ref().unwrap().recall_at[0]);
    let sad_line = format!("- against raw pixels (SAD of 32×24): {best:.3} vs {:.3} ({:+.3})", sad.recall_at[0], best - sad.recall_at[0]);
    assert!(md.contains(&sad_line) && md.contains(&format!("- against the best published row (HybridNet): {best:.3} vs 0.901")), "{sad_line} in\n{md}");
    assert!(md.find("## Headline").unwrap() < md.find("## Synthetic test split").unwrap(), "the report opens with the headline");
    assert!(md.contains("## Headline: renders only, single-image Recall@1") && md.contains(&format!("This model, trained on renders only: {best:.3}")), "{md}");
    for table in ["## Fine-tuning over 2 seeds", "| 50 % of ref |", "## Sequence matching (own protocol", "| this model, renders only, 4×4 feature grid |", "HOG of 64×48 pixels, cosine (training-free) |", "AUC-PR grid", "R@1 grid, sequences", "training time", "| CORAL to unlabelled real/ref |", "## Run-to-run spread", "## Synthetic test split", "## Test renders", "## Levers", "| main recipe | none |", "## Place retrieval", "HybridNet (VPR-Bench, published)", "SAD of 32×24", "4×4 feature grid", "4×4 feature grid, centred per walk", "HOG of 64×48 pixels, cosine, centred per walk", "R@1 grid centred", "(1) class means top-1", "Real place classification of the held-out query walk", "- by the class means of the renders: ", "(1) class means self-labelled on ref", "(1) with the labelled real frames, self-labelled on ref", "(1) labelled real frames' class means alone", "(control), class means of 12 labelled ref frames |", "class means top-1, query walk", "class means self-labelled on ref, query walk", "untrained (random weights)", "## Place classification", "place ⌊12·i/n⌋", "real P | real R", "## Model comparison", "## Ablation", "| without fisheye |", "## Domain gap", "## Training", "## Gates"] {
        assert!(md.contains(table), "report.md lacks {table}");
    }
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("<table>") && !html.contains("**"));
    assert_eq!(html.matches("<svg").count(), 8, "training of both models, the ablation and lever curves, precision-recall, two confusion matrices and the scatter");
    assert_eq!(html.matches("<img src=\"data:image/png;base64,").count(), r.samples.len(), "every sample is an inline thumbnail");
    assert!(!html.contains("plot unavailable"), "every plot is drawn");
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert!(json["config_hash"].as_str().unwrap().len() == 64);

    // `simgap report --compare` of a result with itself: nothing moved.
    let cmp = std::process::Command::new(env!("CARGO_BIN_EXE_simgap")).args(["report", "--compare"]).arg(out.join("metrics.json")).arg(out.join("metrics.json")).output().unwrap();
    assert!(cmp.status.success(), "{}", String::from_utf8_lossy(&cmp.stderr));
    let table = String::from_utf8_lossy(&cmp.stdout);
    assert!(table.contains("| real Recall@1 (before) |") && table.contains("+0.0000"), "{table}");
    assert!(!table.lines().skip(2).any(|l| !l.trim().is_empty() && !l.contains("+0.0000")), "{table}");

    // The same experiment again: everything cached.
    let mut log = Vec::new();
    workbench::run(&experiment(tmp.path(), real.to_str().unwrap(), 1), &out, None, |l| log.push(l)).unwrap();
    assert!(log.iter().filter(|l| l.contains(": running")).count() == 0, "{log:?}");
    // Its file and its output folder named another way (as from another working
    // directory): the stage keys hold the resolved paths, so everything is still cached.
    let mut log = Vec::new();
    let other = Experiment::load(&real.join("../exp.toml")).unwrap();
    workbench::run(&other, &real.join("../out"), None, |l| log.push(l)).unwrap();
    assert!(log.iter().filter(|l| l.contains(": running")).count() == 0, "{log:?}");
    // A fine-tuning setting changed: only fine-tuning reruns.
    let mut log = Vec::new();
    workbench::run(&experiment(tmp.path(), real.to_str().unwrap(), 2), &out, None, |l| log.push(l)).unwrap();
    let ran: Vec<&String> = log.iter().filter(|l| l.contains(": running")).collect();
    assert_eq!(ran.len(), 2, "the main model's and seed 5's: {log:?}");
    assert!(ran.iter().all(|l| l.starts_with("fine-tune")));
    // `--from ablation`: the ablation and every later stage rerun, nothing before it.
    let mut log = Vec::new();
    workbench::run(&experiment(tmp.path(), real.to_str().unwrap(), 2), &out, Some(Stage::Ablation), |l| log.push(l)).unwrap();
    let ran: Vec<&String> = log.iter().filter(|l| l.contains(": running")).collect();
    assert_eq!(ran, ["render without fisheye: running", "train without fisheye: running", "render lever More renders: running", "train lever More renders seed 0: running", "train lever More renders seed 5: running", "train lever FDA seed 0: running", "train lever FDA seed 5: running", "train lever CORAL seed 0: running", "train lever CORAL seed 5: running", "fine-tune on 50 % of ref: running", "fine-tune on 50 % of ref, seed 5: running"], "{log:?}");
}

#[test]
fn adaptation_may_not_see_the_query_walk() {
    let tmp = tempfile::tempdir().unwrap();
    let real = tmp.path().join("real");
    fake_walks(&real);
    experiment(tmp.path(), real.to_str().unwrap(), 1);
    let text = std::fs::read_to_string(tmp.path().join("exp.toml")).unwrap();
    for (extra, key) in [("[[levers]]\nname = \"peek\"\ntrain = { adapt = { method = \"histogram\", target = \"real\" } }\n", "adapt"), ("[[levers]]\nname = \"peek\"\ntrain = { align = { method = \"coral\", target = \"real/query\" } }\n", "align")] {
        std::fs::write(tmp.path().join("peek.toml"), format!("{text}{extra}")).unwrap();
        let err = Experiment::load(&tmp.path().join("peek.toml")).unwrap_err().to_string();
        assert!(err.contains("peek.toml") && err.contains(&format!("lever `peek`: train.{key}.target")) && err.contains("holds the real query walk"), "{err}");
    }
}

#[test]
fn missing_real_data_is_stated_and_corrupt_frames_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let r = workbench::run(&experiment(tmp.path(), "/nonexistent/realdata", 1), &out, None, |_| {}).unwrap();
    assert!(r.before.is_none() && r.after.is_empty());
    assert!(r.target.contains("no real data") && r.target.contains("held-out synthetic domain"), "{}", r.target);
    assert_eq!(r.held_out.as_ref().unwrap().samples, 12, "one frame per place of the held-out domain");
    let gap = r.domain_gap.as_ref().unwrap();
    assert!(gap.frechet.is_finite() && gap.frechet >= -1e-6 && (0.0..=1.0).contains(&gap.domain_accuracy));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("no real data") && md.contains("## Held-out synthetic domain") && md.contains("## Domain gap"));

    let real = tmp.path().join("real");
    fake_walks(&real);
    std::fs::write(real.join("query/0000005.jpg"), b"not a jpeg").unwrap();
    let err = simgap::dataset::real::PlaceSet::open(&real, simgap::dataset::real::OnCorrupt::Fail).unwrap_err().to_string();
    assert!(err.contains("0000005.jpg"), "{err}");
    let import = |extra: &[&str]| std::process::Command::new(env!("CARGO_BIN_EXE_simgap")).arg("import").arg(&real).args(extra).output().unwrap();
    let failed = import(&[]);
    assert!(!failed.status.success() && String::from_utf8_lossy(&failed.stderr).contains("0000005.jpg"));
    let skipped = import(&["--skip-corrupt"]);
    let text = String::from_utf8_lossy(&skipped.stdout);
    assert!(skipped.status.success() && text.contains("24 reference frames, 23 query frames") && text.contains("skipped (cannot decode)"), "{text}");
    let set = simgap::dataset::real::PlaceSet::open(&real, simgap::dataset::real::OnCorrupt::Skip).unwrap();
    assert_eq!(set.skipped.len(), 1);
    assert_eq!(set.queries.len(), 23);
    assert_eq!(set.matches.len(), 23);
}

#[test]
fn import_reads_imagefolder_and_csv_layouts_and_names_corrupt_files() {
    let tmp = tempfile::tempdir().unwrap();
    let csv = fake_labelled(&tmp.path().join("real"));
    let import = |what: &Path, extra: &[&str]| std::process::Command::new(env!("CARGO_BIN_EXE_simgap")).arg("import").arg(what).args(extra).output().unwrap();
    let ok = import(&csv, &[]);
    let text = String::from_utf8_lossy(&ok.stdout);
    assert!(ok.status.success() && text.contains("24 images in 12 classes") && text.contains("24 with camera poses"), "{text}");
    // An ImageFolder tree: a folder per class, no poses.
    let folder = tmp.path().join("folder");
    for (i, class) in ["place000", "place001"].iter().enumerate() {
        std::fs::create_dir_all(folder.join(class)).unwrap();
        for k in 0..3 {
            image::RgbImage::from_pixel(8, 8, image::Rgb([i as u8 * 100, k * 50, 0])).save(folder.join(class).join(format!("{k}.png"))).unwrap();
        }
    }
    let ok = import(&folder, &[]);
    let text = String::from_utf8_lossy(&ok.stdout);
    assert!(ok.status.success() && text.contains("6 images in 2 classes (place000, place001), 0 with camera poses"), "{text}");
    // A corrupt file fails the import by name, or is skipped and listed.
    for bad in [tmp.path().join("real/img/007.png"), folder.join("place001/2.png")] {
        std::fs::write(&bad, b"not a png").unwrap();
    }
    for (what, name, left) in [(&csv, "007.png", "23 images"), (&folder, "2.png", "5 images")] {
        let failed = import(what, &[]);
        assert!(!failed.status.success() && String::from_utf8_lossy(&failed.stderr).contains(name), "{}", String::from_utf8_lossy(&failed.stderr));
        let skipped = import(what, &["--skip-corrupt"]);
        let text = String::from_utf8_lossy(&skipped.stdout);
        assert!(skipped.status.success() && text.contains(left) && text.contains("skipped (cannot decode)") && text.contains(name), "{text}");
    }
}

#[test]
fn every_shipped_experiment_file_loads() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "toml") {
            // Each file is read by its kind's schema.
            let scene = if workbench::experiment::Header::kind_of(&p).unwrap() == "junctions" {
                workbench::junctions::experiment::JunctionsExperiment::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())).junctions.scene
            } else {
                Experiment::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())).render.scene
            };
            assert!(scene.is_file(), "{}: scene {} missing", p.display(), scene.display());
            n += 1;
        }
    }
    assert!(n >= 5, "default, ci-corridor, paper-scale, ci-junctions, junctions");
    let bad = tempfile::tempdir().unwrap();
    std::fs::write(bad.path().join("x.toml"), "[experiment]\nname = \"x\"\nspeed = 1\n").unwrap();
    let err = Experiment::load(&bad.path().join("x.toml")).unwrap_err().to_string();
    assert!(err.contains("x.toml:3") && err.contains("speed"), "{err}");
    // Levers and crops are checked when the file loads, naming the file and the lever.
    let default = std::fs::read_to_string(dir.join("default.toml")).unwrap().replace("../", &format!("{}/", dir.parent().unwrap().display()));
    for (extra, expect) in [
        ("[[levers]]\nname = \"a\"\ntrain = { speed = 2 }\n", "lever `a`: train: unknown field `speed`"),
        ("[[levers]]\nname = \"b\"\ntrain = { epochs = \"many\" }\n", "lever `b`: train:"),
        ("[[levers]]\nname = \"c\"\nrender = { seed = 4 }\n", "lever `c`: `seed` cannot change in a lever"),
        ("[[levers]]\nname = \"d\"\ntrain = { crop = [0.9, 0.5] }\n", "lever `d`: train: crop = [0.9, 0.5]: needs 0 < lo ≤ hi ≤ 1"),
        ("[[levers]]\nname = \"e f\"\n[[levers]]\nname = \"e-f\"\n", "two levers named like `e-f`"),
        ("[[levers]]\nname = \"g\"\ntrain = { adapt = { method = \"fda\", target = \"x\", beta = 0 } }\n", "lever `g`: train.adapt.beta = 0: needs 0 < β ≤ 0.5"),
        ("[[levers]]\nname = \"h\"\ntrain = { adapt = { method = \"cyclegan\", target = \"x\" } }\n", "lever `h`: train: unknown variant `cyclegan`"),
        ("[[levers]]\nname = \"i\"\ntrain = { align = { method = \"coral\", target = \"x\", weight = -1.0 } }\n", "lever `i`: train.align.weight = -1: needs a finite weight ≥ 0"),
        ("[[levers]]\nname = \"j\"\ntrain = { align = { method = \"mmd\", target = \"x\" } }\n", "lever `j`: train: unknown variant `mmd`"),
        ("[test_renders]\nper_class = 5\nseed = 1\n", "[test_renders] needs per_class > 0 and a seed other than [render] seed 1"),
        ("[[levers]]\nname = \"k\"\nrender = { pose_set = \"walk\" }\n", "lever `k`: `pose_set` cannot change in a lever"),
        ("[[levers]]\nname = \"l\"\ntrain = { interpolate = 1.5 }\n", "lever `l`: train.interpolate = 1.5: the weight of the trained weights must lie in [0, 1]"),
        ("[[levers]]\nname = \"m\"\nrender = { fit = [], texture_tile_m = 2.0 }\n", "lever `m`: render.texture_tile_m needs `texture` among the fitted parts"),
        ("[[levers]]\nname = \"n\"\nrender = { texture_tile_m = 0.01 }\n", "lever `n`: render.texture_tile_m = 0.01 must be in [0.05, 100] metres"),
    ] {
        // The default experiment has its own [test_renders]: replaced, not repeated.
        let text = match extra.strip_prefix("[test_renders]\n") {
            Some(_) => default.replacen("[test_renders]\nper_class = 30\nseed = 77\n", extra, 1),
            None => format!("{default}\n{extra}"),
        };
        assert_ne!(text, default);
        std::fs::write(bad.path().join("y.toml"), text).unwrap();
        let err = Experiment::load(&bad.path().join("y.toml")).unwrap_err().to_string();
        assert!(err.contains("y.toml") && err.contains(expect), "{expect}: {err}");
    }
    // A lever may render another scene of the place (a fitted twin), named relative to the
    // experiment file; the main recipe keeps its own.
    std::fs::write(bad.path().join("w.toml"), format!("{default}\n[[levers]]\nname = \"fitted\"\nrender = {{ scene = \"fitted/twin.toml\" }}\n")).unwrap();
    let exp = Experiment::load(&bad.path().join("w.toml")).unwrap();
    let (render, _) = exp.levers[0].apply(&exp.render, &exp.train).unwrap();
    assert_eq!((render.scene, render.pose_set.as_str()), (bad.path().join("fitted/twin.toml"), exp.render.pose_set.as_str()));
    assert!(exp.render.scene.ends_with("scenes/office_corridor.toml"));
    // Two [compare] entries of one model and kind would share a stage folder.
    let text = default.replacen("lr = 1e-3 }]", "lr = 1e-3 }, { model = \"vil-t\", size = 64, lr = 3e-4 }]", 1);
    assert_ne!(text, default);
    std::fs::write(bad.path().join("u.toml"), text).unwrap();
    let err = Experiment::load(&bad.path().join("u.toml")).unwrap_err().to_string();
    assert!(err.contains("u.toml") && err.contains("[compare] has two entries for `vil-t`"), "{err}");
    // A distillation needs epochs, a batch and a learning rate.
    let text = default.replacen("lr = 1e-3 }]", "lr = 1e-3, distill = { epochs = 0 } }]", 1);
    assert_ne!(text, default);
    std::fs::write(bad.path().join("v.toml"), text).unwrap();
    let err = Experiment::load(&bad.path().join("v.toml")).unwrap_err().to_string();
    assert!(err.contains("v.toml") && err.contains("`vil-t`: distill needs epochs ≥ 1"), "{err}");
    let crop = default.replacen("flip = false", "flip = false\ncrop = [0, 1]", 1);
    std::fs::write(bad.path().join("z.toml"), crop).unwrap();
    let err = Experiment::load(&bad.path().join("z.toml")).unwrap_err().to_string();
    assert!(err.contains("z.toml: [train] crop = [0, 1]: needs 0 < lo"), "{err}");
    // Interpolated weights are measured by levers, and only from a pretrained start.
    std::fs::write(bad.path().join("i.toml"), default.replacen("flip = false", "flip = false\ninterpolate = 0.5", 1)).unwrap();
    let err = Experiment::load(&bad.path().join("i.toml")).unwrap_err().to_string();
    assert!(err.contains("i.toml: [train] interpolate is a lever setting"), "{err}");
    let random_start = default.lines().filter(|l| !l.starts_with("init = ")).collect::<Vec<_>>().join("\n");
    assert_ne!(random_start, default);
    std::fs::write(bad.path().join("j.toml"), format!("{random_start}\n[[levers]]\nname = \"wise\"\ntrain = {{ interpolate = 0.5 }}\n")).unwrap();
    let err = Experiment::load(&bad.path().join("j.toml")).unwrap_err().to_string();
    assert!(err.contains("j.toml: lever `wise`: train.interpolate needs [train] init"), "{err}");
}

/// Headless Chromium, when installed (`SIMGAP_REQUIRE_BROWSER=1`, set by `simgap.sh test`
/// after installing it, makes its absence a failure).
fn chromium() -> Option<std::path::PathBuf> {
    let found = std::env::var_os("SIMGAP_CHROMIUM").map(std::path::PathBuf::from).or_else(|| ["/usr/bin/chromium", "/usr/bin/chromium-browser"].iter().map(std::path::PathBuf::from).find(|p| p.is_file()));
    if found.is_none() {
        assert!(std::env::var_os("SIMGAP_REQUIRE_BROWSER").is_none(), "SIMGAP_REQUIRE_BROWSER is set but no chromium was found");
        eprintln!("skipping: chromium is not installed (./simgap.sh test installs it)");
    }
    found
}

/// Opens `page` in headless Chromium at 1100 × `height` pixels, screenshots it into `png`,
/// and returns the browser's console lines (errors, failed loads, uncaught exceptions).
fn open_in_chromium(browser: &Path, page: &Path, png: &Path, height: u32) -> Vec<String> {
    let profile = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(browser)
        .args(["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars", "--enable-logging=stderr", "--v=0"])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .arg(format!("--window-size=1100,{height}"))
        .arg(format!("--screenshot={}", png.display()))
        .arg(format!("file://{}", page.display()))
        .output()
        .unwrap();
    assert!(out.status.success(), "chromium failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stderr).lines().filter(|l| l.contains(":CONSOLE")).map(str::to_string).collect()
}

#[test]
fn report_html_loads_in_headless_chromium_and_shows_its_plots() {
    let Some(browser) = chromium() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let real = tmp.path().join("real");
    fake_walks(&real);
    let out = tmp.path().join("out");
    workbench::run(&experiment(tmp.path(), real.to_str().unwrap(), 1), &out, None, |_| {}).unwrap();
    let shot = tmp.path().join("report.png");
    let console = open_in_chromium(&browser, &out.join("report.html"), &shot, 9000);
    assert!(console.is_empty(), "console messages: {console:?}");
    let img = image::open(&shot).unwrap().to_rgb8();
    // The plots' line and point colours (plotters' first series colours) are on screen,
    // and the confusion matrices' blue shades.
    let count = |want: [u8; 3]| img.pixels().filter(|p| p.0.iter().zip(want).all(|(a, b)| a.abs_diff(b) <= 12)).count();
    let (blue, orange, green) = (count([31, 119, 180]), count([255, 127, 14]), count([44, 160, 44]));
    assert!(blue > 50 && orange > 50 && green > 30, "plot colours on screen: blue {blue}, orange {orange}, green {green}");
    let dark_cells = img.pixels().filter(|p| p.0[2] == 255 && p.0[0] < 80 && p.0[1] < 160).count();
    assert!(dark_cells > 1000, "confusion-matrix cells on screen ({dark_cells})");

    // Self-contained: nothing is loaded from elsewhere (Chromium does not report a missing
    // file:// image on the console, so this is checked in the text).
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.matches("src=\"").count() == html.matches("src=\"data:image/png;base64,").count() && !html.contains("href="), "external resources in report.html");
    // The console check itself can fail: a page with a script error is caught.
    let broken = tmp.path().join("broken.html");
    std::fs::write(&broken, html.replace("</body>", "<script>undefined_function()</script></body>")).unwrap();
    let console = open_in_chromium(&browser, &broken, &shot, 800);
    assert!(console.iter().any(|l| l.contains("undefined_function")), "{console:?}");
}

#[test]
fn labelled_real_photos_with_poses() {
    let tmp = tempfile::tempdir().unwrap();
    let csv = fake_labelled(&tmp.path().join("real"));
    let out = tmp.path().join("out");
    let mut log = Vec::new();
    let r = workbench::run(&experiment(tmp.path(), csv.to_str().unwrap(), 1), &out, None, |l| log.push(l)).unwrap();
    assert!(r.target.starts_with("real photographs (labelled)"), "{}", r.target);
    let before = r.before.as_ref().unwrap();
    assert!(before.vpr.is_none(), "no walks: no place retrieval");
    assert_eq!(before.classification.samples, 24);
    // Fine-tuning on every 2nd photo of each place, tested on the other 12.
    assert_eq!(r.after.len(), 1);
    assert_eq!(r.after[0].1.classification.samples, 12);
    assert!(log.iter().any(|l| l == "fine-tune on 50 % of the real photos: running"), "{log:?}");
    // Every photo is posed: each takes the pose of its nearest training render.
    let p = r.pose_retrieval.as_ref().expect("pose retrieval");
    assert_eq!(p.queries, 24);
    let e = p.median_position_error_m.unwrap();
    assert!(e.is_finite() && e < 40.0, "{e}");
    assert!(p.median_orientation_error_deg.unwrap() < 90.0, "renders face down the corridor, like the photos");
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("## Pose retrieval") && md.contains("## Place classification on the real photos") && !md.contains("## Place retrieval"), "{md}");

    // A class the pose set does not have is named.
    let text = std::fs::read_to_string(&csv).unwrap().replace("place011", "kitchen");
    std::fs::write(&csv, text).unwrap();
    let err = workbench::run(&experiment(tmp.path(), csv.to_str().unwrap(), 1), &out, None, |_| {}).unwrap_err().to_string();
    assert!(err.contains("kitchen") && err.contains("labels.csv"), "{err}");
}

/// A tiny "ImageNet" resnet-micro checkpoint as timm writes it (1000 classes, BatchNorm's
/// weightless counters beside the statistics) in `dir`, and an experiment file starting its
/// main model from it with `train_extra` in `[train]`: (the network, checkpoint, experiment).
fn pretrained_experiment(dir: &Path, train_extra: &str) -> (Box<dyn simgap::model::ImageModel>, std::path::PathBuf, std::path::PathBuf) {
    use candle_core::{Device, Tensor};
    let real = dir.join("real");
    fake_walks(&real);
    let pretrained = simgap::model::build("resnet-micro", 1000, 32, 42, &Device::Cpu).unwrap();
    let mut tensors: std::collections::HashMap<String, Tensor> = pretrained.params().all().iter().map(|(n, v)| (n.clone(), v.as_tensor().clone())).collect();
    for n in pretrained.params().all().keys().filter(|n| n.ends_with(".running_mean")) {
        tensors.insert(n.replace("running_mean", "num_batches_tracked"), Tensor::new(10i64, &Device::Cpu).unwrap());
    }
    let ckpt = dir.join("resnet-micro-in1k.safetensors");
    candle_core::safetensors::save(&tensors, &ckpt).unwrap();
    let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/office_corridor.toml");
    let text = format!(
        "[experiment]\nname = \"pretrained\"\n[render]\nscene = \"{}\"\npose_set = \"places\"\nprofile = \"none\"\nper_class = 2\nsize = [48, 36]\n[train]\nmodel = \"resnet-micro\"\nsize = 32\nepochs = 1\n{train_extra}init = \"resnet-micro-in1k.safetensors\"\n[real]\ndata = \"{}\"\nplaces = 12\n[finetune]\nfractions = []\nfreeze = 1\nepochs = 1\nlr = 1e-3\n",
        scene.display(),
        real.display()
    );
    let path = dir.join("exp.toml");
    std::fs::write(&path, text).unwrap();
    (pretrained, ckpt, path)
}

#[test]
fn train_freeze_keeps_the_pretrained_lower_layers_while_the_rest_learns() {
    use candle_core::Device;
    let tmp = tempfile::tempdir().unwrap();
    let (pretrained, _, path) = pretrained_experiment(tmp.path(), "lr = 1e-2\nfreeze = 1\n");
    let out = tmp.path().join("out");
    workbench::run(&Experiment::load(&path).unwrap(), &out, None, |_| {}).unwrap();
    let last = simgap::model::weights::read(&out.join("train/run/last.safetensors"), &Device::Cpu).unwrap();
    let diff = |name: &str| (&last[name] - pretrained.params().all()[name].as_tensor()).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert_eq!(diff("conv1.weight"), 0.0, "the stem is frozen");
    assert_eq!(diff("layer1.0.conv1.weight"), 0.0, "the first stage is frozen");
    assert!(diff("layer2.0.conv1.weight") > 0.0, "the second stage trains");
}

#[test]
fn main_model_starts_from_a_pretrained_checkpoint_and_the_report_says_so() {
    use candle_core::Device;
    let tmp = tempfile::tempdir().unwrap();
    // A learning rate so small that the trained weights are the checkpoint's.
    let (pretrained, ckpt, path) = pretrained_experiment(tmp.path(), "lr = 1e-20\n");
    let exp = Experiment::load(&path).unwrap();
    let out = tmp.path().join("out");
    let r = workbench::run(&exp, &out, None, |_| {}).unwrap();
    let init = r.init.as_deref().expect("the results name the initial weights");
    assert!(init.contains("resnet-micro-in1k.safetensors") && init.contains("head `fc` has 1000 classes, the model 12: head re-initialised") && init.contains("buffers without weights ignored"), "{init}");
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains(&format!("Initialised from: {init}.")), "{md}");
    assert!(md.contains("the same network untrained (its initial weights)"), "the control is the pretrained network");
    let best = simgap::model::weights::read(&out.join("train/run/best.safetensors"), &Device::Cpu).unwrap();
    let diff = (&best["layer2.0.conv1.weight"] - pretrained.params().all()["layer2.0.conv1.weight"].as_tensor()).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(diff < 1e-6, "training started from the checkpoint (max difference {diff})");
    assert_eq!(best["fc.weight"].dims(), [12, 64]);
    // A missing checkpoint is named before anything runs.
    std::fs::remove_file(&ckpt).unwrap();
    let err = workbench::run(&Experiment::load(&path).unwrap(), &tmp.path().join("out2"), None, |_| {}).unwrap_err().to_string();
    assert!(err.contains("train.init") && err.contains("resnet-micro-in1k.safetensors") && !tmp.path().join("out2").exists(), "{err}");
}

#[test]
fn the_clip_check_measures_a_rendered_walk_clip_model_on_the_real_walk_pairs() {
    let tmp = tempfile::tempdir().unwrap();
    let real = tmp.path().join("real");
    fake_walks(&real);
    let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/office_corridor.toml");
    let text = format!(
        "[experiment]\nname = \"clips\"\n[render]\nscene = \"{}\"\npose_set = \"places\"\nprofile = \"none\"\nper_class = 1\nsize = [48, 36]\n[train]\nmodel = \"resnet-micro\"\nsize = 32\nepochs = 1\n[real]\ndata = \"{}\"\nplaces = 12\n[finetune]\nfractions = []\nfreeze = 1\nepochs = 1\nlr = 1e-3\n[clips]\npose_set = \"walk\"\nprofile = \"walk-clips\"\nlength = 4\nstride = 2\nfar = 8\nnear_m = 1.0\nfar_m = 8.0\nhidden = 8\nepochs = 2\nseed = 1\n",
        scene.display(),
        real.display()
    );
    let path = tmp.path().join("clips.toml");
    std::fs::write(&path, text).unwrap();
    let exp = Experiment::load(&path).unwrap();
    let out = tmp.path().join("out");
    let r = workbench::run(&exp, &out, None, |_| {}).unwrap();
    let c = r.clips.as_ref().expect("the clip check ran");
    // The real pairs are walk_clip_pairs' of the walks.
    let walks = simgap::dataset::real::PlaceSet::open(&real, simgap::dataset::real::OnCorrupt::Fail).unwrap();
    let (q, refs, pairs) = simgap::dataset::pairs::walk_clip_pairs(&walks, 4, 2, 8);
    assert_eq!(c.real_clips, [q.len(), refs.len()]);
    assert_eq!(c.real_pairs, [pairs.iter().filter(|p| p.same).count(), pairs.iter().filter(|p| !p.same).count()]);
    // Rendered: 4 traversals of the 111-frame walk, a 4-frame clip every 2 frames.
    assert_eq!(c.rendered_clips, 4 * 54);
    assert!(c.rendered_pairs[0] > 0 && c.rendered_pairs[1] == c.rendered_pairs[0] && c.rendered_pairs[2] > 0, "{:?}", c.rendered_pairs);
    assert_eq!(c.rows.len(), 6);
    assert_eq!(c.rows[1].threshold, 0.5);
    for row in &c.rows {
        assert!((0.0..=1.0).contains(&row.auc) && (0.0..=1.0).contains(&row.recall_at_1) && (0.0..=1.0).contains(&row.accuracy), "{row:?}");
    }
    // Both SeqSLAM rows and the single frame come from the training-free descriptors.
    assert!(c.rows[3].method.contains("SAD") && c.rows[4].method.contains("HOG") && c.rows[5].method.contains("centre frame"));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("## Clip pairs of the real walks"), "{md}");
    // A rerun finds the clip renders and the clip model cached.
    let mut log = Vec::new();
    let again = workbench::run(&exp, &out, None, |l| log.push(l)).unwrap();
    assert!(log.iter().any(|l| l.starts_with("render walk clips: cached")) && log.iter().any(|l| l.starts_with("train the walk clip model") && l.contains("cached")), "{log:?}");
    assert_eq!(again.clips, r.clips);
}

#[test]
fn report_compare_fails_on_a_stated_regression() {
    let old = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/metrics-small.json");
    let tmp = tempfile::tempdir().unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&old).unwrap()).unwrap();
    let top1 = v["synthetic_test"]["top1"].as_f64().unwrap();
    v["synthetic_test"]["top1"] = serde_json::json!(top1 - 0.1);
    let new = tmp.path().join("new.json");
    std::fs::write(&new, v.to_string()).unwrap();
    let run = |args: &[&str]| std::process::Command::new(env!("CARGO_BIN_EXE_simgap")).args(["report", "--compare"]).arg(&old).arg(&new).args(args).output().unwrap();
    assert!(run(&[]).status.success(), "without --fail-on-drop a comparison only reports");
    assert!(run(&["--fail-on-drop", "0.2"]).status.success());
    let o = run(&["--fail-on-drop", "0.05"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("synthetic test top-1") && e.contains("worse by 0.1000"), "{e}");
    let o = run(&["--fail-on-drop=-1"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--fail-on-drop must be"));
}

/// How many stages under `dir` have finished: the `stage.json` records the stage cache
/// writes last.
fn stage_records(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else { return 0 };
    entries.flatten().map(|e| if e.file_type().is_ok_and(|t| t.is_dir()) { stage_records(&e.path()) } else { usize::from(e.file_name() == "stage.json") }).sum()
}

#[test]
fn a_workbench_killed_at_random_points_resumes_to_the_same_results() {
    // `simgap workbench` killed with SIGKILL three times at seeded random moments, then run
    // again: it resumes at the stage it was in and ends with the figures and weights of an
    // uninterrupted run.
    let tmp = tempfile::tempdir().unwrap();
    let real = tmp.path().join("real");
    fake_walks(&real);
    experiment(tmp.path(), real.to_str().unwrap(), 1);
    let exp = tmp.path().join("exp.toml");
    let run = |out: &Path| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_simgap"));
        c.arg("workbench").arg(&exp).arg("--out").arg(out).env("XDG_RUNTIME_DIR", std::env::temp_dir());
        c
    };
    let (straight, killed) = (tmp.path().join("straight"), tmp.path().join("killed"));
    let started = std::time::Instant::now();
    let o = run(&straight).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let full = started.elapsed().as_millis() as u64;
    // Each run is killed within a short while of finishing one more stage of its own (the
    // kill timed from the killed run's progress, not from another run's wall time, which a
    // resumed run no longer needs): three runs, each past one more stage, leave room for
    // at least two kills.
    let stages_done = || stage_records(&killed);
    let kills = common::sigkill_after_progress(3, 0..(full / 8).max(5), 11, Some(&stages_done), |_| run(&killed));
    assert!(kills >= 2, "only {kills} of 3 runs were still running when killed");
    let o = run(&killed).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Every headline figure equal both ways (no figure worse by more than 0 either way).
    for (a, b) in [(&straight, &killed), (&killed, &straight)] {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_simgap")).args(["report", "--fail-on-drop", "0", "--compare"]).arg(a.join("metrics.json")).arg(b.join("metrics.json")).output().unwrap();
        assert!(o.status.success(), "after {kills} kills: {}", String::from_utf8_lossy(&o.stderr));
    }
    for file in ["train/run/last.safetensors", "train/run/best.safetensors"] {
        let (a, b) = (straight.join(file), killed.join(file));
        assert!(a.is_file(), "{}", a.display());
        assert!(std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap(), "{file} must be bit-identical after {kills} kills");
    }
}

#[test]
fn a_lever_renders_another_scene_of_the_place() {
    // A lever that renders the twin fitted to the reference walk (its camera mounted 0.6 m
    // right of the rig): its own render from that scene file, through the fitted camera.
    let tmp = tempfile::tempdir().unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let fitted = root.join("scenes/fitted/camera/fitted.toml");
    let text = format!(
        "[experiment]\nname = \"fitted\"\n[render]\nscene = \"{}\"\npose_set = \"places\"\nprofile = \"none\"\nper_class = 1\nsize = [48, 36]\n[train]\nmodel = \"vil-micro\"\nsize = 32\nepochs = 1\n[finetune]\nfractions = []\nfreeze = 1\nepochs = 1\nlr = 1e-3\n[[levers]]\nname = \"fitted twin\"\nrender = {{ scene = \"{}\" }}\n",
        root.join("scenes/office_corridor.toml").display(),
        fitted.display()
    );
    std::fs::write(tmp.path().join("exp.toml"), text).unwrap();
    let exp = Experiment::load(&tmp.path().join("exp.toml")).unwrap();
    let out = tmp.path().join("out");
    let r = workbench::run(&exp, &out, None, |_| {}).unwrap();
    assert_eq!((r.levers.len(), r.levers[0].runs.len()), (1, 1));
    let run = |dir: &str| -> serde_json::Value { serde_json::from_str(&std::fs::read_to_string(out.join(dir).join("data/run.json")).unwrap()).unwrap() };
    let (main, lever) = (run("render"), run("render-lever-fitted-twin"));
    assert!(main["scene"].as_str().unwrap().ends_with("office_corridor.toml"), "{}", main["scene"]);
    assert!(lever["scene"].as_str().unwrap().ends_with("fitted/camera/fitted.toml"), "{}", lever["scene"]);
    let first_pose = |dir: &str| -> serde_json::Value {
        let line = std::fs::read_to_string(out.join(dir).join("data/manifest.jsonl")).unwrap().lines().next().unwrap().to_string();
        serde_json::from_str::<serde_json::Value>(&line).unwrap()["pose"]["position"].clone()
    };
    let (a, b) = (first_pose("render"), first_pose("render-lever-fitted-twin"));
    let x = |v: &serde_json::Value| v[0].as_f64().unwrap();
    assert!(x(&b) - x(&a) > 0.3, "the fitted camera sits right of the rig: {a} → {b}");
}

#[test]
fn the_twin_section_measures_the_descriptor_blocks_training_free() {
    // `[twin] blocks`: each block of a frozen Lite0 (random weights, saved as a checkpoint:
    // the measurement needs no ImageNet file) as the grid descriptor's layer, scored on the
    // fake walks: real-to-real retrieval by hand against eval::vpr, and the query walk's
    // fidelity among the twin's renders.
    let tmp = tempfile::tempdir().unwrap();
    let real = tmp.path().join("real");
    fake_walks(&real);
    let m = simgap::model::build("efficientnet-lite0", 1000, simgap::model::InputSize { width: 64, height: 48 }, 5, &candle_core::Device::Cpu).unwrap();
    let weights = tmp.path().join("lite0.safetensors");
    m.params().save(&weights).unwrap();
    let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/office_corridor.toml");
    let text = format!(
        "[experiment]\nname = \"blocks\"\n[render]\nscene = \"{}\"\npose_set = \"places\"\nprofile = \"none\"\nper_class = 1\nsize = [48, 36]\n[train]\nmodel = \"vil-micro\"\nsize = 32\nepochs = 1\n[real]\ndata = \"{}\"\nplaces = 12\n[finetune]\nfractions = []\nfreeze = 1\nepochs = 1\nlr = 1e-3\n[twin]\npose_set = \"walk\"\nweights = \"{}\"\nsize = [64, 48]\nblocks = [10, 12]\n",
        scene.display(),
        real.display(),
        weights.display()
    );
    std::fs::write(tmp.path().join("exp.toml"), text).unwrap();
    let exp = Experiment::load(&tmp.path().join("exp.toml")).unwrap();
    let out = tmp.path().join("out");
    let r = workbench::run(&exp, &out, None, |_| {}).unwrap();
    assert_eq!(r.descriptor_blocks.iter().map(|b| b.block).collect::<Vec<_>>(), vec![10, 12]);
    let walks = simgap::dataset::real::PlaceSet::open(&real, simgap::dataset::real::OnCorrupt::Fail).unwrap();
    for b in &r.descriptor_blocks {
        let d = simgap::twin::Descriptor::backbone(&weights, b.block, simgap::model::InputSize { width: 64, height: 48 }).unwrap();
        let (q, refs) = (d.describe(&walks.queries).unwrap(), d.describe(&walks.references).unwrap());
        let want = simgap::eval::vpr::match_walks(&q, &refs, simgap::eval::retrieval::cosine, &walks.matches);
        assert_eq!(b.grid, want, "block {}", b.block);
        assert_eq!(b.twin.frames, 24);
        // The fake walks are flat colours per place, one reference frame per query frame:
        // every query finds its own place's frames.
        assert!(b.grid.recall_at[0] > 0.9, "block {}: {}", b.block, b.grid.recall_at[0]);
    }
    assert_ne!(r.descriptor_blocks[0].twin.mean_own_similarity, r.descriptor_blocks[1].twin.mean_own_similarity, "two blocks, two descriptors");
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("## Descriptor block (training-free") && md.contains(&format!("| 12 | {:.3} |", r.descriptor_blocks[1].grid.recall_at[0])), "{md}");

    // The walk map: the training scene at the walk's nominal poses, one render per query
    // frame — the very renders `[twin]` scores the query walk against (same scene, pose set
    // and camera) — and the query walk classified by its class means, as by hand.
    let map: Vec<std::path::PathBuf> = (0..24).map(|i| out.join(format!("render-walk/renders/{i:07}.png"))).collect();
    for (i, p) in map.iter().enumerate() {
        let twin = image::open(out.join(format!("twin/query/renders/{i:07}.png"))).unwrap();
        assert_eq!(image::open(p).unwrap().as_bytes(), twin.as_bytes(), "walk map render {i}");
    }
    let walk_means = r.before.as_ref().and_then(|b| b.walk_prototypes.as_ref()).expect("the walk map's class means");
    assert!(r.untrained.as_ref().is_some_and(|u| u.walk_prototypes.is_some()), "the control's too");
    let (_, m) = simgap::train::load_run(&out.join("train/run"), "best", &simgap::model::device()).unwrap();
    let classes = simgap::train::data::ImageSet::open(&out.join("render/data")).unwrap().classes;
    let samples = |paths: &[std::path::PathBuf]| paths.iter().enumerate().map(|(i, p)| simgap::train::data::Sample { path: p.clone(), label: i * 12 / paths.len(), split: "test".into(), pose: None }).collect::<Vec<_>>();
    let w = simgap::eval::predict(m.as_ref(), &samples(&map)).unwrap();
    // Both walks in one pass, references first, as the workbench describes them.
    let both = simgap::eval::predict(m.as_ref(), &[samples(&walks.references), samples(&walks.queries)].concat()).unwrap();
    let nr = walks.references.len();
    let want = simgap::eval::prototypes::PrototypeFigures::of(&classes, &w.grids, &w.truth, &both.grids[..nr], &[], &both.grids[nr..], &both.truth[nr..]);
    assert_eq!(walk_means.by_reference, want.by_reference);
    assert_eq!(walk_means.self_labelled, want.self_labelled);
    assert_eq!(walk_means.by_reference.confusion.iter().flatten().sum::<usize>(), 24, "every query frame");
    assert!(md.contains("by the class means of the walk map"), "{md}");
}
