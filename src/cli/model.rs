//! `simgap model info`, `simgap model forward`, `simgap model convert` and `simgap model
//! interpolate`.

use crate::model::checkpoint::Family;
use crate::model::{self, weights};
use anyhow::{bail, Context, Result};
use candle_core::Device;
use clap::Subcommand;
use std::path::PathBuf;

/// `simgap model ...`.
#[derive(Debug, Subcommand)]
pub enum ModelAction {
    /// Parameter count of a preset, with a per-module breakdown.
    Info {
        /// Preset: vil-t, vil-s, vil-b, vil-micro, vit-tiny, vit-micro, resnet18, resnet-micro, convnext-atto, convnext-micro, efficientnet-lite0 … efficientnet-lite4, efficientnet-micro.
        preset: String,
        /// Output classes.
        #[arg(long, default_value_t = 1000)]
        classes: usize,
        /// Input image side.
        #[arg(long, default_value_t = 224)]
        size: usize,
    },
    /// One forward pass on a given input: writes the logits and the pooled embedding.
    Forward {
        /// Preset.
        preset: String,
        /// Weights (.safetensors, or an official .pth/.th).
        #[arg(long)]
        weights: PathBuf,
        /// Input: a safetensors file with one (B, 3, H, W) f32 tensor (named `input`, or the only one).
        #[arg(long)]
        input: PathBuf,
        /// Output safetensors with `logits` and `embedding`.
        #[arg(long)]
        out: PathBuf,
        /// Classes (default: read from the weights' head).
        #[arg(long)]
        classes: Option<usize>,
    },
    /// Rewrites a checkpoint (timm, torchvision, official ConvNeXt V2 or ViL release, .pth
    /// or .safetensors) under simgap's parameter names as one safetensors file.
    Convert {
        /// The checkpoint.
        input: PathBuf,
        /// Output `.safetensors`.
        #[arg(long)]
        to: PathBuf,
        /// Also check that it loads into this preset, and write the preset's complete
        /// parameter set (BatchNorm statistics included).
        #[arg(long)]
        preset: Option<String>,
        /// Input side for `--preset` (a position embedding is interpolated to it).
        #[arg(long, default_value_t = 224)]
        size: usize,
        /// Classes for `--preset` (default: the checkpoint head's).
        #[arg(long)]
        classes: Option<usize>,
    },
    /// Writes a finished training run's weights moved back towards the pretrained weights it
    /// started from (its recipe's `init`): `(1 − alpha)·init + alpha·trained`, the trained
    /// head kept (WiSE-FT weight-space ensembling), as one safetensors file that `--init`,
    /// `model forward` and `train --init` read.
    Interpolate {
        /// The training run's folder (its recipe.json and weights).
        run: PathBuf,
        /// The trained weights' share, in [0, 1] (1: the trained weights, 0: the start's
        /// under the trained head).
        #[arg(long)]
        alpha: f64,
        /// Which of the run's weights: `best` or `last`.
        #[arg(long, default_value = "best", value_parser = ["best", "last"])]
        weights: String,
        /// Output `.safetensors`.
        #[arg(long)]
        to: PathBuf,
    },
}

/// Runs `simgap model ...`.
pub fn run(action: ModelAction) -> Result<()> {
    match action {
        ModelAction::Info { preset, classes, size } => {
            let m = model::build(&preset, classes, size, 0, &Device::Cpu)?;
            println!("{} — {} parameters", m.name(), group_digits(m.params().count()));
            let mut groups: Vec<(String, usize)> = Vec::new();
            for (name, var) in m.params().all() {
                if model::params::is_buffer(name) {
                    continue;
                }
                let parts: Vec<&str> = name.split('.').collect();
                let key = if parts.len() > 2 && (parts[0] == "blocks" || parts[0] == "_blocks" || parts[0].starts_with("layer")) { format!("{}.{}", parts[0], parts[1]) } else { parts[0].to_string() };
                match groups.iter_mut().find(|(k, _)| *k == key) {
                    Some((_, n)) => *n += var.elem_count(),
                    None => groups.push((key, var.elem_count())),
                }
            }
            groups.sort_by_key(|(k, _)| {
                let n: usize = k.split('.').nth(1).and_then(|i| i.parse().ok()).unwrap_or(0);
                (k.split('.').next().map(str::to_string), n)
            });
            for (k, n) in groups {
                println!("  {k:<28} {:>14}", group_digits(n));
            }
            Ok(())
        }
        ModelAction::Forward { preset, weights: wpath, input, out, classes } => {
            let dev = Device::Cpu;
            let tensors = model::Params::read_safetensors(&input, &dev)?;
            let x = match tensors.get("input") {
                Some(t) => t.clone(),
                None if tensors.len() == 1 => tensors.values().next().expect("one tensor").clone(),
                None => bail!("{}: expected a tensor named `input` or a single tensor, found {}", input.display(), tensors.len()),
            };
            let (_, c, h, w) = x.dims4().with_context(|| format!("{}: input must be (B, 3, H, W)", input.display()))?;
            if c != 3 || h != w {
                bail!("{}: input must be (B, 3, S, S), got {:?}", input.display(), x.dims());
            }
            let checkpoint = weights::read_canonical(&wpath, &dev)?;
            let mut m = preset_for(&preset, &checkpoint, classes, h, &wpath)?;
            weights::assign(m.as_mut(), checkpoint, &wpath, weights::HeadFit::Exact)?;
            let o = m.forward(&x.to_dtype(candle_core::DType::F32)?)?;
            let map = std::collections::HashMap::from([("logits".to_string(), o.logits), ("embedding".to_string(), o.embedding)]);
            candle_core::safetensors::save(&map, &out).with_context(|| format!("writing {}", out.display()))?;
            println!("{}", out.display());
            Ok(())
        }
        ModelAction::Convert { input, to, preset, size, classes } => {
            if to.extension().and_then(|e| e.to_str()) != Some("safetensors") {
                bail!("{}: the output must be a .safetensors file", to.display());
            }
            let dev = Device::Cpu;
            let checkpoint = weights::read_canonical(&input, &dev)?;
            let family = checkpoint.family.map_or("an unrecognised model".to_string(), |f| f.to_string());
            println!("{}: {} tensors, {}, {family}{}", input.display(), checkpoint.tensors.len(), checkpoint.naming, checkpoint.classes().map_or(String::new(), |c| format!(", head for {c} classes")));
            match preset {
                Some(preset) => {
                    let mut m = preset_for(&preset, &checkpoint, classes, size, &input)?;
                    let loaded = weights::assign(m.as_mut(), checkpoint, &input, weights::HeadFit::Exact)?;
                    println!("loads into {}: {loaded}", m.name());
                    m.params().save(&to)?;
                }
                None => {
                    let map = checkpoint.tensors.into_iter().map(|(n, t)| Ok((n, t.to_dtype(candle_core::DType::F32)?))).collect::<Result<std::collections::HashMap<_, _>>>()?;
                    model::params::save_safetensors(&map, &to)?;
                }
            }
            println!("{}", to.display());
            Ok(())
        }
        ModelAction::Interpolate { run, alpha, weights, to } => {
            if to.extension().and_then(|e| e.to_str()) != Some("safetensors") {
                bail!("{}: the output must be a .safetensors file", to.display());
            }
            let (recipe, m) = crate::train::load_run(&run, &weights, &Device::Cpu).with_context(|| format!("{}: not a finished training run", run.display()))?;
            crate::train::interpolate_to_start(m.as_ref(), &recipe, alpha).with_context(|| format!("{}", run.display()))?;
            m.params().save(&to)?;
            let start = recipe.init.as_ref().map_or(String::new(), |p| p.display().to_string());
            println!("{}: (1 − {alpha})·{start} + {alpha}·{}'s {weights} weights, the head as trained", to.display(), run.display());
            Ok(())
        }
    }
}

/// Builds `preset` for `checkpoint` (read from `path`): refuses a checkpoint of another
/// model family, and takes the class count from its head unless `classes` is given.
fn preset_for(preset: &str, checkpoint: &weights::Canonical, classes: Option<usize>, size: usize, path: &std::path::Path) -> Result<Box<dyn model::ImageModel>> {
    if let (Some(want), Some(have)) = (Family::of_preset(preset), checkpoint.family) {
        if want != have {
            bail!("{}: the checkpoint holds {have} (by its names), not {want} like `{preset}`", path.display());
        }
    }
    let classes = match classes.or(checkpoint.classes()) {
        Some(c) => c,
        None => bail!("{}: the checkpoint has no classification head (`head.weight` or `fc.weight`); pass --classes", path.display()),
    };
    Ok(model::build(preset, classes, size, 0, &Device::Cpu)?)
}

/// 6391528 → "6,391,528".
pub fn group_digits(n: usize) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, ch) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(ch);
    }
    out
}
