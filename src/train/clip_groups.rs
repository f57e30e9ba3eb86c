//! Steps of a few junctions' clips each — the P × K sampler of metric learning (Hermans,
//! Beyer and Leibe 2017, "In Defense of the Triplet Loss for Person Re-Identification",
//! §3.3): a step draws P junctions and K clips of each, and trains on every pair among
//! those clips that the pair list allows. End-to-end training needs it: there every clip
//! of a step goes through the frame encoder, so a step of shuffled pairs (nearly two new
//! clips per pair) costs about twice its pairs in clips, while a group of P·K clips serves
//! up to P·K·(P·K − 1)/2 pairs.
//!
//! A group's pairs: the listed positives among its clips (a scenario's pair list decides
//! which two clips of one junction count as a positive, e.g. only those that overlap in
//! view) and every two of its clips of different junctions as a negative (any two clips
//! of different junctions are a negative in every scenario; the list samples them only to
//! keep the tables' ratio). Each step weighs its positives by its own balance, as the seed
//! weighs a whole training set.

use super::clips::{balance, Step};
use crate::dataset::pairs::Pair;
use crate::dataset::rng::stream;
use crate::model::ModelError;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};

/// How many junctions a step draws (P) and how many clips of each (K).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Groups {
    /// Junctions per step (P, at least 2: negatives need two); all of them where fewer.
    pub junctions: usize,
    /// Clips of each junction per step (K, at least 2: positives need two); all of a
    /// junction's where it has fewer.
    pub clips: usize,
}

impl Groups {
    /// Refuses P or K below 2 (a step needs two junctions for its negatives and two clips
    /// of a junction for its positives), saying which.
    pub fn check(&self) -> Result<(), String> {
        if self.junctions < 2 || self.clips < 2 {
            return Err(format!("at least 2 junctions and 2 clips of each a step, not {} and {}", self.junctions, self.clips));
        }
        Ok(())
    }
}

/// The clips of a pair list by junction and its positives: what [`Pool::steps`] draws from.
#[derive(Debug, Clone)]
pub struct Pool<'a> {
    /// Each junction's clips (those some pair holds), in id order.
    by_junction: BTreeMap<usize, Vec<u64>>,
    /// The listed positives by their clips.
    positives: HashMap<(u64, u64), &'a Pair>,
    /// The split of the pairs (negatives made from the pool carry it).
    split: String,
    /// P and K.
    groups: Groups,
}

impl<'a> Pool<'a> {
    /// The pool of `pairs` (one split's), every clip of which `junction_of` places.
    /// Errors when P or K is below 2, a clip has no junction, the pairs span two splits,
    /// or they hold fewer than two junctions.
    pub fn new(junction_of: &HashMap<u64, usize>, pairs: &'a [Pair], groups: Groups) -> Result<Self, ModelError> {
        groups.check().map_err(|e| ModelError::Config(format!("clip groups need {e}")))?;
        let split = pairs.first().map(|p| p.split.clone()).unwrap_or_default();
        let mut by_junction: BTreeMap<usize, Vec<u64>> = BTreeMap::new();
        let mut positives = HashMap::new();
        for p in pairs {
            if p.split != split {
                return Err(ModelError::Config(format!("clip groups draw from one split, not `{split}` and `{}`", p.split)));
            }
            for id in [p.clips.0, p.clips.1] {
                let junction = junction_of.get(&id).ok_or_else(|| ModelError::Config(format!("clip {id} of a pair has no junction")))?;
                by_junction.entry(*junction).or_default().push(id);
            }
            if p.same {
                positives.insert(key(p.clips.0, p.clips.1), p);
            }
        }
        for ids in by_junction.values_mut() {
            ids.sort_unstable();
            ids.dedup();
        }
        if by_junction.len() < 2 {
            return Err(ModelError::Config(format!("clip groups need pairs of at least 2 junctions, not {}", by_junction.len())));
        }
        Ok(Pool { by_junction, positives, split, groups })
    }

    /// The steps of epoch `epoch`: as many as it takes for P·K clips a step to add up to
    /// the pool's clips, step s drawing its P junctions and their K clips from
    /// (seed, epoch, s) alone. Each step's pairs are in clip order.
    pub fn steps(&self, seed: u64, epoch: usize) -> Vec<Step> {
        let clips: usize = self.by_junction.values().map(Vec::len).sum();
        let per_step = self.groups.junctions.min(self.by_junction.len()) * self.groups.clips;
        (0..clips.div_ceil(per_step)).map(|s| self.step(seed, ((epoch as u64) << 32) | s as u64)).collect()
    }

    /// Step `index`'s group and pairs.
    fn step(&self, seed: u64, index: u64) -> Step {
        let mut rng = stream(seed, index, "clip-groups");
        let mut junctions: Vec<(&usize, &Vec<u64>)> = self.by_junction.iter().collect();
        junctions.shuffle(&mut rng);
        let mut group: Vec<(u64, usize)> = Vec::new();
        for (junction, ids) in junctions.into_iter().take(self.groups.junctions) {
            let mut ids = ids.clone();
            ids.shuffle(&mut rng);
            group.extend(ids.into_iter().take(self.groups.clips).map(|id| (id, *junction)));
        }
        group.sort_unstable();
        let mut pairs = Vec::new();
        for (i, &(a, ja)) in group.iter().enumerate() {
            for &(b, jb) in &group[i + 1..] {
                if ja != jb {
                    pairs.push(Pair { clips: (a, b), same: false, relation: None, split: self.split.clone() });
                } else if let Some(p) = self.positives.get(&key(a, b)) {
                    pairs.push((*p).clone());
                }
            }
        }
        Step { positive_weight: balance(&pairs), pairs }
    }
}

/// A pair's clips, smaller id first (as [`Pair::clips`]).
fn key(a: u64, b: u64) -> (u64, u64) {
    (a.min(b), a.max(b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::pairs::sample;
    use crate::eval::pairs::best_threshold;
    use crate::model::bilstm::BiLstm;
    use crate::train::clips::tests::clips;
    use crate::train::clips::{distances, init_seeded, train, trainable, Plan, SiameseConfig};
    use candle_core::{DType, Device};
    use candle_nn::{VarBuilder, VarMap};
    use std::collections::HashSet;

    /// Three junctions of four clips (ids 10·j + c); positives listed for some clip pairs
    /// of each junction only (as a scenario that keeps some), a few negatives listed.
    fn listed() -> (HashMap<u64, usize>, Vec<Pair>) {
        let junction_of: HashMap<u64, usize> = (0..3).flat_map(|j| (0..4).map(move |c| (10 * j + c, j as usize))).collect();
        let mut pairs = Vec::new();
        for j in 0..3u64 {
            for (a, b) in [(0, 1), (2, 3), (0, 3)] {
                pairs.push(Pair { clips: (10 * j + a, 10 * j + b), same: true, relation: None, split: "train".into() });
            }
        }
        pairs.push(Pair { clips: (0, 11), same: false, relation: None, split: "train".into() });
        pairs.push(Pair { clips: (12, 23), same: false, relation: None, split: "train".into() });
        (junction_of, pairs)
    }

    #[test]
    fn a_step_holds_p_junctions_of_k_clips_and_every_pair_the_list_allows() {
        let (junction_of, pairs) = listed();
        let listed_positives: HashSet<(u64, u64)> = pairs.iter().filter(|p| p.same).map(|p| p.clips).collect();
        let pool = Pool::new(&junction_of, &pairs, Groups { junctions: 2, clips: 2 }).unwrap();
        let steps = pool.steps(7, 0);
        // 12 clips, 4 a step.
        assert_eq!(steps.len(), 3);
        for step in &steps {
            let clips: HashSet<u64> = step.pairs.iter().flat_map(|p| [p.clips.0, p.clips.1]).collect();
            let junctions: HashSet<usize> = clips.iter().map(|c| junction_of[c]).collect();
            assert_eq!(junctions.len(), 2, "{step:?}");
            // Both junctions' two clips: the 4 pairs across them are negatives, and a
            // junction's own pair is in only where it is a listed positive.
            let negatives: Vec<&Pair> = step.pairs.iter().filter(|p| !p.same).collect();
            assert_eq!(negatives.len(), 4, "{step:?}");
            assert!(negatives.iter().all(|p| junction_of[&p.clips.0] != junction_of[&p.clips.1] && p.clips.0 < p.clips.1));
            let mut want_positives = 0;
            for &j in &junctions {
                let mine: Vec<u64> = clips.iter().copied().filter(|c| junction_of[c] == j).collect();
                assert!(mine.len() <= 2, "{step:?}");
                let pair = (mine[0].min(mine[mine.len() - 1]), mine[0].max(mine[mine.len() - 1]));
                want_positives += usize::from(mine.len() == 2 && listed_positives.contains(&pair));
            }
            let positives: Vec<&Pair> = step.pairs.iter().filter(|p| p.same).collect();
            assert_eq!(positives.len(), want_positives, "{step:?}");
            assert!(positives.iter().all(|p| listed_positives.contains(&p.clips)));
            // The seed's balance on the step: negatives / positives, at least 1.
            let want_weight = if want_positives == 0 { 1.0 } else { 4.0 / want_positives as f64 };
            assert_eq!(step.positive_weight, want_weight.max(1.0));
            // Clips only go through the encoder once, but all of them serve pairs.
            assert_eq!(clips.len(), 4);
        }
        // Every draw depends on (seed, epoch, step) alone.
        assert_eq!(pool.steps(7, 0), steps);
        assert_ne!(pool.steps(7, 1), steps);
        assert_ne!(pool.steps(8, 0), steps);
        // K above a junction's clips takes all of them, P above the junctions all of them:
        // one step of every pair of distinct junctions and every listed positive.
        let all = Pool::new(&junction_of, &pairs, Groups { junctions: 5, clips: 9 }).unwrap().steps(1, 0);
        assert_eq!(all.len(), 1);
        assert_eq!(all[0].pairs.iter().filter(|p| !p.same).count(), 3 * 4 * 4);
        assert_eq!(all[0].pairs.iter().filter(|p| p.same).count(), 9);
        assert_eq!(all[0].positive_weight, 48.0 / 9.0);
    }

    #[test]
    fn bad_groups_and_pools_are_refused() {
        let (junction_of, pairs) = listed();
        let refused = |j: &HashMap<u64, usize>, p: &[Pair], g: Groups| Pool::new(j, p, g).map(|_| ()).unwrap_err().to_string();
        assert!(refused(&junction_of, &pairs, Groups { junctions: 1, clips: 4 }).contains("at least 2 junctions"));
        assert!(refused(&junction_of, &pairs, Groups { junctions: 2, clips: 1 }).contains("2 clips"));
        let one_junction: Vec<Pair> = pairs.iter().filter(|p| p.same && junction_of[&p.clips.0] == 0).cloned().collect();
        assert!(refused(&junction_of, &one_junction, Groups { junctions: 2, clips: 2 }).contains("at least 2 junctions, not 1"));
        let mut unknown = pairs.clone();
        unknown.push(Pair { clips: (1, 99), same: false, relation: None, split: "train".into() });
        assert!(refused(&junction_of, &unknown, Groups { junctions: 2, clips: 2 }).contains("clip 99"));
        let mut mixed = pairs.clone();
        mixed[0].split = "val".into();
        assert!(refused(&junction_of, &mixed, Groups { junctions: 2, clips: 2 }).contains("one split"));
    }

    #[test]
    fn training_in_groups_learns_what_only_frame_order_tells() {
        // The toy of `clips`' own test: two train junctions whose clips differ in frame
        // order only, two held-out ones.
        let (meta, data) = clips(40, 3);
        let junction_of: HashMap<u64, usize> = meta.iter().map(|m| (m.id, m.junction)).collect();
        let pairs = sample(&meta, 1.0, None, 5).unwrap();
        let (train_pairs, test_pairs): (Vec<Pair>, Vec<Pair>) = pairs.into_iter().partition(|p| p.split == "train");
        let same: Vec<bool> = test_pairs.iter().map(|p| p.same).collect();
        let map = VarMap::new();
        let net = BiLstm::new(VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu), 6, 8).unwrap();
        init_seeded(&map, 1).unwrap();
        let config = SiameseConfig { epochs: 25, lr: 1e-2, ..SiameseConfig::default() };
        let before = best_threshold(&distances(&net, &data, &test_pairs).unwrap(), &same).1;
        let plan = Plan::Groups(Pool::new(&junction_of, &train_pairs, Groups { junctions: 2, clips: 4 }).unwrap());
        let losses = train(&net, trainable(&map), &data, &plan, &config).unwrap();
        let after = best_threshold(&distances(&net, &data, &test_pairs).unwrap(), &same).1;
        assert!(losses[losses.len() - 1] < 0.5 * losses[0], "loss {losses:?}");
        assert!(after >= 0.95, "held-out verification accuracy {before:.2} → {after:.2}");
        // 20 train clips, 8 a step: 3 steps an epoch, each of 4 × 4 negatives and the
        // 2 × C(4, 2) positives (every two clips of a junction are listed).
        assert_eq!(plan.pairs(&config), 25 * 3 * (16 + 12));
    }
}
