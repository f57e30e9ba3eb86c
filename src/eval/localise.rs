//! Localisation against the twin: each real frame placed by its nearest render in
//! descriptor space — no classifier, the labelled renders are the map. What a user with a
//! BIM model and a camera asks of a twin: which place does this photo show?

use super::retrieval::rank;
use super::vpr::centred;
use serde::{Deserialize, Serialize};

/// How well real frames find their place among labelled renders.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Localisation {
    /// Real frames placed.
    pub frames: usize,
    /// Renders in the map.
    pub renders: usize,
    /// Fraction whose nearest render (cosine similarity) is of their own place.
    pub top1: f64,
    /// Fraction whose nearest render is of their own place or a neighbouring one (places
    /// numbered along the walk).
    pub within_one: f64,
    /// The same with each side less its own mean ([`centred`]: removes what every real
    /// frame shares and what every render shares).
    pub centred_top1: f64,
    /// Within ±1 place, centred.
    pub centred_within_one: f64,
}

/// The label of each frame's nearest render (cosine similarity, the first on a tie).
fn nearest(frames: &[Vec<f32>], renders: &[Vec<f32>], labels: &[usize]) -> Vec<usize> {
    frames.iter().map(|f| labels[rank(f, renders)[0]]).collect()
}

/// Places `frames` (true places `truth`) among `renders` (places `labels`); no renders
/// place nothing (every figure 0).
pub fn localise(frames: &[Vec<f32>], truth: &[usize], renders: &[Vec<f32>], labels: &[usize]) -> Localisation {
    let mut l = Localisation { frames: frames.len(), renders: renders.len(), top1: 0.0, within_one: 0.0, centred_top1: 0.0, centred_within_one: 0.0 };
    if renders.is_empty() {
        return l;
    }
    let n = frames.len().max(1) as f64;
    let score = |found: Vec<usize>| {
        let exact = found.iter().zip(truth).filter(|(a, b)| a == b).count() as f64 / n;
        let near = found.iter().zip(truth).filter(|(a, b)| a.abs_diff(**b) <= 1).count() as f64 / n;
        (exact, near)
    };
    (l.top1, l.within_one) = score(nearest(frames, renders, labels));
    (l.centred_top1, l.centred_within_one) = score(nearest(&centred(frames), &centred(renders), labels));
    l
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_places() {
        // Renders of places 0, 1, 2 along the axes; frames near place 0, between 1 and 2
        // (nearer 2), and at place 2 but labelled 0 (two places off).
        let renders = vec![vec![1.0, 0.0, 0.0], vec![0.0, 1.0, 0.0], vec![0.0, 0.0, 1.0]];
        let frames = vec![vec![0.9, 0.1, 0.0], vec![0.0, 0.4, 0.6], vec![0.0, 0.0, 1.0]];
        let l = localise(&frames, &[0, 1, 0], &renders, &[0, 1, 2]);
        assert_eq!((l.frames, l.renders), (3, 3));
        assert!((l.top1 - 1.0 / 3.0).abs() < 1e-12, "{l:?}");
        assert!((l.within_one - 2.0 / 3.0).abs() < 1e-12, "{l:?}");
        // Centred: render mean (1/3, 1/3, 1/3), frame mean (0.3, 1/6, 8/15); frame 0 less
        // its mean is (0.6, −1/15, −8/15), nearest to render 0 less its mean (2/3, −1/3, −1/3).
        assert!(l.centred_top1 >= 1.0 / 3.0 - 1e-12);
        assert_eq!(localise(&frames, &[0, 1, 0], &[], &[]).top1, 0.0);
    }
}
