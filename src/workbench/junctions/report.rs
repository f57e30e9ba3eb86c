//! The junction experiment's report: `metrics.json` (every figure), `report.md` (Table I
//! counts, Table II beside the seed's published figures, recall per route relation, clip
//! retrieval, throughput) and `report.html` (the same, with ROC and precision–recall
//! curves, distance histograms, and strips of sample pairs with a top view of both drives
//! over the junction's roads).

use super::clips::{ClipData, Scenario};
use super::set::Junction;
use crate::dataset::pairs::{Pair, Relation, SplitCounts};
use crate::eval::pairs::PairCounts;
use crate::workbench::plots::{lines, Series};
use crate::workbench::report::{escape, page, pct, thumbnail, write_files};
use crate::workbench::WorkbenchError;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Verification figures at one threshold on the test pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairMetrics {
    /// θ: "same" when the distance is below it.
    pub threshold: f32,
    /// Accuracy.
    pub accuracy: f64,
    /// Precision.
    pub precision: f64,
    /// Recall.
    pub recall: f64,
    /// F1.
    pub f1: f64,
    /// The confusion counts.
    pub counts: PairCounts,
}

/// Counts of test-pair distances in equal bins, positives and negatives apart.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Histogram {
    /// Bin edges (bins + 1).
    pub edges: Vec<f32>,
    /// Positive pairs per bin.
    pub positives: Vec<usize>,
    /// Negative pairs per bin.
    pub negatives: Vec<usize>,
}

impl Histogram {
    /// `bins` equal bins from 0 to the largest finite distance.
    pub fn of(distances: &[f32], same: &[bool], bins: usize) -> Self {
        let hi = distances.iter().copied().filter(|d| d.is_finite()).fold(0f32, f32::max).max(1e-6);
        let edges: Vec<f32> = (0..=bins).map(|k| hi * k as f32 / bins as f32).collect();
        let (mut positives, mut negatives) = (vec![0; bins], vec![0; bins]);
        for (d, s) in distances.iter().zip(same).filter(|(d, _)| d.is_finite()) {
            let k = ((d / hi * bins as f32) as usize).min(bins - 1);
            if *s { positives[k] += 1 } else { negatives[k] += 1 }
        }
        Histogram { edges, positives, negatives }
    }
}

/// One row of Table II: a method on a scenario's test pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairRow {
    /// `bilstm`, `mlstm` or `siamese-cnn`.
    pub method: String,
    /// The trajectory scenario.
    pub scenario: Scenario,
    /// At the seed's fixed θ = 0.5 (the clip models; the baseline learns its θ).
    pub fixed: Option<PairMetrics>,
    /// At the θ that maximises validation accuracy.
    pub validated: PairMetrics,
    /// That validation accuracy.
    pub val_accuracy: f64,
    /// Area under the test ROC curve.
    pub auc: f64,
    /// ROC curve: (false-positive rate, true-positive rate).
    pub roc: Vec<(f64, f64)>,
    /// Precision–recall curve: (recall, precision).
    pub pr: Vec<(f64, f64)>,
    /// Test distances of positive and negative pairs.
    pub histogram: Histogram,
    /// Test positives per route relation and how many were recognised at the validated θ.
    pub relations: Vec<(Relation, usize, usize)>,
    /// Training loss per epoch.
    pub losses: Vec<f64>,
    /// The clip models' figures for each seed (`[temporal] seed`, then `spread_seeds`).
    #[serde(default)]
    pub spread: Vec<SeedFigures>,
    /// The epoch whose weights the clip model kept, with `select = "validation"` (`[temporal]`,
    /// or `[end_to_end]` for an `-e2e` row).
    #[serde(default)]
    pub kept: Option<KeptEpoch>,
}

/// The epoch a clip model kept on validation (`[temporal] select = "validation"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeptEpoch {
    /// The epoch kept, counted from 1.
    pub epoch: usize,
    /// The validation pairs' ROC AUC after each epoch.
    pub val_auc: Vec<f64>,
}

/// One seed's headline figures of a Table II row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeedFigures {
    /// The seed (initialisation and pair order).
    pub seed: u64,
    /// Accuracy at the validated θ.
    pub accuracy: f64,
    /// Accuracy and F1 at θ = 0.5.
    pub accuracy_fixed: f64,
    /// F1 at θ = 0.5.
    pub f1_fixed: f64,
    /// ROC area.
    pub auc: f64,
}

impl SeedFigures {
    /// The figures of `row`, trained with `seed`.
    pub fn of(seed: u64, row: &PairRow) -> Self {
        let fixed = row.fixed.as_ref();
        SeedFigures { seed, accuracy: row.validated.accuracy, accuracy_fixed: fixed.map_or(f64::NAN, |f| f.accuracy), f1_fixed: fixed.map_or(f64::NAN, |f| f.f1), auc: row.auc }
    }
}

/// `mean ± sd` (sample sd) of a figure over seeds, in per cent or plain.
fn spread(values: &[f64], percent: bool) -> String {
    let (mean, sd) = crate::workbench::report::mean_and_sd(values);
    if percent { format!("{:.1} ± {:.1} %", 100.0 * mean, 100.0 * sd) } else { format!("{mean:.3} ± {sd:.3}") }
}

/// A pair shown in the report: a few frames of each clip and both drives in plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairSample {
    /// Why it is shown.
    pub caption: String,
    /// Whether both clips are of one junction.
    pub same: bool,
    /// Route relation (positives).
    pub relation: Option<Relation>,
    /// View overlap (positives).
    pub view_overlap: Option<f32>,
    /// The clips' names (`j05 arm0-left#1`).
    pub names: (String, String),
    /// Up to four frames of each clip.
    pub frames: (Vec<PathBuf>, Vec<PathBuf>),
    /// Camera positions in plan (x, z) of each clip.
    pub tracks: (Vec<[f32; 2]>, Vec<[f32; 2]>),
    /// The first clip's junction: its arms' compass directions and road half-width, for
    /// the map.
    pub junction: (Vec<f64>, f64),
    /// Each method's distance for the pair.
    pub distances: Vec<(String, f32)>,
}

/// Everything measured under one lighting setting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LightingResults {
    /// The setting's name.
    pub lighting: String,
    /// Its randomisation profile.
    pub profile: String,
    /// Clips rendered.
    pub clips: usize,
    /// Frames rendered.
    pub frames: usize,
    /// Table I: counts per split of each scenario.
    pub table1: Vec<(Scenario, BTreeMap<String, SplitCounts>)>,
    /// The frame encoder's last validation top-1 (junction classification of held-out
    /// clips of the train junctions).
    pub encoder_val_top1: Option<f64>,
    /// Its epochs.
    pub encoder_epochs: usize,
    /// Table II rows.
    pub rows: Vec<PairRow>,
    /// Clip retrieval among the test junctions' clips: (method, Recall@1 and Recall@5).
    pub retrieval: Vec<(String, [f64; 2])>,
    /// Sample pairs.
    pub samples: Vec<PairSample>,
    /// Clips rendered per second (when the renders were made).
    pub clips_per_second: Option<f64>,
    /// Clip pairs trained per second (pairs × epochs over the clip models' training time).
    pub pairs_per_second: Option<f64>,
    /// The real clips (`[real_clips]`) measured with this setting's models.
    #[serde(default)]
    pub real: Option<RealClipResults>,
}

/// The real clips' figures under one lighting setting's models.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RealClipResults {
    /// The folder.
    pub data: PathBuf,
    /// Clips and junctions read.
    pub clips: usize,
    /// Junctions.
    pub junctions: usize,
    /// Positive and negative pairs.
    pub pairs: [usize; 2],
    /// Verification rows (θ from the rendered validation pairs, and 0.5 for the clip
    /// models).
    pub rows: Vec<PairRow>,
    /// Clip retrieval among the real clips: (method, Recall@1 and Recall@5).
    pub retrieval: Vec<(String, [f64; 2])>,
    /// Frames and clips left out (undecodable).
    pub skipped: Vec<PathBuf>,
}

/// Everything the report shows (`DIR/metrics.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JunctionResults {
    /// Experiment name.
    pub experiment: String,
    /// Hash of the experiment's resolved settings.
    pub config_hash: String,
    /// Git revision of the simgap checkout, when known.
    pub git_revision: Option<String>,
    /// Every seed.
    pub seeds: Vec<(String, u64)>,
    /// The junction set.
    pub junctions: Vec<Junction>,
    /// Per lighting setting.
    pub lighting: Vec<LightingResults>,
    /// Gate results: (name, value, minimum, passed).
    pub gates: Vec<(String, f64, f64, bool)>,
}

/// The seed's Table II (GTA: day and night × all, day and night × overlap, day × all;
/// Mapillary: day × all, day × overlap): accuracy and F1 of its method and of the
/// Siamese-CNN, in per cent.
pub const SEED_TABLE2: [(&str, &str, &str, f64, f64, f64, f64); 5] = [
    ("GTA", "day and night", "all combinations", 70.95, 62.3, 65.3, 47.9),
    ("GTA", "day and night", "overlap in view and trajectory", 78.2, 60.0, 65.3, 52.8),
    ("GTA", "day", "all combinations", 76.72, 72.7, 68.0, 51.1),
    ("Mapillary", "day", "all combinations", 72.1, 61.9, 63.0, 59.0),
    ("Mapillary", "day", "overlap in view and trajectory", 81.0, 82.4, 71.6, 73.8),
];

/// Picks the report's sample pairs of the test split: a positive on the same route, the
/// hardest positive relation there is (reversed, opposite arm, disjoint, shared arm), and a
/// negative.
pub(super) fn pick_samples(all: &[Pair], clips: &HashMap<u64, &ClipData>, junctions: &[Junction], views: &HashMap<(u64, u64), f32>, distances: &HashMap<(u64, u64), Vec<(String, f32)>>) -> Vec<PairSample> {
    let test: Vec<&Pair> = all.iter().filter(|p| p.split == "test").collect();
    let mut chosen: Vec<(&Pair, String)> = Vec::new();
    if let Some(p) = test.iter().find(|p| p.relation == Some(Relation::SameRoute)) {
        chosen.push((p, "positive, same route".into()));
    }
    for rel in [Relation::Reversed, Relation::OppositeArm, Relation::Disjoint, Relation::SharedArm] {
        if let Some(p) = test.iter().find(|p| p.relation == Some(rel)) {
            chosen.push((p, format!("positive, {}", relation_name(rel))));
            break;
        }
    }
    if let Some(p) = test.iter().find(|p| !p.same) {
        chosen.push((p, "negative: two junctions".into()));
    }
    chosen
        .into_iter()
        .map(|(p, caption)| {
            let (a, b) = (clips[&p.clips.0], clips[&p.clips.1]);
            let some = |c: &ClipData| {
                let n = c.frames.len().min(4);
                (0..n).map(|k| c.frames[if n > 1 { k * (c.frames.len() - 1) / (n - 1) } else { 0 }].clone()).collect::<Vec<_>>()
            };
            let track = |c: &ClipData| c.poses.iter().map(|q| [q.position.x, q.position.z]).collect::<Vec<_>>();
            let j = &junctions[a.junction];
            PairSample {
                caption,
                same: p.same,
                relation: p.relation,
                view_overlap: views.get(&p.clips).copied(),
                names: (format!("{} {}", junctions[a.junction].name, a.name), format!("{} {}", junctions[b.junction].name, b.name)),
                frames: (some(a), some(b)),
                tracks: (track(a), track(b)),
                junction: (j.arms_deg.clone(), j.half_width()),
                distances: distances.get(&p.clips).cloned().unwrap_or_default(),
            }
        })
        .collect()
}

fn relation_name(r: Relation) -> &'static str {
    match r {
        Relation::SameRoute => "same route",
        Relation::Reversed => "reversed (the same route driven backwards)",
        Relation::SharedArm => "shared arm, same direction",
        Relation::OppositeArm => "shared arm, opposite directions",
        Relation::Disjoint => "no arm in common",
    }
}

fn metrics_cells(m: &PairMetrics) -> String {
    format!("{} | {} | {} | {} | {:.3}", pct(m.accuracy), pct(m.precision), pct(m.recall), pct(m.f1), m.threshold)
}

/// The Markdown report.
pub fn markdown(r: &JunctionResults) -> String {
    let mut s = format!("# {} — junction recognition from clip pairs\n\n", r.experiment);
    s += &format!("Config hash `{}`, git revision `{}`. Seeds: {}.\n\n", &r.config_hash[..12], r.git_revision.as_deref().unwrap_or("unknown"), r.seeds.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", "));
    s += "## Junction set\n\n| junction | split | arms | arm directions | lanes | lane width | sidewalk | buildings | traffic lights |\n|---|---|---|---|---|---|---|---|---|\n";
    for j in &r.junctions {
        let directions = j.arms_deg.iter().map(|a| format!("{a:.0}°")).collect::<Vec<_>>().join(" ");
        s += &format!("| {} | {} | {} | {directions} | {} | {:.2} m | {:.2} m | {:.0}–{:.0} m | {} |\n", j.name, j.split, j.arms, j.lanes, j.lane_width, j.sidewalk_width, j.building_height[0], j.building_height[1], if j.traffic_lights { "yes" } else { "no" });
    }
    s += "\nSplits are by junction: no junction has clips in two splits.\n\n";
    for l in &r.lighting {
        s += &format!("## Lighting: {} (profile `{}`)\n\n{} clips, {} frames. Frame encoder: {} epochs, validation top-1 (junction of held-out train-junction clips) {}.\n", l.lighting, l.profile, l.clips, l.frames, l.encoder_epochs, l.encoder_val_top1.map_or("–".into(), pct));
        if let (Some(c), Some(p)) = (l.clips_per_second, l.pairs_per_second) {
            s += &format!("Throughput (2 vCPU when run here): {c:.2} clips rendered per second; {p:.0} clip pairs trained per second (the clip models on cached features).\n");
        }
        s += "\n### Table I: clips and pairs per split\n\n| scenario | train clips | train +/− | val clips | val +/− | test clips | test +/− |\n|---|---|---|---|---|---|---|\n";
        for (scenario, t) in &l.table1 {
            let cell = |k: &str| t.get(k).map_or("–".into(), |c| format!("{} | {} / {}", c.clips, c.positives, c.negatives));
            s += &format!("| {} | {} | {} | {} |\n", scenario.title(), cell("train"), cell("val"), cell("test"));
        }
        s += "\n### Table II: verification on the test junctions\n\n| scenario | method | accuracy | precision | recall | F1 | θ | accuracy at θ = 0.5 | F1 at θ = 0.5 | ROC AUC |\n|---|---|---|---|---|---|---|---|---|---|\n";
        for row in &l.rows {
            let fixed = row.fixed.as_ref().map_or("– | –".into(), |f| format!("{} | {}", pct(f.accuracy), pct(f.f1)));
            s += &format!("| {} | {} | {} | {fixed} | {:.3} |\n", row.scenario.title(), row.method, metrics_cells(&row.validated), row.auc);
        }
        if l.rows.iter().any(|r| r.spread.len() > 1) {
            s += "\n### Spread over the clip models' seeds (initialisation and pair order; same pairs)\n\n| scenario | method | seeds | accuracy (val θ) | accuracy at θ = 0.5 | F1 at θ = 0.5 | ROC AUC |\n|---|---|---|---|---|---|---|\n";
            for row in l.rows.iter().filter(|r| r.spread.len() > 1) {
                let pick = |f: fn(&SeedFigures) -> f64| row.spread.iter().map(f).collect::<Vec<_>>();
                let seeds = row.spread.iter().map(|f| f.seed.to_string()).collect::<Vec<_>>().join(", ");
                s += &format!("| {} | {} | {seeds} | {} | {} | {} | {} |\n", row.scenario.title(), row.method, spread(&pick(|f| f.accuracy), true), spread(&pick(|f| f.accuracy_fixed), true), spread(&pick(|f| f.f1_fixed), true), spread(&pick(|f| f.auc), false));
            }
        }
        let kept: Vec<String> = l.rows.iter().filter_map(|r| r.kept.as_ref().map(|k| format!("{} ({}): epoch {} of {} (validation AUC {:.3}; after the last epoch {:.3})", r.method, r.scenario.title(), k.epoch, k.val_auc.len(), k.val_auc[k.epoch - 1], k.val_auc.last().copied().unwrap_or(f64::NAN)))).collect();
        if !kept.is_empty() {
            s += &format!("\nEpochs kept on validation (`select = \"validation\"` in `[temporal]`, or `[end_to_end]` for the `-e2e` rows): {}.\n", kept.join("; "));
        }
        s += "\nθ: the threshold that maximises validation accuracy (the seed fixes θ = 0.5 for its model and learns the Siamese-CNN's on validation; both are shown). The Siamese-CNN's distance is the share of a clip pair's n·m frame pairs not called same at θ = 0.5.\n";
        s += "\n### Recall per route relation (test positives, validated θ)\n\n| scenario | method | relation | positives | recognised |\n|---|---|---|---|---|\n";
        for row in &l.rows {
            for (rel, n, hit) in &row.relations {
                s += &format!("| {} | {} | {} | {n} | {} |\n", row.scenario.title(), row.method, relation_name(*rel), pct(*hit as f64 / *n as f64));
            }
        }
        s += "\n### Clip retrieval (each test clip ranks every other test clip)\n\n| method | Recall@1 | Recall@5 |\n|---|---|---|\n";
        for (m, rec) in &l.retrieval {
            s += &format!("| {m} | {} | {} |\n", pct(rec[0]), pct(rec[1]));
        }
        if let Some(real) = &l.real {
            s += &format!("\n### Real clips: {} ({} clips of {} junctions, {} positive and {} negative pairs)\n\n| method | accuracy | precision | recall | F1 | θ (rendered validation) | accuracy at θ = 0.5 | F1 at θ = 0.5 | ROC AUC | clip R@1 | clip R@5 |\n|---|---|---|---|---|---|---|---|---|---|---|\n", real.data.display(), real.clips, real.junctions, real.pairs[0], real.pairs[1]);
            for row in &real.rows {
                let fixed = row.fixed.as_ref().map_or("– | –".into(), |f| format!("{} | {}", pct(f.accuracy), pct(f.f1)));
                let r = real.retrieval.iter().find(|(m, _)| *m == row.method).map_or("– | –".into(), |(_, r)| format!("{} | {}", pct(r[0]), pct(r[1])));
                s += &format!("| {} | {} | {fixed} | {:.3} | {r} |\n", row.method, metrics_cells(&row.validated), row.auc);
            }
            for p in &real.skipped {
                s += &format!("\nSkipped (cannot decode): {}", p.display());
            }
            s += "\n";
        }
        s += "\n";
    }
    s += "## The seed's published Table II (IROS 2018), for reference\n\n| dataset | lighting | scenario | accuracy (theirs) | F1 (theirs) | Siamese-CNN accuracy | Siamese-CNN F1 |\n|---|---|---|---|---|---|---|\n";
    for (d, l, sc, a, f, ba, bf) in SEED_TABLE2 {
        s += &format!("| {d} | {l} | {sc} | {a:.2} % | {f:.1} % | {ba:.1} % | {bf:.1} % |\n");
    }
    s += "\nTheirs are GTA V and Mapillary video pairs with an ImageNet-pretrained CNN; ours are rendered junctions with an encoder trained on the train junctions' renders. The rows compare protocols, not data.\n";
    if !r.gates.is_empty() {
        s += "\n## Gates\n\n| gate | value | minimum | passed |\n|---|---|---|---|\n";
        for (name, v, min, ok) in &r.gates {
            s += &format!("| {name} | {v:.3} | {min:.3} | {} |\n", if *ok { "yes" } else { "**no**" });
        }
    }
    s
}

/// A top view of both drives over the junction's roads (SVG).
fn map_svg(sample: &PairSample) -> String {
    let (arms, half) = &sample.junction;
    let all: Vec<[f32; 2]> = sample.tracks.0.iter().chain(&sample.tracks.1).copied().collect();
    let extent = all.iter().map(|p| p[0].abs().max(p[1].abs())).fold(10f32, f32::max) + 4.0;
    let scale = 90.0 / extent;
    let at = |p: [f32; 2]| (100.0 + p[0] * scale, 100.0 + p[1] * scale);
    let width = 2.0 * *half as f32 * scale;
    let mut svg = String::from("<svg width=\"200\" height=\"200\" viewBox=\"0 0 200 200\" overflow=\"hidden\" xmlns=\"http://www.w3.org/2000/svg\"><rect width=\"200\" height=\"200\" fill=\"#e8e4d8\"/>");
    // Each arm: a road as wide as the junction's, from the centre out of the picture.
    for a in arms {
        let (sin, cos) = (a.to_radians() as f32).sin_cos();
        let (x, y) = at([sin * extent * 1.5, -cos * extent * 1.5]);
        svg += &format!("<line x1=\"100\" y1=\"100\" x2=\"{x:.1}\" y2=\"{y:.1}\" stroke=\"#888\" stroke-width=\"{width:.1}\"/>");
    }
    svg += &format!("<circle cx=\"100\" cy=\"100\" r=\"{:.1}\" fill=\"#888\"/>", width / 2.0);
    for (track, colour) in [(&sample.tracks.0, "#1f77b4"), (&sample.tracks.1, "#ff7f0e")] {
        let pts: Vec<String> = track.iter().map(|p| { let (x, y) = at(*p); format!("{x:.1},{y:.1}") }).collect();
        svg += &format!("<polyline points=\"{}\" fill=\"none\" stroke=\"{colour}\" stroke-width=\"3\"/>", pts.join(" "));
        if let Some(last) = track.last() {
            let (x, y) = at(*last);
            svg += &format!("<circle cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"4\" fill=\"{colour}\"/>");
        }
    }
    svg + "</svg>"
}

fn figures(r: &JunctionResults) -> String {
    let mut out = String::from("<h2>Figures</h2>");
    let put = |out: &mut String, title: &str, svg: Result<String, String>| {
        *out += &format!("<h4>{}</h4>{}", escape(title), svg.unwrap_or_else(|e| format!("<p>plot failed: {}</p>", escape(&e))));
    };
    for l in &r.lighting {
        out += &format!("<h3>{}</h3>", escape(&l.lighting));
        for scenario in Scenario::BOTH {
            let rows: Vec<&PairRow> = l.rows.iter().filter(|row| row.scenario == scenario).collect();
            let roc: Vec<Series> = rows.iter().enumerate().map(|(k, row)| (format!("{} (AUC {:.3})", row.method, row.auc), k, row.roc.clone())).collect();
            put(&mut out, &format!("ROC, {}", scenario.title()), lines("ROC", "false-positive rate", "true-positive rate", (0.0, 1.0), 1.0, &roc));
            let pr: Vec<Series> = rows.iter().enumerate().map(|(k, row)| (row.method.clone(), k, row.pr.clone())).collect();
            put(&mut out, &format!("Precision–recall, {}", scenario.title()), lines("precision-recall", "recall", "precision", (0.0, 1.0), 1.0, &pr));
            for row in rows {
                let h = &row.histogram;
                let centre = |k: usize| f64::from((h.edges[k] + h.edges[k + 1]) / 2.0);
                let top = h.positives.iter().chain(&h.negatives).copied().max().unwrap_or(1).max(1) as f64;
                let series: Vec<Series> = vec![("positive pairs".into(), 2, (0..h.positives.len()).map(|k| (centre(k), h.positives[k] as f64)).collect()), ("negative pairs".into(), 3, (0..h.negatives.len()).map(|k| (centre(k), h.negatives[k] as f64)).collect())];
                put(&mut out, &format!("Test distances, {} — {}", row.method, scenario.title()), lines("distance histogram", "distance", "pairs", (0.0, f64::from(*h.edges.last().unwrap_or(&1.0))), top * 1.1, &series));
            }
        }
        out += "<h4>Sample test pairs (blue: first clip, orange: second; dot: end of the drive)</h4>";
        for sample in &l.samples {
            let strip = |frames: &[PathBuf]| frames.iter().map(|f| match thumbnail(f) {
                Ok(uri) => format!("<img src=\"{uri}\" alt=\"{}\">", escape(&f.display().to_string())),
                Err(e) => format!("<span>{}</span>", escape(&e)),
            }).collect::<String>();
            let d = sample.distances.iter().map(|(m, d)| format!("{m} {d:.3}")).collect::<Vec<_>>().join(", ");
            let view = sample.view_overlap.map_or(String::new(), |v| format!(", view overlap {:.0} %", 100.0 * v));
            out += &format!("<figure><figcaption><b>{}</b>{view}; distances: {}</figcaption><div class=\"grid\"><div>{}<br>{}</div><div>{}<br>{}</div>{}</div></figure>", escape(&sample.caption), escape(&d), escape(&sample.names.0), strip(&sample.frames.0), escape(&sample.names.1), strip(&sample.frames.1), map_svg(sample));
        }
    }
    out
}

/// Writes `metrics.json`, `report.md` and `report.html` into `dir` (atomically).
pub fn write(dir: &Path, r: &JunctionResults) -> Result<(), WorkbenchError> {
    let json = serde_json::to_string_pretty(r).map_err(|e| crate::workbench::io(dir, e))?;
    let md = markdown(r);
    let html = page(&r.experiment, &md, &figures(r));
    write_files(dir, &[("metrics.json", json), ("report.md", md), ("report.html", html)])
}
