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
//!
//! After fine-tuning on a few labelled real frames, those frames make class means of their
//! own (centred on the reference walk's mean), classified by alone and joined with the
//! renders' ([`Prototypes::joined`]: each class the unit mean of the two domains' means),
//! so that what the renders add to a little real data is measured by the same classifier.

use super::metrics::Classification;
use super::retrieval::cosine;
use super::vpr::mean;
use super::walk_filter::WALK_FILTER;
use serde::{Deserialize, Serialize};

/// Unit-length class means of unit-length centred descriptors.
#[derive(Debug, Clone, PartialEq)]
pub struct Prototypes {
    /// One unit-length mean per class, None for a class without descriptors (never
    /// predicted).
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
    /// The class means of `vectors` (descriptors, all of one length) with labels `labels`
    /// (each below `classes`), every vector less `centre` and scaled to unit length first.
    pub fn of(vectors: &[Vec<f32>], labels: &[usize], classes: usize, centre: &[f32]) -> Self {
        let mut sums: Vec<Option<Vec<f32>>> = vec![None; classes];
        for (v, &l) in vectors.iter().zip(labels) {
            let u = unit_centred(v, centre);
            match &mut sums[l] {
                Some(s) => s.iter_mut().zip(&u).for_each(|(a, b)| *a += b),
                slot => *slot = Some(u),
            }
        }
        Prototypes { means: sums.into_iter().map(|s| s.map(unit)).collect() }
    }

    /// The prototypes of labelled renders, centred on the renders' own mean.
    pub fn of_renders(renders: &[Vec<f32>], labels: &[usize], classes: usize) -> Self {
        Self::of(renders, labels, classes, &mean(renders))
    }

    /// Each class of `self` and `other` (prototypes of two domains, of one class count)
    /// the unit-length mean of the two, or the one that has the class.
    pub fn joined(&self, other: &Prototypes) -> Self {
        let means = self
            .means
            .iter()
            .zip(&other.means)
            .map(|(a, b)| match (a, b) {
                (Some(a), Some(b)) => Some(unit(a.iter().zip(b).map(|(x, y)| x + y).collect())),
                (a, b) => a.clone().or_else(|| b.clone()),
            })
            .collect();
        Prototypes { means }
    }

    /// The prototypes adapted to real `frames` (less `centre`) by self-labelling: each frame
    /// labelled by the nearest class mean — of `self` joined with the class means of the
    /// `known` frames (index into `frames`, class: labelled frames, which keep their class
    /// throughout) — the class means of all frames so labelled joined with `self`'s
    /// ([`Prototypes::joined`]), and the frames labelled again by the joined means, until
    /// no label changes or after `rounds` rounds. `self` stays the anchor of every round (a
    /// class mean moves at most halfway to its real frames), and a class no frame is
    /// labelled with keeps its own mean. Returns the adapted prototypes and the frames'
    /// labels they were made from.
    pub fn self_labelled(&self, frames: &[Vec<f32>], known: &[(usize, usize)], centre: &[f32], rounds: usize) -> (Self, Vec<usize>) {
        let classes = self.means.len();
        let keep_known = |labels: &mut Vec<usize>| known.iter().for_each(|&(i, c)| labels[i] = c);
        let (known_frames, known_labels): (Vec<Vec<f32>>, Vec<usize>) = known.iter().map(|&(i, c)| (frames[i].clone(), c)).unzip();
        let mut adapted = self.joined(&Prototypes::of(&known_frames, &known_labels, classes, centre));
        let mut labels = adapted.classify(frames, centre);
        keep_known(&mut labels);
        for _ in 0..rounds {
            adapted = self.joined(&Prototypes::of(frames, &labels, classes, centre));
            let mut next = adapted.classify(frames, centre);
            keep_known(&mut next);
            if next == labels {
                break;
            }
            labels = next;
        }
        (adapted, labels)
    }

    /// The class of each of `frames` (descriptors of the prototypes' length), each less
    /// `centre` (a real mean, [`mean`](super::vpr::mean)): the class mean of largest
    /// cosine similarity ([`cosine`]), the first on a tie; class 0 when there are no
    /// prototypes.
    pub fn classify(&self, frames: &[Vec<f32>], centre: &[f32]) -> Vec<usize> {
        self.similarities(frames, centre).iter().map(|s| super::first_max(s)).collect()
    }

    /// Each of `frames` (less `centre`) by its cosine similarity ([`cosine`]) to every
    /// class mean, −∞ for a class without one: what [`Prototypes::classify`] and the walk
    /// filter ([`super::walk_filter`]) read.
    pub fn similarities(&self, frames: &[Vec<f32>], centre: &[f32]) -> Vec<Vec<f64>> {
        frames
            .iter()
            .map(|f| {
                let u: Vec<f32> = f.iter().zip(centre).map(|(a, c)| a - c).collect();
                self.means.iter().map(|m| m.as_ref().map_or(f64::NEG_INFINITY, |m| cosine(&u, m))).collect()
            })
            .collect()
    }
}

/// The walk classified along its frames' order by the forward filter
/// ([`super::walk_filter::WALK_FILTER`]) over the class means' similarities: an own
/// protocol beside the single-image figures, causal (each frame's place from it and the
/// frames before it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlongWalk {
    /// By the renders' class means, centred on the reference walk's mean.
    pub strict: Classification,
    /// By the renders' class means self-labelled on the reference walk.
    pub self_labelled: Classification,
}

/// The walk classified with the class means of labelled real frames (those a model was
/// fine-tuned on), centred on the reference walk's mean.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WithReal {
    /// How many labelled real frames made class means.
    pub frames: usize,
    /// By the real frames' class means joined with the renders' ([`Prototypes::joined`]).
    pub joined: Classification,
    /// By the real frames' class means alone: what the renders add is `joined` less this.
    pub real_only: Classification,
    /// By the renders' class means self-labelled on the whole reference walk, its labelled
    /// frames keeping their classes ([`Prototypes::self_labelled`]): the labelled frames
    /// and the unlabelled rest of the walk together. None in figures written before it was
    /// measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joined_self_labelled: Option<Classification>,
}

/// The most rounds of [`Prototypes::self_labelled`] in [`PrototypeFigures`] (the real
/// corridor's walks settle within a few).
pub const SELF_LABEL_ROUNDS: usize = 10;

/// A walk classified by the prototypes of a model's descriptors of labelled renders.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrototypeFigures {
    /// The real frames centred on the mean of other, unlabelled real frames (the reference
    /// walk's, for the query walk): the strict figure.
    pub by_reference: Classification,
    /// The real frames centred on the classified walk's own mean (transductive).
    pub by_walk: Classification,
    /// As [`by_reference`](Self::by_reference), by the prototypes adapted to the unlabelled
    /// reference walk ([`Prototypes::self_labelled`], [`SELF_LABEL_ROUNDS`]): feature-level
    /// adaptation that sees neither a real label nor the classified walk. None in figures
    /// written before it was measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub self_labelled: Option<Classification>,
    /// With the class means of labelled reference frames, one entry per labelled set (a
    /// fine-tuned model: the frames it was fine-tuned on; the control: each fraction's);
    /// empty when no real frame was labelled.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub with_real: Vec<WithReal>,
    /// The walk classified along its order ([`AlongWalk`]); None in figures written before
    /// it was measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub along_walk: Option<AlongWalk>,
}

impl PrototypeFigures {
    /// Classifies `walk` (true classes `truth`) by the prototypes of `renders` (classes
    /// `labels`), centred once on `reference`'s mean and once on the walk's own; and, for
    /// each set in `labelled` (frames of `reference` with their classes: index, class), by
    /// the set's class means alone and joined with the renders', centred on `reference`'s
    /// mean; and by the renders' prototypes self-labelled on `reference`; and both kinds of
    /// the renders' prototypes along the walk's order (`walk` in walk order).
    pub fn of(classes: &[String], renders: &[Vec<f32>], labels: &[usize], reference: &[Vec<f32>], labelled: &[Vec<(usize, usize)>], walk: &[Vec<f32>], truth: &[usize]) -> Self {
        let p = Prototypes::of_renders(renders, labels, classes.len());
        let centre = mean(reference);
        let with_real = labelled
            .iter()
            .map(|set| {
                let (frames, real_labels): (Vec<Vec<f32>>, Vec<usize>) = set.iter().map(|&(i, c)| (reference[i].clone(), c)).unzip();
                let real = Prototypes::of(&frames, &real_labels, classes.len(), &centre);
                let joined = p.joined(&real);
                let adapted = p.self_labelled(reference, set, &centre, SELF_LABEL_ROUNDS).0;
                WithReal {
                    frames: frames.len(),
                    joined: Classification::of(classes, truth, &joined.classify(walk, &centre)),
                    real_only: Classification::of(classes, truth, &real.classify(walk, &centre)),
                    joined_self_labelled: Some(Classification::of(classes, truth, &adapted.classify(walk, &centre))),
                }
            })
            .collect();
        let adapted = p.self_labelled(reference, &[], &centre, SELF_LABEL_ROUNDS).0;
        let filtered = |p: &Prototypes| Classification::of(classes, truth, &WALK_FILTER.classify(&p.similarities(walk, &centre)));
        let along_walk = Some(AlongWalk { strict: filtered(&p), self_labelled: filtered(&adapted) });
        PrototypeFigures {
            by_reference: Classification::of(classes, truth, &p.classify(walk, &centre)),
            by_walk: Classification::of(classes, truth, &p.classify(walk, &mean(walk))),
            self_labelled: Some(Classification::of(classes, truth, &adapted.classify(walk, &centre))),
            with_real,
            along_walk,
        }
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
        assert_eq!(mean(&renders), vec![2.0, 2.0]);
        let p = Prototypes::of_renders(&renders, &[0, 0, 1, 1], 3);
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
        let f = PrototypeFigures::of(&classes, &renders, &[0, 1], &reference, &[], &walk, &[0, 0]);
        assert_eq!(f.by_reference.top1, 1.0);
        assert_eq!(f.by_walk.top1, 0.5);
        assert_eq!(f.by_walk.confusion, vec![vec![1, 1], vec![0, 0]]);
        assert!(f.with_real.is_empty(), "no labelled real frame");
        // Along the walk, centred on the reference walk: both frames read as a.
        let along = f.along_walk.expect("measured");
        assert_eq!((along.strict.top1, along.strict.confusion.clone()), (1.0, vec![vec![2, 0], vec![0, 0]]));
    }

    #[test]
    fn self_labelling_on_the_reference_walk_turns_the_class_means_towards_the_real_frames() {
        let classes: Vec<String> = ["a", "b"].iter().map(|s| s.to_string()).collect();
        // Renders: a at (1, 0), b at (−1, 0) (mean 0). The reference walk, mean 0, has a
        // frame at (0.6, 0.8) — nearest a — and one at (−0.6, −0.8) — nearest b: the real
        // class means turn by 53°. Joined, a is unit(1.6, 0.8) = (0.894, 0.447) and b its
        // negative; labelled again by those, the frames keep their labels: one round.
        let renders = vec![vec![1.0, 0.0], vec![-1.0, 0.0]];
        let reference = vec![vec![0.6, 0.8], vec![-0.6, -0.8]];
        let p = Prototypes::of_renders(&renders, &[0, 1], 2);
        let (adapted, labels) = p.self_labelled(&reference, &[], &[0.0, 0.0], SELF_LABEL_ROUNDS);
        assert_eq!(labels, vec![0, 1]);
        let a = adapted.means[0].as_ref().unwrap();
        assert!((a[0] - 0.894_427).abs() < 1e-5 && (a[1] - 0.447_214).abs() < 1e-5, "{a:?}");
        // Query frames (−0.1, 1) of a and (0.1, −1) of b: the renders' means give each the
        // other class (cosine −0.1 / 1.005 with a), the adapted ones the right one
        // (0.358 against −0.358).
        let walk = vec![vec![-0.1, 1.0], vec![0.1, -1.0]];
        let f = PrototypeFigures::of(&classes, &renders, &[0, 1], &reference, &[], &walk, &[0, 1]);
        assert_eq!(f.by_reference.top1, 0.0);
        assert_eq!(f.self_labelled.as_ref().unwrap().top1, 1.0);
        // Without real frames nearer one class than the other nothing moves: a class no
        // frame is labelled with keeps the renders' mean.
        let (same, labels) = p.self_labelled(&[vec![0.9, 0.0]], &[], &[0.0, 0.0], SELF_LABEL_ROUNDS);
        assert_eq!(labels, vec![0]);
        assert_eq!(same.means[1], p.means[1]);
        assert_eq!(same.means[0], p.means[0], "(0.9, 0) points along a's own mean");
    }

    #[test]
    fn labelled_real_frames_make_class_means_alone_and_joined() {
        let classes: Vec<String> = ["a", "b", "c"].iter().map(|s| s.to_string()).collect();
        // Renders: class a at (1, 0), b at (−1, 0), c at (0, 1); their mean is (0, 1/3), so
        // centred a is (0.949, −0.316), b (−0.949, −0.316), c (0, 1).
        let renders = vec![vec![1.0, 0.0], vec![-1.0, 0.0], vec![0.0, 1.0]];
        // The reference walk, mean (0, 0); its frame 0, at (1, 0), is labelled b: the real
        // class b points along +x, and joined with the renders' b it is
        // unit(0.051, −0.316) = (0.160, −0.987).
        let reference = vec![vec![1.0, 0.0], vec![-1.0, 0.0]];
        // Two query frames of class b: (−1, 0) and (0.2, −1) (unit: (0.196, −0.981)).
        let walk = vec![vec![-1.0, 0.0], vec![0.2, -1.0]];
        let f = PrototypeFigures::of(&classes, &renders, &[0, 1, 2], &reference, &[vec![(0, 1)]], &walk, &[1, 1]);
        // Renders alone: (−1, 0) is b (cosine 0.949); (0.2, −1) is a (0.496 against b's 0.124).
        assert_eq!(f.by_reference.confusion, vec![vec![0, 0, 0], vec![1, 1, 0], vec![0, 0, 0]]);
        let [w] = &f.with_real[..] else { panic!("one labelled set: {:?}", f.with_real) };
        assert_eq!(w.frames, 1);
        // The real class means alone hold b only: every frame is b.
        assert_eq!(w.real_only.top1, 1.0);
        // Joined: (−1, 0) now has cosine −0.160 with b and 0 with c, so it is c; (0.2, −1)
        // has 0.999 with b.
        assert_eq!(w.joined.confusion, vec![vec![0, 0, 0], vec![0, 1, 1], vec![0, 0, 0]]);
        // Self-labelled on the reference walk with frame 0 kept as b: frame 1, (−1, 0), is c
        // by the joined means (0 against b's −0.160), so the real c is (−1, 0) and the
        // adapted c unit(−1, 1); b is the joined b again. Frame 1 stays c: one round, and
        // the query frames come out as joined.
        let (adapted, labels) = Prototypes::of_renders(&renders, &[0, 1, 2], 3).self_labelled(&reference, &[(0, 1)], &[0.0, 0.0], SELF_LABEL_ROUNDS);
        assert_eq!(labels, vec![1, 2]);
        let c = adapted.means[2].as_ref().unwrap();
        assert!((c[0] + std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-5 && (c[1] - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-5, "{c:?}");
        assert_eq!(w.joined_self_labelled.as_ref().unwrap().confusion, w.joined.confusion);
    }
}
