//! Place classification along a walk (an own protocol beside the single-image ones): the
//! frames of a walk come in order, and a walk moves from place to place, so each frame's
//! place can be read from it and the frames before it. A forward filter — the forward pass
//! of a hidden Markov model over the places — does that causally: the belief over places
//! after frame t is the belief after frame t − 1 moved by one step of the walk (stay, or
//! one place on in either direction, or, rarely, a jump anywhere) times how well frame t
//! matches each place (a softmax of its class-mean similarities). No frame after t is
//! read, so a robot could report the same place on line.

/// The filter's settings: the softmax temperature of the class-mean similarities and the
/// walk's step between frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WalkFilter {
    /// Temperature of the frames' similarities to the class means (cosine).
    pub temperature: f64,
    /// Chance that the walk moves to each neighbouring place between two frames.
    pub move_probability: f64,
    /// Chance that it jumps to any place (re-localisation after a wrong turn of belief).
    pub jump_probability: f64,
}

/// The workbench's filter, fixed before it was measured (nothing is tuned on a real walk):
/// temperature 0.05 (class-mean cosines of the real corridor spread over about 0.3), one
/// place on every ten frames or so (the corridor's 12 places over 111 frames: 9 frames a
/// place), a jump one frame in a hundred.
pub const WALK_FILTER: WalkFilter = WalkFilter { temperature: 0.05, move_probability: 0.1, jump_probability: 0.01 };

impl WalkFilter {
    /// The place of every frame of a walk, from `similarities[t][k]` (frame t's similarity
    /// to place k's class mean; −∞ for a place that has none, never given): after each
    /// frame the most believed place, the first on a tie. Empty for an empty walk.
    pub fn classify(&self, similarities: &[Vec<f64>]) -> Vec<usize> {
        let Some(k) = similarities.first().map(Vec::len) else { return Vec::new() };
        let mut belief = vec![1.0 / k as f64; k];
        let mut out = Vec::with_capacity(similarities.len());
        let stay = 1.0 - 2.0 * self.move_probability - self.jump_probability;
        for s in similarities {
            // One step of the walk: stay, one place either way (the mass of a missing
            // neighbour at an end stays put), or a jump anywhere.
            let mut prior = vec![self.jump_probability / k as f64; k];
            for (j, &b) in belief.iter().enumerate() {
                prior[j] += b * stay;
                for n in [j.wrapping_sub(1), j + 1] {
                    prior[if n < k { n } else { j }] += b * self.move_probability;
                }
            }
            // Times the frame's softmax over places, normalised.
            let top = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            for (p, &x) in prior.iter_mut().zip(s) {
                *p *= if top.is_finite() { ((x - top) / self.temperature).exp() } else { 1.0 };
            }
            let total: f64 = prior.iter().sum();
            belief = if total > 0.0 { prior.iter().map(|p| p / total).collect() } else { vec![1.0 / k as f64; k] };
            out.push(super::first_max(&belief));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_step_by_hand() {
        // Two places, no moves or jumps: the belief is the running product of the frames'
        // softmaxes. Frame 0 prefers place 0 by 0.1 (temperature 0.1: odds e), frame 1
        // prefers place 1 by 0.05 (odds e^0.5): after both, place 0 is still ahead (odds
        // e^0.5), so the filter says 0, 0 where single frames say 0, 1.
        let f = WalkFilter { temperature: 0.1, move_probability: 0.0, jump_probability: 0.0 };
        assert_eq!(f.classify(&[vec![0.3, 0.2], vec![0.2, 0.25]]), vec![0, 0]);
        // A third frame for place 1 by 0.1 more tips it (odds e^-0.5).
        assert_eq!(f.classify(&[vec![0.3, 0.2], vec![0.2, 0.25], vec![0.2, 0.3]]), vec![0, 0, 1]);
    }

    #[test]
    fn a_noisy_frame_on_a_walk_keeps_its_place_and_a_real_move_is_followed() {
        // Three places walked in order, four frames each; frame 5 (place 1) looks like
        // place 2 by a small margin, and the walk then moves on to place 2 for real.
        let mut s: Vec<Vec<f64>> = (0..12).map(|t| (0..3).map(|k| if k == t / 4 { 0.4 } else { 0.2 }).collect()).collect();
        s[5] = vec![0.2, 0.3, 0.33];
        let single: Vec<usize> = s.iter().map(|v| (0..3).max_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap()).collect();
        assert_eq!(single[5], 2, "the single frame is wrong");
        let filtered = WALK_FILTER.classify(&s);
        assert_eq!(filtered, vec![0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2]);
    }

    #[test]
    fn a_place_without_a_class_mean_is_never_given() {
        let f = WALK_FILTER;
        let s = vec![vec![f64::NEG_INFINITY, 0.1, 0.2]; 3];
        assert!(f.classify(&s).iter().all(|&c| c == 2));
        // A frame that matches nothing leaves the belief as the walk moves it.
        assert_eq!(f.classify(&[vec![0.0, 0.5], vec![f64::NEG_INFINITY; 2]]), vec![1, 1]);
        assert!(f.classify(&[]).is_empty());
    }
}
