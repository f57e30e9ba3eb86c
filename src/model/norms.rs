//! The batch-norm layers of a CNN (ResNet, EfficientNet) over the model's parameters: batch
//! statistics while training (the running statistics updated with the layer's momentum),
//! the running statistics otherwise and in frozen layers, and AdaBN's re-estimation of
//! every layer's running statistics from a set of batches. Each layer is named by its
//! parameter prefix (`layer1.0.bn1`, `_blocks.3._bn0`), whose `weight`, `bias`,
//! `running_mean` and `running_var` the model holds.

use super::fused;
use super::params::{Init, Params};
use super::{ModelError, Output};
use candle_core::Tensor;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

/// One batch-norm layer's sums while AdaBN re-estimates: batch means, unbiased batch
/// variances, batches.
type BatchSums = (Tensor, Tensor, usize);

/// The batch-norm behaviour of one model: its ε and momentum (PyTorch's convention: the
/// weight of the new batch in the running statistics), whether it trains, and the sums of
/// a re-estimation in progress.
pub struct BatchNorms {
    eps: f64,
    momentum: f64,
    training: AtomicBool,
    restat: Mutex<Option<BTreeMap<String, BatchSums>>>,
}

/// Creates the parameters of a batch-norm layer of `c` channels under `name`: γ (ones, or
/// zeros for a residual branch's last layer), β, running mean and running variance.
pub fn make(p: &mut Params, name: &str, c: usize, zero_gamma: bool) -> Result<(), ModelError> {
    p.make(&format!("{name}.weight"), &[c], if zero_gamma { Init::Zeros } else { Init::Ones })?;
    p.make(&format!("{name}.bias"), &[c], Init::Zeros)?;
    p.make(&format!("{name}.running_mean"), &[c], Init::Zeros)?;
    p.make(&format!("{name}.running_var"), &[c], Init::Ones)?;
    Ok(())
}

impl BatchNorms {
    /// Layers normalising with ε `eps` and running statistics updated by `momentum`, in
    /// evaluation mode.
    pub fn new(eps: f64, momentum: f64) -> Self {
        BatchNorms { eps, momentum, training: AtomicBool::new(false), restat: Mutex::new(None) }
    }

    /// Switches training (batch statistics) on or off.
    pub fn set_training(&self, training: bool) {
        self.training.store(training, Ordering::Relaxed);
    }

    /// Layer `name` applied to x (B, C, H, W).
    pub fn apply(&self, params: &Params, x: &Tensor, name: &str) -> Result<Tensor, ModelError> {
        let g = |s: &str| params.get(&format!("{name}.{s}"));
        let c = x.dim(1)?;
        let mut restat = self.restat.lock().expect("statistics lock");
        // Batch statistics while re-estimating (AdaBN) or training an unfrozen layer; frozen
        // layers (fine-tuning) keep their running statistics.
        if restat.is_some() || (self.training.load(Ordering::Relaxed) && !params.is_frozen(&format!("{name}.weight"))) {
            let (y, batch_mean, batch_var) = fused::batch_norm::batch_norm(x, &g("weight")?, &g("bias")?, self.eps)?;
            let n = (x.elem_count() / c) as f64;
            match restat.as_mut() {
                // Re-estimation: summed per layer (unbiased variances), the running statistics untouched.
                Some(acc) => {
                    let unbiased = (batch_var * (n / (n - 1.0).max(1.0)))?;
                    let entry = acc.entry(name.to_string()).or_insert((batch_mean.zeros_like()?, unbiased.zeros_like()?, 0));
                    *entry = ((&entry.0 + batch_mean)?, (&entry.1 + unbiased)?, entry.2 + 1);
                }
                None => {
                    let m = self.momentum;
                    let rm = ((g("running_mean")? * (1.0 - m))? + (batch_mean * m)?)?;
                    let rv = ((g("running_var")? * (1.0 - m))? + (batch_var * (m * n / (n - 1.0).max(1.0)))?)?;
                    params.set(&format!("{name}.running_mean"), &rm)?;
                    params.set(&format!("{name}.running_var"), &rv)?;
                }
            }
            return Ok(y);
        }
        Ok(fused::batch_norm::with_statistics(x, &g("running_mean")?, &g("running_var")?, &g("weight")?, &g("bias")?, self.eps)?)
    }

    /// AdaBN: runs `forward` over `batches` with every layer normalising by the batch's own
    /// statistics, then replaces each layer's running statistics in `params` by the average
    /// of its batch means and unbiased variances. Returns the number of layers re-estimated.
    pub fn reestimate(&self, params: &Params, batches: &[Tensor], forward: impl Fn(&Tensor) -> Result<Output, ModelError>) -> Result<usize, ModelError> {
        *self.restat.lock().expect("statistics lock") = Some(BTreeMap::new());
        let passes: Result<Vec<_>, _> = batches.iter().map(forward).collect();
        let sums = self.restat.lock().expect("statistics lock").take().unwrap_or_default();
        passes?;
        for (name, (mean, var, n)) in &sums {
            params.set(&format!("{name}.running_mean"), &(mean / *n as f64)?)?;
            params.set(&format!("{name}.running_var"), &(var / *n as f64)?)?;
        }
        Ok(sums.len())
    }
}
