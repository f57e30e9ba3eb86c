//! Real frames placed among the twin's renders by descriptor similarity.

pub use crate::eval::retrieval::cosine;
use serde::{Deserialize, Serialize};

/// What the nearest renders say about a walk of real frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fidelity {
    /// Real frames scored.
    pub frames: usize,
    /// Places the walk is cut into.
    pub places: usize,
    /// Fraction of real frames whose nearest render is of their own place.
    pub place_top1: f64,
    /// Fraction whose nearest render is of their own place or a neighbouring one.
    pub within_one_place: f64,
    /// Median distance along the walk between a real frame's pose and its nearest
    /// render's (m).
    pub median_error_m: f64,
    /// 90th percentile of that distance (m).
    pub p90_error_m: f64,
    /// Fraction of real frames more similar to their own-pose render than to every render
    /// of another place.
    pub own_render_first: f64,
    /// The same against only the other places' renders more than [`NEAR_M`] along the walk
    /// from the frame's pose: what is left when renders a step or two away, which look
    /// alike whatever the twin, are not counted (`own_render_first` less this is the part
    /// lost to neighbouring poses).
    #[serde(default)]
    pub own_render_first_beyond_near: f64,
    /// Mean cosine similarity of a real frame to its own-pose render.
    pub mean_own_similarity: f64,
    /// Mean over real frames of the highest similarity to another place's render.
    pub mean_best_other_similarity: f64,
}

impl Fidelity {
    /// The header cells of [`Fidelity::cells`] (no leading or trailing bar).
    pub const HEADER: &'static str = "place top-1 | within ±1 place | median error (m) | 90th pct (m) | own render first | own first, beyond 1 m | own similarity | best other";

    /// Its figures as Markdown table cells, from place top-1 to the best other similarity
    /// (the columns of `twin.md` and of the workbench report, [`Fidelity::HEADER`]).
    pub fn cells(&self) -> String {
        format!(
            "{:.3} | {:.3} | {:.2} | {:.2} | {:.3} | {:.3} | {:.3} | {:.3}",
            self.place_top1, self.within_one_place, self.median_error_m, self.p90_error_m, self.own_render_first, self.own_render_first_beyond_near, self.mean_own_similarity, self.mean_best_other_similarity
        )
    }
}

/// Other places' renders nearer than this along the walk (m) do not count against a frame's
/// own render in [`Fidelity::own_render_first_beyond_near`]: three frames of the real
/// corridor's walks (0.35 m apart), about the error of a nominal pose.
pub const NEAR_M: f32 = 1.0;

/// The place of frame `i` of `n` when a walk is cut into `places` equal parts, ⌊places·i/n⌋
/// (the workbench's convention for the real corridor).
pub fn place_of(i: usize, n: usize, places: usize) -> usize {
    (places * i / n.max(1)).min(places.saturating_sub(1))
}

/// The `q`-quantile (0–1) of `values` by linear interpolation between order statistics.
fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let at = q * (v.len() - 1) as f64;
    let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
    v[lo] + (v[hi] - v[lo]) * (at - lo as f64)
}

/// Scores real frames against renders taken at their poses: `real[i]` and `renders[i]`
/// are the descriptors of real frame i and of the twin rendered at its pose, `along[i]` that
/// pose's distance along the walk (m). Renders are the map: each real frame's nearest
/// render (highest cosine similarity; the first on ties) gives its place and position.
pub fn fidelity(real: &[Vec<f32>], renders: &[Vec<f32>], along: &[f32], places: usize) -> Fidelity {
    let n = real.len().min(renders.len()).min(along.len());
    let mut top1 = 0usize;
    let mut within = 0usize;
    let (mut own_first, mut own_first_far) = (0usize, 0usize);
    let mut errors = Vec::with_capacity(n);
    let (mut own_sum, mut other_sum) = (0f64, 0f64);
    for (i, r) in real.iter().take(n).enumerate() {
        let sims: Vec<f64> = renders.iter().take(n).map(|d| cosine(r, d)).collect();
        let best = crate::eval::first_max(&sims);
        let (pi, pb) = (place_of(i, n, places), place_of(best, n, places));
        top1 += usize::from(pi == pb);
        within += usize::from(pi.abs_diff(pb) <= 1);
        errors.push(f64::from((along[i] - along[best]).abs()));
        let best_other = (0..n).filter(|&j| place_of(j, n, places) != pi).map(|j| sims[j]).fold(f64::NEG_INFINITY, f64::max);
        own_first += usize::from(sims[i] > best_other);
        let best_far = (0..n).filter(|&j| place_of(j, n, places) != pi && (along[j] - along[i]).abs() > NEAR_M).map(|j| sims[j]).fold(f64::NEG_INFINITY, f64::max);
        own_first_far += usize::from(sims[i] > best_far);
        own_sum += sims[i];
        other_sum += if best_other.is_finite() { best_other } else { 0.0 };
    }
    let frac = |k: usize| if n == 0 { f64::NAN } else { k as f64 / n as f64 };
    Fidelity {
        frames: n,
        places,
        place_top1: frac(top1),
        within_one_place: frac(within),
        median_error_m: quantile(&errors, 0.5),
        p90_error_m: quantile(&errors, 0.9),
        own_render_first: frac(own_first),
        own_render_first_beyond_near: frac(own_first_far),
        mean_own_similarity: if n == 0 { f64::NAN } else { own_sum / n as f64 },
        mean_best_other_similarity: if n == 0 { f64::NAN } else { other_sum / n as f64 },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn places_positions_and_own_renders_by_hand() {
        // Six frames, three places of two, 1 m apart. Real frame i looks like render i except
        // frame 2, which looks like render 5 (two places off), and frame 3, which looks a
        // little more like render 2 (of place 1, its own).
        let e = |k: usize| {
            let mut v = vec![0f32; 6];
            v[k] = 1.0;
            v
        };
        let renders: Vec<Vec<f32>> = (0..6).map(e).collect();
        let mut real: Vec<Vec<f32>> = (0..6).map(e).collect();
        real[2] = vec![0.0, 0.0, 0.2, 0.0, 0.0, 1.0];
        real[3] = vec![0.0, 0.0, 1.0, 0.9, 0.0, 0.0];
        let along = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0];
        let f = fidelity(&real, &renders, &along, 3);
        assert_eq!((f.frames, f.places), (6, 3));
        // Nearest renders: 0, 1, 5, 2, 4, 5 → places 0, 0, 2, 1, 2, 2 against 0, 0, 1, 1, 2, 2.
        assert!((f.place_top1 - 5.0 / 6.0).abs() < 1e-12, "{f:?}");
        assert!((f.within_one_place - 1.0).abs() < 1e-12, "{f:?}");
        // Errors 0, 0, 3, 1, 0, 0 m: median 0, 90th percentile 2 (between 1 and 3).
        assert_eq!(f.median_error_m, 0.0);
        assert!((f.p90_error_m - 2.0).abs() < 1e-12, "{f:?}");
        // Frame 2's own render (0.2/√1.04) is below render 5 of place 2 (1/√1.04): not first.
        assert!((f.own_render_first - 5.0 / 6.0).abs() < 1e-12, "{f:?}");
        let own2 = 0.2 / 1.04f64.sqrt();
        let own3 = 0.9 / 1.81f64.sqrt();
        assert!((f.mean_own_similarity - (4.0 + own2 + own3) / 6.0).abs() < 1e-6, "{f:?}");
    }

    #[test]
    fn own_renders_beyond_the_near_poses() {
        // Four frames, two places (0, 0, 1, 1) at 0, 0.5, 1.0 and 3.0 m. Real frame 1 looks
        // a little more like render 2 (the other place, 0.5 m on) than like its own render:
        // not first; beyond 1 m only render 3 counts against it, which it does not resemble.
        let renders = vec![vec![1.0, 0.0, 0.0, 0.0], vec![0.0, 1.0, 0.0, 0.0], vec![0.0, 0.0, 1.0, 0.0], vec![0.0, 0.0, 0.0, 1.0]];
        let mut real = renders.clone();
        real[1] = vec![0.0, 0.8, 0.9, 0.1];
        let f = fidelity(&real, &renders, &[0.0, 0.5, 1.0, 3.0], 2);
        assert!((f.own_render_first - 0.75).abs() < 1e-12, "{f:?}");
        assert!((f.own_render_first_beyond_near - 1.0).abs() < 1e-12, "{f:?}");
        // Frame 2 (1.0 m) is exactly 1 m from frame 0: still near, so it does not count.
        real[2] = vec![1.0, 0.0, 0.5, 0.0];
        let f = fidelity(&real, &renders, &[0.0, 0.5, 1.0, 3.0], 2);
        assert!((f.own_render_first - 0.5).abs() < 1e-12 && (f.own_render_first_beyond_near - 1.0).abs() < 1e-12, "{f:?}");
        assert_eq!(f.cells().split('|').count(), Fidelity::HEADER.split('|').count());
    }

    #[test]
    fn cosine_and_places_edge_cases() {
        assert_eq!(cosine(&[0.0, 0.0], &[1.0, 0.0]), 0.0);
        assert!((cosine(&[1.0, 1.0], &[2.0, 2.0]) - 1.0).abs() < 1e-12);
        assert_eq!((place_of(0, 111, 12), place_of(110, 111, 12), place_of(9, 111, 12), place_of(10, 111, 12)), (0, 11, 0, 1));
        assert!(fidelity(&[], &[], &[], 12).place_top1.is_nan());
    }
}
