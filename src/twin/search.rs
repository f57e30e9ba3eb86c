//! The coordinate search the camera, layout and trajectory fits share: derivative-free,
//! deterministic, one parameter at a time. Each round tries every parameter one step up and
//! one step down and keeps the better move when it raises the objective (the step up on a
//! tie); a round with no move halves every step; the search ends after a given number of
//! rounds. What a parameter is, how a move is scored and what taking one means (a camera, a
//! layout's numbers, one frame's pose) is the fit's: [`Coordinates`].

use super::TwinError;

/// A fit searched by [`search`]: its parameters, the moves of each and what taking one does.
pub(crate) trait Coordinates {
    /// A scored candidate: what [`Coordinates::accept`] needs to take it.
    type Move;

    /// The parameters searched.
    fn parameters(&self) -> usize;

    /// The moves of parameter `k` by `scale` times its first step, up then down, each with
    /// its objective; a move the fit refuses (out of its bounds, a layout that does not
    /// load) is left out, and a parameter with nothing to try gives none.
    fn moves(&mut self, k: usize, scale: f32) -> Result<Vec<(f64, Self::Move)>, TwinError>;

    /// Takes move `m` of parameter `k`, whose objective `objective` beat the current one.
    fn accept(&mut self, k: usize, objective: f64, m: Self::Move);

    /// After every round: the current objective, exact (the layout's local re-renders are
    /// redone in full here); `value` by default.
    fn end_round(&mut self, value: f64) -> Result<f64, TwinError> {
        Ok(value)
    }
}

/// Runs `rounds` rounds of the coordinate search on `fit` from the objective `value` of
/// its start; returns the objective where it stops.
pub(crate) fn search(fit: &mut impl Coordinates, mut value: f64, rounds: usize) -> Result<f64, TwinError> {
    let mut scale = 1.0f32;
    for _ in 0..rounds {
        let mut moved = false;
        for k in 0..fit.parameters() {
            // The better of the moves; the step up on a tie.
            if let Some((o, m)) = fit.moves(k, scale)?.into_iter().reduce(|a, x| if x.0 > a.0 { x } else { a }) {
                if o > value {
                    value = o;
                    fit.accept(k, o, m);
                    moved = true;
                }
            }
        }
        value = fit.end_round(value)?;
        if !moved {
            scale *= 0.5;
        }
    }
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A separable quadratic with its maximum at `target`, searched from the origin with
    /// steps of 1, counting the moves scored.
    struct Quadratic {
        at: Vec<f32>,
        target: Vec<f32>,
        bound: f32,
        scored: usize,
        rounds_ended: usize,
    }

    impl Quadratic {
        fn value(&self, at: &[f32]) -> f64 {
            -at.iter().zip(&self.target).map(|(a, t)| f64::from((a - t) * (a - t))).sum::<f64>()
        }
    }

    impl Coordinates for Quadratic {
        type Move = Vec<f32>;
        fn parameters(&self) -> usize {
            self.at.len()
        }
        fn moves(&mut self, k: usize, scale: f32) -> Result<Vec<(f64, Vec<f32>)>, TwinError> {
            let mut out = Vec::new();
            for sign in [1.0f32, -1.0] {
                let mut v = self.at.clone();
                v[k] += sign * scale;
                if v[k].abs() <= self.bound {
                    self.scored += 1;
                    out.push((self.value(&v), v));
                }
            }
            Ok(out)
        }
        fn accept(&mut self, _: usize, _: f64, m: Vec<f32>) {
            self.at = m;
        }
        fn end_round(&mut self, value: f64) -> Result<f64, TwinError> {
            self.rounds_ended += 1;
            Ok(value)
        }
    }

    #[test]
    fn steps_halve_after_a_round_without_a_move_and_bounds_hold() {
        // Target (2.25, −0.5) from (0, 0), steps of 1. By hand: rounds 1 and 2 move x to 1
        // and 2; y = −1 only ties y = 0 (both 0.5 from −0.5) and a tie does not move.
        let mut q = Quadratic { at: vec![0.0, 0.0], target: vec![2.25, -0.5], bound: 10.0, scored: 0, rounds_ended: 0 };
        let start = q.value(&q.at.clone());
        let end = search(&mut q, start, 8).unwrap();
        // Round 3 has no move and halves the steps; round 4 (0.5): x = 2.5 ties x = 2, y
        // moves to −0.5; round 5 has no move and halves again; round 6 (0.25): x = 2.25.
        assert_eq!(q.at, vec![2.25, -0.5], "{end}");
        assert_eq!(end, 0.0);
        assert_eq!(q.rounds_ended, 8, "end_round after every round");
        assert_eq!(q.scored, 8 * 4, "two moves per parameter per round");
        // A bound leaves moves out: x may not pass 1.
        let mut q = Quadratic { at: vec![0.0, 0.0], target: vec![2.25, 0.0], bound: 1.0, scored: 0, rounds_ended: 0 };
        let start = q.value(&q.at.clone());
        search(&mut q, start, 6).unwrap();
        assert_eq!(q.at, vec![1.0, 0.0]);
        assert!(q.scored < 6 * 4, "moves past the bound are never scored");
    }
}
