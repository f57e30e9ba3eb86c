//! The workbench report: `metrics.json` (every figure), `report.md` (the tables, for CI
//! logs) and `report.html` (one self-contained file: the tables, SVG plots of training
//! curves, precision–recall curves, confusion matrices and the embedding scatter, and a
//! grid of synthetic and target samples with their predictions as inline thumbnails).

use super::{ModelRow, Results, WorkbenchError};
use crate::eval::vpr::CORRIDOR_PUBLISHED;
use std::path::Path;

pub(super) fn pct(v: f64) -> String {
    format!("{:.1} %", 100.0 * v)
}

/// `mean ± sd` (sample standard deviation) of the values to three decimals, `–` for
/// fewer than one, the value alone for one.
fn mean_sd(v: &[f64]) -> String {
    mean_sd_to(v, 3)
}

/// The mean and sample standard deviation of `v` (sd 0 for one value; NaN for none).
pub(super) fn mean_and_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let sd = if v.len() > 1 { (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() } else { 0.0 };
    (mean, sd)
}

/// [`mean_sd`] to `decimals` decimals.
fn mean_sd_to(v: &[f64], decimals: usize) -> String {
    match v.len() {
        0 => "–".to_string(),
        1 => format!("{:.decimals$}", v[0]),
        _ => {
            let (mean, sd) = mean_and_sd(v);
            format!("{mean:.decimals$} ± {sd:.decimals$}")
        }
    }
}

/// The levers table: the main recipe (its main and spread runs) and each lever, every
/// figure as mean ± sd over the seeds.
fn levers_table(r: &Results, target: &str) -> String {
    let Some(main) = r.comparison.first() else { return String::new() };
    if r.levers.is_empty() {
        return String::new();
    }
    let seeds = 1 + r.spread.len();
    let mut md = format!("## Levers: recipe variants, mean ± sd over {seeds} seed{} each

| lever | changes | real data seen | synthetic test top-1 | test renders top-1 | {target} top-1 | {target} top-1, query walk | {target} class means top-1, query walk | {target} class means self-labelled on ref, query walk | {target} R@1 | {target} R@1 grid | {target} R@1 grid centred | {target} AUC-PR grid | {target} R@1 grid, sequences | domain classifier | FD | KID | train img/s | training time |
|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|
", if seeds == 1 { "" } else { "s" });
    let base: Vec<ModelRow> = std::iter::once(main.clone()).chain(r.spread.iter().cloned()).collect();
    let rows = std::iter::once(("main recipe", "none", &base)).chain(r.levers.iter().map(|l| (l.name.as_str(), l.changes.as_str(), &l.runs)));
    for (name, changes, runs) in rows {
        let col = |f: &dyn Fn(&ModelRow) -> Option<f64>| mean_sd(&runs.iter().filter_map(f).collect::<Vec<_>>());
        let seen = runs.first().and_then(|c| c.real_data.clone()).unwrap_or_else(|| "–".into());
        md += &format!(
            "| {name} | {changes} | {seen} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} s |\n",
            col(&|c| Some(c.synthetic.top1)),
            col(&|c| c.test_renders_top1),
            col(&|c| c.target.as_ref().map(|t| t.top1)),
            col(&|c| c.target_query.as_ref().map(|t| t.top1)),
            col(&|c| c.target_prototypes.as_ref().map(|p| p.by_reference.top1)),
            col(&|c| c.target_prototypes.as_ref().and_then(|p| p.self_labelled.as_ref()).map(|c| c.top1)),
            col(&|c| c.target_recall_at_1),
            col(&|c| c.target_grid_recall_at_1),
            col(&|c| c.target_grid_centred_recall_at_1),
            col(&|c| c.target_grid_auc_pr),
            col(&|c| c.target_grid_sequence_recall_at_1),
            col(&|c| c.domain_gap.as_ref().map(|g| g.domain_accuracy)),
            col(&|c| c.domain_gap.as_ref().map(|g| g.frechet)),
            col(&|c| c.domain_gap.as_ref().map(|g| g.kid)),
            col(&|c| Some(c.train_images_per_s)),
            mean_sd_to(&runs.iter().map(|c| c.train_seconds).collect::<Vec<_>>(), 0),
        );
    }
    md + &format!("\nEvery row trains with the same seeds; the synthetic test split is the main render's (unseen 1 m cells of positions), the test renders a new render seed. A lever whose figures move by less than their sd has not been shown to help. The sequence column is its own protocol (SeqSLAM-style matching of the last {} frames of each walk), not single-image retrieval; training time counts the training steps only.\n\n", crate::eval::sequence::SequenceParams::default().length)
}

/// A section with one row of classification figures.
fn classification_table(title: &str, c: &crate::eval::Classification) -> String {
    format!("## {title}\n\n| top-1 | macro P | macro R | macro F1 | images |\n|---:|---:|---:|---:|---:|\n| {} | {} | {} | {} | {} |\n\n", pct(c.top1), pct(c.macro_precision), pct(c.macro_recall), pct(c.macro_f1), c.samples)
}

/// The opening block on the real walks: the main model's single-image Recall@1 (trained on
/// renders only, or with an adaptation to unlabelled real frames, which the block names;
/// the better of its pooled and grid descriptors) against its untrained control, raw
/// pixels (SAD) and the best published row, one line each; empty without real walks.
fn headline_block(r: &Results) -> String {
    let Some(b) = r.before.as_ref().filter(|b| b.vpr.is_some()) else { return String::new() };
    let at1 = |f: &Option<crate::eval::vpr::VprFigures>| f.as_ref().map(|v| v.recall_at[0]);
    let best = |f: &super::RealFigures| [at1(&f.vpr), at1(&f.vpr_grid)].into_iter().flatten().fold(f64::NAN, f64::max);
    let model = best(b);
    let line = |what: &str, other: f64| format!("- against {what}: {model:.3} vs {other:.3} ({:+.3})\n", model - other);
    // A main model adapted towards unlabelled real frames did not learn from renders only.
    let seen = r.comparison.first().and_then(|c| c.real_data.clone()).filter(|s| s != "none");
    let (title, trained) = match &seen {
        None => ("renders only".to_string(), "trained on renders only".to_string()),
        Some(s) => ("renders and unlabelled real frames".to_string(), format!("trained on renders with {s}")),
    };
    let mut md = format!("## Headline: {title}, single-image Recall@1 on the real walk\n\nThis model, {trained}: {model:.3} (pooled {}, 4×4 grid {}).\n", at1(&b.vpr).map_or("–".into(), |v| format!("{v:.3}")), at1(&b.vpr_grid).map_or("–".into(), |v| format!("{v:.3}")));
    if let Some(u) = &r.untrained {
        md += &line(if r.init.is_some() { "the same network at its initial weights" } else { "the same network untrained" }, best(u));
    }
    if let Some(sad) = &r.sad_baseline {
        md += &line("raw pixels (SAD of 32×24)", sad.recall_at[0]);
    }
    if let Some(p) = CORRIDOR_PUBLISHED.iter().max_by(|a, b| a.recall_at_1.total_cmp(&b.recall_at_1)) {
        md += &line(&format!("the best published row ({})", p.method), p.recall_at_1);
    }
    md + "\n" + &classification_headline(r, b)
}

/// The headline's real place classification of the held-out query walk by the renders'
/// class means (`eval::prototypes`), strict and self-labelled on the reference walk, and
/// after each fine-tuning with the labelled frames: mean ± sd over the main model's seeds,
/// each set against the control measured the same way, said plainly.
fn classification_headline(r: &Results, b: &super::RealFigures) -> String {
    use crate::eval::prototypes::{PrototypeFigures, WithReal};
    let Some(first) = &b.prototypes else { return String::new() };
    let renders: Vec<&PrototypeFigures> = std::iter::once(first).chain(r.spread.iter().filter_map(|c| c.target_prototypes.as_ref())).collect();
    let control = r.untrained.as_ref().and_then(|u| u.prototypes.as_ref());
    // "v against the control's c (above / within the spread of / below it)".
    let against = |v: &[f64], c: Option<f64>| {
        let (mean, sd) = mean_and_sd(v);
        let verdict = |c: f64| if mean - sd > c { "above it" } else if mean + sd < c { "below it" } else if sd > 0.0 { "within the spread" } else { "level with it" };
        match c {
            Some(c) => format!("{} against the control's {c:.3} ({})", mean_sd(v), verdict(c)),
            None => mean_sd(v),
        }
    };
    // One figure of every seed's figures of a map.
    let of = |maps: &[&PrototypeFigures], f: &dyn Fn(&PrototypeFigures) -> Option<f64>| maps.iter().filter_map(|p| f(p)).collect::<Vec<_>>();
    let mut md = format!("Real place classification of the held-out query walk, top-1 over {} seed(s) (chance {:.3}; the seed paper: 91.25 % from renders only, 97.23 % after 10–20 % real):\n\n", renders.len(), 1.0 / first.by_reference.confusion.len().max(1) as f64);
    md += &format!("- by the class means of the renders: {}\n", against(&of(&renders, &|p| Some(p.by_reference.top1)), control.map(|c| c.by_reference.top1)));
    let self_labelled = of(&renders, &|p| p.self_labelled.as_ref().map(|c| c.top1));
    if !self_labelled.is_empty() {
        md += &format!("- the same, self-labelled on the unlabelled reference walk: {}\n", against(&self_labelled, control.and_then(|c| c.self_labelled.as_ref()).map(|c| c.top1)));
    }
    let (along, along_self) = (of(&renders, &|p| p.along_walk.as_ref().map(|a| a.strict.top1)), of(&renders, &|p| p.along_walk.as_ref().map(|a| a.self_labelled.top1)));
    if !along.is_empty() {
        let theirs = control.and_then(|c| c.along_walk.as_ref());
        md += &format!(
            "- along the walk (an own protocol: the class means' similarities filtered forward in frame order, `eval::walk_filter`; each frame's place from it and the frames before it): {}; self-labelled {}\n",
            against(&along, theirs.map(|a| a.strict.top1)),
            against(&along_self, theirs.map(|a| a.self_labelled.top1))
        );
    }
    let walk_maps: Vec<&PrototypeFigures> = b.walk_prototypes.iter().chain(r.spread.iter().filter_map(|c| c.target_walk_prototypes.as_ref())).collect();
    if !walk_maps.is_empty() {
        let theirs = r.untrained.as_ref().and_then(|u| u.walk_prototypes.as_ref());
        let self_along = |p: &PrototypeFigures| p.along_walk.as_ref().map(|a| a.self_labelled.top1);
        md += &format!(
            "- by the class means of the walk map (the twin rendered at the walk's nominal poses, one render per query frame, labelled by place): {}; self-labelled {}; self-labelled along the walk {}\n",
            against(&of(&walk_maps, &|p| Some(p.by_reference.top1)), theirs.map(|c| c.by_reference.top1)),
            against(&of(&walk_maps, &|p| p.self_labelled.as_ref().map(|c| c.top1)), theirs.and_then(|c| c.self_labelled.as_ref()).map(|c| c.top1)),
            against(&of(&walk_maps, &self_along), theirs.and_then(self_along))
        );
    }
    md += &format!("- by the network's head: {}\n", mean_sd(&std::iter::once(b.query_classification.as_ref().unwrap_or(&b.classification).top1).chain(r.spread.iter().filter_map(|c| c.target_query.as_ref().or(c.target.as_ref()).map(|t| t.top1))).collect::<Vec<_>>()));
    for (k, (fraction, a)) in r.after.iter().enumerate() {
        let tuned: Vec<&WithReal> = std::iter::once(a).chain(r.after_seeds.iter().filter_map(|(_, after)| after.get(k).map(|(_, f)| f))).filter_map(|f| f.prototypes.as_ref().and_then(|p| p.with_real.first())).collect();
        let Some(w) = tuned.first() else { continue };
        let theirs = control.and_then(|c| c.with_real.iter().find(|c| c.frames == w.frames));
        let values: Vec<f64> = tuned.iter().filter_map(|w| w.joined_self_labelled.as_ref().map(|c| c.top1)).collect();
        if !values.is_empty() {
            md += &format!("- fine-tuned on {:.0} % of ref ({} labelled frames), their class means joined with the renders' and self-labelled on the rest of the walk: {}\n", fraction * 100.0, w.frames, against(&values, theirs.and_then(|c| c.joined_self_labelled.as_ref()).map(|c| c.top1)));
        }
    }
    md + "\n"
}

/// One run's figures by the three protocols of the real walks (None: not measured).
#[derive(Default)]
struct Protocols {
    top1: Option<f64>,
    query_top1: Option<f64>,
    macro_f1: Option<f64>,
    /// (1) by the renders' centred class means ([`crate::eval::prototypes`]).
    renders: RenderMeanCells,
    /// (1) with the class means of labelled real frames (fine-tuned runs; the control's
    /// rows of their own).
    labelled: LabelledMeanCells,
    twin_top1: Option<f64>,
    twin_within_one: Option<f64>,
    /// (2) with each side less its own mean (what every real frame shares, and every render).
    twin_centred: [Option<f64>; 2],
    pooled: Option<f64>,
    grid: Option<f64>,
    grid_auc: Option<f64>,
}

impl Protocols {
    fn of(f: &super::RealFigures) -> Self {
        let at1 = |v: &Option<crate::eval::vpr::VprFigures>| v.as_ref().map(|v| v.recall_at[0]);
        Protocols {
            top1: Some(f.classification.top1),
            query_top1: f.query_classification.as_ref().map(|c| c.top1),
            macro_f1: Some(f.classification.macro_f1),
            renders: RenderMeanCells::of(&f.prototypes),
            labelled: LabelledMeanCells::of(f.prototypes.as_ref().and_then(|p| p.with_real.first())),
            twin_top1: f.localisation.as_ref().map(|l| l.top1),
            twin_within_one: f.localisation.as_ref().map(|l| l.within_one),
            twin_centred: [f.localisation.as_ref().map(|l| l.centred_top1), f.localisation.as_ref().map(|l| l.centred_within_one)],
            pooled: at1(&f.vpr),
            grid: at1(&f.vpr_grid),
            grid_auc: f.vpr_grid.as_ref().map(|v| v.auc_pr),
        }
    }

    fn of_row(c: &ModelRow) -> Self {
        Protocols {
            top1: c.target.as_ref().map(|t| t.top1),
            query_top1: c.target_query.as_ref().map(|t| t.top1),
            macro_f1: c.target.as_ref().map(|t| t.macro_f1),
            renders: RenderMeanCells::of(&c.target_prototypes),
            labelled: LabelledMeanCells::of(c.target_prototypes.as_ref().and_then(|p| p.with_real.first())),
            twin_top1: c.target_localisation.as_ref().map(|l| l.top1),
            twin_within_one: c.target_localisation.as_ref().map(|l| l.within_one),
            twin_centred: [c.target_localisation.as_ref().map(|l| l.centred_top1), c.target_localisation.as_ref().map(|l| l.centred_within_one)],
            pooled: c.target_recall_at_1,
            grid: c.target_grid_recall_at_1,
            grid_auc: c.target_grid_auc_pr,
        }
    }
}

/// The query walk by the renders' class means: top-1 and within ±1 centred on the
/// reference walk, top-1 centred on itself, top-1 self-labelled on the reference walk, and
/// top-1 strict and self-labelled along the walk.
#[derive(Default)]
struct RenderMeanCells {
    strict: Option<f64>,
    within_one: Option<f64>,
    walk_centred: Option<f64>,
    self_labelled: Option<f64>,
    /// Strict and self-labelled, filtered along the walk's order.
    along_walk: [Option<f64>; 2],
}

impl RenderMeanCells {
    fn of(p: &Option<crate::eval::prototypes::PrototypeFigures>) -> Self {
        p.as_ref().map_or_else(Self::default, |p| RenderMeanCells {
            strict: Some(p.by_reference.top1),
            within_one: Some(p.by_reference.within_one()),
            walk_centred: Some(p.by_walk.top1),
            self_labelled: p.self_labelled.as_ref().map(|c| c.top1),
            along_walk: [p.along_walk.as_ref().map(|a| a.strict.top1), p.along_walk.as_ref().map(|a| a.self_labelled.top1)],
        })
    }
}

/// The query walk by the class means of labelled reference frames: joined with the
/// renders', joined and self-labelled on the rest of the reference walk, and alone (top-1).
#[derive(Default)]
struct LabelledMeanCells {
    joined: Option<f64>,
    joined_self_labelled: Option<f64>,
    alone: Option<f64>,
}

impl LabelledMeanCells {
    fn of(w: Option<&crate::eval::prototypes::WithReal>) -> Self {
        w.map_or_else(Self::default, |w| LabelledMeanCells { joined: Some(w.joined.top1), joined_self_labelled: w.joined_self_labelled.as_ref().map(|c| c.top1), alone: Some(w.real_only.top1) })
    }
}

/// The three protocols on the real walks in one table, mean ± sd over the main model's
/// seeds: (1) place classification of real frames, (2) localisation of the query walk
/// against the twin's renders by nearest render, (3) real-to-real retrieval — for the
/// control (the network at its initial weights), renders only, after each fine-tuning, and
/// each `[compare]` model beside it (one seed).
fn protocols_table(r: &Results) -> String {
    let Some(b) = r.before.as_ref().filter(|b| b.vpr.is_some()) else { return String::new() };
    let mut groups: Vec<(String, Vec<Protocols>)> = Vec::new();
    if let Some(u) = &r.untrained {
        let control = if r.init.is_some() { "the network at its initial weights (control)" } else { "the network untrained (control)" };
        // Its labelled-frame cells have rows of their own below.
        let figures = Protocols { labelled: LabelledMeanCells::default(), ..Protocols::of(u) };
        groups.push((control.to_string(), vec![figures]));
        // The control with each fraction's labelled reference frames as class means alone:
        // only their two cells.
        for w in u.prototypes.iter().flat_map(|p| &p.with_real) {
            let cells = Protocols { labelled: LabelledMeanCells::of(Some(w)), ..Protocols::default() };
            groups.push((format!("{control}, class means of {} labelled ref frames", w.frames), vec![cells]));
        }
    }
    groups.push(("renders only".to_string(), std::iter::once(Protocols::of(b)).chain(r.spread.iter().map(Protocols::of_row)).collect()));
    for (k, (fraction, a)) in r.after.iter().enumerate() {
        let seeds = r.after_seeds.iter().filter_map(|(_, after)| after.get(k)).map(|(_, f)| Protocols::of(f));
        groups.push((format!("fine-tuned on {:.0} % of ref", fraction * 100.0), std::iter::once(Protocols::of(a)).chain(seeds).collect()));
    }
    // The `[compare]` models beside the main one (the seed paper's ViL), renders only.
    for c in r.comparison.iter().skip(1) {
        groups.push((format!("{} beside it, renders only", c.model), vec![Protocols::of_row(c)]));
    }
    let mut md = "## Three protocols on the real walks\n\n(1) place classification of the real frames (renders only: every ref and query frame, and the query walk alone; fine-tuned: the held-out query walk) by the network's head, and of the query walk by the class means of its 4×4 grid descriptors of the test renders (each render less the renders' mean, each query frame less the reference walk's mean or, transductively, the query walk's own; self-labelled on ref: the class means joined with those of the unlabelled reference walk labelled by them, until the labels settle; `eval::prototypes`; fine-tuned, also with the class means of the labelled reference frames joined to the renders', joined and self-labelled on the rest of the reference walk, and alone; along the walk: an own protocol, the class means' similarities of the query walk's frames filtered forward in their order, `eval::walk_filter`); (2) localisation against the twin: each query frame placed by its nearest render (4×4 grid descriptor, cosine; the test renders are the map), no classifier, as described and centred (each side less its own mean: the query walk's and the map's); (3) real-to-real retrieval of the query walk against the reference walk. Mean ± sd over the row's seeds.\n\n| model | seeds | (1) top-1 | (1) top-1, query walk | (1) macro F1 | (1) class means top-1 | (1) class means ±1 | (1) class means, walk-centred top-1 | (1) class means self-labelled on ref | (1) class means along the walk | (1) self-labelled, along the walk | (1) class means with the labelled real frames | (1) with the labelled real frames, self-labelled on ref | (1) labelled real frames' class means alone | (2) place top-1 | (2) within ±1 | (2) centred top-1 | (2) centred ±1 | (3) R@1 pooled | (3) R@1 grid | (3) AUC-PR grid |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n".to_string();
    for (name, runs) in &groups {
        let col = |f: &dyn Fn(&Protocols) -> Option<f64>| mean_sd(&runs.iter().filter_map(f).collect::<Vec<_>>());
        md += &format!("| {name} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n", runs.len(), col(&|p| p.top1), col(&|p| p.query_top1), col(&|p| p.macro_f1), col(&|p| p.renders.strict), col(&|p| p.renders.within_one), col(&|p| p.renders.walk_centred), col(&|p| p.renders.self_labelled), col(&|p| p.renders.along_walk[0]), col(&|p| p.renders.along_walk[1]), col(&|p| p.labelled.joined), col(&|p| p.labelled.joined_self_labelled), col(&|p| p.labelled.alone), col(&|p| p.twin_top1), col(&|p| p.twin_within_one), col(&|p| p.twin_centred[0]), col(&|p| p.twin_centred[1]), col(&|p| p.pooled), col(&|p| p.grid), col(&|p| p.grid_auc));
    }
    md + "\nChance: one place in the number of places for (1) and (2).\n\n"
}

/// Sequence matching on the walks, its own protocol: every descriptor (the model's pooled
/// and grid descriptors before and after fine-tuning, the untrained control, SAD, HOG) with
/// SeqSLAM-style matching, beside its single-image Recall@1.
fn sequence_table(r: &Results) -> String {
    let Some(b) = &r.before else { return String::new() };
    let p = crate::eval::sequence::SequenceParams::default();
    let contrast = if p.contrast_window == 0 { "no contrast normalisation".to_string() } else { format!("contrast over ±{} references", p.contrast_window) };
    let mut md = format!("## Sequence matching (own protocol: SeqSLAM-style, the last {} frames of each walk, velocities {}–{}, {contrast})\n\n| descriptor | single-image R@1 | sequence R@1 | sequence R@5 | sequence AUC-PR |\n|---|---:|---:|---:|---:|\n", p.length, p.velocities.0, p.velocities.1);
    let row = |name: &str, single: Option<&crate::eval::vpr::VprFigures>, seq: &crate::eval::vpr::VprFigures| format!("| {name} | {} | {:.3} | {:.3} | {:.3} |\n", single.map_or("–".into(), |v| format!("{:.3}", v.recall_at[0])), seq.recall_at[0], seq.recall_at[1], seq.auc_pr);
    let mut runs = vec![("this model, renders only".to_string(), b)];
    runs.extend(r.after.iter().map(|(fraction, a)| (format!("this model, fine-tuned on {:.0} % of ref", fraction * 100.0), a)));
    runs.extend(r.untrained.iter().map(|u| ("the same network untrained".to_string(), u)));
    let mut any = false;
    for (run, f) in runs {
        if let Some([pooled, grid]) = &f.vpr_sequence {
            md += &row(&format!("{run}, pooled embedding"), f.vpr.as_ref(), pooled);
            md += &row(&format!("{run}, 4×4 feature grid"), f.vpr_grid.as_ref(), grid);
            any = true;
        }
    }
    if let Some([sad, hog]) = &r.sequence_baselines {
        md += &row("SAD of 32×24 pixels (training-free)", r.sad_baseline.as_ref(), sad);
        md += &row("HOG of 64×48 pixels, cosine (training-free)", r.hog_baseline.as_ref(), hog);
        any = true;
    }
    if !any {
        return String::new();
    }
    md + "\nA query here is matched with the frames before it on its walk, assuming both walks run the same way: temporal context, not single-image recognition, so these rows are not comparable with the published ones.\n\n"
}

/// Twin fidelity on the real walks (`[twin]`).
fn twin_table(r: &Results) -> String {
    let Some(first) = r.twin.first() else { return String::new() };
    let mut md = format!("## Twin fidelity (training-free: each real frame placed among the twin's renders at the walk's poses, pose set `{}`, camera `{}`)\n\n| walk | descriptor | {} |\n|---|---|---:|---:|---:|---:|---:|---:|---:|---:|\n", first.pose_set, first.camera, crate::twin::Fidelity::HEADER);
    for (walk, s) in ["ref", "query", "query, twin fitted on ref"].iter().zip(&r.twin) {
        for (name, f) in &s.descriptors {
            md += &format!("| {walk} | {name} | {} |\n", f.cells());
        }
    }
    md += "\nChance is one place in the walk's count; `_centred` rows: each side less its own mean over the walk. `twin/ref/sheet.png` and `twin/query/sheet.png`: real frame | render at its pose | difference, one row per place.\n\n";
    if let Some(fitted) = r.twin.get(2) {
        md += &format!("The fitted twin (`twin/fit/fitted.toml`; `twin/fit/fit.json` holds every step, `twin/query-fitted/sheet.png` its sheet), rendered through the camera (as fitted, or the scene's when `[twin] fit` leaves it): {}.\n\n", fitted.rendered.map(|c| c.summary()).unwrap_or_else(|| "not a fisheye".into()));
    }
    md
}

/// The frozen network's blocks as the descriptor's layer (`[twin] blocks`).
fn blocks_table(r: &Results) -> String {
    if r.descriptor_blocks.is_empty() {
        return String::new();
    }
    let mut md = "## Descriptor block (training-free: the frozen pretrained network's 4×4 grid after each block)\n\n| block | real R@1 grid | AUC-PR grid | R@1 grid centred | twin: query place top-1 | within ±1 place |\n|---:|---:|---:|---:|---:|---:|\n".to_string();
    for b in &r.descriptor_blocks {
        md += &format!("| {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |\n", b.block, b.grid.recall_at[0], b.grid.auc_pr, b.grid_centred.recall_at[0], b.twin.place_top1, b.twin.within_one_place);
    }
    md + "\nThe real rows retrieve the query walk against the reference walk; the twin rows place each query frame among the twin's renders at the walk's poses (`twin/blocks/`).\n\n"
}

/// The clip check on the real walks (`[clips]`).
fn clips_table(r: &Results) -> String {
    let Some(c) = &r.clips else { return String::new() };
    let mut md = format!("## Clip pairs of the real walks (issue #14's real check: {}-frame clips every {} frames)\n\n{} query and {} reference clips, {} positive pairs (reference centre a ground-truth match of the query centre) and {} negatives (30 frames or more from every match). Rendered along the twin's walk: {} clips, train pairs {} + / {} −, validation pairs {} + / {} −.\n\n| method | θ from | θ | accuracy | precision | recall | F1 | ROC AUC | clip R@1 |\n|---|---|---:|---:|---:|---:|---:|---:|---:|\n", c.length, c.stride, c.real_clips[0], c.real_clips[1], c.real_pairs[0], c.real_pairs[1], c.rendered_clips, c.rendered_pairs[0], c.rendered_pairs[1], c.rendered_pairs[2], c.rendered_pairs[3]);
    for row in &c.rows {
        md += &format!("| {} | {} | {:.3} | {} | {} | {} | {} | {:.3} | {:.3} |\n", row.method, row.threshold_from, row.threshold, pct(row.accuracy), pct(row.precision), pct(row.recall), pct(row.f1), row.auc, row.recall_at_1);
    }
    md + "\nθ \"best on these pairs\" is chosen on the real pairs themselves: an upper bound for every method alike; ROC AUC and clip R@1 need no threshold.\n\n"
}

/// Fine-tuning of the main model and of each spread seed's (`[finetune] every_seed`):
/// per fraction, mean ± sd over the seeds of the query walk's figures.
fn finetune_seeds_table(r: &Results) -> String {
    if r.after_seeds.is_empty() || r.after.is_empty() {
        return String::new();
    }
    let seeds = 1 + r.after_seeds.len();
    let mut md = format!("## Fine-tuning over {seeds} seeds (the main recipe's models, each fine-tuned the same way; mean ± sd)\n\n| labelled real frames | query top-1 | R@1 pooled | R@1 grid | R@1 grid centred | R@1 grid, sequences |\n|---|---:|---:|---:|---:|---:|\n");
    let at1 = |v: &Option<crate::eval::vpr::VprFigures>| v.as_ref().map(|v| v.recall_at[0]);
    for (k, (fraction, _)) in r.after.iter().enumerate() {
        let runs: Vec<&super::RealFigures> = std::iter::once(&r.after[k].1).chain(r.after_seeds.iter().filter_map(|(_, a)| a.get(k).map(|x| &x.1))).collect();
        let col = |f: &dyn Fn(&super::RealFigures) -> Option<f64>| mean_sd(&runs.iter().filter_map(|x| f(x)).collect::<Vec<_>>());
        md += &format!(
            "| {:.0} % of ref | {} | {} | {} | {} | {} |\n",
            fraction * 100.0,
            col(&|x| Some(x.classification.top1)),
            col(&|x| at1(&x.vpr)),
            col(&|x| at1(&x.vpr_grid)),
            col(&|x| at1(&x.vpr_grid_centred)),
            col(&|x| x.vpr_sequence.as_ref().map(|s| s[1].recall_at[0])),
        );
    }
    md + "\nThe renders-only figures of the same seeds are the main recipe's row of the levers table (or the run-to-run spread table).\n\n"
}

/// The Markdown report.
pub fn markdown(r: &Results) -> String {
    let mut md = format!("# Workbench: {}\n\nTarget: {}. Model parameters: {}. Config hash `{}`{}.\n\n", r.experiment, r.target, r.parameters, &r.config_hash[..16], r.git_revision.as_deref().map_or(String::new(), |g| format!(", revision `{}`", &g[..g.len().min(12)])));
    md += &format!("Initialised from: {}.\n\n", r.init.as_deref().unwrap_or("random weights (seeded)"));
    md += &headline_block(r);
    md += &protocols_table(r);
    md += &classification_table("Synthetic test split (unseen 1 m cells of the training render)", &r.synthetic_test);
    if let Some(t) = &r.test_renders {
        md += &classification_table("Test renders (the training profile, a new render seed)", t);
    }
    let of = if r.before.as_ref().is_some_and(|b| b.vpr.is_some()) { "ref" } else { "the real photos" };
    if let Some(b) = &r.before {
        if b.vpr.is_some() {
            md += "## Place retrieval on the real corridor (query walk vs reference walk, tolerance ±2 frames)\n\n| method | R@1 | R@5 | R@10 | AUC-PR (VPR-Bench) | AP | measured here |\n|---|---:|---:|---:|---:|---:|---|\n";
            let row = |name: &str, f: &crate::eval::vpr::VprFigures| format!("| {name} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | yes |\n", f.recall_at[0], f.recall_at[1], f.recall_at[2], f.auc_pr, f.average_precision);
            let mut runs = vec![("this model, renders only (before)".to_string(), b)];
            runs.extend(r.after.iter().map(|(fraction, a)| (format!("this model, fine-tuned on {:.0} % of ref", fraction * 100.0), a)));
            runs.extend(r.untrained.iter().map(|u| (format!("the same network untrained ({})", if r.init.is_some() { "its initial weights" } else { "random weights" }), u)));
            for (run, f) in runs {
                for (descriptor, v) in [("pooled embedding", &f.vpr), ("4×4 feature grid", &f.vpr_grid), ("4×4 feature grid, centred per walk", &f.vpr_grid_centred)] {
                    if let Some(v) = v {
                        md += &row(&format!("{run}, {descriptor}"), v);
                    }
                }
            }
            let centred = r.centred_baselines.as_ref();
            for (name, v) in [("SAD of 32×24 pixels (training-free)", r.sad_baseline.as_ref()), ("SAD of 32×24 pixels, centred per walk (training-free)", centred.map(|c| &c[0])), ("HOG of 64×48 pixels, cosine (training-free)", r.hog_baseline.as_ref()), ("HOG of 64×48 pixels, cosine, centred per walk (training-free)", centred.map(|c| &c[1]))] {
                if let Some(v) = v {
                    md += &row(name, v);
                }
            }
            for p in CORRIDOR_PUBLISHED {
                md += &format!("| {} (VPR-Bench, published) | {:.3} | | | {:.3} | | no |\n", p.method, p.recall_at_1, p.auc_pr);
            }
            md += "\nRows centred per walk subtract each walk's mean descriptor before matching: no labels, but the whole walk at once (the published rows match single images).\n\n";
            md += &sequence_table(r);
            md += &clips_table(r);
            md += &twin_table(r);
            md += &blocks_table(r);
        }
        md += &format!("## Place classification on the real photos{}\n\n| model | frames | top-1 | macro P | macro R | macro F1 |\n|---|---|---:|---:|---:|---:|\n", if b.vpr.is_some() { format!(" (classes by frame index: frame i of an n-frame walk is place ⌊{}·i/n⌋)", r.synthetic_test.per_class.len()) } else { String::new() });
        let crow = |name: &str, f: &super::RealFigures| format!("| {name} | {} | {} | {} | {} | {} |\n", f.classified, pct(f.classification.top1), pct(f.classification.macro_precision), pct(f.classification.macro_recall), pct(f.classification.macro_f1));
        md += &crow("renders only (before)", b);
        for (fraction, a) in &r.after {
            md += &crow(&format!("fine-tuned on {:.0} % of {of} (after)", fraction * 100.0), a);
        }
        md.push('\n');
    }
    let target = if r.before.is_some() { "real" } else { "target" };
    let cell = |c: &ModelRow, f: fn(&crate::eval::Classification) -> f64| c.target.as_ref().map_or("–".to_string(), |x| pct(f(x)));
    let recall = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.3}"));
    let r1 = |c: &ModelRow| recall(c.target_recall_at_1);
    let g1 = |c: &ModelRow| recall(c.target_grid_recall_at_1);
    let c1 = |c: &ModelRow| recall(c.target_grid_centred_recall_at_1);
    if r.comparison.len() > 1 {
        md += &format!("## Model comparison (same renders; the main recipe, or a `[compare]` entry's own size, epochs and learning rate)\n\n| model | parameters | train img/s | synthetic top-1 | synthetic F1 | {target} top-1 | {target} P | {target} R | {target} F1 | {target} R@1 | {target} R@1 grid | {target} R@1 grid centred |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
        for c in &r.comparison {
            md += &format!("| {} | {} | {:.1} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n", c.model, c.parameters, c.train_images_per_s, pct(c.synthetic.top1), pct(c.synthetic.macro_f1), cell(c, |x| x.top1), cell(c, |x| x.macro_precision), cell(c, |x| x.macro_recall), cell(c, |x| x.macro_f1), r1(c), g1(c), c1(c));
        }
        md.push('\n');
    }
    if let (false, Some(main)) = (r.spread.is_empty(), r.comparison.first()) {
        md += &format!("## Run-to-run spread ({}, the same recipe and renders, other seeds)\n\n| seed | synthetic top-1 | {target} top-1 | {target} R@1 | {target} R@1 grid | {target} R@1 grid centred |\n|---|---:|---:|---:|---:|---:|\n", main.model);
        let rows: Vec<&ModelRow> = std::iter::once(main).chain(&r.spread).collect();
        for c in &rows {
            md += &format!("| {} | {} | {} | {} | {} | {} |\n", c.seed.map_or("main".to_string(), |s| s.to_string()), pct(c.synthetic.top1), cell(c, |x| x.top1), r1(c), g1(c), c1(c));
        }
        let spread = |f: &dyn Fn(&ModelRow) -> Option<f64>| mean_sd(&rows.iter().filter_map(|c| f(c)).collect::<Vec<_>>());
        md += &format!("| mean ± sd | {} | {} | {} | {} | {} |\n\n", spread(&|c| Some(c.synthetic.top1)), spread(&|c| c.target.as_ref().map(|t| t.top1)), spread(&|c| c.target_recall_at_1), spread(&|c| c.target_grid_recall_at_1), spread(&|c| c.target_grid_centred_recall_at_1));
    }
    if let (false, Some(main)) = (r.ablation.is_empty(), r.comparison.first()) {
        md += &format!("## Ablation: each randomisation factor off in turn ({}, same recipe; change against all factors on)\n\n| training renders | synthetic top-1 | {target} top-1 | change | {target} F1 | {target} R@1 | change |\n|---|---:|---:|---:|---:|---:|---:|\n", main.model);
        let delta = |a: Option<f64>, b: Option<f64>| a.zip(b).map_or("–".to_string(), |(a, b)| format!("{:+.1} pt", 100.0 * (a - b)));
        let base_top1 = main.target.as_ref().map(|t| t.top1);
        md += &format!("| all factors on | {} | {} | | {} | {} | |\n", pct(main.synthetic.top1), cell(main, |x| x.top1), cell(main, |x| x.macro_f1), r1(main));
        for a in &r.ablation {
            md += &format!("| without {} | {} | {} | {} | {} | {} | {} |\n", a.without.as_deref().unwrap_or("?"), pct(a.synthetic.top1), cell(a, |x| x.top1), delta(a.target.as_ref().map(|t| t.top1), base_top1), cell(a, |x| x.macro_f1), r1(a), delta(a.target_recall_at_1, main.target_recall_at_1));
        }
        md += "\nA factor whose removal lowers the target figures helps the transfer; differences of a few points are within the run-to-run spread of a small experiment.\n\n";
    }
    md += &levers_table(r, target);
    md += &finetune_seeds_table(r);
    if let Some(p) = &r.pose_retrieval {
        let m = |v: Option<f64>, unit: &str| v.map_or("–".to_string(), |v| format!("{v:.2} {unit}"));
        md += &format!("## Pose retrieval of the posed real photos among the training renders (nearest render's pose)\n\n| photos | same-class R@1 | R@5 | R@10 | median position error | median orientation error |\n|---:|---:|---:|---:|---:|---:|\n| {} | {:.3} | {:.3} | {:.3} | {} | {} |\n\n", p.queries, p.recall_at[0], p.recall_at[1], p.recall_at[2], m(p.median_position_error_m, "m"), m(p.median_orientation_error_deg, "°"));
    }
    if let Some(h) = &r.held_out {
        md += &classification_table("Held-out synthetic domain", h);
    }
    if let Some(g) = &r.domain_gap {
        md += &format!("## Domain gap (embedding space, synthetic test split vs target)\n\n| Fréchet distance | KID (MMD², cubic kernel) | domain classifier accuracy | proxy A-distance |\n|---:|---:|---:|---:|\n| {:.3} | {:.4} | {} | {:.3} |\n\n", g.frechet, g.kid, pct(g.domain_accuracy), g.proxy_a_distance);
    }
    if !r.training().is_empty() {
        md += "## Training\n\n| epoch | loss | train acc | val acc | lr |\n|---:|---:|---:|---:|---:|\n";
        for e in r.training() {
            md += &format!("| {} | {:.4} | {} | {} | {:.2e} |\n", e.epoch, e.train_loss, pct(e.train_acc), e.val_acc.map_or("-".into(), pct), e.lr);
        }
        md.push('\n');
    }
    if !r.gates.is_empty() {
        md += "## Gates\n\n| gate | value | minimum | |\n|---|---:|---:|---|\n";
        for (name, v, min, ok) in &r.gates {
            md += &format!("| {name} | {v:.3} | {min:.3} | {} |\n", if *ok { "pass" } else { "**FAIL**" });
        }
    }
    md
}

/// The report's figures as SVG: training curves, precision–recall curves, confusion
/// matrices. A plot that cannot be drawn says why in its place.
fn figures_html(r: &Results) -> String {
    use super::plots;
    let mut out = String::new();
    let mut put = |title: &str, svg: Result<String, String>| {
        out += &format!("<h3>{}</h3>", escape(title));
        out += &svg.unwrap_or_else(|e| format!("<p>plot unavailable: {}</p>", escape(&e)));
    };
    for c in &r.comparison {
        if c.training.is_empty() {
            continue;
        }
        let n = c.training.len() as f64;
        let max_loss = c.training.iter().map(|e| e.train_loss).fold(1e-9, f64::max);
        let s = vec![
            ("train loss".to_string(), 0, c.training.iter().map(|e| (e.epoch as f64, e.train_loss)).collect()),
            ("train accuracy".to_string(), 2, c.training.iter().map(|e| (e.epoch as f64, e.train_acc)).collect()),
            ("val accuracy".to_string(), 1, c.training.iter().filter_map(|e| e.val_acc.map(|v| (e.epoch as f64, v))).collect()),
        ];
        put(&format!("Training of {}: loss and accuracy per epoch", c.model), plots::lines(&c.model, "epoch", "loss / accuracy", (1.0, n.max(2.0)), max_loss.max(1.0) * 1.05, &s));
    }
    // Validation accuracy per epoch of runs that differ in one thing (the first seed of
    // each lever).
    let val_curves = |runs: Vec<(String, &ModelRow)>| {
        let s: Vec<plots::Series> = runs.into_iter().enumerate().map(|(k, (name, c))| (name, k, c.training.iter().filter_map(|e| e.val_acc.map(|v| (e.epoch as f64, v))).collect())).collect();
        let n = s.iter().flat_map(|x| x.2.iter().map(|p| p.0)).fold(2.0, f64::max);
        (s, n)
    };
    if let (false, Some(main)) = (r.ablation.is_empty(), r.comparison.first()) {
        let (s, n) = val_curves(std::iter::once(("all factors".to_string(), main)).chain(r.ablation.iter().map(|a| (format!("without {}", a.without.as_deref().unwrap_or("?")), a))).collect());
        put("Ablation: validation accuracy per epoch", plots::lines("ablation", "epoch", "val accuracy", (1.0, n), 1.02, &s));
    }
    if let (false, Some(main)) = (r.levers.is_empty(), r.comparison.first()) {
        let (s, n) = val_curves(std::iter::once(("main recipe".to_string(), main)).chain(r.levers.iter().filter_map(|l| l.runs.first().map(|c| (l.name.clone(), c)))).collect());
        put("Levers: validation accuracy per epoch (first seed)", plots::lines("levers", "epoch", "val accuracy", (1.0, n), 1.02, &s));
    }
    if let Some(v) = r.before.as_ref().and_then(|b| b.vpr.as_ref()) {
        let mut s = vec![("renders only".to_string(), 0, v.pr_curve.clone())];
        for (k, (f, a)) in r.after.iter().enumerate() {
            if let Some(v) = &a.vpr {
                s.push((format!("fine-tuned {:.0} %", f * 100.0), 1 + k, v.pr_curve.clone()));
            }
        }
        if let Some(sad) = &r.sad_baseline {
            s.push(("SAD".into(), 4, sad.pr_curve.clone()));
        }
        if let Some(hog) = &r.hog_baseline {
            s.push(("HOG".into(), 5, hog.pr_curve.clone()));
        }
        put("Precision–recall of the best match per query (VPR-Bench)", plots::lines("precision-recall", "recall", "precision", (0.0, 1.0), 1.02, &s));
    }
    if let Some(b) = &r.before {
        put("Confusion matrix: real frames, renders only", plots::confusion("real, before", &b.classification.confusion));
    }
    put("Confusion matrix: synthetic test split", plots::confusion("synthetic test", &r.synthetic_test.confusion));
    if !r.scatter.is_empty() {
        let mut domains: Vec<&str> = r.scatter.iter().map(|p| p.domain.as_str()).collect();
        domains.dedup();
        let groups: Vec<plots::Series> = domains.iter().enumerate().map(|(k, d)| (d.to_string(), k, r.scatter.iter().filter(|p| p.domain == *d).map(|p| (p.pc[0], p.pc[1])).collect())).collect();
        put("Embeddings of the synthetic test split and the target (first two principal components)", plots::scatter("embedding PCA", "PC 1", "PC 2", &groups));
    }
    out
}

/// A PNG thumbnail (at most 120 pixels wide) of `path` as a data URI.
pub(super) fn thumbnail(path: &Path) -> Result<String, String> {
    use base64::Engine;
    let img = crate::dataset::real::decode_image(path)?.thumbnail(120, 120);
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).map_err(|e| e.to_string())?;
    Ok(format!("data:image/png;base64,{}", base64::engine::general_purpose::STANDARD.encode(png)))
}

/// The grid of samples: a block per domain, a figure per class with the image, its true class
/// and the main model's prediction (green when right, red when wrong).
fn samples_html(r: &Results) -> String {
    if r.samples.is_empty() {
        return String::new();
    }
    let mut out = String::from("<h3>Samples with the main model's predictions (before fine-tuning)</h3>");
    let mut domains: Vec<&str> = r.samples.iter().map(|s| s.domain.as_str()).collect();
    domains.dedup();
    for d in domains {
        out += &format!("<h4>{}</h4><div class=\"grid\">", escape(d));
        for s in r.samples.iter().filter(|s| s.domain == d) {
            let img = match thumbnail(&s.path) {
                Ok(uri) => format!("<img src=\"{uri}\" alt=\"{}\">", escape(&s.path.display().to_string())),
                Err(e) => format!("<span>{}: {}</span>", escape(&s.path.display().to_string()), escape(&e)),
            };
            let colour = if s.truth == s.predicted { "#2c2" } else { "#d22" };
            out += &format!("<figure>{img}<figcaption>true {}<br><span style=\"color:{colour}\">predicted {}</span></figcaption></figure>", escape(&s.truth), escape(&s.predicted));
        }
        out += "</div>";
    }
    out
}

/// The self-contained HTML report.
pub fn html(r: &Results) -> String {
    let twin: String = if r.twin.is_empty() { String::new() } else { "<h3>Twin fidelity: real frame | render at its pose | difference, per place</h3><div class=\"grid\"><figure><img src=\"twin/ref/sheet.png\" alt=\"reference walk\"><figcaption>reference walk</figcaption></figure><figure><img src=\"twin/query/sheet.png\" alt=\"query walk\"><figcaption>query walk</figcaption></figure></div>".to_string() };
    page(&r.experiment, &markdown(r), &format!("<h2>Figures</h2>{}{}{twin}", figures_html(r), samples_html(r)))
}

/// A self-contained HTML page: the Markdown report `md` (headings, tables, paragraphs)
/// followed by `extra` (figures), titled after the experiment.
pub(super) fn page(experiment: &str, md: &str, extra: &str) -> String {
    let mut body = String::new();
    let mut in_table = false;
    for line in md.lines() {
        if let Some(t) = line.strip_prefix("### ") {
            body += &format!("<h3>{}</h3>", escape(t));
        } else if let Some(t) = line.strip_prefix("## ") {
            body += &format!("<h2>{}</h2>", escape(t));
        } else if let Some(t) = line.strip_prefix("# ") {
            body += &format!("<h1>{}</h1>", escape(t));
        } else if line.starts_with('|') {
            if line.contains("---") {
                continue;
            }
            if !in_table {
                body += "<table>";
                in_table = true;
            }
            let cells: Vec<String> = line.trim_matches('|').split('|').map(|c| format!("<td>{}</td>", escape(c.trim()).replace("**", ""))).collect();
            body += &format!("<tr>{}</tr>", cells.join(""));
        } else {
            if in_table {
                body += "</table>";
                in_table = false;
            }
            if !line.trim().is_empty() {
                body += &format!("<p>{}</p>", escape(line));
            }
        }
    }
    if in_table {
        body += "</table>";
    }
    format!("<!doctype html><html><head><meta charset=\"utf-8\"><title>simgap workbench: {}</title><style>body{{font-family:sans-serif;max-width:60em;margin:2em auto}}table{{border-collapse:collapse;margin:1em 0}}td{{border:1px solid #ccc;padding:.2em .6em}}tr:first-child td{{font-weight:bold;background:#f4f4f4}}div.grid{{display:flex;flex-wrap:wrap;gap:.5em}}figure{{margin:0;font-size:80%;text-align:center}}</style></head><body>{body}{extra}</body></html>", escape(experiment))
}

pub(super) fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// Writes `metrics.json`, `report.md` and `report.html` into `dir` (atomically).
pub fn write(dir: &Path, r: &Results) -> Result<(), WorkbenchError> {
    let json = serde_json::to_string_pretty(r).map_err(|e| super::io(dir, e))?;
    write_files(dir, &[("metrics.json", json), ("report.md", markdown(r)), ("report.html", html(r))])
}

/// Writes each `(name, text)` into `dir`, each file atomically (a killed run leaves the
/// old file or the new one, never half of one).
pub(super) fn write_files(dir: &Path, files: &[(&str, String)]) -> Result<(), WorkbenchError> {
    for (name, text) in files {
        let path = dir.join(name);
        crate::render::frame::write_atomic(&path, |f| std::io::Write::write_all(f, text.as_bytes())).map_err(|e| super::io(&path, e))?;
    }
    Ok(())
}

/// The headline figures of a result, by name, for comparisons.
pub fn headline(r: &Results) -> Vec<(String, f64)> {
    let mut out = vec![("synthetic test top-1".to_string(), r.synthetic_test.top1), ("synthetic test macro F1".to_string(), r.synthetic_test.macro_f1)];
    if let Some(b) = &r.before {
        if let Some(v) = &b.vpr {
            out.push(("real Recall@1 (before)".into(), v.recall_at[0]));
            out.push(("real AUC-PR (before)".into(), v.auc_pr));
        }
        if let Some(v) = &b.vpr_grid {
            out.push(("real Recall@1, 4×4 grid (before)".into(), v.recall_at[0]));
        }
        if let Some(v) = &b.vpr_grid_centred {
            out.push(("real Recall@1, 4×4 grid centred per walk (before)".into(), v.recall_at[0]));
        }
        out.push(("real classification top-1 (before)".into(), b.classification.top1));
        if let Some(l) = &b.localisation {
            out.push(("real localisation against the twin, place top-1 (before)".into(), l.top1));
            out.push(("real localisation against the twin, within ±1 place (before)".into(), l.within_one));
        }
        if let Some(p) = &b.prototypes {
            out.push(("real query walk by the renders' class means, top-1 (before)".into(), p.by_reference.top1));
            out.push(("real query walk by the renders' class means, within ±1 place (before)".into(), p.by_reference.within_one()));
            out.extend(p.self_labelled.as_ref().map(|c| ("real query walk by the renders' class means self-labelled on ref, top-1 (before)".to_string(), c.top1)));
            if let Some(a) = &p.along_walk {
                out.push(("real query walk by the renders' class means along the walk, top-1 (before)".into(), a.strict.top1));
                out.push(("real query walk by the renders' class means self-labelled on ref, along the walk, top-1 (before)".into(), a.self_labelled.top1));
            }
        }
    }
    if let Some(u) = &r.untrained {
        for w in u.prototypes.iter().flat_map(|p| &p.with_real) {
            out.push((format!("control: real query walk by the class means of renders and {} labelled ref frames, top-1", w.frames), w.joined.top1));
            out.push((format!("control: real query walk by {} labelled ref frames' class means alone, top-1", w.frames), w.real_only.top1));
            out.extend(w.joined_self_labelled.as_ref().map(|c| (format!("control: real query walk by the class means of renders and {} labelled ref frames, self-labelled on ref, top-1", w.frames), c.top1)));
        }
    }
    if let Some(p) = &r.pose_retrieval {
        out.extend(p.median_position_error_m.map(|v| ("real pose retrieval: median position error (m)".to_string(), v)));
    }
    for (f, a) in &r.after {
        if let Some(v) = &a.vpr {
            out.push((format!("real Recall@1 (after {:.0} %)", f * 100.0), v.recall_at[0]));
        }
        out.push((format!("real classification top-1 (after {:.0} %)", f * 100.0), a.classification.top1));
        if let Some(l) = &a.localisation {
            out.push((format!("real localisation against the twin, place top-1 (after {:.0} %)", f * 100.0), l.top1));
        }
        if let Some(p) = &a.prototypes {
            out.push((format!("real query walk by the renders' class means, top-1 (after {:.0} %)", f * 100.0), p.by_reference.top1));
            for w in &p.with_real {
                out.push((format!("real query walk by the class means of renders and labelled real frames, top-1 (after {:.0} %)", f * 100.0), w.joined.top1));
                out.push((format!("real query walk by the labelled real frames' class means alone, top-1 (after {:.0} %)", f * 100.0), w.real_only.top1));
                out.extend(w.joined_self_labelled.as_ref().map(|c| (format!("real query walk by the class means of renders and labelled real frames, self-labelled on ref, top-1 (after {:.0} %)", f * 100.0), c.top1)));
            }
        }
    }
    if let Some(h) = &r.held_out {
        out.push(("held-out synthetic top-1".into(), h.top1));
    }
    if let Some(g) = &r.domain_gap {
        out.push(("domain gap: Fréchet".into(), g.frechet));
        out.push(("domain gap: proxy A-distance".into(), g.proxy_a_distance));
    }
    out
}

/// A Markdown table of what moved between two results (figures present in either).
pub fn compare(old: &Results, new: &Results) -> String {
    let (a, b) = (headline(old), headline(new));
    let mut names: Vec<String> = a.iter().map(|(n, _)| n.clone()).collect();
    names.extend(b.iter().map(|(n, _)| n.clone()).filter(|n| !a.iter().any(|(m, _)| m == n)));
    let get = |v: &[(String, f64)], n: &str| v.iter().find(|(m, _)| m == n).map(|(_, x)| *x);
    let mut md = format!("| figure | {} | {} | change |\n|---|---:|---:|---:|\n", old.experiment, new.experiment);
    for n in names {
        let (x, y) = (get(&a, &n), get(&b, &n));
        let f = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.4}"));
        let delta = match (x, y) {
            (Some(x), Some(y)) => format!("{:+.4}", y - x),
            _ => "new / gone".into(),
        };
        md += &format!("| {n} | {} | {} | {delta} |\n", f(x), f(y));
    }
    md
}

/// Whether a lower value of the [`headline`] figure `name` is better (errors and gaps).
fn lower_is_better(name: &str) -> bool {
    name.contains("error") || name.starts_with("domain gap")
}

/// The figures of [`headline`] that got worse from `old` to `new` by more than `tolerance`
/// (fell, or rose for an error or a gap), each as a line naming it and both values; a
/// figure missing from `new` counts as worse.
pub fn regressions(old: &Results, new: &Results, tolerance: f64) -> Vec<String> {
    let b = headline(new);
    headline(old)
        .into_iter()
        .filter_map(|(name, x)| match b.iter().find(|(m, _)| *m == name).map(|(_, y)| *y) {
            None => Some(format!("{name}: {x:.4} → missing")),
            Some(y) => {
                let worse = if lower_is_better(&name) { y - x } else { x - y };
                (worse > tolerance).then(|| format!("{name}: {x:.4} → {y:.4} (worse by {worse:.4}, more than {tolerance})"))
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::mean_sd;

    #[test]
    fn regressions_by_hand() {
        let old: super::Results = serde_json::from_str(&std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/metrics-small.json")).unwrap()).unwrap();
        let mut new = old.clone();
        assert!(super::regressions(&old, &new, 0.0).is_empty());
        new.synthetic_test.top1 -= 0.05;
        new.domain_gap.as_mut().unwrap().frechet -= 1.0; // lower gap: better
        let r = super::regressions(&old, &new, 0.02);
        assert_eq!(r.len(), 1, "{r:?}");
        assert!(r[0].starts_with("synthetic test top-1") && r[0].contains("worse by 0.0500"), "{r:?}");
        assert!(super::regressions(&old, &new, 0.06).is_empty());
        new.domain_gap.as_mut().unwrap().frechet += 3.0; // a gap 2 above the old: worse
        let r = super::regressions(&old, &new, 0.06);
        assert!(r.len() == 1 && r[0].starts_with("domain gap: Fréchet") && r[0].contains("worse by 2.0000"), "{r:?}");
    }

    #[test]
    fn mean_and_sample_standard_deviation() {
        // Mean 2, sample variance ((1 + 0 + 1) / 2) = 1.
        assert_eq!(mean_sd(&[1.0, 2.0, 3.0]), "2.000 ± 1.000");
        assert_eq!(mean_sd(&[0.25]), "0.250");
        assert_eq!(mean_sd(&[]), "–");
    }
}
