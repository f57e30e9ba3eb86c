//! AdamW with two parameter groups (weight decay on weights, none on biases, norms and
//! position embeddings), optional learning-rate multiples per group of variables
//! ([`Trainable`]: e.g. a pretrained encoder tuned slower than a new head), a warm-up +
//! cosine learning-rate schedule, and gradient-norm clipping. Written here (not candle-nn's AdamW) so the moment estimates can be saved and
//! restored: a resumed run continues bit for bit.

use crate::model::ModelError;
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// AdamW hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    /// β₁.
    pub beta1: f64,
    /// β₂.
    pub beta2: f64,
    /// ε.
    pub eps: f64,
    /// Decoupled weight decay of the decayed group.
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.05 }
    }
}

/// Whether a parameter gets weight decay: weights of linear and conv layers do; biases,
/// norm parameters, position embeddings, class tokens, skips and gate biases do not.
pub fn decays(name: &str, rank: usize) -> bool {
    rank >= 2 && !name.contains("pos_embed") && !name.contains("cls_token") && !name.contains("norm")
}

/// The variables an optimiser updates, in groups that each train at their own multiple of
/// the step's learning rate. A plain list of (name, variable) is one group at 1×.
#[derive(Debug, Clone, Default)]
pub struct Trainable {
    groups: Vec<(Vec<(String, Var)>, f64)>,
}

impl Trainable {
    /// Adds `vars`, trained at `lr_scale` × the step's learning rate.
    pub fn with(mut self, vars: Vec<(String, Var)>, lr_scale: f64) -> Self {
        self.groups.push((vars, lr_scale));
        self
    }

    /// Every variable, group after group.
    pub fn vars(&self) -> impl Iterator<Item = &(String, Var)> {
        self.groups.iter().flat_map(|(vars, _)| vars)
    }
}

impl From<Vec<(String, Var)>> for Trainable {
    fn from(vars: Vec<(String, Var)>) -> Self {
        Trainable::default().with(vars, 1.0)
    }
}

struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    decay: bool,
    lr_scale: f64,
}

/// The optimiser over a fixed list of trainable variables.
pub struct AdamW {
    config: AdamWConfig,
    slots: Vec<Slot>,
    /// Steps taken.
    pub step: u64,
}

impl AdamW {
    /// An optimiser for `vars` (a list of (name, variable), or [`Trainable`] groups with
    /// their learning-rate multiples), with zeroed moments.
    pub fn new(vars: impl Into<Trainable>, config: AdamWConfig) -> Result<Self, ModelError> {
        let slots = vars
            .into()
            .groups
            .into_iter()
            .flat_map(|(vars, lr_scale)| vars.into_iter().map(move |v| (v, lr_scale)))
            .map(|((name, var), lr_scale)| {
                let zeros = var.as_tensor().zeros_like()?;
                Ok(Slot { decay: decays(&name, var.rank()), name, m: zeros.clone(), v: zeros, var, lr_scale })
            })
            .collect::<Result<Vec<_>, ModelError>>()?;
        Ok(AdamW { config, slots, step: 0 })
    }

    /// Names of the variables it updates.
    pub fn names(&self) -> Vec<&str> {
        self.slots.iter().map(|s| s.name.as_str()).collect()
    }

    /// The global L2 norm of the gradients of the optimised variables.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64, ModelError> {
        let mut sum = 0f64;
        for s in &self.slots {
            if let Some(g) = grads.get(s.var.as_tensor()) {
                sum += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
            }
        }
        Ok(sum.sqrt())
    }

    /// One AdamW step at learning rate `lr` (times each group's multiple), with gradients
    /// scaled so that their global norm is at most `clip` (when given). Returns the norm
    /// before clipping.
    pub fn step(&mut self, grads: &GradStore, lr: f64, clip: Option<f64>) -> Result<f64, ModelError> {
        let norm = self.grad_norm(grads)?;
        let scale = match clip {
            Some(c) if norm > c && norm > 0.0 => c / norm,
            _ => 1.0,
        };
        self.step += 1;
        let AdamWConfig { beta1, beta2, eps, weight_decay } = self.config;
        let (bc1, bc2) = (1.0 - beta1.powi(self.step as i32), 1.0 - beta2.powi(self.step as i32));
        for s in &mut self.slots {
            let Some(g) = grads.get(s.var.as_tensor()) else { continue };
            let lr = lr * s.lr_scale;
            // Detached: a gradient that still records how it was computed (ResNet's do)
            // would chain every step's graph into the moments, growing memory each step.
            let g = (g.detach() * scale)?;
            s.m = ((&s.m * beta1)? + (&g * (1.0 - beta1))?)?;
            s.v = ((&s.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let update = ((&s.m / bc1)? / ((&s.v / bc2)?.sqrt()? + eps)?)?;
            let mut theta = s.var.as_tensor().clone();
            if s.decay && weight_decay > 0.0 {
                theta = (theta * (1.0 - lr * weight_decay))?;
            }
            s.var.set(&(theta - (update * lr)?)?)?;
        }
        Ok(norm)
    }

    /// Saves the moments (`m.NAME`, `v.NAME`) as safetensors, atomically; the step count
    /// is kept by the caller's checkpoint record.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let mut map = HashMap::new();
        for s in &self.slots {
            map.insert(format!("m.{}", s.name), s.m.clone());
            map.insert(format!("v.{}", s.name), s.v.clone());
        }
        crate::model::params::save_safetensors(&map, path)
    }

    /// Restores moments saved by [`AdamW::save`] and the step count.
    pub fn load(&mut self, path: &Path, step: u64) -> Result<(), ModelError> {
        let map: BTreeMap<String, Tensor> = crate::model::Params::read_safetensors(path, self.slots.first().map_or(&candle_core::Device::Cpu, |s| s.var.device()))?;
        for s in &mut self.slots {
            let get = |k: String| map.get(&k).cloned().ok_or_else(|| ModelError::Weights(format!("{}: no `{k}`", path.display())));
            s.m = get(format!("m.{}", s.name))?;
            s.v = get(format!("v.{}", s.name))?;
        }
        self.step = step;
        Ok(())
    }
}

/// Linear warm-up over `warmup` steps, then cosine decay from `lr` to `min_lr` at `total`.
pub fn cosine_lr(step: u64, total: u64, warmup: u64, lr: f64, min_lr: f64) -> f64 {
    if step < warmup {
        return lr * (step + 1) as f64 / warmup as f64;
    }
    let t = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    min_lr + (lr - min_lr) * 0.5 * (1.0 + (std::f64::consts::PI * t.min(1.0)).cos())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn moments_keep_no_graph_between_steps() {
        // ResNet's gradients record how they were computed; moments built from them
        // without a detach chained every step's graph (memory grew ~19 MB per step).
        let m = crate::model::build("resnet-micro", 3, 32, 1, &Device::Cpu).unwrap();
        m.set_training(true);
        let mut opt = AdamW::new(m.params().trainable(), AdamWConfig::default()).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 3, 32, 32), &Device::Cpu).unwrap();
        for _ in 0..2 {
            let grads = m.forward(&x).unwrap().logits.sum_all().unwrap().backward().unwrap();
            opt.step(&grads, 1e-3, Some(1.0)).unwrap();
        }
        // A moment that kept its graph would pass gradients back to the variables.
        let vars: Vec<Var> = opt.slots.iter().map(|s| s.var.clone()).collect();
        let tracked: Vec<&str> = opt
            .slots
            .iter()
            .filter(|s| [&s.m, &s.v].iter().any(|t| t.sum_all().and_then(|x| x.backward()).is_ok_and(|g| vars.iter().any(|v| g.get(v.as_tensor()).is_some()))))
            .map(|s| s.name.as_str())
            .collect();
        assert!(tracked.is_empty(), "moments that keep a graph: {tracked:?}");
    }

    #[test]
    fn schedule_warms_up_then_follows_a_cosine() {
        assert!((cosine_lr(0, 100, 10, 1e-3, 0.0) - 1e-4).abs() < 1e-12);
        assert!((cosine_lr(9, 100, 10, 1e-3, 0.0) - 1e-3).abs() < 1e-12);
        assert!((cosine_lr(10, 100, 10, 1e-3, 0.0) - 1e-3).abs() < 1e-12);
        assert!((cosine_lr(55, 100, 10, 1e-3, 0.0) - 5e-4).abs() < 1e-9, "half way: half the rate");
        assert!(cosine_lr(100, 100, 10, 1e-3, 1e-5) - 1e-5 < 1e-12);
    }

    #[test]
    fn one_step_matches_hand_computed_adamw() {
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::new(&[[1.0f32, -2.0]], &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::new(&[0.5f32], &dev).unwrap()).unwrap();
        let mut opt = AdamW::new(vec![("fc.weight".into(), w.clone()), ("fc.bias".into(), b.clone())], AdamWConfig { weight_decay: 0.1, ..Default::default() }).unwrap();
        // loss = 3·w0 + w1 + 2·b: gradients (3, 1) and 2.
        let loss = ((w.as_tensor().matmul(&Tensor::new(&[[3.0f32], [1.0]], &dev).unwrap()).unwrap().sum_all().unwrap()) + (b.as_tensor() * 2.0).unwrap().sum_all().unwrap()).unwrap();
        let grads = loss.backward().unwrap();
        let norm = opt.step(&grads, 0.01, None).unwrap();
        assert!((norm - (9.0f64 + 1.0 + 4.0).sqrt()).abs() < 1e-5);
        // First step: update = g / |g| = sign(g) (up to ε); weights decay by lr·wd first.
        let w1 = w.as_tensor().to_vec2::<f32>().unwrap()[0].clone();
        assert!((w1[0] - (1.0 * (1.0 - 0.001) - 0.01)).abs() < 1e-6, "{w1:?}");
        assert!((w1[1] - (-2.0 * (1.0 - 0.001) - 0.01)).abs() < 1e-6, "{w1:?}");
        let b1 = b.as_tensor().to_vec1::<f32>().unwrap()[0];
        assert!((b1 - (0.5 - 0.01)).abs() < 1e-6, "biases get no decay: {b1}");
    }

    #[test]
    fn each_group_steps_at_its_multiple_of_the_rate() {
        let dev = Device::Cpu;
        let slow = Var::from_tensor(&Tensor::new(&[1.0f32, 1.0], &dev).unwrap()).unwrap();
        let fast = Var::from_tensor(&Tensor::new(&[1.0f32], &dev).unwrap()).unwrap();
        let vars = Trainable::default().with(vec![("enc.bias".into(), slow.clone())], 0.1).with(vec![("head.bias".into(), fast.clone())], 1.0);
        assert_eq!(vars.vars().map(|(n, _)| n.as_str()).collect::<Vec<_>>(), ["enc.bias", "head.bias"]);
        let mut opt = AdamW::new(vars, AdamWConfig { weight_decay: 0.0, ..Default::default() }).unwrap();
        // loss = 2·slow0 − slow1 + 5·fast: Adam's first step moves each by lr·sign(g).
        let loss = ((slow.as_tensor() * Tensor::new(&[2.0f32, -1.0], &dev).unwrap()).unwrap().sum_all().unwrap() + (fast.as_tensor() * 5.0).unwrap().sum_all().unwrap()).unwrap();
        opt.step(&loss.backward().unwrap(), 0.01, None).unwrap();
        let s = slow.as_tensor().to_vec1::<f32>().unwrap();
        assert!((s[0] - (1.0 - 0.001)).abs() < 1e-6 && (s[1] - (1.0 + 0.001)).abs() < 1e-6, "slow group at 0.1 × 0.01: {s:?}");
        let f = fast.as_tensor().to_vec1::<f32>().unwrap()[0];
        assert!((f - (1.0 - 0.01)).abs() < 1e-6, "fast group at 0.01: {f}");
    }

    #[test]
    fn clipping_scales_the_gradient_to_the_limit() {
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::new(&[0.0f32, 0.0], &dev).unwrap()).unwrap();
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], AdamWConfig { weight_decay: 0.0, ..Default::default() }).unwrap();
        let loss = (w.as_tensor() * Tensor::new(&[30.0f32, 40.0], &dev).unwrap()).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        assert!((opt.step(&grads, 0.1, Some(1.0)).unwrap() - 50.0).abs() < 1e-4);
        // Adam's first step is sign-like whatever the scale, so check the moment instead.
        let m = opt.slots[0].m.to_vec1::<f32>().unwrap();
        assert!((m[0] - 0.1 * 0.6).abs() < 1e-6 && (m[1] - 0.1 * 0.8).abs() < 1e-6, "clipped gradient (0.6, 0.8): m = {m:?}");
    }
}
