//! Checkpoints from the ecosystem under simgap's parameter names.
//!
//! Users start from weights they downloaded themselves: timm or torchvision ImageNet
//! checkpoints, the official ConvNeXt V2 or Vision-LSTM releases, or a raw training
//! checkpoint of the official ViL code. [`canonical`] recognises the naming scheme from the
//! names alone and renames every tensor to the name simgap's models use (see the table in
//! `docs/models.md`):
//!
//! | source | naming | renamed |
//! |---|---|---|
//! | timm / torchvision ResNet, timm ViT, official ConvNeXt V2, released ViL, `efficientnet_pytorch` EfficientNet-Lite | [`Naming::Native`] | no |
//! | raw ViL training checkpoints (`xlstm.blocks.N…`) | [`Naming::VilTraining`] | [`vil_released_name`] |
//! | timm ConvNeXt V2 (`stem.0`, `stages.N.blocks.M.conv_dw`, `head.fc`) | [`Naming::TimmConvNext`] | yes, GRN reshaped |
//! | torchvision `VisionTransformer` (`conv_proj`, `encoder.layers…`) | [`Naming::TorchvisionVit`] | yes |
//! | timm EfficientNet-Lite (`conv_stem`, `blocks.S.B.conv_dw`, `classifier`) | [`Naming::TimmEfficientNet`] | yes, blocks numbered in order |
//!
//! Buffers that carry no weights (BatchNorm's `num_batches_tracked`) are dropped, and a
//! `module.` / `model.` prefix on every name (DistributedDataParallel, Lightning) is
//! removed.

use super::ModelError;
use candle_core::Tensor;
use std::collections::BTreeMap;

/// The naming scheme a checkpoint was written with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Naming {
    /// simgap's own names, which are also those of timm's and torchvision's ResNet, timm's
    /// ViT, the official ConvNeXt V2 release and the released Vision-LSTM checkpoints.
    Native,
    /// The raw training names of the official Vision-LSTM code (`xlstm.blocks.N.xlstm.…`).
    VilTraining,
    /// timm's ConvNeXt V2 names (`stem.0`, `stages.N.blocks.M.conv_dw`, `mlp.grn`, `head.fc`).
    TimmConvNext,
    /// torchvision's `VisionTransformer` names (`conv_proj`, `encoder.layers.encoder_layer_N`,
    /// `heads.head`).
    TorchvisionVit,
    /// timm's EfficientNet names (`tf_efficientnet_lite0`, `efficientnet_lite0`: `conv_stem`,
    /// `bn1`, `blocks.S.B.conv_dw` / `conv_pw` / `conv_pwl`, `conv_head`, `classifier`).
    TimmEfficientNet,
}

impl std::fmt::Display for Naming {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Naming::Native => "simgap / timm / torchvision / official names",
            Naming::VilTraining => "raw Vision-LSTM training names",
            Naming::TimmConvNext => "timm ConvNeXt names",
            Naming::TorchvisionVit => "torchvision ViT names",
            Naming::TimmEfficientNet => "timm EfficientNet names",
        })
    }
}

/// The model family a checkpoint's (renamed) tensors belong to, as far as the names tell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// Vision-LSTM (`vil-*` presets).
    Vil,
    /// Vision Transformer (`vit-*`).
    Vit,
    /// ResNet with basic blocks (`resnet*`).
    ResNet,
    /// ConvNeXt V2 (`convnext-*`).
    ConvNext,
    /// EfficientNet-Lite (`efficientnet-*`), `efficientnet_pytorch` names.
    EfficientNet,
}

impl Family {
    /// The family of a model preset.
    pub fn of_preset(preset: &str) -> Option<Family> {
        [("vil-", Family::Vil), ("vit-", Family::Vit), ("resnet", Family::ResNet), ("convnext-", Family::ConvNext), ("efficientnet-", Family::EfficientNet)].into_iter().find(|(p, _)| preset.starts_with(p)).map(|(_, f)| f)
    }

    fn of_names<'a>(names: impl Iterator<Item = &'a String>) -> Option<Family> {
        // The first name that only one family has decides.
        names
            .filter_map(|n| {
                if n.starts_with("pos_embed.embed") || n.contains(".rowwise_from_top_left.") {
                    Some(Family::Vil)
                } else if n.starts_with("blocks.0.attn.qkv.") {
                    Some(Family::Vit)
                } else if n.starts_with("layer1.0.conv1.") {
                    Some(Family::ResNet)
                } else if n.starts_with("downsample_layers.0.0.") {
                    Some(Family::ConvNext)
                } else if n.starts_with("_conv_stem.") {
                    Some(Family::EfficientNet)
                } else {
                    None
                }
            })
            .next()
    }
}

impl std::fmt::Display for Family {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Family::Vil => "a Vision-LSTM",
            Family::Vit => "a ViT",
            Family::ResNet => "a ResNet",
            Family::ConvNext => "a ConvNeXt V2",
            Family::EfficientNet => "an EfficientNet-Lite",
        })
    }
}

/// A checkpoint's tensors under simgap's names, with what was done to get there.
#[derive(Debug)]
pub struct Canonical {
    /// Tensors by simgap name (values and dtypes as stored).
    pub tensors: BTreeMap<String, Tensor>,
    /// The naming scheme recognised.
    pub naming: Naming,
    /// The model family the names belong to, when recognisable.
    pub family: Option<Family>,
    /// Stored names dropped because they carry no weights (`num_batches_tracked`).
    pub dropped: Vec<String>,
    /// A prefix removed from every name (`module.`, `model.`).
    pub stripped_prefix: Option<String>,
}

impl Canonical {
    /// The number of classes of the checkpoint's classification head (`head`, `fc` or
    /// `_fc`), if it has one.
    pub fn classes(&self) -> Option<usize> {
        ["head.weight", "fc.weight", "_fc.weight"].iter().find_map(|n| self.tensors.get(*n)).and_then(|t| t.dims().first().copied())
    }
}

/// Buffers that carry no weights and are dropped on loading.
fn carries_no_weights(name: &str) -> bool {
    name.ends_with("num_batches_tracked")
}

/// Renames `raw` (as read from a checkpoint file named `source`) to simgap's names.
/// Errors when two stored names map to one simgap name.
pub fn canonical(raw: BTreeMap<String, Tensor>, source: &str) -> Result<Canonical, ModelError> {
    let stripped_prefix = ["module.", "model."].into_iter().find(|p| !raw.is_empty() && raw.keys().all(|n| n.starts_with(p))).map(str::to_string);
    let mut dropped = Vec::new();
    let mut kept = BTreeMap::new();
    for (name, t) in raw {
        let name = match &stripped_prefix {
            Some(p) => name[p.len()..].to_string(),
            None => name,
        };
        if carries_no_weights(&name) {
            dropped.push(name);
        } else {
            kept.insert(name, t);
        }
    }
    let has = |pat: &str| kept.keys().any(|n| n.starts_with(pat));
    let naming = if has("conv_proj.") && has("encoder.layers.") {
        Naming::TorchvisionVit
    } else if has("stem.0.") && kept.keys().any(|n| n.contains(".blocks.0.conv_dw.")) {
        Naming::TimmConvNext
    } else if kept.keys().any(|n| n.starts_with("xlstm.") || n.contains(".xlstm.") || n.starts_with("post_blocks_norm.")) {
        Naming::VilTraining
    } else if has("conv_stem.") && has("blocks.0.0.conv_dw.") {
        Naming::TimmEfficientNet
    } else {
        Naming::Native
    };
    let blocks = TimmBlocks::of(kept.keys());
    let mut tensors = BTreeMap::new();
    for (name, t) in kept {
        let (to, t) = match naming {
            Naming::Native => (name.clone(), t),
            Naming::VilTraining => (vil_released_name(&name), t),
            Naming::TimmConvNext => timm_convnext(&name, t)?,
            Naming::TorchvisionVit => (torchvision_vit(&name), t),
            Naming::TimmEfficientNet => (blocks.rename(&name), t),
        };
        if tensors.insert(to.clone(), t).is_some() {
            return Err(ModelError::Weights(format!("{source}: two tensors map to `{to}` (the second is `{name}`)")));
        }
    }
    let family = Family::of_names(tensors.keys());
    Ok(Canonical { tensors, naming, family, dropped, stripped_prefix })
}

/// Renames one raw training-checkpoint name of the official Vision-LSTM code to the
/// released name (`vil.md`); released names pass through unchanged.
pub fn vil_released_name(raw: &str) -> String {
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

/// `prefix.<number>.rest` → (number, rest).
fn indexed<'a>(name: &'a str, prefix: &str) -> Option<(usize, &'a str)> {
    let (i, rest) = name.strip_prefix(prefix)?.split_once('.')?;
    Some((i.parse().ok()?, rest))
}

/// One timm ConvNeXt V2 tensor under the official ConvNeXt V2 name (what simgap uses).
/// timm's GRN keeps γ and β as (C,), the official code as (1, 1, 1, C); a 1×1 convolution
/// MLP (`conv_mlp`) stores (C_out, C_in, 1, 1) where the official linear layer has (C_out, C_in).
fn timm_convnext(name: &str, t: Tensor) -> Result<(String, Tensor), ModelError> {
    let renamed = if let Some(rest) = name.strip_prefix("stem.") {
        format!("downsample_layers.0.{rest}")
    } else if let Some(rest) = name.strip_prefix("head.") {
        match rest.strip_prefix("norm.") {
            Some(r) => format!("norm.{r}"),
            None => format!("head.{}", rest.strip_prefix("fc.").unwrap_or(rest)),
        }
    } else if let Some((i, rest)) = indexed(name, "stages.") {
        if let Some(r) = rest.strip_prefix("downsample.") {
            format!("downsample_layers.{i}.{r}")
        } else if let Some((j, r)) = indexed(rest, "blocks.") {
            let r = [("conv_dw.", "dwconv."), ("mlp.fc1.", "pwconv1."), ("mlp.fc2.", "pwconv2."), ("mlp.grn.weight", "grn.gamma"), ("mlp.grn.bias", "grn.beta")]
                .iter()
                .find_map(|(from, to)| r.strip_prefix(from).map(|tail| format!("{to}{tail}")))
                .unwrap_or_else(|| r.to_string());
            format!("stages.{i}.{j}.{r}")
        } else {
            name.to_string()
        }
    } else {
        name.to_string()
    };
    let t = if (renamed.ends_with(".grn.gamma") || renamed.ends_with(".grn.beta")) && t.rank() == 1 {
        let c = t.dim(0)?;
        t.reshape((1, 1, 1, c))?
    } else if (renamed.contains(".pwconv1.") || renamed.contains(".pwconv2.")) && renamed.ends_with(".weight") && t.rank() == 4 {
        t.flatten_from(1)?
    } else {
        t
    };
    Ok((renamed, t))
}

/// One torchvision `VisionTransformer` name under timm's (simgap's) ViT name. Both store
/// the attention's q, k, v stacked in one (3·D, D) matrix in the same order.
fn torchvision_vit(name: &str) -> String {
    match name {
        "class_token" => return "cls_token".into(),
        "encoder.pos_embedding" => return "pos_embed".into(),
        _ => {}
    }
    for (from, to) in [("conv_proj.", "patch_embed.proj."), ("encoder.ln.", "norm."), ("heads.head.", "head.")] {
        if let Some(rest) = name.strip_prefix(from) {
            return format!("{to}{rest}");
        }
    }
    if let Some((i, rest)) = indexed(name, "encoder.layers.encoder_layer_") {
        let rest = match rest {
            "self_attention.in_proj_weight" => "attn.qkv.weight".to_string(),
            "self_attention.in_proj_bias" => "attn.qkv.bias".to_string(),
            _ => [("ln_1.", "norm1."), ("ln_2.", "norm2."), ("self_attention.out_proj.", "attn.proj."), ("mlp.0.", "mlp.fc1."), ("mlp.linear_1.", "mlp.fc1."), ("mlp.3.", "mlp.fc2."), ("mlp.linear_2.", "mlp.fc2.")]
                .iter()
                .find_map(|(from, to)| rest.strip_prefix(from).map(|tail| format!("{to}{tail}")))
                .unwrap_or_else(|| rest.to_string()),
        };
        return format!("blocks.{i}.{rest}");
    }
    name.to_string()
}

/// timm's EfficientNet blocks, `blocks.S.B` (stage S, block B): their order (the
/// `efficientnet_pytorch` index of each) and which are depthwise-separable (the first stage's,
/// without an expansion: `conv_dw`, `bn1`, `conv_pw`, `bn2`) rather than inverted residuals
/// (`conv_pw`, `bn1`, `conv_dw`, `bn2`, `conv_pwl`, `bn3`).
struct TimmBlocks {
    index: BTreeMap<(usize, usize), usize>,
    separable: std::collections::BTreeSet<(usize, usize)>,
}

impl TimmBlocks {
    /// The blocks the names mention.
    fn of<'a>(names: impl Iterator<Item = &'a String>) -> Self {
        let mut seen = BTreeMap::new();
        for n in names {
            if let Some((s, (b, layer))) = indexed(n, "blocks.").and_then(|(s, rest)| Some((s, indexed(rest, "")?))) {
                let residual = seen.entry((s, b)).or_insert(false);
                *residual |= layer.starts_with("conv_pwl.");
            }
        }
        let index = seen.keys().enumerate().map(|(i, k)| (*k, i)).collect();
        let separable = seen.iter().filter(|(_, residual)| !**residual).map(|(k, _)| *k).collect();
        TimmBlocks { index, separable }
    }

    /// One timm EfficientNet name under `efficientnet_pytorch`'s (simgap's).
    fn rename(&self, name: &str) -> String {
        for (from, to) in [("conv_stem.", "_conv_stem."), ("bn1.", "_bn0."), ("conv_head.", "_conv_head."), ("bn2.", "_bn1."), ("classifier.", "_fc.")] {
            if let Some(rest) = name.strip_prefix(from) {
                return format!("{to}{rest}");
            }
        }
        let Some((s, (b, layer))) = indexed(name, "blocks.").and_then(|(s, rest)| Some((s, indexed(rest, "")?))) else { return name.to_string() };
        let Some(i) = self.index.get(&(s, b)) else { return name.to_string() };
        let layers: &[(&str, &str)] = if self.separable.contains(&(s, b)) {
            &[("conv_dw.", "_depthwise_conv."), ("bn1.", "_bn1."), ("conv_pw.", "_project_conv."), ("bn2.", "_bn2.")]
        } else {
            &[("conv_pw.", "_expand_conv."), ("bn1.", "_bn0."), ("conv_dw.", "_depthwise_conv."), ("bn2.", "_bn1."), ("conv_pwl.", "_project_conv."), ("bn3.", "_bn2.")]
        };
        match layers.iter().find_map(|(from, to)| layer.strip_prefix(from).map(|tail| format!("{to}{tail}"))) {
            Some(l) => format!("_blocks.{i}.{l}"),
            None => name.to_string(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn zeros(shape: &[usize]) -> Tensor {
        Tensor::zeros(shape, DType::F32, &Device::Cpu).unwrap()
    }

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
            assert_eq!(vil_released_name(raw), want, "{raw}");
        }
    }

    #[test]
    fn timm_convnext_names_and_grn_shapes() {
        let raw: BTreeMap<String, Tensor> = [
            ("stem.0.weight", vec![8, 3, 4, 4]),
            ("stem.1.bias", vec![8]),
            ("stages.0.blocks.0.conv_dw.weight", vec![8, 1, 7, 7]),
            ("stages.0.blocks.0.mlp.fc1.weight", vec![32, 8, 1, 1]),
            ("stages.0.blocks.0.mlp.grn.weight", vec![32]),
            ("stages.0.blocks.0.mlp.grn.bias", vec![32]),
            ("stages.1.downsample.1.weight", vec![16, 8, 2, 2]),
            ("stages.1.blocks.2.norm.weight", vec![16]),
            ("head.norm.weight", vec![16]),
            ("head.fc.bias", vec![10]),
        ]
        .into_iter()
        .map(|(n, s)| (n.to_string(), zeros(&s)))
        .collect();
        let c = canonical(raw, "t").unwrap();
        assert_eq!(c.naming, Naming::TimmConvNext);
        assert_eq!(c.family, Some(Family::ConvNext));
        let dims = |n: &str| c.tensors.get(n).unwrap_or_else(|| panic!("no {n}: {:?}", c.tensors.keys())).dims().to_vec();
        assert_eq!(dims("downsample_layers.0.0.weight"), [8, 3, 4, 4]);
        assert_eq!(dims("downsample_layers.0.1.bias"), [8]);
        assert_eq!(dims("stages.0.0.dwconv.weight"), [8, 1, 7, 7]);
        assert_eq!(dims("stages.0.0.pwconv1.weight"), [32, 8]);
        assert_eq!(dims("stages.0.0.grn.gamma"), [1, 1, 1, 32]);
        assert_eq!(dims("stages.0.0.grn.beta"), [1, 1, 1, 32]);
        assert_eq!(dims("downsample_layers.1.1.weight"), [16, 8, 2, 2]);
        assert_eq!(dims("stages.1.2.norm.weight"), [16]);
        assert_eq!(dims("norm.weight"), [16]);
        assert_eq!(dims("head.bias"), [10]);
        assert_eq!(c.classes(), None, "no head.weight in this list");
    }

    #[test]
    fn torchvision_vit_names_buffers_and_prefixes() {
        let raw: BTreeMap<String, Tensor> = [
            "module.class_token",
            "module.conv_proj.weight",
            "module.encoder.pos_embedding",
            "module.encoder.layers.encoder_layer_11.self_attention.in_proj_weight",
            "module.encoder.layers.encoder_layer_0.self_attention.out_proj.bias",
            "module.encoder.layers.encoder_layer_3.mlp.3.weight",
            "module.encoder.layers.encoder_layer_3.mlp.linear_1.bias",
            "module.encoder.layers.encoder_layer_2.ln_2.weight",
            "module.encoder.ln.bias",
            "module.heads.head.weight",
        ]
        .into_iter()
        .map(|n| (n.to_string(), zeros(&[7, 2])))
        .collect();
        let c = canonical(raw, "t").unwrap();
        assert_eq!(c.naming, Naming::TorchvisionVit);
        assert_eq!(c.stripped_prefix.as_deref(), Some("module."));
        let names: Vec<&str> = c.tensors.keys().map(String::as_str).collect();
        assert_eq!(
            names,
            [
                "blocks.0.attn.proj.bias",
                "blocks.11.attn.qkv.weight",
                "blocks.2.norm2.weight",
                "blocks.3.mlp.fc1.bias",
                "blocks.3.mlp.fc2.weight",
                "cls_token",
                "head.weight",
                "norm.bias",
                "patch_embed.proj.weight",
                "pos_embed",
            ]
        );
        assert_eq!(c.classes(), Some(7));

        // A BatchNorm buffer without weights is dropped; native names stay as they are.
        let raw: BTreeMap<String, Tensor> = [("layer1.0.conv1.weight", zeros(&[4, 4, 3, 3])), ("bn1.num_batches_tracked", Tensor::new(3i64, &Device::Cpu).unwrap()), ("fc.weight", zeros(&[5, 4]))].into_iter().map(|(n, t)| (n.to_string(), t)).collect();
        let c = canonical(raw, "t").unwrap();
        assert_eq!((c.naming, c.family), (Naming::Native, Some(Family::ResNet)));
        assert_eq!(c.dropped, ["bn1.num_batches_tracked"]);
        assert_eq!(c.tensors.len(), 2);
        assert_eq!(c.classes(), Some(5));
    }

    #[test]
    fn timm_efficientnet_names_number_the_blocks_in_order() {
        let raw: BTreeMap<String, Tensor> = [
            "conv_stem.weight",
            "bn1.running_var",
            "blocks.0.0.conv_dw.weight",
            "blocks.0.0.bn2.bias",
            "blocks.0.0.conv_pw.weight",
            "blocks.1.0.conv_pw.weight",
            "blocks.1.1.conv_pwl.weight",
            "blocks.1.0.conv_pwl.weight",
            "blocks.1.1.bn3.weight",
            "blocks.10.0.bn1.bias",
            "blocks.10.0.conv_pwl.weight",
            "conv_head.weight",
            "bn2.weight",
            "classifier.weight",
        ]
        .into_iter()
        .map(|n| (n.to_string(), zeros(&[4, 2])))
        .collect();
        let c = canonical(raw, "t").unwrap();
        assert_eq!((c.naming, c.family), (Naming::TimmEfficientNet, Some(Family::EfficientNet)));
        let names: Vec<&str> = c.tensors.keys().map(String::as_str).collect();
        assert_eq!(
            names,
            [
                "_blocks.0._bn2.bias",
                "_blocks.0._depthwise_conv.weight",
                "_blocks.0._project_conv.weight",
                "_blocks.1._expand_conv.weight",
                "_blocks.1._project_conv.weight",
                "_blocks.2._bn2.weight",
                "_blocks.2._project_conv.weight",
                "_blocks.3._bn0.bias",
                "_blocks.3._project_conv.weight",
                "_bn0.running_var",
                "_bn1.weight",
                "_conv_head.weight",
                "_conv_stem.weight",
                "_fc.weight",
            ]
        );
        assert_eq!(c.classes(), Some(4));
    }

    #[test]
    fn two_names_for_one_tensor_are_refused() {
        let raw: BTreeMap<String, Tensor> = [("head.1.bias", zeros(&[3])), ("head.bias", zeros(&[3])), ("xlstm.blocks.0.xlstm.proj_up.weight", zeros(&[2, 2]))].into_iter().map(|(n, t)| (n.to_string(), t)).collect();
        let err = canonical(raw, "ckpt.pth").unwrap_err().to_string();
        assert!(err.contains("ckpt.pth") && err.contains("`head.bias`"), "{err}");
    }
}
