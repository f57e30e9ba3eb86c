//! Training a clip model on pairs, as the IROS 2018 seed trains its temporal model: the
//! same [`ClipEncoder`] (its BiLSTM, or the mLSTM over time) on both clips of a pair (Siamese), the Euclidean distance of their
//! descriptors, the contrastive loss ([`super::siamese::contrastive_pairs`]) and Adam. The
//! clips are per-frame features (T, F) of a frozen frame encoder, cached — the paper's
//! greedy training.

use super::clip_groups::Pool;
use super::optim::{AdamW, AdamWConfig, Trainable};
use super::siamese::contrastive_pairs;
use crate::dataset::pairs::Pair;
use crate::dataset::rng::stream;
use crate::model::bilstm::pair_distance;
use crate::model::temporal::ClipEncoder;
use crate::model::ModelError;
use candle_core::{Tensor, Var};
use rand::seq::SliceRandom;
use std::collections::HashMap;

/// Hyper-parameters of Siamese clip training.
#[derive(Debug, Clone, PartialEq)]
pub struct SiameseConfig {
    /// Passes over the pairs.
    pub epochs: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// Contrastive margin m.
    pub margin: f64,
    /// Weight of positive pairs in the loss.
    pub positive_weight: f64,
    /// Pairs per step.
    pub batch: usize,
    /// Seed of the pair order (epoch e's order depends only on (seed, e)).
    pub seed: u64,
    /// AdamW's decoupled weight decay (0: plain Adam, the seed's optimiser).
    pub weight_decay: f64,
}

impl Default for SiameseConfig {
    fn default() -> Self {
        SiameseConfig { epochs: 20, lr: 1e-3, margin: 1.0, positive_weight: 1.0, batch: 32, seed: 0, weight_decay: 0.0 }
    }
}

/// What a training run kept when each epoch was scored ([`train_selecting`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Selected {
    /// The mean loss of each epoch.
    pub losses: Vec<f64>,
    /// Each epoch's score (higher is better).
    pub scores: Vec<f64>,
    /// The epoch whose weights were kept (0-based): the best score, the earliest of ties.
    pub epoch: usize,
}

/// The descriptor distance of each pair. Each clip's descriptor is computed once however
/// many of the pairs hold it, and clips of one length go through the model as one batch
/// (a step of the recurrence then serves them all).
fn pair_distances(net: &dyn ClipEncoder, clips: &HashMap<u64, Tensor>, pairs: &[&Pair]) -> Result<Tensor, ModelError> {
    let mut by_length: std::collections::BTreeMap<usize, Vec<u64>> = std::collections::BTreeMap::new();
    let mut seen = std::collections::HashSet::new();
    for id in pairs.iter().flat_map(|p| [p.clips.0, p.clips.1]) {
        if seen.insert(id) {
            let clip = clips.get(&id).ok_or_else(|| ModelError::Config(format!("no features for clip {id}")))?;
            by_length.entry(clip.dim(0)?).or_default().push(id);
        }
    }
    // Descriptors of every clip, row `row[id]` of `all`.
    let (mut blocks, mut row, mut n) = (Vec::new(), HashMap::new(), 0u32);
    for ids in by_length.values() {
        let batch = Tensor::stack(&ids.iter().map(|id| &clips[id]).collect::<Vec<_>>(), 0)?;
        blocks.push(net.descriptor(&batch)?);
        for id in ids {
            row.insert(*id, n);
            n += 1;
        }
    }
    let all = Tensor::cat(&blocks, 0)?;
    let device = all.device().clone();
    let index = |pick: fn(&Pair) -> u64| Tensor::from_vec(pairs.iter().map(|p| row[&pick(p)]).collect::<Vec<u32>>(), pairs.len(), &device);
    let (a, b) = (all.index_select(&index(|p| p.clips.0)?, 0)?, all.index_select(&index(|p| p.clips.1)?, 0)?);
    Ok(pair_distance(&a, &b)?)
}

/// How each epoch's steps are drawn from the training pairs.
#[derive(Debug, Clone)]
pub enum Plan<'a> {
    /// Epoch e's shuffle of the pairs (from (seed, e)) cut into batches of
    /// [`SiameseConfig::batch`], positives weighted by [`SiameseConfig::positive_weight`].
    Shuffled(&'a [Pair]),
    /// A few junctions' clips a step and every pair among them ([`Pool::steps`]), each step
    /// weighing its positives by its own [`balance`]: the config's `batch` and
    /// `positive_weight` are not read.
    Groups(Pool<'a>),
}

impl Plan<'_> {
    /// Epoch `epoch`'s steps.
    pub fn steps(&self, config: &SiameseConfig, epoch: usize) -> Vec<Step> {
        match self {
            Plan::Shuffled(pairs) => {
                let mut order: Vec<&Pair> = pairs.iter().collect();
                order.shuffle(&mut stream(config.seed, epoch as u64, "siamese-order"));
                order.chunks(config.batch.max(1)).map(|batch| Step { pairs: batch.iter().map(|p| (*p).clone()).collect(), positive_weight: config.positive_weight }).collect()
            }
            Plan::Groups(pool) => pool.steps(config.seed, epoch),
        }
    }

    /// The pairs trained on over all of `config`'s epochs (a pair counted once per step
    /// that holds it): what a pairs-per-second figure divides.
    pub fn pairs(&self, config: &SiameseConfig) -> usize {
        match self {
            Plan::Shuffled(pairs) => pairs.len() * config.epochs,
            Plan::Groups(_) => (0..config.epochs).map(|e| self.steps(config, e).iter().map(|s| s.pairs.len()).sum::<usize>()).sum(),
        }
    }
}

/// Trains `net` (its parameters `vars`: a list, or [`Trainable`] groups at their own
/// learning-rate multiples) on the training pairs of `plan`, of the clips `clips` (clip id
/// → features (T, F)). Returns the mean loss of each epoch.
pub fn train(net: &dyn ClipEncoder, vars: impl Into<Trainable>, clips: &HashMap<u64, Tensor>, plan: &Plan, config: &SiameseConfig) -> Result<Vec<f64>, ModelError> {
    epochs(net, vars.into(), clips, plan, config, |_, _| Ok(()))
}

/// [`train`], scoring the model after every epoch with `score` (e.g. its validation AUC,
/// computed by the caller: training knows nothing of evaluation) and keeping the weights of
/// the best-scoring epoch — early stopping on validation, with every epoch still run so
/// the scores of all are reported.
pub fn train_selecting(net: &dyn ClipEncoder, vars: impl Into<Trainable>, clips: &HashMap<u64, Tensor>, plan: &Plan, config: &SiameseConfig, mut score: impl FnMut(&dyn ClipEncoder) -> Result<f64, ModelError>) -> Result<Selected, ModelError> {
    let (mut scores, mut best): (Vec<f64>, Option<(usize, Vec<Tensor>)>) = (Vec::new(), None);
    let vars = vars.into();
    let kept: Vec<(String, Var)> = vars.vars().cloned().collect();
    let losses = epochs(net, vars, clips, plan, config, |epoch, net| {
        let s = score(net)?;
        // The first epoch, or one that beats every earlier score (ties keep the earlier).
        if scores.iter().all(|b| s > *b) {
            best = Some((epoch, kept.iter().map(|(_, v)| v.as_tensor().copy()).collect::<candle_core::Result<Vec<_>>>()?));
        }
        scores.push(s);
        Ok(())
    })?;
    let (epoch, weights) = best.ok_or_else(|| ModelError::Config("selecting an epoch needs at least one".into()))?;
    for ((_, var), w) in kept.iter().zip(&weights) {
        var.set(w)?;
    }
    Ok(Selected { losses, scores, epoch })
}

/// One optimiser step: its pairs and the weight of their positives in the loss.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// The pairs whose loss the step descends.
    pub pairs: Vec<Pair>,
    /// The weight of their positives in the contrastive loss.
    pub positive_weight: f64,
}

/// Negatives / positives of `pairs`, at least 1 (1 without positives): the seed's weight
/// of positive pairs, which balances the two in the loss.
pub fn balance(pairs: &[Pair]) -> f64 {
    let (pos, neg) = (pairs.iter().filter(|p| p.same).count(), pairs.iter().filter(|p| !p.same).count());
    if pos == 0 { 1.0 } else { (neg as f64 / pos as f64).max(1.0) }
}

/// The epochs of training, each `plan`'s steps; `after(epoch, net)` is called at the end
/// of each. Returns the mean loss of each epoch (over its pairs).
fn epochs(net: &dyn ClipEncoder, vars: Trainable, clips: &HashMap<u64, Tensor>, plan: &Plan, config: &SiameseConfig, mut after: impl FnMut(usize, &dyn ClipEncoder) -> Result<(), ModelError>) -> Result<Vec<f64>, ModelError> {
    if matches!(plan, Plan::Shuffled(p) if p.is_empty() || config.batch == 0) {
        return Err(ModelError::Config("Siamese training needs pairs and a batch of at least one".into()));
    }
    let mut optimiser = AdamW::new(vars, AdamWConfig { weight_decay: config.weight_decay, ..AdamWConfig::default() })?;
    let device = clips.values().next().map(|t| t.device().clone()).unwrap_or(candle_core::Device::Cpu);
    let mut losses = Vec::with_capacity(config.epochs);
    for epoch in 0..config.epochs {
        let (mut sum, mut n) = (0.0, 0usize);
        for step in plan.steps(config, epoch).iter().filter(|s| !s.pairs.is_empty()) {
            let batch: Vec<&Pair> = step.pairs.iter().collect();
            let d = pair_distances(net, clips, &batch)?;
            let same = Tensor::from_vec(batch.iter().map(|p| if p.same { 1f32 } else { 0.0 }).collect::<Vec<_>>(), batch.len(), &device)?.to_dtype(d.dtype())?;
            let loss = contrastive_pairs(&d, &same, config.margin, step.positive_weight)?;
            sum += f64::from(loss.to_dtype(candle_core::DType::F32)?.to_scalar::<f32>()?) * batch.len() as f64;
            n += batch.len();
            optimiser.step(&loss.backward()?, config.lr, None)?;
        }
        losses.push(if n == 0 { 0.0 } else { sum / n as f64 });
        after(epoch, net)?;
    }
    Ok(losses)
}

/// The parameters of `map` by name, in name order: what [`train`] optimises.
pub fn trainable(map: &candle_nn::VarMap) -> Vec<(String, Var)> {
    let mut v: Vec<(String, Var)> = map.data().lock().expect("var map").iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// One clip's features (T, F) from its frames' rows (T of width F), on the CPU.
pub fn clip_tensor(rows: &[Vec<f32>]) -> Result<Tensor, ModelError> {
    let width = rows.first().map_or(0, Vec::len);
    Ok(Tensor::from_vec(rows.concat(), (rows.len(), width), &candle_core::Device::Cpu)?)
}

/// The descriptor of each clip `ids` names (its features in `clips`), each clip on its own.
pub fn descriptors(net: &dyn ClipEncoder, clips: &HashMap<u64, Tensor>, ids: &[u64]) -> Result<Vec<Vec<f32>>, ModelError> {
    ids.iter()
        .map(|id| {
            let clip = clips.get(id).ok_or_else(|| ModelError::Config(format!("no features for clip {id}")))?;
            Ok(net.descriptor(&clip.unsqueeze(0)?)?.flatten_all()?.to_vec1::<f32>()?)
        })
        .collect()
}

/// Re-initialises every parameter of `map` from `seed` (candle's own initialisers draw
/// from an unseeded generator): uniform in ±1/√fan-in, PyTorch's default for linear and
/// LSTM layers — a 2-D weight's fan-in is its second dimension; a bias takes that of its
/// weight (`bias…` ↔ `weight…`), else its own length. Parameters are visited by name, so
/// the draw depends only on (seed, names, shapes).
pub fn init_seeded(map: &candle_nn::VarMap, seed: u64) -> Result<(), ModelError> {
    use rand::Rng;
    let data = map.data().lock().map_err(|_| ModelError::Config("parameter map poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = stream(seed, 0, "clip-model-init");
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let fan_in = match dims.as_slice() {
            [_, fan] => *fan,
            _ => data.get(&name.replacen("bias", "weight", 1)).and_then(|w| w.dims().get(1).copied()).unwrap_or(dims.iter().product()),
        };
        let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
        let values: Vec<f32> = (0..dims.iter().product::<usize>()).map(|_| rng.random_range(-bound..=bound)).collect();
        var.set(&Tensor::from_vec(values, dims.as_slice(), var.device())?.to_dtype(var.dtype())?)?;
    }
    Ok(())
}

/// The descriptor distance of each pair, for verification ([`crate::eval::pairs`]).
pub fn distances(net: &dyn ClipEncoder, clips: &HashMap<u64, Tensor>, pairs: &[Pair]) -> Result<Vec<f32>, ModelError> {
    let refs: Vec<&Pair> = pairs.iter().collect();
    Ok(pair_distances(net, clips, &refs)?.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::dataset::pairs::{sample, ClipMeta};
    use crate::eval::pairs::best_threshold;
    use crate::model::bilstm::BiLstm;
    use crate::model::temporal::MlstmClip;
    use candle_core::{DType, Device};
    use candle_nn::{VarBuilder, VarMap};

    /// Two "junctions" whose clips hold the same frames in opposite orders (a ramp up and
    /// a ramp down, each frame a noisy one-hot of its step): no bag of frames tells them
    /// apart, the order does.
    pub(crate) fn clips(n: usize, seed: u64) -> (Vec<ClipMeta>, HashMap<u64, Tensor>) {
        use rand::Rng;
        let (frames, features) = (6, 6);
        let mut rng = stream(seed, 0, "toy-clips");
        let (mut meta, mut data) = (Vec::new(), HashMap::new());
        for id in 0..n as u64 {
            let junction = (id % 2) as usize;
            let mut v = vec![0f32; frames * features];
            for t in 0..frames {
                let step = if junction == 0 { t } else { frames - 1 - t };
                for f in 0..features {
                    v[t * features + f] = if f == step { 1.0 } else { 0.0 } + rng.random_range(-0.2..0.2);
                }
            }
            data.insert(id, Tensor::from_vec(v, (frames, features), &Device::Cpu).unwrap());
            meta.push(ClipMeta { id, junction: junction + 2 * usize::from(id >= n as u64 / 2), route: (0, 1), split: if id < n as u64 / 2 { "train" } else { "test" }.into() });
        }
        (meta, data)
    }

    #[test]
    fn siamese_clip_models_learn_what_only_frame_order_tells() {
        let (meta, data) = clips(40, 3);
        // Junctions 0/1 train, 2/3 test: the same two orders, fresh clips.
        let pairs = sample(&meta, 1.0, None, 5).unwrap();
        let (train_pairs, test_pairs): (Vec<Pair>, Vec<Pair>) = pairs.into_iter().partition(|p| p.split == "train");
        let same: Vec<bool> = test_pairs.iter().map(|p| p.same).collect();
        for kind in ["bilstm", "mlstm"] {
            let map = VarMap::new();
            let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
            let net: Box<dyn ClipEncoder> = if kind == "bilstm" { Box::new(BiLstm::new(vb, 6, 8).unwrap()) } else { Box::new(MlstmClip::new(vb, 6, 8).unwrap()) };
            let before = best_threshold(&distances(net.as_ref(), &data, &test_pairs).unwrap(), &same).1;
            let config = SiameseConfig { epochs: 25, lr: 1e-2, batch: 16, ..SiameseConfig::default() };
            let losses = train(net.as_ref(), trainable(&map), &data, &Plan::Shuffled(&train_pairs), &config).unwrap();
            let after = best_threshold(&distances(net.as_ref(), &data, &test_pairs).unwrap(), &same).1;
            assert!(losses[losses.len() - 1] < 0.5 * losses[0], "{kind}: loss {losses:?}");
            assert!(after >= 0.95, "{kind}: held-out verification accuracy {before:.2} → {after:.2}");
        }
    }

    /// The weights kept are those of the best-scoring epoch (the earliest of ties), the
    /// scores and losses of every epoch are reported, and without scores nothing changes:
    /// the last epoch's weights, the same losses as `train`.
    #[test]
    fn selecting_keeps_the_best_scored_epochs_weights() {
        let (meta, data) = clips(16, 4);
        let pairs: Vec<Pair> = sample(&meta, 1.0, None, 5).unwrap().into_iter().filter(|p| p.split == "train").collect();
        let ids: Vec<u64> = data.keys().copied().collect();
        let config = SiameseConfig { epochs: 4, lr: 1e-2, batch: 8, ..SiameseConfig::default() };
        let fresh = || {
            let map = VarMap::new();
            let net = BiLstm::new(VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu), 6, 5).unwrap();
            init_seeded(&map, 2).unwrap();
            (map, net)
        };
        let (map, net) = fresh();
        let mut seen = Vec::new();
        let made_up = [0.2, 0.7, 0.7, 0.4];
        let kept = train_selecting(&net, trainable(&map), &data, &Plan::Shuffled(&pairs), &config, |net| {
            seen.push(descriptors(net, &data, &ids).unwrap());
            Ok(made_up[seen.len() - 1])
        })
        .unwrap();
        assert_eq!((kept.epoch, kept.scores.as_slice(), kept.losses.len()), (1, &made_up[..], 4));
        assert_eq!(descriptors(&net, &data, &ids).unwrap(), seen[1]);
        assert_ne!(seen[1], seen[3], "the epochs' weights differ");
        let (map, plain) = fresh();
        let losses = train(&plain, trainable(&map), &data, &Plan::Shuffled(&pairs), &config).unwrap();
        assert_eq!(losses, kept.losses);
        assert_eq!(descriptors(&plain, &data, &ids).unwrap(), seen[3]);
    }

    #[test]
    fn seeded_initialisation_repeats_and_follows_the_fan_in() {
        let draw = |seed: u64| {
            let map = VarMap::new();
            let _net = BiLstm::new(VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu), 6, 4).unwrap();
            init_seeded(&map, seed).unwrap();
            let data = map.data().lock().unwrap();
            let mut v: Vec<(String, Vec<f32>)> = data.iter().map(|(k, v)| (k.clone(), v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap())).collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        let (a, b, c) = (draw(1), draw(1), draw(2));
        assert_eq!(a, b);
        assert_ne!(a, c);
        // weight_ih (16 × 6): within ±1/√6; its bias too; weight_hh (16 × 4): ±1/2.
        for (name, values) in &a {
            let bound = if name.contains("_ih") { 1.0 / 6f32.sqrt() } else { 0.5 };
            assert!(values.iter().all(|v| v.abs() <= bound + 1e-6), "{name}");
            assert!(values.iter().any(|v| v.abs() > bound * 0.5), "{name}: spread");
        }
    }
}
