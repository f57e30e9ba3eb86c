//! Visual place recognition figures from a query × reference similarity matrix: Recall@N,
//! VPR-Bench's AUC-PR and standard average precision; and a training-free baseline (sum
//! of absolute differences of downsampled, normalised pixels, as in SeqSLAM).

use serde::{Deserialize, Serialize};
use std::path::Path;

/// Place-recognition figures over a query set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VprFigures {
    /// Queries evaluated.
    pub queries: usize,
    /// Recall@1, @5, @10: a true match among the N most similar references.
    pub recall_at: [f64; 3],
    /// VPR-Bench's AUC-PR: each query's best match only, ranked by its similarity; recall
    /// divided by the number of correct best matches; trapezoid rule over the curve.
    pub auc_pr: f64,
    /// Average precision of the same ranking: mean of precision at each correct best match.
    pub average_precision: f64,
    /// The precision–recall points of the AUC-PR curve, in ranking order.
    pub pr_curve: Vec<(f64, f64)>,
}

/// Computes the figures; `similarity[q][r]` is higher for more similar pairs and
/// `matches[q]` lists the references that are correct for query q.
pub fn figures(similarity: &[Vec<f64>], matches: &[Vec<usize>]) -> VprFigures {
    let n = similarity.len();
    let mut hits = [0usize; 3];
    let mut best: Vec<(f64, bool)> = Vec::with_capacity(n);
    for (q, row) in similarity.iter().enumerate() {
        let mut order: Vec<usize> = (0..row.len()).collect();
        order.sort_by(|&a, &b| row[b].total_cmp(&row[a]).then(a.cmp(&b)));
        for (slot, k) in [1usize, 5, 10].iter().enumerate() {
            if order.iter().take(*k).any(|r| matches[q].contains(r)) {
                hits[slot] += 1;
            }
        }
        if let Some(&top) = order.first() {
            best.push((row[top], matches[q].contains(&top)));
        }
    }
    best.sort_by(|a, b| b.0.total_cmp(&a.0));
    let correct = best.iter().filter(|b| b.1).count();
    let (mut tp, mut curve, mut ap) = (0usize, Vec::with_capacity(best.len()), 0f64);
    for (k, (_, ok)) in best.iter().enumerate() {
        if *ok {
            tp += 1;
            ap += tp as f64 / (k + 1) as f64;
        }
        let recall = if correct > 0 { tp as f64 / correct as f64 } else { 0.0 };
        curve.push((recall, tp as f64 / (k + 1) as f64));
    }
    let auc = curve.windows(2).map(|w| (w[1].0 - w[0].0) * (w[0].1 + w[1].1) / 2.0).sum();
    VprFigures { queries: n, recall_at: hits.map(|h| h as f64 / n.max(1) as f64), auc_pr: auc, average_precision: if correct > 0 { ap / correct as f64 } else { 0.0 }, pr_curve: curve }
}

/// A way of matching two walks' descriptors ([`match_walks`], [`match_walks_centred`],
/// [`match_walks_sequence`]): queries, references, the similarity, the true matches.
pub type WalkMatcher = fn(&[Vec<f32>], &[Vec<f32>], fn(&[f32], &[f32]) -> f64, &[Vec<usize>]) -> VprFigures;

/// The figures of `queries` against `references` compared by `similarity` (higher is
/// more alike).
pub fn match_walks(queries: &[Vec<f32>], references: &[Vec<f32>], similarity: fn(&[f32], &[f32]) -> f64, matches: &[Vec<usize>]) -> VprFigures {
    figures(&similarity_matrix(queries, references, similarity), matches)
}

/// The query × reference matrix of `similarity`.
pub fn similarity_matrix(queries: &[Vec<f32>], references: &[Vec<f32>], similarity: fn(&[f32], &[f32]) -> f64) -> Vec<Vec<f64>> {
    queries.iter().map(|q| references.iter().map(|r| similarity(q, r)).collect()).collect()
}

/// The figures of sequence matching ([`super::sequence`], default settings) of the walks:
/// its own protocol, beside the single-image rows.
pub fn match_walks_sequence(queries: &[Vec<f32>], references: &[Vec<f32>], similarity: fn(&[f32], &[f32]) -> f64, matches: &[Vec<usize>]) -> VprFigures {
    let single = similarity_matrix(queries, references, similarity);
    figures(&super::sequence::sequence_similarity(&single, &super::sequence::SequenceParams::default()), matches)
}

/// [`match_walks`] with each walk's descriptors [`centred`] first.
pub fn match_walks_centred(queries: &[Vec<f32>], references: &[Vec<f32>], similarity: fn(&[f32], &[f32]) -> f64, matches: &[Vec<usize>]) -> VprFigures {
    match_walks(&centred(queries), &centred(references), similarity, matches)
}

/// The descriptors less their mean. Matching each walk's centred descriptors removes what
/// every frame of that walk shares (the corridor itself, and a walk-wide difference such
/// as the camera's sideways offset), leaving what tells places apart. It needs no labels
/// but uses the whole walk at once, so the report gives it beside the single-image rows.
pub fn centred(descriptors: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let mean = mean(descriptors);
    descriptors.iter().map(|d| d.iter().zip(&mean).map(|(v, m)| v - m).collect()).collect()
}

/// The mean of the descriptors (all of one length; empty for none), summed in `f64`.
pub fn mean(descriptors: &[Vec<f32>]) -> Vec<f32> {
    let Some(first) = descriptors.first() else { return Vec::new() };
    let n = descriptors.len() as f64;
    (0..first.len()).map(|j| (descriptors.iter().map(|d| d[j] as f64).sum::<f64>() / n) as f32).collect()
}

/// The SAD descriptor of an image: grey, resized to `w × h`, normalised to zero mean and
/// unit variance.
pub fn sad_descriptor(path: &Path, w: u32, h: u32) -> Result<Vec<f32>, String> {
    let img = crate::dataset::real::decode_image(path)?.to_luma8();
    let small = image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle);
    let v: Vec<f32> = small.pixels().map(|p| p[0] as f32).collect();
    let mean = v.iter().sum::<f32>() / v.len() as f32;
    let std = (v.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / v.len() as f32).sqrt().max(1e-6);
    Ok(v.iter().map(|x| (x - mean) / std).collect())
}

/// Similarity of two SAD descriptors: minus the mean absolute difference.
pub fn sad_similarity(a: &[f32], b: &[f32]) -> f64 {
    -(a.iter().zip(b).map(|(x, y)| f64::from((x - y).abs())).sum::<f64>() / a.len().max(1) as f64)
}

/// The HOG descriptor of an image (Dalal & Triggs): grey, resized to `w × h`, 8×8-pixel
/// cells with 9 unsigned orientation bins (magnitude-weighted, linearly interpolated),
/// 2×2-cell blocks with stride one cell, L2-Hys normalised (clip 0.2). Compare with
/// [`crate::eval::retrieval::cosine`].
pub fn hog_descriptor(path: &Path, w: u32, h: u32) -> Result<Vec<f32>, String> {
    Ok(hog_of(&crate::dataset::real::decode_image(path)?, w, h))
}

/// [`hog_descriptor`] of an image already decoded.
pub fn hog_of(img: &image::DynamicImage, w: u32, h: u32) -> Vec<f32> {
    let g = image::imageops::resize(&img.to_luma8(), w, h, image::imageops::FilterType::Triangle);
    let (w, h) = (w as usize, h as usize);
    let px = |x: usize, y: usize| f32::from(g.get_pixel(x as u32, y as u32)[0]) / 255.0;
    let (cw, ch) = (w / 8, h / 8);
    let mut cells = vec![[0f32; 9]; cw * ch];
    for y in 0..ch * 8 {
        for x in 0..cw * 8 {
            let gx = px((x + 1).min(w - 1), y) - px(x.saturating_sub(1), y);
            let gy = px(x, (y + 1).min(h - 1)) - px(x, y.saturating_sub(1));
            let mag = (gx * gx + gy * gy).sqrt();
            let angle = gy.atan2(gx).to_degrees().rem_euclid(180.0);
            let pos = angle / 20.0 - 0.5;
            let b0 = pos.floor();
            let t = pos - b0;
            let cell = &mut cells[(y / 8) * cw + x / 8];
            cell[(b0 as i32).rem_euclid(9) as usize] += mag * (1.0 - t);
            cell[((b0 as i32) + 1).rem_euclid(9) as usize] += mag * t;
        }
    }
    let mut out = Vec::new();
    for by in 0..ch.saturating_sub(1) {
        for bx in 0..cw.saturating_sub(1) {
            let mut block: Vec<f32> = [(0, 0), (1, 0), (0, 1), (1, 1)].iter().flat_map(|(dx, dy)| cells[(by + dy) * cw + bx + dx]).collect();
            for _ in 0..2 {
                let norm = (block.iter().map(|v| v * v).sum::<f32>() + 1e-6).sqrt();
                block.iter_mut().for_each(|v| *v = (*v / norm).min(0.2));
            }
            let norm = (block.iter().map(|v| v * v).sum::<f32>() + 1e-6).sqrt();
            out.extend(block.iter().map(|v| v / norm));
        }
    }
    out
}

/// A published result on the VPR-Bench corridor set (R@1, AUC-PR), for the report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Published {
    /// Method.
    pub method: &'static str,
    /// Recall@1.
    pub recall_at_1: f64,
    /// VPR-Bench AUC-PR.
    pub auc_pr: f64,
}

/// VPR-Bench (Zaffar et al., IJCV 2021) figures on the corridor dataset, recomputed from
/// its released match files (as listed in issue #5).
pub const CORRIDOR_PUBLISHED: [Published; 10] = [
    Published { method: "HybridNet", recall_at_1: 0.901, auc_pr: 0.937 },
    Published { method: "AMOSNet", recall_at_1: 0.847, auc_pr: 0.954 },
    Published { method: "DenseVLAD", recall_at_1: 0.703, auc_pr: 0.892 },
    Published { method: "AlexNet-conv3", recall_at_1: 0.685, auc_pr: 0.806 },
    Published { method: "NetVLAD", recall_at_1: 0.676, auc_pr: 0.822 },
    Published { method: "CoHOG", recall_at_1: 0.622, auc_pr: 0.687 },
    Published { method: "AP-GeM", recall_at_1: 0.532, auc_pr: 0.855 },
    Published { method: "HOG", recall_at_1: 0.477, auc_pr: 0.697 },
    Published { method: "RegionVLAD", recall_at_1: 0.432, auc_pr: 0.686 },
    Published { method: "CALC", recall_at_1: 0.324, auc_pr: 0.788 },
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recall_auc_and_ap_by_hand() {
        // Four queries, three references. Best matches: q0 → r0 (0.9, correct), q1 → r2
        // (0.8, wrong), q2 → r1 (0.7, correct), q3 → r2 (0.6, correct).
        let sim = vec![vec![0.9, 0.1, 0.2], vec![0.3, 0.5, 0.8], vec![0.1, 0.7, 0.2], vec![0.0, 0.1, 0.6]];
        let matches = vec![vec![0], vec![1], vec![1], vec![2]];
        let f = figures(&sim, &matches);
        assert_eq!(f.recall_at[0], 0.75);
        assert_eq!(f.recall_at[1], 1.0, "q1's match is second");
        // Ranked best matches: ✓ ✗ ✓ ✓; 3 correct. Points (1/3, 1), (1/3, 1/2), (2/3, 2/3), (1, 3/4).
        assert!((f.auc_pr - 31.0 / 72.0).abs() < 1e-12, "{}", f.auc_pr);
        assert!((f.average_precision - 29.0 / 36.0).abs() < 1e-12, "{}", f.average_precision);
        assert_eq!(f.pr_curve.len(), 4);
    }

    #[test]
    fn centring_removes_what_a_walk_shares() {
        assert_eq!(centred(&[vec![1.0, 4.0], vec![3.0, 0.0]]), vec![vec![-1.0, 2.0], vec![1.0, -2.0]]);
        assert!(centred(&[]).is_empty());
        // Two places; the query walk carries an offset towards the second that makes raw
        // cosine send the first query there (cosines 0.32 and 0.95).
        let refs = vec![vec![1.0, 0.0], vec![0.0, 1.0]];
        let queries = vec![vec![1.0, 3.0], vec![0.0, 4.0]];
        let matches = vec![vec![0], vec![1]];
        let cos = crate::eval::retrieval::cosine;
        assert_eq!(match_walks(&queries, &refs, cos, &matches).recall_at[0], 0.5);
        // Centred, the offset is gone: refs and queries are both ±(0.5, −0.5).
        assert_eq!(match_walks_centred(&queries, &refs, cos, &matches).recall_at[0], 1.0);
    }

    #[test]
    fn hog_sees_edge_orientation() {
        let dir = tempfile::tempdir().unwrap();
        let stripes = |vertical: bool| image::GrayImage::from_fn(32, 32, |x, y| image::Luma([if ((if vertical { x } else { y }) / 4) % 2 == 0 { 220 } else { 30 }]));
        let (v, hz) = (dir.path().join("v.png"), dir.path().join("h.png"));
        stripes(true).save(&v).unwrap();
        stripes(false).save(&hz).unwrap();
        let (dv, dh) = (hog_descriptor(&v, 32, 32).unwrap(), hog_descriptor(&hz, 32, 32).unwrap());
        assert_eq!(dv.len(), 3 * 3 * 36, "3×3 blocks of 2×2 cells × 9 bins");
        let cos = crate::eval::retrieval::cosine(&dv, &dh);
        assert!(crate::eval::retrieval::cosine(&dv, &dv) > 0.999 && cos < 0.5, "vertical vs horizontal stripes: cosine {cos}");
    }

    #[test]
    fn sad_prefers_the_same_image() {
        let a: Vec<f32> = (0..64).map(|i| (i as f32).sin()).collect();
        let b: Vec<f32> = (0..64).map(|i| (i as f32 * 1.7).cos()).collect();
        assert!(sad_similarity(&a, &a) > sad_similarity(&a, &b));
        assert_eq!(sad_similarity(&a, &a), 0.0);
    }
}
