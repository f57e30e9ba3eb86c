//! Named parameters with seeded initialisation, freezing by name prefix, and
//! safetensors I/O. Models read their weights from here by the official checkpoint names.

use super::ModelError;
use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use std::collections::BTreeMap;
use std::path::Path;

/// How a parameter starts.
#[derive(Debug, Clone)]
pub enum Init {
    /// All zeros.
    Zeros,
    /// All ones.
    Ones,
    /// A normal distribution with this standard deviation (mean 0).
    Normal(f32),
    /// A normal distribution truncated at ±2 σ (redrawn beyond), as timm's trunc_normal_.
    TruncNormal(f32),
    /// Evenly spaced values from `a` to `b` (inclusive) over the elements.
    Linspace(f32, f32),
    /// Uniform in [-a, a].
    Uniform(f32),
}

/// A model's parameters by name (sorted), each a trainable [`Var`] unless frozen.
#[derive(Debug)]
pub struct Params {
    vars: BTreeMap<String, Var>,
    frozen: Vec<String>,
    rng: Pcg64,
    device: Device,
}

/// Non-trainable state kept with the parameters: BatchNorm running statistics.
pub fn is_buffer(name: &str) -> bool {
    name.ends_with(".running_mean") || name.ends_with(".running_var")
}

/// Writes `tensors` to the safetensors file `path` atomically (a temporary name, then a
/// rename), so a killed run never leaves a truncated weights file.
pub fn save_safetensors(tensors: &std::collections::HashMap<String, Tensor>, path: &Path) -> Result<(), ModelError> {
    let tmp = path.with_extension("safetensors.tmp");
    candle_core::safetensors::save(tensors, &tmp).map_err(|e| ModelError::Weights(format!("{}: {e}", path.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| ModelError::Weights(format!("{}: {e}", path.display())))
}

impl Params {
    /// An empty set whose initial values are drawn from `seed`.
    pub fn new(seed: u64, device: &Device) -> Self {
        Params { vars: BTreeMap::new(), frozen: Vec::new(), rng: Pcg64::seed_from_u64(seed), device: device.clone() }
    }

    /// The device tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Creates parameter `name` of `shape` (panics on a duplicate name: a model bug).
    pub fn make(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Tensor, ModelError> {
        assert!(!self.vars.contains_key(name), "parameter {name} defined twice");
        let n: usize = shape.iter().product();
        let values: Vec<f32> = match init {
            Init::Zeros => vec![0.0; n],
            Init::Ones => vec![1.0; n],
            Init::Normal(s) => (0..n).map(|_| crate::dataset::rng::standard_normal(&mut self.rng) * s).collect(),
            Init::TruncNormal(s) => (0..n)
                .map(|_| loop {
                    let v = crate::dataset::rng::standard_normal(&mut self.rng);
                    if v.abs() <= 2.0 {
                        break v * s;
                    }
                })
                .collect(),
            Init::Linspace(a, b) => (0..n).map(|i| if n > 1 { a + (b - a) * i as f32 / (n - 1) as f32 } else { a }).collect(),
            Init::Uniform(a) => (0..n).map(|_| self.rng.random_range(-a..=a)).collect(),
        };
        let var = Var::from_tensor(&Tensor::from_vec(values, shape, &self.device)?)?;
        let t = var.as_tensor().clone();
        self.vars.insert(name.to_string(), var);
        Ok(t)
    }

    /// The tensor of parameter `name` for a forward pass: detached when frozen, so no
    /// gradient flows to it (or through it to frozen layers below).
    pub fn get(&self, name: &str) -> Result<Tensor, ModelError> {
        let var = self.vars.get(name).ok_or_else(|| ModelError::Weights(format!("no parameter `{name}`")))?;
        Ok(if self.is_frozen(name) { var.as_tensor().detach() } else { var.as_tensor().clone() })
    }

    /// Whether `name` is frozen (buffers such as BatchNorm running statistics always are).
    pub fn is_frozen(&self, name: &str) -> bool {
        is_buffer(name) || self.frozen.iter().any(|p| name.starts_with(p.as_str()))
    }

    /// Overwrites a buffer (e.g. a running statistic) in place.
    pub fn set(&self, name: &str, value: &Tensor) -> Result<(), ModelError> {
        let var = self.vars.get(name).ok_or_else(|| ModelError::Weights(format!("no parameter `{name}`")))?;
        Ok(var.set(&value.detach())?)
    }

    /// Freezes every parameter whose name starts with one of `prefixes`.
    pub fn freeze(&mut self, prefixes: &[String]) {
        self.frozen.extend(prefixes.iter().cloned());
    }

    /// Names and variables of the trainable parameters.
    pub fn trainable(&self) -> Vec<(String, Var)> {
        self.vars.iter().filter(|(n, _)| !self.is_frozen(n)).map(|(n, v)| (n.clone(), v.clone())).collect()
    }

    /// Every parameter, by name.
    pub fn all(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    /// Total number of scalar parameters (buffers not counted, as in PyTorch).
    pub fn count(&self) -> usize {
        self.vars.iter().filter(|(n, _)| !is_buffer(n)).map(|(_, v)| v.elem_count()).sum()
    }

    /// Parameter counts grouped by the first `depth` components of the name.
    pub fn breakdown(&self, depth: usize) -> BTreeMap<String, usize> {
        let mut out = BTreeMap::new();
        for (name, v) in &self.vars {
            let key: Vec<&str> = name.split('.').take(depth).collect();
            *out.entry(key.join(".")).or_default() += v.elem_count();
        }
        out
    }

    /// Overwrites parameter values from `tensors` (by name). Every parameter must be
    /// given, with its shape, unless `partial`; unknown names are errors either way.
    pub fn assign(&mut self, tensors: &BTreeMap<String, Tensor>, partial: bool, source: &str) -> Result<(), ModelError> {
        // Everything is checked before anything is written: a checkpoint that does not fit
        // leaves the model as it was.
        for (name, t) in tensors {
            let var = self.vars.get(name).ok_or_else(|| ModelError::Weights(format!("{source}: unexpected tensor `{name}` (the model has no such parameter)")))?;
            if var.dims() != t.dims() {
                return Err(ModelError::Weights(format!("{source}: `{name}` has shape {:?}, the model expects {:?}", t.dims(), var.dims())));
            }
        }
        if !partial {
            if let Some(missing) = self.vars.keys().find(|n| !tensors.contains_key(*n)) {
                return Err(ModelError::Weights(format!("{source}: no tensor for parameter `{missing}`")));
            }
        }
        for (name, t) in tensors {
            self.vars[name].set(&t.to_dtype(DType::F32)?.to_device(&self.device)?)?;
        }
        Ok(())
    }

    /// Moves every parameter whose name does not start with `keep` (the head, which the
    /// start has none of for these classes) to `(1 − alpha)·start + alpha·self`: the
    /// weight-space ensemble of a trained network with the weights its training started
    /// from (WiSE-FT, Wortsman et al., CVPR 2022), BatchNorm running statistics included.
    /// `alpha` 1 keeps the trained weights, 0 the start's. `start` must hold every such
    /// name with its shape; nothing is written unless all of them do.
    pub fn interpolate_from(&self, start: &Params, alpha: f64, keep: &str) -> Result<(), ModelError> {
        let moved: Vec<(&String, &Var)> = self.vars.iter().filter(|(n, _)| !n.starts_with(keep)).collect();
        for (name, var) in &moved {
            let s = start.vars.get(*name).ok_or_else(|| ModelError::Weights(format!("interpolation: the start has no parameter `{name}`")))?;
            if s.dims() != var.dims() {
                return Err(ModelError::Weights(format!("interpolation: `{name}` has shape {:?} in the start, {:?} here", s.dims(), var.dims())));
            }
        }
        for (name, var) in moved {
            let blended = ((start.vars[name].as_tensor() * (1.0 - alpha))? + (var.as_tensor() * alpha)?)?;
            var.set(&blended)?;
        }
        Ok(())
    }

    /// Writes every parameter to a safetensors file (atomically).
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let map: std::collections::HashMap<String, Tensor> = self.vars.iter().map(|(n, v)| (n.clone(), v.as_tensor().clone())).collect();
        save_safetensors(&map, path)
    }

    /// Reads a safetensors file into a name → tensor map.
    pub fn read_safetensors(path: &Path, device: &Device) -> Result<BTreeMap<String, Tensor>, ModelError> {
        let map = candle_core::safetensors::load(path, device).map_err(|e| ModelError::Weights(format!("{}: {e}", path.display())))?;
        Ok(map.into_iter().collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(values: &[(&str, [f32; 2])]) -> Params {
        let mut p = Params::new(0, &Device::Cpu);
        for (name, v) in values {
            p.make(name, &[2], Init::Zeros).unwrap();
            p.set(name, &Tensor::new(v, &Device::Cpu).unwrap()).unwrap();
        }
        p
    }

    fn value(p: &Params, name: &str) -> Vec<f32> {
        p.all()[name].as_tensor().to_vec1().unwrap()
    }

    #[test]
    fn interpolation_moves_all_but_the_kept_prefix_towards_the_start() {
        let trained = params(&[("body.w", [1.0, 3.0]), ("bn.running_var", [2.0, 2.0]), ("head.w", [5.0, 7.0])]);
        let start = params(&[("body.w", [3.0, -1.0]), ("bn.running_var", [4.0, 0.0]), ("head.w", [0.0, 0.0])]);
        trained.interpolate_from(&start, 0.25, "head.").unwrap();
        // 0.75·start + 0.25·trained, by hand.
        assert_eq!(value(&trained, "body.w"), [2.5, 0.0]);
        assert_eq!(value(&trained, "bn.running_var"), [3.5, 0.5]);
        assert_eq!(value(&trained, "head.w"), [5.0, 7.0]);
        trained.interpolate_from(&start, 1.0, "head.").unwrap();
        assert_eq!(value(&trained, "body.w"), [2.5, 0.0]);
    }

    #[test]
    fn a_start_that_does_not_fit_changes_nothing() {
        let trained = params(&[("a", [1.0, 1.0]), ("b", [1.0, 1.0])]);
        let start = params(&[("a", [0.0, 0.0])]);
        let e = trained.interpolate_from(&start, 0.5, "head.").unwrap_err().to_string();
        assert!(e.contains("no parameter `b`"), "{e}");
        assert_eq!(value(&trained, "a"), [1.0, 1.0]);
    }
}
