//! Retrieval with embeddings: each query takes the pose of its most similar reference
//! (cosine similarity); Recall@k counts queries with a correct reference among the k most
//! similar; pose errors compare the retrieved pose with the query's true pose.

use serde::{Deserialize, Serialize};

/// Cosine similarity of two vectors (0 when either is zero), in f64: rounding to f32
/// would tie near-duplicates with an image's own embedding.
pub fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let (mut dot, mut na, mut nb) = (0f64, 0f64, 0f64);
    for (x, y) in a.iter().zip(b) {
        dot += f64::from(*x) * f64::from(*y);
        na += f64::from(*x) * f64::from(*x);
        nb += f64::from(*y) * f64::from(*y);
    }
    if na == 0.0 || nb == 0.0 {
        0.0
    } else {
        dot / (na.sqrt() * nb.sqrt())
    }
}

/// References ranked by similarity to `query`, most similar first (ties by index).
pub fn rank(query: &[f32], references: &[Vec<f32>]) -> Vec<usize> {
    let sims: Vec<f64> = references.iter().map(|r| cosine(query, r)).collect();
    let mut order: Vec<usize> = (0..references.len()).collect();
    order.sort_by(|&a, &b| sims[b].total_cmp(&sims[a]).then(a.cmp(&b)));
    order
}

/// Retrieval figures over a query set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Retrieval {
    /// Queries.
    pub queries: usize,
    /// Recall@1, @5, @10: fraction of queries with a correct reference in the top k.
    pub recall_at: [f64; 3],
    /// Nearest reference of each query.
    pub nearest: Vec<usize>,
    /// Median position error (m) of the retrieved pose, when poses are known.
    pub median_position_error_m: Option<f64>,
    /// Median orientation error (degrees), when poses are known.
    pub median_orientation_error_deg: Option<f64>,
}

/// The median of `v` (the mean of the two middle values for an even count); `None` when
/// empty. Also the benches' median over repeated rounds.
pub fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 { v[n / 2] } else { (v[n / 2 - 1] + v[n / 2]) / 2.0 })
}

/// The angle (degrees) between two rotations given as unit quaternions (x, y, z, w).
pub fn rotation_angle_deg(a: [f32; 4], b: [f32; 4]) -> f64 {
    let dot: f64 = a.iter().zip(&b).map(|(x, y)| f64::from(*x) * f64::from(*y)).sum();
    (2.0 * dot.abs().min(1.0).acos()).to_degrees()
}

/// A pose for error figures: position (m) and rotation quaternion (x, y, z, w).
pub type PoseXyzQ = ([f32; 3], [f32; 4]);

impl Retrieval {
    /// Retrieves each query among `references`; `correct(q, r)` says whether reference r
    /// is a right answer for query q; `poses` (query poses, reference poses) give the
    /// pose errors of the nearest reference.
    pub fn of(queries: &[Vec<f32>], references: &[Vec<f32>], correct: impl Fn(usize, usize) -> bool, poses: Option<(&[PoseXyzQ], &[PoseXyzQ])>) -> Self {
        let mut hits = [0usize; 3];
        let mut nearest = Vec::with_capacity(queries.len());
        let (mut pos_err, mut rot_err) = (Vec::new(), Vec::new());
        for (q, emb) in queries.iter().enumerate() {
            let order = rank(emb, references);
            for (slot, k) in [1usize, 5, 10].iter().enumerate() {
                if order.iter().take(*k).any(|&r| correct(q, r)) {
                    hits[slot] += 1;
                }
            }
            let best = order.first().copied().unwrap_or(0);
            nearest.push(best);
            if let Some((qp, rp)) = poses {
                let (a, b) = (qp[q], rp[best]);
                pos_err.push(a.0.iter().zip(&b.0).map(|(x, y)| f64::from(x - y).powi(2)).sum::<f64>().sqrt());
                rot_err.push(rotation_angle_deg(a.1, b.1));
            }
        }
        let n = queries.len().max(1) as f64;
        Retrieval { queries: queries.len(), recall_at: hits.map(|h| h as f64 / n), nearest, median_position_error_m: median(pos_err), median_orientation_error_deg: median(rot_err) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_and_ranking() {
        assert!((cosine(&[1.0, 0.0], &[2.0, 0.0]) - 1.0).abs() < 1e-6);
        assert!(cosine(&[1.0, 0.0], &[0.0, 3.0]).abs() < 1e-6);
        assert!((cosine(&[1.0, 1.0], &[-1.0, -1.0]) + 1.0).abs() < 1e-6);
        let refs = vec![vec![0.0, 1.0], vec![1.0, 0.1], vec![1.0, 1.0]];
        assert_eq!(rank(&[1.0, 0.0], &refs), vec![1, 2, 0]);
    }

    #[test]
    fn recall_at_k_and_pose_errors_by_hand() {
        // Three references on a line; query 0 is nearest to ref 0 (correct), query 1 to
        // ref 2 but only ref 1 is correct (second place).
        let refs = vec![vec![1.0, 0.0], vec![0.0, 1.0], vec![0.6, 0.8]];
        let queries = vec![vec![0.9, 0.1], vec![0.5, 0.9]];
        let truth = [0usize, 1];
        let identity = [0.0f32, 0.0, 0.0, 1.0];
        let turned = [0.0f32, (45f32.to_radians() / 2.0).sin(), 0.0, (45f32.to_radians() / 2.0).cos()];
        let qp = [([0.0f32, 0.0, 0.0], identity), ([0.0, 0.0, 3.0], identity)];
        let rp = [([1.0f32, 0.0, 0.0], identity), ([0.0, 0.0, 3.0], identity), ([0.0, 0.0, 5.0], turned)];
        let r = Retrieval::of(&queries, &refs, |q, r| truth[q] == r, Some((&qp, &rp)));
        assert_eq!(r.nearest, vec![0, 2]);
        assert_eq!(r.recall_at, [0.5, 1.0, 1.0]);
        // Position errors 1 m and 2 m → median 1.5; orientation errors 0° and 45° → 22.5°.
        assert!((r.median_position_error_m.unwrap() - 1.5).abs() < 1e-6);
        assert!((r.median_orientation_error_deg.unwrap() - 22.5).abs() < 1e-3);
    }
}
