//! Clip pairs for junction verification, as the IROS 2018 seed's Table I builds them:
//! positives are two traversals of the same junction, negatives two clips of different
//! junctions, sampled to a stated ratio, never across splits; with how two traversals
//! of one junction relate — the relation of their routes (approach and exit arms) and how
//! much of what one clip sees the other sees too — for its scenarios "overlap in view
//! and trajectory" and "all combinations".

use super::rng::stream;
use crate::scene::Pose;
use glam::Vec2;
use rand::Rng;
use serde::Serialize;
use std::collections::{BTreeMap, HashSet};

/// How the routes of two traversals of one junction relate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Relation {
    /// The same approach and exit.
    SameRoute,
    /// The same route driven the other way (approach and exit swapped).
    Reversed,
    /// One arm in common, driven the same way (same approach or same exit).
    SharedArm,
    /// One arm in common, driven opposite ways (one's approach is the other's exit).
    OppositeArm,
    /// No arm in common (a 4-way junction's crossing drives).
    Disjoint,
}

impl Relation {
    /// The relation of routes `(approach, exit)` `a` and `b` (arm indices).
    pub fn of(a: (usize, usize), b: (usize, usize)) -> Self {
        if a == b {
            Relation::SameRoute
        } else if a == (b.1, b.0) {
            Relation::Reversed
        } else if a.0 == b.0 || a.1 == b.1 {
            Relation::SharedArm
        } else if a.0 == b.1 || a.1 == b.0 {
            Relation::OppositeArm
        } else {
            Relation::Disjoint
        }
    }

    /// Whether the two drive a stretch of road the same way: the seed's "overlap in
    /// trajectory".
    pub fn trajectories_overlap(self) -> bool {
        matches!(self, Relation::SameRoute | Relation::SharedArm)
    }
}

/// The share of the ground that clip `a`'s cameras see (in plan: the union of each
/// frame's field-of-view sector, `hfov_deg` wide and `range` metres deep) that clip `b`'s
/// cameras see too, sampled on a `cell`-metre grid. 0 when `a` sees nothing.
pub fn view_overlap(a: &[Pose], b: &[Pose], hfov_deg: f32, range: f32, cell: f32) -> f32 {
    let sectors = |clip: &[Pose]| -> Vec<(Vec2, Vec2)> {
        clip.iter()
            .map(|p| {
                let forward = p.rotation * -glam::Vec3::Z;
                (Vec2::new(p.position.x, p.position.z), Vec2::new(forward.x, forward.z).normalize_or_zero())
            })
            .collect()
    };
    let (sa, sb) = (sectors(a), sectors(b));
    let half = (hfov_deg.to_radians() / 2.0).cos();
    let sees = |s: &[(Vec2, Vec2)], q: Vec2| s.iter().any(|(at, dir)| {
        let d = q - *at;
        let len = d.length();
        len <= range && (len < 1e-6 || d.dot(*dir) / len >= half)
    });
    let Some((lo, hi)) = sa.iter().map(|(at, _)| *at).fold(None, |b: Option<(Vec2, Vec2)>, p| Some(b.map_or((p, p), |(lo, hi)| (lo.min(p), hi.max(p))))) else { return 0.0 };
    let (lo, hi) = (lo - Vec2::splat(range), hi + Vec2::splat(range));
    let (nx, nz) = (((hi.x - lo.x) / cell).ceil() as usize, ((hi.y - lo.y) / cell).ceil() as usize);
    let (mut seen, mut both) = (0usize, 0usize);
    for i in 0..nx {
        for j in 0..nz {
            let q = lo + (Vec2::new(i as f32, j as f32) + 0.5) * cell;
            if sees(&sa, q) {
                seen += 1;
                both += usize::from(sees(&sb, q));
            }
        }
    }
    if seen == 0 { 0.0 } else { both as f32 / seen as f32 }
}

/// What pair sampling needs to know of a clip.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClipMeta {
    /// Clip id (unique).
    pub id: u64,
    /// The junction it traverses.
    pub junction: usize,
    /// Its route: approach and exit arm.
    pub route: (usize, usize),
    /// Its split (`train`, `val`, `test`).
    pub split: String,
}

/// A pair of clips and what it is.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Pair {
    /// The clips' ids (the first the smaller).
    pub clips: (u64, u64),
    /// Whether both traverse the same junction.
    pub same: bool,
    /// For a positive, how the two routes relate.
    pub relation: Option<Relation>,
    /// The split both belong to.
    pub split: String,
}

/// Every positive pair of each split (two clips of one junction) — or a seeded subset of
/// `max_positives` of them where there are more (frame pairs are many) — and, per split,
/// `negatives_per_positive` times as many negatives (clips of two junctions) drawn without
/// repeats from `(seed, split)` — all of them where fewer exist. Errors when a junction's
/// clips are in more than one split (the splits must be disjoint by junction).
pub fn sample(clips: &[ClipMeta], negatives_per_positive: f64, max_positives: Option<usize>, seed: u64) -> Result<Vec<Pair>, String> {
    let mut split_of: BTreeMap<usize, &str> = BTreeMap::new();
    for c in clips {
        if let Some(other) = split_of.insert(c.junction, &c.split).filter(|s| *s != c.split) {
            return Err(format!("junction {} has clips in `{other}` and `{}`: splits must be disjoint by junction", c.junction, c.split));
        }
    }
    let mut splits: BTreeMap<&str, Vec<&ClipMeta>> = BTreeMap::new();
    for c in clips {
        splits.entry(&c.split).or_default().push(c);
    }
    let mut out = Vec::new();
    for (k, (split, members)) in splits.iter().enumerate() {
        let pair = |a: &ClipMeta, b: &ClipMeta| (a.id.min(b.id), a.id.max(b.id));
        let mut same = Vec::new();
        for (i, a) in members.iter().enumerate() {
            for b in members[i + 1..].iter().filter(|b| b.junction == a.junction) {
                same.push(Pair { clips: pair(a, b), same: true, relation: Some(Relation::of(a.route, b.route)), split: split.to_string() });
            }
        }
        if let Some(cap) = max_positives.filter(|c| *c < same.len()) {
            let mut rng = stream(seed, k as u64, "positive-cap");
            for i in 0..cap {
                let j = rng.random_range(i..same.len());
                same.swap(i, j);
            }
            same.truncate(cap);
        }
        let positives = same.len();
        out.extend(same);
        let n = members.len();
        let by_junction = members.iter().fold(BTreeMap::new(), |mut m: BTreeMap<usize, usize>, c| {
            *m.entry(c.junction).or_default() += 1;
            m
        });
        let available = (n * n.saturating_sub(1) / 2).saturating_sub(by_junction.values().map(|c| c * c.saturating_sub(1) / 2).sum::<usize>());
        let wanted = ((positives as f64 * negatives_per_positive).round() as usize).min(available);
        let mut rng = stream(seed, k as u64, "pairs");
        let mut taken: HashSet<(u64, u64)> = HashSet::new();
        let mut negatives = Vec::with_capacity(wanted);
        if wanted * 2 > available {
            // Dense: every negative, then a seeded subset.
            let mut all: Vec<(u64, u64)> = Vec::with_capacity(available);
            for (i, a) in members.iter().enumerate() {
                all.extend(members[i + 1..].iter().filter(|b| b.junction != a.junction).map(|b| pair(a, b)));
            }
            for i in 0..wanted {
                let j = rng.random_range(i..all.len());
                all.swap(i, j);
            }
            negatives.extend_from_slice(&all[..wanted]);
        } else {
            while negatives.len() < wanted {
                let (a, b) = (members[rng.random_range(0..n)], members[rng.random_range(0..n)]);
                if a.junction != b.junction && taken.insert(pair(a, b)) {
                    negatives.push(pair(a, b));
                }
            }
        }
        out.extend(negatives.into_iter().map(|clips| Pair { clips, same: false, relation: None, split: split.to_string() }));
    }
    Ok(out)
}

/// Table I's counts of one split: clips, positive pairs (all, and those whose routes
/// drive a stretch the same way), negative pairs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct SplitCounts {
    /// Clips in the split.
    pub clips: usize,
    /// Positive pairs.
    pub positives: usize,
    /// Positive pairs whose trajectories overlap ([`Relation::trajectories_overlap`]).
    pub positives_overlapping: usize,
    /// Negative pairs.
    pub negatives: usize,
}

/// Table I: the counts per split.
pub fn table(clips: &[ClipMeta], pairs: &[Pair]) -> BTreeMap<String, SplitCounts> {
    let mut t: BTreeMap<String, SplitCounts> = BTreeMap::new();
    for c in clips {
        t.entry(c.split.clone()).or_default().clips += 1;
    }
    for p in pairs {
        let row = t.entry(p.split.clone()).or_default();
        if p.same {
            row.positives += 1;
            row.positives_overlapping += usize::from(p.relation.is_some_and(Relation::trajectories_overlap));
        } else {
            row.negatives += 1;
        }
    }
    t
}

/// A clip of a real walk: `length` consecutive frames from `start`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct WalkClip {
    /// First frame.
    pub start: usize,
    /// Frames.
    pub length: usize,
}

impl WalkClip {
    /// The clip's centre frame.
    pub fn centre(&self) -> usize {
        self.start + self.length / 2
    }
}

/// A pair of a query-walk clip and a reference-walk clip (indices into the clip lists).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct WalkPair {
    /// The query clip.
    pub query: usize,
    /// The reference clip.
    pub reference: usize,
    /// Whether they show the same place.
    pub same: bool,
}

/// Clip pairs of a real place-recognition set (two walks with ground truth): clips of
/// `length` frames every `stride` frames on both walks; a pair is positive when the
/// reference clip's centre is one of the query centre's ground-truth matches, negative
/// when it lies at least `far` frames from every match; pairs in between are left out,
/// as are query clips whose centre has no match.
pub fn walk_clip_pairs(set: &super::real::PlaceSet, length: usize, stride: usize, far: usize) -> (Vec<WalkClip>, Vec<WalkClip>, Vec<WalkPair>) {
    let clips = |frames: usize| -> Vec<WalkClip> {
        if length == 0 || frames < length {
            return Vec::new();
        }
        (0..=frames - length).step_by(stride.max(1)).map(|start| WalkClip { start, length }).collect()
    };
    let (queries, references) = (clips(set.queries.len()), clips(set.references.len()));
    let mut pairs = Vec::new();
    for (qi, q) in queries.iter().enumerate() {
        let matches = &set.matches[q.centre()];
        if matches.is_empty() {
            continue;
        }
        for (ri, r) in references.iter().enumerate() {
            let c = r.centre();
            if matches.contains(&c) {
                pairs.push(WalkPair { query: qi, reference: ri, same: true });
            } else if matches.iter().all(|m| m.abs_diff(c) >= far) {
                pairs.push(WalkPair { query: qi, reference: ri, same: false });
            }
        }
    }
    (queries, references, pairs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    fn clip(id: u64, junction: usize, route: (usize, usize), split: &str) -> ClipMeta {
        ClipMeta { id, junction, route, split: split.into() }
    }

    #[test]
    fn pairs_stay_in_their_split_at_the_stated_ratio() {
        // Train: junctions 0 and 1 with 3 clips each (3 + 3 positives, 9 negatives exist);
        // test: junction 2 with 2 clips and junction 3 with 1 (1 positive, 2 negatives).
        let clips = vec![
            clip(0, 0, (0, 1), "train"), clip(1, 0, (0, 1), "train"), clip(2, 0, (1, 0), "train"),
            clip(3, 1, (0, 2), "train"), clip(4, 1, (1, 2), "train"), clip(5, 1, (2, 1), "train"),
            clip(6, 2, (0, 1), "test"), clip(7, 2, (0, 2), "test"), clip(8, 3, (0, 1), "test"),
        ];
        let pairs = sample(&clips, 1.0, None, 7).unwrap();
        let t = table(&clips, &pairs);
        // Overlapping trajectories among the train positives: clips 0–1 (same route) and
        // 3–4 (shared exit arm 2); 0–2 and 1–2 are reversed, 3–5 opposite, 4–5 reversed.
        assert_eq!(t["train"], SplitCounts { clips: 6, positives: 6, positives_overlapping: 2, negatives: 6 });
        assert_eq!(t["test"], SplitCounts { clips: 3, positives: 1, positives_overlapping: 1, negatives: 1 });
        let split = |id: u64| clips.iter().find(|c| c.id == id).unwrap();
        for p in &pairs {
            let (a, b) = (split(p.clips.0), split(p.clips.1));
            assert_eq!(a.split, b.split, "{p:?} crosses splits");
            assert_eq!(p.same, a.junction == b.junction);
        }
        // Relations of the train positives of junction 0: (0,1)-(0,1) same route,
        // (0,1)-(1,0) reversed twice.
        let rel = |a: u64, b: u64| pairs.iter().find(|p| p.clips == (a, b)).unwrap().relation;
        assert_eq!(rel(0, 1), Some(Relation::SameRoute));
        assert_eq!(rel(0, 2), Some(Relation::Reversed));
        // No negative twice; the same draw from the same seed; ratio 10 takes all 9.
        let negatives: HashSet<_> = pairs.iter().filter(|p| !p.same).map(|p| p.clips).collect();
        assert_eq!(negatives.len(), 7);
        assert_eq!(pairs, sample(&clips, 1.0, None, 7).unwrap());
        assert_eq!(table(&clips, &sample(&clips, 10.0, None, 7).unwrap())["train"].negatives, 9);
        // A junction in two splits is refused.
        let mut leaky = clips.clone();
        leaky[2].split = "val".into();
        assert!(sample(&leaky, 1.0, None, 7).unwrap_err().contains("junction 0"));
        // A cap keeps that many positives per split (a seeded subset), negatives to match.
        let capped = sample(&clips, 1.0, Some(2), 7).unwrap();
        let t = table(&clips, &capped);
        assert_eq!((t["train"].positives, t["train"].negatives, t["test"].positives), (2, 2, 1));
        assert!(capped.iter().filter(|p| p.same).all(|p| pairs.contains(p)));
    }

    #[test]
    fn walk_clip_pairs_follow_the_ground_truth() {
        // 20 frames a walk, query q matching references q−1..q+1; clips of 4 every 2
        // (centres 2, 4, .., 18): a positive where the centres agree (9), a negative where
        // they are 8 or more apart (≥ 6 from every match): 2·(5 + 4 + 3 + 2 + 1) = 30.
        let frames: Vec<std::path::PathBuf> = (0..20).map(|i| format!("{i}.png").into()).collect();
        let set = crate::dataset::real::PlaceSet {
            root: "walks".into(),
            references: frames.clone(),
            queries: frames,
            matches: (0..20usize).map(|q| (q.saturating_sub(1)..(q + 2).min(20)).collect()).collect(),
            skipped: Vec::new(),
        };
        let (queries, references, pairs) = walk_clip_pairs(&set, 4, 2, 6);
        assert_eq!((queries.len(), references.len()), (9, 9));
        assert_eq!(queries[8], WalkClip { start: 16, length: 4 });
        assert_eq!(pairs.iter().filter(|p| p.same).count(), 9);
        assert!(pairs.iter().filter(|p| p.same).all(|p| p.query == p.reference));
        assert_eq!(pairs.iter().filter(|p| !p.same).count(), 30);
        assert!(pairs.iter().filter(|p| !p.same).all(|p| p.query.abs_diff(p.reference) >= 4));
        // Clips longer than the walk: none.
        assert!(walk_clip_pairs(&set, 21, 2, 6).2.is_empty());
    }

    #[test]
    fn relations_of_routes() {
        assert_eq!(Relation::of((0, 2), (0, 2)), Relation::SameRoute);
        assert_eq!(Relation::of((0, 2), (2, 0)), Relation::Reversed);
        assert_eq!(Relation::of((0, 2), (0, 1)), Relation::SharedArm);
        assert_eq!(Relation::of((0, 2), (1, 2)), Relation::SharedArm);
        assert_eq!(Relation::of((0, 2), (2, 1)), Relation::OppositeArm);
        assert_eq!(Relation::of((0, 2), (1, 3)), Relation::Disjoint);
        assert!(Relation::SharedArm.trajectories_overlap() && !Relation::Reversed.trajectories_overlap());
    }

    #[test]
    fn view_overlap_of_hand_built_clips() {
        // Yaw 0 looks north (−z). A camera at the origin looking north and one 1 m to its
        // right looking north see nearly the same; looking south, nothing of it.
        let at = |x: f32, z: f32, yaw: f32| Pose::from_ypr_deg(Vec3::new(x, 1.5, z), yaw, 0.0, 0.0);
        let north = [at(0.0, 0.0, 0.0)];
        assert!((view_overlap(&north, &north, 90.0, 10.0, 0.1) - 1.0).abs() < 1e-6);
        let beside = view_overlap(&north, &[at(1.0, 0.0, 0.0)], 90.0, 10.0, 0.1);
        assert!(beside > 0.7 && beside < 1.0, "{beside}");
        assert!(view_overlap(&north, &[at(0.0, 0.0, 180.0)], 90.0, 10.0, 0.1) < 0.01);
        // 90° sectors 10 m deep: facing east from the same place shares only the north-east
        // ray with facing north; facing north-east shares the 45° wedge between north and
        // north-east, half of the north sector.
        let east = view_overlap(&north, &[at(0.0, 0.0, -90.0)], 90.0, 10.0, 0.05);
        assert!((east - 0.0).abs() < 0.02, "{east}");
        let north_east = view_overlap(&north, &[at(0.0, 0.0, -45.0)], 90.0, 10.0, 0.05);
        assert!((north_east - 0.5).abs() < 0.02, "{north_east}");
        assert_eq!(view_overlap(&[], &north, 90.0, 10.0, 0.1), 0.0);
    }
}
