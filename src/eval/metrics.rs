//! Classification metrics from predicted and true labels.

use serde::{Deserialize, Serialize};

/// Per-class precision, recall, F1 and support.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassFigures {
    /// Class name.
    pub class: String,
    /// TP / (TP + FP); 0 when the class is never predicted.
    pub precision: f64,
    /// TP / (TP + FN); 0 when the class has no samples.
    pub recall: f64,
    /// Harmonic mean of precision and recall (0 when both are 0).
    pub f1: f64,
    /// Samples of the class.
    pub support: usize,
}

/// Top-1 accuracy, macro averages, per-class figures and the confusion matrix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Classification {
    /// Samples.
    pub samples: usize,
    /// Fraction predicted correctly.
    pub top1: f64,
    /// Mean of per-class precision over classes with samples or predictions.
    pub macro_precision: f64,
    /// Mean of per-class recall.
    pub macro_recall: f64,
    /// Mean of per-class F1.
    pub macro_f1: f64,
    /// Per class.
    pub per_class: Vec<ClassFigures>,
    /// `confusion[true][predicted]` counts.
    pub confusion: Vec<Vec<usize>>,
}

impl Classification {
    /// Computes the metrics of `predicted` against `truth` (class indices into `classes`).
    /// Macro averages run over the classes that occur in the truth or the predictions.
    pub fn of(classes: &[String], truth: &[usize], predicted: &[usize]) -> Self {
        let k = classes.len();
        let mut confusion = vec![vec![0usize; k]; k];
        for (&t, &p) in truth.iter().zip(predicted) {
            confusion[t][p] += 1;
        }
        let per_class: Vec<ClassFigures> = (0..k)
            .map(|c| {
                let tp = confusion[c][c] as f64;
                let support: usize = confusion[c].iter().sum();
                let predicted_c: usize = (0..k).map(|t| confusion[t][c]).sum();
                let precision = if predicted_c > 0 { tp / predicted_c as f64 } else { 0.0 };
                let recall = if support > 0 { tp / support as f64 } else { 0.0 };
                let f1 = if precision + recall > 0.0 { 2.0 * precision * recall / (precision + recall) } else { 0.0 };
                ClassFigures { class: classes[c].clone(), precision, recall, f1, support }
            })
            .collect();
        let active: Vec<&ClassFigures> = per_class.iter().enumerate().filter(|(c, f)| f.support > 0 || (0..k).any(|t| confusion[t][*c] > 0)).map(|(_, f)| f).collect();
        let mean = |f: fn(&ClassFigures) -> f64| if active.is_empty() { 0.0 } else { active.iter().map(|c| f(c)).sum::<f64>() / active.len() as f64 };
        let correct: usize = (0..k).map(|c| confusion[c][c]).sum();
        Classification {
            samples: truth.len(),
            top1: if truth.is_empty() { 0.0 } else { correct as f64 / truth.len() as f64 },
            macro_precision: mean(|c| c.precision),
            macro_recall: mean(|c| c.recall),
            macro_f1: mean(|c| c.f1),
            per_class,
            confusion,
        }
    }

    /// The fraction predicted within one class of the truth (classes numbered along a walk:
    /// the place or a neighbouring one), from the confusion matrix.
    pub fn within_one(&self) -> f64 {
        let near: usize = self.confusion.iter().enumerate().flat_map(|(t, row)| row.iter().enumerate().filter(move |(p, _)| p.abs_diff(t) <= 1).map(|(_, n)| n)).sum();
        if self.samples == 0 {
            0.0
        } else {
            near as f64 / self.samples as f64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_three_class_example() {
        let classes: Vec<String> = ["a", "b", "c"].iter().map(|s| s.to_string()).collect();
        // truth:     a a a b b c
        // predicted: a a b b c c
        let m = Classification::of(&classes, &[0, 0, 0, 1, 1, 2], &[0, 0, 1, 1, 2, 2]);
        assert_eq!(m.confusion, vec![vec![2, 1, 0], vec![0, 1, 1], vec![0, 0, 1]]);
        assert!((m.top1 - 4.0 / 6.0).abs() < 1e-12);
        // a: P 2/2, R 2/3, F1 0.8; b: P 1/2, R 1/2, F1 0.5; c: P 1/2, R 1, F1 2/3.
        let f = |c: usize| (m.per_class[c].precision, m.per_class[c].recall, m.per_class[c].f1);
        let close = |a: (f64, f64, f64), b: (f64, f64, f64)| (a.0 - b.0).abs() < 1e-12 && (a.1 - b.1).abs() < 1e-12 && (a.2 - b.2).abs() < 1e-12;
        assert!(close(f(0), (1.0, 2.0 / 3.0, 0.8)));
        assert!(close(f(1), (0.5, 0.5, 0.5)));
        assert!(close(f(2), (0.5, 1.0, 2.0 / 3.0)));
        assert!((m.macro_precision - 2.0 / 3.0).abs() < 1e-12);
        assert!((m.macro_recall - (2.0 / 3.0 + 0.5 + 1.0) / 3.0).abs() < 1e-12);
        assert!((m.macro_f1 - (0.8 + 0.5 + 2.0 / 3.0) / 3.0).abs() < 1e-12);
        assert_eq!(m.per_class[0].support, 3);
        // Within one class: all but none here (the two misses are one class off) …
        assert_eq!(m.within_one(), 1.0);
        // … and two of three when one miss is two classes off.
        assert!((Classification::of(&classes, &[0, 2, 1], &[2, 2, 1]).within_one() - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn classes_absent_from_truth_and_predictions_do_not_dilute_macro_averages() {
        let classes: Vec<String> = ["a", "b", "unused"].iter().map(|s| s.to_string()).collect();
        let m = Classification::of(&classes, &[0, 1], &[0, 1]);
        assert_eq!(m.macro_f1, 1.0);
        assert_eq!(m.top1, 1.0);
    }
}
