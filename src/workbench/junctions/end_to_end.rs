//! The `[end_to_end]` stage of a junction experiment: a clip model and the frame encoder
//! trained together from their greedy weights (the seed's end-to-end option), in shuffled
//! pair batches or in clip groups ([`crate::train::clip_groups`]), its epoch optionally
//! kept on validation.

use super::clips::{ClipData, Scenario};
use super::experiment::{self, LightingSetting};
use super::{clip_dir, clip_model, io, positive_weight, read_clip_model, record_kept, write_json, ClipModel, Encoder, JunctionStage, Run, Timing};
use crate::dataset::pairs::Pair;
use crate::eval::pairs::sweep;
use crate::model::temporal::EndToEnd;
use crate::model::{self, ModelError};
use crate::train::clip_groups::Pool;
use crate::train::clips::{self as clip_training, Plan, SiameseConfig};
use crate::train::optim::Trainable;
use crate::train;
use crate::workbench::stage::hash_of;
use crate::workbench::WorkbenchError;
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use std::collections::{HashMap, HashSet};
use std::time::Instant;

impl Run<'_> {
    /// Trains the frame encoder and clip model `name` together on the train pairs of a
    /// scenario (cached), both from their greedy weights (`greedy`: the clip model's
    /// greedy stage hash): `[end_to_end]`. Returns the tuned encoder and clip model.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn end_to_end(&mut self, lighting: &LightingSetting, scenario: Scenario, name: &str, settings: &experiment::EndToEndSettings, encoder: &Encoder, greedy: &str, clips: &[ClipData], pairs: &[Pair], width: usize) -> Result<(Box<dyn model::ImageModel>, ClipModel), WorkbenchError> {
        let t = &self.exp.temporal;
        let train_pairs: Vec<Pair> = pairs.iter().filter(|p| p.split == "train").cloned().collect();
        let config = SiameseConfig { epochs: settings.epochs, lr: settings.lr, margin: t.margin, positive_weight: positive_weight(t, &train_pairs), batch: settings.batch, seed: settings.seed.unwrap_or(t.seed), weight_decay: t.weight_decay };
        let hash = hash_of(&serde_json::json!({"greedy": greedy, "encoder": encoder.hash, "end_to_end": settings}));
        let greedy_dir = self.stages.out.join(clip_dir(lighting, scenario, name));
        let dir = format!("{}-e2e", clip_dir(lighting, scenario, name));
        let force = self.force(JunctionStage::Temporal);
        let load_encoder = || train::load_run(&encoder.run, "last", &Device::Cpu).map(|(_, m)| m);
        self.stages.run(&dir, &format!("train {name} and the frame encoder end to end on {} pairs ({}, {} train pairs)", scenario.title(), lighting.name, train_pairs.len()), force, &hash, |d, log| {
            let tuned = load_encoder()?;
            let training_mode = !settings.running_statistics;
            tuned.set_training(training_mode);
            let mut map = VarMap::new();
            let net = clip_model(name, &map, width, t.hidden, t.seed)?;
            map.load(greedy_dir.join("weights.safetensors")).map_err(|e| io(&greedy_dir.join("weights.safetensors"), e))?;
            let used: HashSet<u64> = train_pairs.iter().flat_map(|p| [p.clips.0, p.clips.1]).collect();
            let images = clip_images(clips.iter().filter(|c| used.contains(&c.id)), tuned.input_size())?;
            // The encoder's weights less its classifier head (unused by the descriptor), and
            // the clip model's. Its batch-norm statistics ride along where an epoch is
            // selected and they move (batch statistics), so the kept epoch's come back with
            // its weights: no gradient reaches them, so the optimiser leaves them.
            let head = tuned.head_prefix();
            let keep_buffers = settings.select == experiment::EpochSelection::Validation && training_mode;
            let encoder_vars: Vec<_> = tuned.params().trainable().into_iter().filter(|(n, _)| (keep_buffers || !model::params::is_buffer(n)) && !n.starts_with(head)).collect();
            let vars = Trainable::default().with(encoder_vars, settings.encoder_lr.map_or(1.0, |e| e / settings.lr)).with(clip_training::trainable(&map), 1.0);
            let started = Instant::now();
            let both = EndToEnd { encoder: tuned.as_ref(), clip: net.as_ref() };
            let plan = match settings.groups {
                None => Plan::Shuffled(&train_pairs),
                Some(groups) => Plan::Groups(Pool::new(&clips.iter().map(|c| (c.id, c.junction)).collect(), &train_pairs, groups)?),
            };
            let losses = match settings.select {
                experiment::EpochSelection::Last => clip_training::train(&both, vars, &images, &plan, &config)?,
                experiment::EpochSelection::Validation => {
                    let val: Vec<Pair> = pairs.iter().filter(|p| p.split == "val").cloned().collect();
                    let same: Vec<bool> = val.iter().map(|p| p.same).collect();
                    let val_used: HashSet<u64> = val.iter().flat_map(|p| [p.clips.0, p.clips.1]).collect();
                    let val_images = clip_images(clips.iter().filter(|c| val_used.contains(&c.id)), tuned.input_size())?;
                    // Scored with the encoder's running statistics, as it will be used.
                    let kept = clip_training::train_selecting(&both, vars, &images, &plan, &config, |net| {
                        tuned.set_training(false);
                        let auc = clip_training::distances(net, &val_images, &val).map(|d| sweep(&d, &same).1);
                        tuned.set_training(training_mode);
                        auc
                    })?;
                    record_kept(d, &format!("{name}-e2e"), kept, log)?
                }
            };
            let trained = plan.pairs(&config);
            log(format!("  {name}-e2e: loss {:.4} → {:.4} ({trained} pairs)", losses.first().unwrap_or(&0.0), losses.last().unwrap_or(&0.0)));
            write_json(&d.join("timing.json"), &Timing { seconds: started.elapsed().as_secs_f64(), count: trained as f64 })?;
            write_json(&d.join("losses.json"), &losses)?;
            tuned.params().save(&d.join("encoder.safetensors"))?;
            map.save(d.join("weights.safetensors")).map_err(|e| io(&d.join("weights.safetensors"), e))
        })?;
        let d = self.stages.out.join(&dir);
        let mut tuned = load_encoder()?;
        model::weights::load(tuned.as_mut(), &d.join("encoder.safetensors"), model::weights::HeadFit::Exact)?;
        Ok((tuned, read_clip_model(&d, name, width, t, hash, settings.select)?))
    }
}

/// Each clip's frames as one tensor of images (T, 3, H, W) at the encoder's input size,
/// normalised as in training (no augmentation): what [`EndToEnd`] reads.
fn clip_images<'c>(clips: impl Iterator<Item = &'c ClipData>, size: model::InputSize) -> Result<HashMap<u64, Tensor>, WorkbenchError> {
    let mut out = HashMap::new();
    for c in clips {
        let samples: Vec<train::data::Sample> = c.frames.iter().map(|f| train::data::Sample { path: f.clone(), label: 0, split: "train".into(), pose: None }).collect();
        let mut images = Vec::new();
        for b in train::data::batches(samples, c.frames.len(), size, None, None, false, 0, 0) {
            images.push(b?.images);
        }
        out.insert(c.id, Tensor::cat(&images, 0).map_err(ModelError::from)?);
    }
    Ok(out)
}

