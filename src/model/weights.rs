//! Loading weights: safetensors, and the official Vision-LSTM release format (PyTorch
//! `.pth`/`.th` with a `state_dict`), with the raw training names renamed to the released
//! ones and the position embedding interpolated when the image size differs.

use super::{ImageModel, ModelError};
use candle_core::{Device, Tensor};
use std::collections::BTreeMap;
use std::path::Path;

/// Renames one raw training-checkpoint name to the released ViL name (`vil.md`);
/// released names pass through unchanged.
pub fn official_name(raw: &str) -> String {
    let mut n = raw.to_string();
    if let Some(rest) = n.strip_prefix("xlstm.") {
        n = rest.to_string();
    }
    for (from, to) in [(".xlstm.", ".layer."), (".xlstm_norm.", ".norm."), (".conv1d.", ".conv.")] {
        n = n.replace(from, to);
    }
    for (from, to) in [("post_blocks_norm.", "norm."), ("head.0.", "legacy_norm."), ("head.1.", "head.")] {
        if let Some(rest) = n.strip_prefix(from) {
            n = format!("{to}{rest}");
        }
    }
    if let Some(rest) = n.strip_prefix("blocks.") {
        if !rest.contains("rowwise_from_") {
            if let Some((j, tail)) = rest.split_once('.') {
                if let Ok(j) = j.parse::<usize>() {
                    let side = if j % 2 == 0 { "rowwise_from_top_left" } else { "rowwise_from_bot_right" };
                    n = format!("blocks.{}.{side}.{tail}", j / 2);
                }
            }
        }
    }
    n
}

/// Reads a weights file: `.safetensors`, or a PyTorch `.pth`/`.th`/`.pt` (its
/// `state_dict` when there is one), with the names as stored.
pub fn read(path: &Path, device: &Device) -> Result<BTreeMap<String, Tensor>, ModelError> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    let raw: Vec<(String, Tensor)> = match ext {
        "safetensors" => super::Params::read_safetensors(path, device)?.into_iter().collect(),
        "pth" | "th" | "pt" | "bin" => {
            let with_key = candle_core::pickle::read_all_with_key(path, Some("state_dict"));
            let entries = match with_key {
                Ok(v) if !v.is_empty() => v,
                _ => candle_core::pickle::read_all(path).map_err(|e| ModelError::Weights(format!("{}: not a PyTorch checkpoint: {e}", path.display())))?,
            };
            entries.into_iter().map(|(n, t)| Ok((n, t.to_device(device)?))).collect::<Result<_, ModelError>>()?
        }
        _ => return Err(ModelError::Weights(format!("{}: unknown weights format (expected .safetensors, .pth, .th or .pt)", path.display()))),
    };
    Ok(raw.into_iter().collect())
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

/// Loads `path` into `model`. With `partial`, tensors whose shape differs from the
/// model's (a head for another class count) are skipped instead of failing; a position
/// embedding of another grid is interpolated either way. Returns the names skipped.
pub fn load(model: &mut dyn ImageModel, path: &Path, partial: bool) -> Result<Vec<String>, ModelError> {
    let device = model.params().device().clone();
    let shapes: BTreeMap<String, Vec<usize>> = model.params().all().iter().map(|(n, v)| (n.clone(), v.dims().to_vec())).collect();
    // Names the model does not know are tried as raw ViL training names.
    let mut tensors = BTreeMap::new();
    for (name, t) in read(path, &device)? {
        let name = if shapes.contains_key(&name) { name } else { official_name(&name) };
        if tensors.insert(name.clone(), t).is_some() {
            return Err(ModelError::Weights(format!("{}: two tensors map to `{name}`", path.display())));
        }
    }
    let mut skipped = Vec::new();
    for (name, t) in tensors.iter_mut() {
        let Some(want) = shapes.get(name) else { continue };
        if name == "pos_embed.embed" && t.dims() != want.as_slice() && t.rank() == 4 && want.len() == 4 && t.dim(3)? == want[3] {
            *t = resize_pos_embed(t, want[1], want[2])?;
        }
    }
    if partial {
        tensors.retain(|name, t| {
            let keep = shapes.get(name).is_some_and(|s| s.as_slice() == t.dims());
            if !keep {
                skipped.push(name.clone());
            }
            keep
        });
    }
    model.params_mut().assign(&tensors, partial, &path.display().to_string())?;
    Ok(skipped)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_training_names_map_to_released_names() {
        for (raw, want) in [
            ("xlstm.blocks.0.xlstm.proj_up.weight", "blocks.0.rowwise_from_top_left.layer.proj_up.weight"),
            ("blocks.3.xlstm_norm.weight", "blocks.1.rowwise_from_bot_right.norm.weight"),
            ("blocks.4.xlstm.conv1d.weight", "blocks.2.rowwise_from_top_left.layer.conv.weight"),
            ("post_blocks_norm.bias", "norm.bias"),
            ("head.0.weight", "legacy_norm.weight"),
            ("head.1.bias", "head.bias"),
            ("blocks.5.rowwise_from_bot_right.layer.learnable_skip", "blocks.5.rowwise_from_bot_right.layer.learnable_skip"),
            ("pos_embed.embed", "pos_embed.embed"),
        ] {
            assert_eq!(official_name(raw), want, "{raw}");
        }
    }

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
