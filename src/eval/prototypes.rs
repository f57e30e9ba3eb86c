//! Place classification by class means of labelled renders ("prototypes"), each domain
//! centred on its own mean: a classifier fitted on renders alone that reads a model's
//! descriptor instead of its softmax head.
//!
//! A head trained on renders learns whatever separates the renders, much of which real
//! frames do not share; the descriptor's direction keeps more of what does. Every render
//! descriptor is moved by the renders' mean and every real one by a real mean, which
//! removes what all renders share and what all real frames share (the first-order part of
//! the domain shift, as CORAL's second-order alignment removes more), and each class is the
//! mean of its renders' unit-length centred descriptors. A real frame is given the class
//! whose mean is nearest by cosine similarity.
//!
//! The real mean is taken over unlabelled real frames: the reference walk's when a query
//! walk is classified ([`PrototypeFigures::by_reference`], never the walk being classified)
//! or the classified walk's own ([`PrototypeFigures::by_walk`], transductive: every frame
//! of the walk is seen, unlabelled, before any is classified).

use super::metrics::Classification;
use super::vpr::mean;
use serde::{Deserialize, Serialize};

/// The centred class means of labelled renders.
#[derive(Debug, Clone, PartialEq)]
pub struct Prototypes {
    /// The renders' mean descriptor, taken from every render before the class means.
    render_mean: Vec<f32>,
    /// One unit-length mean per class, None for a class without renders (never predicted).
    means: Vec<Option<Vec<f32>>>,
}

/// `d` scaled to unit length (zero stays zero).
fn unit(d: Vec<f32>) -> Vec<f32> {
    let norm = d.iter().map(|a| a * a).sum::<f32>().sqrt();
    if norm > 0.0 {
        d.into_iter().map(|a| a / norm).collect()
    } else {
        d
    }
}

/// `v` less `centre`, scaled to unit length.
fn unit_centred(v: &[f32], centre: &[f32]) -> Vec<f32> {
    unit(v.iter().zip(centre).map(|(a, c)| a - c).collect())
}

impl Prototypes {
    /// The prototypes of `renders` (descriptors, all of one length) with labels `labels`
    /// (each below `classes`).
    pub fn of(renders: &[Vec<f32>], labels: &[usize], classes: usize) -> Self {
        let render_mean = mean(renders);
        let mut sums: Vec<Option<Vec<f32>>> = vec![None; classes];
        for (v, &l) in renders.iter().zip(labels) {
            let u = unit_centred(v, &render_mean);
            match &mut sums[l] {
                Some(s) => s.iter_mut().zip(&u).for_each(|(a, b)| *a += b),
                slot => *slot = Some(u),
            }
        }
        let means = sums.into_iter().map(|s| s.map(unit)).collect();
        Prototypes { render_mean, means }
    }

    /// The class of each of `frames` (descriptors of the renders' length), each less
    /// `centre` (a real mean, [`mean`](super::vpr::mean)): the class mean of largest cosine similarity, the
    /// first on a tie; class 0 when there are no prototypes.
    pub fn classify(&self, frames: &[Vec<f32>], centre: &[f32]) -> Vec<usize> {
        frames
            .iter()
            .map(|f| {
                let u = unit_centred(f, centre);
                let mut best = (0, f32::NEG_INFINITY);
                for (c, m) in self.means.iter().enumerate() {
                    if let Some(m) = m {
                        let s: f32 = u.iter().zip(m).map(|(a, b)| a * b).sum();
                        if s > best.1 {
                            best = (c, s);
                        }
                    }
                }
                best.0
            })
            .collect()
    }

    /// The renders' mean the prototypes were centred on.
    pub fn render_mean(&self) -> &[f32] {
        &self.render_mean
    }
}

/// A walk classified by the prototypes of a model's descriptors of labelled renders.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrototypeFigures {
    /// The real frames centred on the mean of other, unlabelled real frames (the reference
    /// walk's, for the query walk): the strict figure.
    pub by_reference: Classification,
    /// The real frames centred on the classified walk's own mean (transductive).
    pub by_walk: Classification,
}

impl PrototypeFigures {
    /// Classifies `walk` (true classes `truth`) by the prototypes of `renders` (classes
    /// `labels`), centred once on `reference`'s mean and once on the walk's own.
    pub fn of(classes: &[String], renders: &[Vec<f32>], labels: &[usize], reference: &[Vec<f32>], walk: &[Vec<f32>], truth: &[usize]) -> Self {
        let p = Prototypes::of(renders, labels, classes.len());
        PrototypeFigures { by_reference: Classification::of(classes, truth, &p.classify(walk, &mean(reference))), by_walk: Classification::of(classes, truth, &p.classify(walk, &mean(walk))) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_class_means_after_centring() {
        // Renders of class 0 at (3, 1) and (3, 3), of class 1 at (1, 1) and (1, 3): mean
        // (2, 2); centred they are (1, ∓1) and (−1, ∓1), class means along +x and −x.
        let renders = vec![vec![3.0, 1.0], vec![3.0, 3.0], vec![1.0, 1.0], vec![1.0, 3.0]];
        let p = Prototypes::of(&renders, &[0, 0, 1, 1], 3);
        assert_eq!(p.render_mean(), &[2.0, 2.0]);
        assert_eq!(p.means[0].as_deref(), Some(&[1.0f32, 0.0][..]));
        assert_eq!(p.means[1].as_deref(), Some(&[-1.0f32, 0.0][..]));
        assert_eq!(p.means[2], None);
        // Real frames shifted by (10, 10) from the renders: uncentred every one would be
        // nearest the direction (1, 1); centred on their own mean (12, 12) they fall back
        // on their classes. Class 2 has no renders and is never given.
        let frames = vec![vec![13.5, 12.0], vec![10.5, 12.5], vec![13.0, 11.0], vec![11.0, 12.5]];
        let centre = mean(&frames);
        assert_eq!(centre, vec![12.0, 12.0]);
        assert_eq!(p.classify(&frames, &centre), vec![0, 1, 0, 1]);
        // Centred on the renders' mean instead, the shift wins: every frame is class 0.
        assert_eq!(p.classify(&frames, &[2.0, 2.0]), vec![0, 0, 0, 0]);
    }

    #[test]
    fn the_strict_figure_centres_on_the_reference_walk() {
        let classes: Vec<String> = ["a", "b"].iter().map(|s| s.to_string()).collect();
        let renders = vec![vec![1.0, 0.0], vec![-1.0, 0.0]];
        // The reference walk's mean is (0, 0); the query walk's is (2, 0), so centred on
        // its own the frame at (1, 0) reads as class b.
        let reference = vec![vec![1.0, 0.0], vec![-1.0, 0.0]];
        let walk = vec![vec![3.0, 0.0], vec![1.0, 0.0]];
        let f = PrototypeFigures::of(&classes, &renders, &[0, 1], &reference, &walk, &[0, 0]);
        assert_eq!(f.by_reference.top1, 1.0);
        assert_eq!(f.by_walk.top1, 0.5);
        assert_eq!(f.by_walk.confusion, vec![vec![1, 1], vec![0, 0]]);
    }
}
