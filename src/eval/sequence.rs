//! Sequence matching, SeqSLAM-style (Milford & Wyeth, ICRA 2012): a training-free way of
//! adding temporal context to any single-image descriptor. Each row of the query ×
//! reference similarity matrix is contrast-normalised over a window of neighbouring
//! references; then query q's score for reference r is the mean normalised similarity
//! along the best straight trajectory through the last `length` queries (q − k matched to
//! r − round(v·k) for k = 0..length, over the velocities v). Its result is a similarity
//! matrix again, so Recall@N and AUC-PR are computed as for single images
//! ([`super::vpr::figures`]).
//!
//! It is its own protocol, reported apart from single-image retrieval: a query uses the
//! frames before it on its walk (never after, as a robot would), and assumes both walks
//! run the same way at comparable speeds.

use serde::{Deserialize, Serialize};

/// The settings of sequence matching.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SequenceParams {
    /// Frames per sequence (the query and the `length − 1` before it; fewer at the start
    /// of the walk).
    pub length: usize,
    /// Reference frames on each side of r over which a query's similarities are
    /// contrast-normalised (SeqSLAM's local contrast enhancement; 0 turns it off).
    pub contrast_window: usize,
    /// Slowest and fastest reference frames per query frame, and how many velocities
    /// between them (inclusive) are tried.
    pub velocities: (f64, f64, usize),
}

impl Default for SequenceParams {
    /// Ten frames (about 3.5 m of the 39 m corridor walk, SeqSLAM's usual length),
    /// velocities 0.8–1.25 in five steps, no contrast normalisation: the walks' frames are
    /// dense (a query's true matches span five references), so each similarity's local
    /// z-score flattens the true match's plateau and favours isolated spikes (measured on
    /// the corridor: SAD single-image R@1 0.306 → 0.072 with a ±5 window; docs/workbench.md).
    fn default() -> Self {
        SequenceParams { length: 10, contrast_window: 0, velocities: (0.8, 1.25, 5) }
    }
}

impl SequenceParams {
    /// The velocities tried.
    fn velocity_list(&self) -> Vec<f64> {
        let (lo, hi, n) = self.velocities;
        if n <= 1 {
            return vec![(lo + hi) / 2.0];
        }
        (0..n).map(|i| lo + (hi - lo) * i as f64 / (n - 1) as f64).collect()
    }
}

/// Each row's similarities less the mean of the references within `window` of the
/// column, over their standard deviation (a row's own neighbourhood decides what is
/// distinctive). A window of 0 returns the matrix unchanged.
pub fn contrast_normalised(similarity: &[Vec<f64>], window: usize) -> Vec<Vec<f64>> {
    if window == 0 {
        return similarity.to_vec();
    }
    similarity
        .iter()
        .map(|row| {
            (0..row.len())
                .map(|r| {
                    let near = &row[r.saturating_sub(window)..(r + window + 1).min(row.len())];
                    let mean = near.iter().sum::<f64>() / near.len() as f64;
                    let sd = (near.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / near.len() as f64).sqrt();
                    (row[r] - mean) / sd.max(1e-9)
                })
                .collect()
        })
        .collect()
}

/// The sequence similarity matrix of a single-image `similarity` matrix (queries ×
/// references, both in walk order).
pub fn sequence_similarity(similarity: &[Vec<f64>], params: &SequenceParams) -> Vec<Vec<f64>> {
    let s = contrast_normalised(similarity, params.contrast_window);
    let velocities = params.velocity_list();
    let refs = s.first().map_or(0, Vec::len);
    (0..s.len())
        .map(|q| {
            let steps = params.length.max(1).min(q + 1);
            (0..refs)
                .map(|r| {
                    velocities
                        .iter()
                        .map(|v| {
                            // The trajectory back from (q, r); references before the walk's
                            // start are left out of the mean.
                            let (mut sum, mut n) = (0.0, 0usize);
                            for k in 0..steps {
                                let back = (v * k as f64).round() as usize;
                                if back <= r {
                                    sum += s[q - k][r - back];
                                    n += 1;
                                }
                            }
                            sum / n as f64
                        })
                        .fold(f64::NEG_INFINITY, f64::max)
                })
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contrast_normalisation_by_hand() {
        let s = vec![vec![1.0, 2.0, 3.0, 10.0]];
        assert_eq!(contrast_normalised(&s, 0), s);
        let n = contrast_normalised(&s, 1);
        // Column 1: neighbours 1, 2, 3 → mean 2, sd √(2/3): (2 − 2)/sd = 0.
        assert!(n[0][1].abs() < 1e-12);
        // Column 3: neighbours 3, 10 → mean 6.5, sd 3.5: (10 − 6.5)/3.5 = 1.
        assert!((n[0][3] - 1.0).abs() < 1e-12, "{}", n[0][3]);
    }

    #[test]
    fn a_sequence_recovers_a_match_one_frame_gets_wrong() {
        // Six queries against six references, the true match the diagonal. Query 4's own
        // frame looks more like reference 1 (an aliased place); its four predecessors match.
        let mut s: Vec<Vec<f64>> = (0..6).map(|q| (0..6).map(|r| if q == r { 1.0 } else { 0.2 }).collect()).collect();
        s[4][1] = 1.5;
        let matches: Vec<Vec<usize>> = (0..6).map(|q| vec![q]).collect();
        assert_eq!(crate::eval::vpr::figures(&s, &matches).recall_at[0], 5.0 / 6.0);
        let p = SequenceParams { length: 4, contrast_window: 0, velocities: (1.0, 1.0, 1) };
        let seq = sequence_similarity(&s, &p);
        // q4 → r4 along the diagonal: (1 + 1 + 1 + 1)/4; q4 → r1: (1.5 + 0.2)/2 (q3 → r0;
        // r1 − 2 and r1 − 3 lie before the walk's start).
        assert!((seq[4][4] - 1.0).abs() < 1e-12 && (seq[4][1] - 0.85).abs() < 1e-12, "{:?}", seq[4]);
        assert_eq!(crate::eval::vpr::figures(&seq, &matches).recall_at[0], 1.0);
        // Length 1 with no contrast is the single-image matrix.
        assert_eq!(sequence_similarity(&s, &SequenceParams { length: 1, ..p }), s);
    }

    #[test]
    fn velocities_follow_a_reference_walk_taken_at_another_speed() {
        // The reference walk is sampled twice as densely: query q is reference 2q.
        let s: Vec<Vec<f64>> = (0..5).map(|q| (0..10).map(|r| if r == 2 * q { 1.0 } else { 0.0 }).collect()).collect();
        let slow = sequence_similarity(&s, &SequenceParams { length: 3, contrast_window: 0, velocities: (1.0, 1.0, 1) });
        let fitted = sequence_similarity(&s, &SequenceParams { length: 3, contrast_window: 0, velocities: (1.0, 2.0, 3) });
        assert!((fitted[4][8] - 1.0).abs() < 1e-12, "velocity 2 runs along the matches");
        assert!(slow[4][8] < 0.5);
        assert_eq!(SequenceParams { velocities: (0.8, 1.2, 3), ..SequenceParams::default() }.velocity_list(), vec![0.8, 1.0, 1.2]);
    }
}
