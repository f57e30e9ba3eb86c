//! Pair verification, as the IROS 2018 seed's Table II reports it: a pair of clips (or
//! frames) is called "the same junction" when its descriptor distance is below a
//! threshold θ; accuracy, precision, recall and F1 of that call over labelled pairs, at
//! the paper's θ = 0.5 and at the θ that maximises accuracy on a validation split; and
//! the ROC and precision–recall curves of the sweep over θ with the ROC's area.

use serde::Serialize;

/// Confusion counts of "same" calls (distance < θ) against labels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct PairCounts {
    /// Same pairs called same.
    pub true_positive: usize,
    /// Different pairs called same.
    pub false_positive: usize,
    /// Different pairs called different.
    pub true_negative: usize,
    /// Same pairs called different.
    pub false_negative: usize,
}

impl PairCounts {
    /// The counts of `distances` against `same` at threshold `threshold`.
    pub fn at(distances: &[f32], same: &[bool], threshold: f32) -> Self {
        let mut c = PairCounts::default();
        for (d, s) in distances.iter().zip(same) {
            match (*d < threshold, *s) {
                (true, true) => c.true_positive += 1,
                (true, false) => c.false_positive += 1,
                (false, false) => c.true_negative += 1,
                (false, true) => c.false_negative += 1,
            }
        }
        c
    }

    /// Share of pairs called right.
    pub fn accuracy(&self) -> f64 {
        let n = self.true_positive + self.false_positive + self.true_negative + self.false_negative;
        ratio(self.true_positive + self.true_negative, n)
    }

    /// Share of "same" calls that are same pairs (0 when nothing is called same).
    pub fn precision(&self) -> f64 {
        ratio(self.true_positive, self.true_positive + self.false_positive)
    }

    /// Share of same pairs called same.
    pub fn recall(&self) -> f64 {
        ratio(self.true_positive, self.true_positive + self.false_negative)
    }

    /// Harmonic mean of precision and recall (0 when both are).
    pub fn f1(&self) -> f64 {
        let (p, r) = (self.precision(), self.recall());
        if p + r > 0.0 { 2.0 * p * r / (p + r) } else { 0.0 }
    }
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 { 0.0 } else { a as f64 / b as f64 }
}

/// The threshold that maximises accuracy on `distances` / `same` (the smallest of equal
/// ones), among the midpoints between consecutive distinct distances and the two ends;
/// with that accuracy.
pub fn best_threshold(distances: &[f32], same: &[bool]) -> (f32, f64) {
    let mut sorted: Vec<f32> = distances.iter().copied().filter(|d| d.is_finite()).collect();
    sorted.sort_by(f32::total_cmp);
    sorted.dedup();
    let Some((&lo, &hi)) = sorted.first().zip(sorted.last()) else { return (0.5, 0.0) };
    let candidates = std::iter::once(lo - 1e-3).chain(sorted.windows(2).map(|w| (w[0] + w[1]) / 2.0)).chain(std::iter::once(hi + 1e-3));
    let mut best = (lo - 1e-3, -1.0);
    for t in candidates {
        let acc = PairCounts::at(distances, same, t).accuracy();
        if acc > best.1 {
            best = (t, acc);
        }
    }
    best
}

/// One point of a threshold sweep: the "same" call at distance < `threshold`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SweepPoint {
    /// The threshold.
    pub threshold: f32,
    /// False-positive rate (different pairs called same).
    pub false_positive_rate: f64,
    /// True-positive rate = recall.
    pub true_positive_rate: f64,
    /// Precision (1 where nothing is called same yet).
    pub precision: f64,
}

/// The ROC and precision–recall curves of pair distances: one point per distinct
/// distance (the threshold just above it), from calling nothing same to calling all, with
/// the area under the ROC curve (trapezoids; 0.5 for distances that do not separate).
pub fn sweep(distances: &[f32], same: &[bool]) -> (Vec<SweepPoint>, f64) {
    let mut order: Vec<(f32, bool)> = distances.iter().copied().zip(same.iter().copied()).filter(|(d, _)| d.is_finite()).collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (positives, negatives) = (order.iter().filter(|p| p.1).count(), order.iter().filter(|p| !p.1).count());
    let point = |threshold: f32, tp: usize, fp: usize| SweepPoint {
        threshold,
        false_positive_rate: ratio(fp, negatives),
        true_positive_rate: ratio(tp, positives),
        precision: if tp + fp == 0 { 1.0 } else { tp as f64 / (tp + fp) as f64 },
    };
    let mut curve = vec![point(order.first().map_or(0.0, |p| p.0), 0, 0)];
    let (mut tp, mut fp) = (0, 0);
    let mut i = 0;
    while i < order.len() {
        let d = order[i].0;
        while i < order.len() && order[i].0 == d {
            if order[i].1 { tp += 1 } else { fp += 1 }
            i += 1;
        }
        curve.push(point(order.get(i).map_or(d + 1e-3, |p| (d + p.0) / 2.0), tp, fp));
    }
    let auc = curve.windows(2).map(|w| (w[1].false_positive_rate - w[0].false_positive_rate) * (w[1].true_positive_rate + w[0].true_positive_rate) / 2.0).sum();
    (curve, auc)
}

/// The Euclidean distance of two descriptors (the distance every clip model here is
/// trained and thresholded on).
pub fn euclidean(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>().sqrt()
}

/// The Siamese-CNN baseline's clip-pair distance (the IROS 2018 seed's): each of the n·m
/// frame pairs of two clips is called same when its frame distance is at most `theta`
/// (Eq. 5), and the clip pair's score is the sum of those calls. Returned as the share of
/// frame pairs *not* called same, `1 − sum / (n·m)`, so that clips of different lengths
/// compare and, like every distance here, smaller means "same"; for clips of one length
/// it orders pairs exactly as the sum does. `frame_distances` holds the n·m distances.
pub fn frame_vote_distance(frame_distances: &[f32], theta: f32) -> f32 {
    if frame_distances.is_empty() {
        return 1.0;
    }
    let votes = frame_distances.iter().filter(|d| **d <= theta).count();
    1.0 - votes as f32 / frame_distances.len() as f32
}

/// Clip retrieval: each item ranks every *other* item by `distance` (smaller first); the
/// share of items whose first `k` ranked hold one of the same `group` (the same junction),
/// for each `k` of `ks`. Items with no other member of their group are left out.
pub fn retrieval_recall(n: usize, group: &[usize], distance: impl Fn(usize, usize) -> f32, ks: &[usize]) -> Vec<f64> {
    let mut hits = vec![0usize; ks.len()];
    let mut queries = 0usize;
    for q in 0..n {
        if !(0..n).any(|r| r != q && group[r] == group[q]) {
            continue;
        }
        queries += 1;
        let mut others: Vec<(f32, usize)> = (0..n).filter(|&r| r != q).map(|r| (distance(q, r), r)).collect();
        others.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let first = others.iter().position(|(_, r)| group[*r] == group[q]).expect("a same-group item exists");
        for (h, k) in hits.iter_mut().zip(ks) {
            *h += usize::from(first < *k);
        }
    }
    hits.iter().map(|h| ratio(*h, queries)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_and_metrics_are_the_hand_computed_ones() {
        // θ = 0.5: 0.1 and 0.4 are same pairs called same, 0.45 a different pair called
        // same, 0.7 a same pair missed, 0.9 and 1.2 different pairs called different.
        let d = [0.1, 0.4, 0.45, 0.7, 0.9, 1.2];
        let same = [true, true, false, true, false, false];
        let c = PairCounts::at(&d, &same, 0.5);
        assert_eq!(c, PairCounts { true_positive: 2, false_positive: 1, true_negative: 2, false_negative: 1 });
        assert!((c.accuracy() - 4.0 / 6.0).abs() < 1e-12);
        assert!((c.precision() - 2.0 / 3.0).abs() < 1e-12);
        assert!((c.recall() - 2.0 / 3.0).abs() < 1e-12);
        assert!((c.f1() - 2.0 / 3.0).abs() < 1e-12);
        // Nothing called same: precision and F1 are 0, not NaN.
        let none = PairCounts::at(&d, &same, 0.0);
        assert_eq!((none.precision(), none.f1(), none.recall()), (0.0, 0.0, 0.0));
        // The best threshold: between 0.4 and 0.45 (only the 0.7 same pair missed) and
        // between 0.7 and 0.9 (only the 0.45 different pair wrong) 5 of 6 are right; the
        // smaller, 0.425, wins.
        let (t, acc) = best_threshold(&d, &same);
        assert!((t - 0.425).abs() < 1e-6, "{t}");
        assert!((acc - 5.0 / 6.0).abs() < 1e-12);
        // ROC: positives at ranks 1, 2, 4 of 6, negatives at 3, 5, 6: of the 9
        // positive–negative pairs the positive is nearer in 8 (all but 0.7 vs 0.45): AUC 8/9.
        let (curve, auc) = sweep(&d, &same);
        assert!((auc - 8.0 / 9.0).abs() < 1e-12, "{auc}");
        assert_eq!(curve.len(), 7);
        assert_eq!((curve[0].true_positive_rate, curve[0].false_positive_rate), (0.0, 0.0));
        assert_eq!((curve[6].true_positive_rate, curve[6].false_positive_rate), (1.0, 1.0));
        assert!((curve[3].precision - 2.0 / 3.0).abs() < 1e-12 && (curve[3].threshold - 0.575).abs() < 1e-6, "{:?}", curve[3]);
        // Ties count together; distances that do not separate give 0.5.
        assert!((sweep(&[1.0, 1.0, 1.0, 1.0], &[true, false, true, false]).1 - 0.5).abs() < 1e-12);
    }

    #[test]
    fn the_siamese_cnn_clip_score_counts_frame_pairs_under_theta() {
        // 2 × 3 frame pairs, three of them at most 0.5 apart: 1 − 3/6.
        assert!((frame_vote_distance(&[0.1, 0.5, 0.9, 0.2, 0.7, 1.3], 0.5) - 0.5).abs() < 1e-6);
        assert_eq!(frame_vote_distance(&[0.6, 0.7], 0.5), 1.0);
        assert_eq!(frame_vote_distance(&[0.0; 4], 0.5), 0.0);
        assert_eq!(frame_vote_distance(&[], 0.5), 1.0);
    }

    #[test]
    fn retrieval_recall_is_the_hand_counted_share() {
        // Points on a line, groups a a b b c (c alone: left out). Item 0's nearest other
        // is 1 (a: hit); 1's nearest is 2 (b), then 0 (a): a hit at 2; 2's nearest is 1
        // (a), then 3 (b); 3's nearest is 2 (b: hit).
        let x = [0.0f32, 1.0, 1.6, 2.5, 9.0];
        let group = [0, 0, 1, 1, 2];
        let r = retrieval_recall(5, &group, |q, r| (x[q] - x[r]).abs(), &[1, 2]);
        assert!((r[0] - 0.5).abs() < 1e-12 && (r[1] - 1.0).abs() < 1e-12, "{r:?}");
    }
}
