//! What the workbench measures its models on besides the synthetic test split: the real
//! place-recognition walks, a labelled set of real photos (ImageFolder or CSV), or, when
//! there are no real photos, a held-out synthetic domain (the same pose set under another
//! profile and seed).

use super::{RealFigures, SampleView, WorkbenchError};
use crate::dataset::real::PlaceSet;
use crate::eval::prototypes::PrototypeFigures;
use crate::eval::vpr;
use crate::eval::{self as evaluation, Classification, Predictions};
use crate::model::ImageModel;
use crate::train::data::{ImageSet, Sample};
use std::path::PathBuf;

/// The target domain.
pub(super) enum Target {
    /// The real walks, cut into `places` classes by frame index.
    Walks {
        /// Reference and query walks with their ground truth.
        walks: PlaceSet,
        /// Place classes (frame i of an n-frame walk is place ⌊places·i/n⌋).
        places: usize,
    },
    /// Labelled real photos, labels in the training set's class indices (and camera poses
    /// where the CSV gives them).
    Labelled(Vec<Sample>),
    /// Renders of a held-out synthetic domain.
    Renders(ImageSet),
    /// Nothing to measure on.
    Absent,
}

/// The labelled renders the real query walk is localised against: to be described by the
/// measured model, or already described by it (a caller that predicted them anyway).
#[derive(Clone, Copy)]
pub(super) enum Map<'a> {
    /// Renders the model has not yet described.
    Renders(&'a [Sample]),
    /// The model's predictions on them.
    Described(&'a Predictions),
}

/// One model's figures on the target.
pub(super) struct Measured {
    /// Retrieval and classification on the walks, or classification of labelled photos.
    pub walks: Option<RealFigures>,
    /// Classification of held-out renders (the target when there are no real photos).
    pub held_out: Option<Classification>,
    /// The evaluated images, in order.
    pub samples: Vec<Sample>,
    /// What the model said about them (embeddings for the domain gap).
    pub predictions: Predictions,
    /// Index of the first image the classification counts (the query walk for "after").
    pub first_classified: usize,
}

impl Measured {
    /// Classification of the evaluated target images, real or held-out renders (none
    /// when the target is absent).
    pub fn classification(&self) -> Option<&Classification> {
        self.walks.as_ref().map(|w| &w.classification).or(self.held_out.as_ref())
    }

    /// One sample per class for the report's grid: the middle one of the class's
    /// classified images, labelled with `domain`.
    pub fn grid(&self, classes: &[String], domain: &str) -> Vec<SampleView> {
        grid(&self.samples[self.first_classified..], &self.predictions.truth[self.first_classified..], &self.predictions.predicted[self.first_classified..], classes, domain)
    }
}

/// One sample per class (the middle one of that class's samples, in order), with its
/// true and predicted class names.
pub(super) fn grid(samples: &[Sample], truth: &[usize], predicted: &[usize], classes: &[String], domain: &str) -> Vec<SampleView> {
    (0..classes.len())
        .filter_map(|c| {
            let of_class: Vec<usize> = (0..truth.len()).filter(|&i| truth[i] == c).collect();
            let &i = of_class.get(of_class.len() / 2)?;
            Some(SampleView { domain: domain.to_string(), path: samples[i].path.clone(), truth: classes[truth[i]].clone(), predicted: classes[predicted[i]].clone() })
        })
        .collect()
}

/// Classification of `samples` (every one) by `m`; `real` photos also give
/// [`RealFigures`] (without retrieval).
pub(super) fn classify(m: &dyn ImageModel, samples: &[Sample], classes: &[String], real: bool) -> Result<Measured, WorkbenchError> {
    let p = evaluation::predict(m, samples)?;
    let classification = Classification::of(classes, &p.truth, &p.predicted);
    let (walks, held_out) = if real { (Some(RealFigures { localisation: None, prototypes: None, walk_prototypes: None, vpr: None, vpr_grid: None, vpr_grid_centred: None, vpr_sequence: None, classification, classified: format!("{} labelled real images", samples.len()), query_classification: None }), None) } else { (None, Some(classification)) };
    Ok(Measured { walks, held_out, samples: samples.to_vec(), predictions: p, first_classified: 0 })
}

impl Target {
    /// Runs `m` over the target in one pass. On the walks (references, then queries) it
    /// gives the VPR figures of the queries against the references, from the pooled
    /// embeddings and from the grid descriptors, and the place classification of every frame or, with `queries_only`,
    /// of the query walk.
    /// `map` (labelled renders, e.g. the test renders) is the twin the query walk is also
    /// localised against ([`crate::eval::localise`]; skipped when empty) and classified by
    /// the class means of ([`crate::eval::prototypes`]); `labelled`: sets of reference
    /// frames (indices) whose labels are known, each of which makes class means of its own
    /// (a fine-tuned model: the frames it was fine-tuned on; the control: each fraction's).
    /// `walk_map` (labelled renders at the walk's poses, `Workbench::walk_map`; skipped when
    /// empty) classifies the query walk by its class means the same way.
    pub fn measure(&self, m: &dyn ImageModel, classes: &[String], queries_only: bool, labelled: &[Vec<usize>], map: Map, walk_map: &[Sample]) -> Result<Measured, WorkbenchError> {
        match self {
            Target::Walks { walks, places } => {
                let walk = |frames: &[PathBuf]| frames.iter().enumerate().map(|(i, p)| Sample { path: p.clone(), label: PlaceSet::place_of(i, frames.len(), *places), split: "test".into(), pose: None }).collect::<Vec<_>>();
                let mut samples = walk(&walks.references);
                samples.extend(walk(&walks.queries));
                let p = evaluation::predict(m, &samples)?;
                let nr = walks.references.len();
                // Queries against references, as they are or centred per walk.
                let retrieval = |descriptors: &[Vec<f32>], compare: vpr::WalkMatcher| {
                    let (refs, queries) = descriptors.split_at(nr);
                    compare(queries, refs, evaluation::retrieval::cosine, &walks.matches)
                };
                let start = if queries_only { nr } else { 0 };
                let described;
                let map = match map {
                    Map::Renders([]) => None,
                    Map::Renders(renders) => {
                        described = evaluation::predict(m, renders)?;
                        Some(&described)
                    }
                    Map::Described(r) => Some(r).filter(|r| !r.grids.is_empty()),
                };
                let localisation = map.map(|r| crate::eval::localise::localise(&p.grids[nr..], &p.truth[nr..], &r.grids, &r.truth));
                // The query walk classified by the map's class means, the real side centred
                // on the reference walk (unlabelled) and on the query walk itself; and by
                // the labelled reference frames' class means.
                let seen: Vec<Vec<(usize, usize)>> = labelled.iter().map(|set| set.iter().map(|&i| (i, p.truth[i])).collect()).collect();
                let by_means = |r: &Predictions| PrototypeFigures::of(classes, &r.grids, &r.truth, &p.grids[..nr], &seen, &p.grids[nr..], &p.truth[nr..]);
                let prototypes = map.map(by_means);
                let walk_prototypes = if walk_map.is_empty() { None } else { Some(by_means(&evaluation::predict(m, walk_map)?)) };
                let figures = RealFigures {
                    localisation,
                    prototypes,
                    walk_prototypes,
                    vpr: Some(retrieval(&p.embeddings, vpr::match_walks)),
                    vpr_grid: Some(retrieval(&p.grids, vpr::match_walks)),
                    vpr_grid_centred: Some(retrieval(&p.grids, vpr::match_walks_centred)),
                    vpr_sequence: Some([retrieval(&p.embeddings, vpr::match_walks_sequence), retrieval(&p.grids, vpr::match_walks_sequence)]),
                    classification: Classification::of(classes, &p.truth[start..], &p.predicted[start..]),
                    classified: if queries_only { "query walk (held out)" } else { "every ref and query frame" }.to_string(),
                    query_classification: Some(Classification::of(classes, &p.truth[nr..], &p.predicted[nr..])),
                };
                Ok(Measured { walks: Some(figures), held_out: None, samples, predictions: p, first_classified: start })
            }
            Target::Labelled(samples) => classify(m, samples, classes, true),
            Target::Renders(set) => classify(m, &set.samples, classes, false),
            Target::Absent => Ok(Measured { walks: None, held_out: None, samples: Vec::new(), predictions: Predictions { truth: Vec::new(), predicted: Vec::new(), embeddings: Vec::new(), grids: Vec::new() }, first_classified: 0 }),
        }
    }

    /// The label of the target in the report's sample grid and scatter plot.
    pub fn domain(&self) -> &'static str {
        match self {
            Target::Walks { .. } | Target::Labelled(_) => "real",
            Target::Renders(_) => "held-out synthetic",
            Target::Absent => "none",
        }
    }
}
