//! One trained model's row of the workbench tables ([`ModelRow`]) and how it is
//! measured: on the synthetic test split, the test renders and the target.

use super::target::{Map, Measured, Target};
use super::{train, Factor, RealFigures, Trained, WorkbenchError};
use crate::eval::vpr::VprFigures;
use crate::eval::gap::{self, GapFigures};
use crate::eval::{self as evaluation, Classification, Predictions};
use crate::train::data::Sample;
use serde::{Deserialize, Serialize};

/// One trained model of the comparison or the ablation table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelRow {
    /// Model preset.
    pub model: String,
    /// The randomisation factor switched off for its training set (ablation rows).
    #[serde(default)]
    pub without: Option<String>,
    /// Parameters.
    pub parameters: usize,
    /// Classification of the main synthetic test split.
    pub synthetic: Classification,
    /// Classification of the target (every real frame, or the held-out synthetic domain).
    #[serde(alias = "real")]
    pub target: Option<Classification>,
    /// Classification of the query walk alone, when the target is the real walks
    /// ([`RealFigures::query_classification`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_query: Option<Classification>,
    /// Real Recall@1 (renders only) with the pooled embedding, when the target is the
    /// real walks.
    #[serde(alias = "real_recall_at_1")]
    pub target_recall_at_1: Option<f64>,
    /// The same with the 4×4 grid descriptor.
    #[serde(default)]
    pub target_grid_recall_at_1: Option<f64>,
    /// The same with the 4×4 grid descriptor centred per walk.
    #[serde(default)]
    pub target_grid_centred_recall_at_1: Option<f64>,
    /// VPR-Bench AUC-PR of the grid descriptor on the walks.
    #[serde(default)]
    pub target_grid_auc_pr: Option<f64>,
    /// Recall@1 of sequence matching ([`crate::eval::sequence`]) with the grid descriptor.
    #[serde(default)]
    pub target_grid_sequence_recall_at_1: Option<f64>,
    /// The training seed, when it differs from the main recipe's (spread rows).
    #[serde(default)]
    pub seed: Option<u64>,
    /// Mean training images per second.
    pub train_images_per_s: f64,
    /// Seconds of training steps over all epochs (without evaluation and checkpoints).
    #[serde(default)]
    pub train_seconds: f64,
    /// Top-1 on the `[test_renders]` (a new render seed), when configured.
    #[serde(default)]
    pub test_renders_top1: Option<f64>,
    /// The domain gap between the synthetic test split and the target in this model's
    /// embedding space.
    #[serde(default)]
    pub domain_gap: Option<GapFigures>,
    /// Training curves (per epoch).
    #[serde(default)]
    pub training: Vec<train::EpochMetrics>,
    /// The query walk localised against the twin's renders ([`RealFigures::localisation`]).
    #[serde(default)]
    pub target_localisation: Option<crate::eval::localise::Localisation>,
    /// The query walk classified by the class means of the map's renders
    /// ([`RealFigures::prototypes`]).
    #[serde(default)]
    pub target_prototypes: Option<crate::eval::prototypes::PrototypeFigures>,
    /// The same by the walk map's class means ([`RealFigures::walk_prototypes`]).
    #[serde(default)]
    pub target_walk_prototypes: Option<crate::eval::prototypes::PrototypeFigures>,
    /// What real data its training saw beside the renders (`none`, or the adaptation
    /// method and its unlabelled frames); `None` in results written before it was kept.
    #[serde(default)]
    pub real_data: Option<String>,
}

/// What every trained model is measured on.
pub(super) struct EvalSet<'a> {
    /// The main render's synthetic test split.
    pub(super) synthetic: &'a [Sample],
    /// The `[test_renders]` (empty without them).
    pub(super) test_renders: &'a [Sample],
    /// The walk map (empty without `[twin]` or real walks; `Workbench::walk_map`).
    pub(super) walk_map: &'a [Sample],
    /// The class names.
    pub(super) classes: &'a [String],
    /// The target.
    pub(super) target: &'a Target,
}

impl EvalSet<'_> {
    /// The renders the real walk is localised against: the test renders, else the
    /// synthetic test split.
    pub(super) fn map(&self) -> Map<'_> {
        Map::Renders(if self.test_renders.is_empty() { self.synthetic } else { self.test_renders })
    }
}

/// The table row of a trained model, with what it predicted on the synthetic test split
/// and its figures on the target.
pub(super) fn row_of(name: &str, without: Option<Factor>, trained: &Trained, on: &EvalSet) -> Result<(ModelRow, Predictions, Measured, Option<Classification>), WorkbenchError> {
    let (classes, target) = (on.classes, on.target);
    let p = evaluation::predict(trained.model.as_ref(), on.synthetic)?;
    let t = if on.test_renders.is_empty() { None } else { Some(evaluation::predict(trained.model.as_ref(), on.test_renders)?) };
    // The map the real walk is localised against ([`EvalSet::map`]), already described.
    let measured = target.measure(trained.model.as_ref(), classes, false, &[], Map::Described(t.as_ref().unwrap_or(&p)), on.walk_map)?;
    let test_renders = t.map(|t| Classification::of(classes, &t.truth, &t.predicted));
    let domain_gap = (!measured.predictions.embeddings.is_empty()).then(|| gap::figures(&p.embeddings, &measured.predictions.embeddings));
    let recall_at_1 = |figures: fn(&RealFigures) -> &Option<VprFigures>| measured.walks.as_ref().and_then(|w| figures(w).as_ref()).map(|v| v.recall_at[0]);
    let speed = if trained.curves.is_empty() { 0.0 } else { trained.curves.iter().map(|e| e.images_per_s).sum::<f64>() / trained.curves.len() as f64 };
    let row = ModelRow {
        model: name.to_string(),
        without: without.map(|f| f.name().to_string()),
        parameters: trained.model.params().count(),
        synthetic: Classification::of(classes, &p.truth, &p.predicted),
        target: measured.classification().cloned(),
        target_query: measured.walks.as_ref().and_then(|w| w.query_classification.clone()),
        target_recall_at_1: recall_at_1(|w| &w.vpr),
        target_grid_recall_at_1: recall_at_1(|w| &w.vpr_grid),
        target_grid_centred_recall_at_1: recall_at_1(|w| &w.vpr_grid_centred),
        target_grid_auc_pr: measured.walks.as_ref().and_then(|w| w.vpr_grid.as_ref()).map(|v| v.auc_pr),
        target_grid_sequence_recall_at_1: measured.walks.as_ref().and_then(|w| w.vpr_sequence.as_ref()).map(|s| s[1].recall_at[0]),
        seed: None,
        train_images_per_s: speed,
        train_seconds: trained.curves.iter().map(|e| e.seconds).sum(),
        test_renders_top1: test_renders.as_ref().map(|c| c.top1),
        domain_gap,
        training: trained.curves.clone(),
        real_data: Some(trained.real_data.clone()),
        target_localisation: measured.walks.as_ref().and_then(|w| w.localisation.clone()),
        target_prototypes: measured.walks.as_ref().and_then(|w| w.prototypes.clone()),
        target_walk_prototypes: measured.walks.as_ref().and_then(|w| w.walk_prototypes.clone()),
    };
    Ok((row, p, measured, test_renders))
}
