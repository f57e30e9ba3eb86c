//! Evaluation: classification metrics (the seed paper's Tables 4–6: top-1 accuracy, macro
//! precision, recall and F1, per-class figures, confusion matrix) and embedding retrieval
//! (nearest reference by cosine similarity, Recall@k, pose errors of the retrieved pose),
//! and classification of real frames by the centred class means of labelled renders
//! ([`prototypes`]), single frames or filtered along the walk ([`walk_filter`]).

pub mod gap;
pub mod localise;
pub mod metrics;
pub mod pairs;
pub mod predict;
pub mod prototypes;
pub mod retrieval;
pub mod sequence;
pub mod vpr;
pub mod walk_filter;

pub use metrics::Classification;

/// The index of the largest of `values`, the first on a tie; 0 when none is above −∞ (or
/// there are none): how a class is read off similarities or beliefs.
pub(crate) fn first_max(values: &[f64]) -> usize {
    values.iter().enumerate().fold((0, f64::NEG_INFINITY), |best, (c, &v)| if v > best.1 { (c, v) } else { best }).0
}
pub use predict::{predict, unit_embeddings, Predictions};
pub use retrieval::Retrieval;
