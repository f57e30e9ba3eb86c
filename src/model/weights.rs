//! Loading weights into a model: safetensors and PyTorch `.pth`/`.pt`/`.th`/`.bin`
//! checkpoints (a bare state dict, or one under `state_dict`, `model` or `module`), with
//! foreign names renamed ([`super::checkpoint`]), a position embedding of another grid
//! interpolated, and a classification head of another class count re-initialised when
//! asked to.

pub use super::checkpoint::Canonical;
use super::checkpoint::{self, Naming};
use super::{ImageModel, ModelError};
use candle_core::{Device, Tensor};
use std::collections::BTreeMap;
use std::path::Path;

/// Keys under which PyTorch checkpoints keep their state dict, tried after the top level.
const WRAPPERS: [&str; 3] = ["state_dict", "model", "module"];

/// Reads a weights file with the names as stored: `.safetensors`, or a PyTorch
/// checkpoint written by `torch.save` (zip or legacy layout, read by [`super::pickle`],
/// which executes nothing) holding a state dict at its top level or under one of
/// `state_dict`, `model`, `module`.
pub fn read(path: &Path, device: &Device) -> Result<BTreeMap<String, Tensor>, ModelError> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    let raw: Vec<(String, Tensor)> = match ext {
        "safetensors" => super::Params::read_safetensors(path, device)?.into_iter().collect(),
        "pth" | "th" | "pt" | "bin" => {
            if !path.is_file() {
                return Err(ModelError::Weights(format!("{}: no such file", path.display())));
            }
            // Our own restricted unpickler (super::pickle): it executes nothing and accepts
            // only the globals that rebuild tensors and ordered dicts.
            let entries = super::pickle::read_state_dict(path, &WRAPPERS, device)?;
            if entries.is_empty() {
                return Err(ModelError::Weights(format!("{}: no tensors found at the top level or under {} (a PyTorch checkpoint written by torch.save is expected)", path.display(), WRAPPERS.join(", "))));
            }
            entries
        }
        _ => return Err(ModelError::Weights(format!("{}: unknown weights format (expected .safetensors, .pth, .pt, .th or .bin)", path.display()))),
    };
    Ok(raw.into_iter().collect())
}

/// Reads a weights file and renames its tensors to simgap's names.
pub fn read_canonical(path: &Path, device: &Device) -> Result<Canonical, ModelError> {
    checkpoint::canonical(read(path, device)?, &path.display().to_string())
}

/// Bilinear resize (align_corners = false) of a position embedding (1, gh, gw, dim) to
/// (1, nh, nw, dim).
pub fn resize_pos_embed(t: &Tensor, nh: usize, nw: usize) -> Result<Tensor, ModelError> {
    let (_, gh, gw, dim) = t.dims4()?;
    let src = t.flatten_all()?.to_vec1::<f32>()?;
    let mut out = vec![0f32; nh * nw * dim];
    let coord = |o: usize, n_out: usize, n_in: usize| -> (usize, usize, f32) {
        let x = ((o as f32 + 0.5) * n_in as f32 / n_out as f32 - 0.5).clamp(0.0, (n_in - 1) as f32);
        let x0 = x.floor() as usize;
        (x0, (x0 + 1).min(n_in - 1), x - x0 as f32)
    };
    for oy in 0..nh {
        let (y0, y1, ty) = coord(oy, nh, gh);
        for ox in 0..nw {
            let (x0, x1, tx) = coord(ox, nw, gw);
            for c in 0..dim {
                let at = |y: usize, x: usize| src[(y * gw + x) * dim + c];
                let top = at(y0, x0) * (1.0 - tx) + at(y0, x1) * tx;
                let bottom = at(y1, x0) * (1.0 - tx) + at(y1, x1) * tx;
                out[(oy * nw + ox) * dim + c] = top * (1.0 - ty) + bottom * ty;
            }
        }
    }
    Ok(Tensor::from_vec(out, (1, nh, nw, dim), t.device())?)
}

/// Resizes a position embedding `t` to the model's shape `want` where the model has one:
/// ViL's (1, gh, gw, D) grid, or ViT's (1, 1 + g², D) class token plus grid (the class
/// token's entry is kept). None when `t` is not a position embedding of another grid.
fn fit_position_embedding(name: &str, t: &Tensor, want: &[usize]) -> Result<Option<Tensor>, ModelError> {
    if t.dims() == want {
        return Ok(None);
    }
    match (name, t.dims(), want) {
        ("pos_embed.embed", &[1, _, _, d], &[1, nh, nw, wd]) if d == wd => Ok(Some(resize_pos_embed(t, nh, nw)?)),
        ("pos_embed", &[1, n, d], &[1, wn, wd]) if d == wd => {
            let (g, wg) = ((n - 1).isqrt(), (wn - 1).isqrt());
            if g * g + 1 != n || wg * wg + 1 != wn {
                return Ok(None);
            }
            let grid = t.narrow(1, 1, n - 1)?.reshape((1, g, g, d))?;
            let grid = resize_pos_embed(&grid, wg, wg)?.reshape((1, wg * wg, d))?;
            Ok(Some(Tensor::cat(&[&t.narrow(1, 0, 1)?, &grid], 1)?))
        }
        _ => Ok(None),
    }
}

/// What to do when the checkpoint's classification head does not fit the model's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeadFit {
    /// The head must match (reloading a run's own weights).
    Exact,
    /// A head of another class count, or none, leaves the model's freshly initialised head
    /// in place (starting from pretrained weights; fine-tuning to new classes).
    Reinitialise,
}

/// The model's head re-initialised because the checkpoint's did not fit.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NewHead {
    /// The head's parameter-name prefix (`head.`, `fc.`).
    pub prefix: String,
    /// The checkpoint head's class count (None: the checkpoint has no head).
    pub from: Option<usize>,
    /// The model's class count.
    pub to: usize,
}

/// What loading a checkpoint did, for the log and the report.
#[derive(Debug, Clone, PartialEq)]
pub struct Loaded {
    /// The file.
    pub path: std::path::PathBuf,
    /// The naming scheme recognised.
    pub naming: Naming,
    /// Stored tensors dropped because they carry no weights (`num_batches_tracked`).
    pub dropped: Vec<String>,
    /// Position embeddings interpolated to the model's grid: name, stored shape.
    pub resized: Vec<(String, Vec<usize>)>,
    /// Set when the head was re-initialised.
    pub new_head: Option<NewHead>,
}

impl std::fmt::Display for Loaded {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({})", self.path.display(), self.naming)?;
        if !self.dropped.is_empty() {
            write!(f, "; {} buffers without weights ignored (`{}`…)", self.dropped.len(), self.dropped[0])?;
        }
        for (name, shape) in &self.resized {
            write!(f, "; `{name}` interpolated from {shape:?}")?;
        }
        if let Some(h) = &self.new_head {
            match h.from {
                Some(from) => write!(f, "; its head `{}` has {from} classes, the model {}: head re-initialised", h.prefix.trim_end_matches('.'), h.to)?,
                None => write!(f, "; it has no head `{}`: head initialised for {} classes", h.prefix.trim_end_matches('.'), h.to)?,
            }
        }
        Ok(())
    }
}

/// Loads `path` into `model`: every parameter must be given with the model's shape, except
/// a position embedding of another grid (interpolated) and, with [`HeadFit::Reinitialise`],
/// a head of another class count or none (the model's own head is kept). Foreign names are
/// renamed first ([`checkpoint::canonical`]).
pub fn load(model: &mut dyn ImageModel, path: &Path, head: HeadFit) -> Result<Loaded, ModelError> {
    let canonical = read_canonical(path, &model.params().device().clone())?;
    assign(model, canonical, path, head)
}

/// [`load`] for tensors already read and renamed from `path`.
pub fn assign(model: &mut dyn ImageModel, canonical: Canonical, path: &Path, head: HeadFit) -> Result<Loaded, ModelError> {
    let source = path.display().to_string();
    let shapes: BTreeMap<String, Vec<usize>> = model.params().all().iter().map(|(n, v)| (n.clone(), v.dims().to_vec())).collect();
    let Canonical { mut tensors, naming, family, dropped, .. } = canonical;
    if let Some(unknown) = tensors.keys().find(|n| !shapes.contains_key(*n)) {
        let holds = family.map(|f| format!(" (the checkpoint holds {f}, by its names)")).unwrap_or_default();
        return Err(ModelError::Weights(format!("{source}: unexpected tensor `{unknown}`: {} has no such parameter{holds}", model.name())));
    }
    let mut resized = Vec::new();
    for (name, t) in tensors.iter_mut() {
        if let Some(fit) = fit_position_embedding(name, t, &shapes[name])? {
            resized.push((name.clone(), t.dims().to_vec()));
            *t = fit;
        }
    }
    let prefix = model.head_prefix();
    let model_classes = shapes[&format!("{prefix}weight")][0];
    let stored: Vec<&String> = tensors.keys().filter(|n| n.starts_with(prefix)).collect();
    let fits = stored.iter().all(|n| tensors[*n].dims() == shapes[*n].as_slice()) && stored.len() == shapes.keys().filter(|n| n.starts_with(prefix)).count();
    let mut new_head = None;
    if head == HeadFit::Exact && !fits {
        if let Some(t) = tensors.get(&format!("{prefix}weight")) {
            let want = &shapes[&format!("{prefix}weight")];
            // Only a head for another class count gets this hint; other shape errors are
            // named, tensor by tensor, when the parameters are assigned.
            if t.dims() != want.as_slice() && t.dims().get(1..) == want.get(1..) {
                return Err(ModelError::Weights(format!("{source}: `{prefix}weight` has shape {:?}, the model expects {want:?} (a head for {} classes, the model has {}; start from it with `--init` to re-initialise the head)", t.dims(), t.dims()[0], want[0])));
            }
        }
    }
    if head == HeadFit::Reinitialise && !fits {
        let from = tensors.get(&format!("{prefix}weight")).map(|t| t.dims().to_vec());
        // Only the class count may differ: another feature width means another model.
        if let Some(dims) = &from {
            let want = &shapes[&format!("{prefix}weight")];
            if dims.len() != want.len() || dims[1..] != want[1..] {
                return Err(ModelError::Weights(format!("{source}: `{prefix}weight` has shape {dims:?}, the model expects {want:?}: its features differ, not only its classes (another preset?)")));
            }
        }
        tensors.retain(|n, _| !n.starts_with(prefix));
        new_head = Some(NewHead { prefix: prefix.to_string(), from: from.map(|d| d[0]), to: model_classes });
    }
    // Without its head, the rest must still be complete.
    if new_head.is_some() {
        if let Some(missing) = shapes.keys().find(|n| !n.starts_with(prefix) && !tensors.contains_key(*n)) {
            return Err(ModelError::Weights(format!("{source}: no tensor for parameter `{missing}`")));
        }
    }
    model.params_mut().assign(&tensors, new_head.is_some(), &source)?;
    Ok(Loaded { path: path.to_path_buf(), naming, dropped, resized, new_head })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resizing_a_constant_embedding_keeps_it_and_same_size_is_identity() {
        let dev = Device::Cpu;
        let t = (Tensor::ones((1, 4, 4, 3), candle_core::DType::F32, &dev).unwrap() * 2.5).unwrap();
        let r = resize_pos_embed(&t, 6, 6).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(r.iter().all(|v| (v - 2.5).abs() < 1e-6));
        let x = Tensor::randn(0f32, 1.0, (1, 3, 5, 2), &dev).unwrap();
        let same = resize_pos_embed(&x, 3, 5).unwrap();
        let diff = (same - &x).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-6);
    }
}
