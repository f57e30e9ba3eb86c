//! The fine-tuning stage: a trained model fine-tuned on each `[finetune]` fraction of the
//! real photos (labelled), with its lower layers frozen, and measured on what it did not
//! see — the real-label rows every adaptation method reads against.

use super::target::{self, Target};
use super::stage::link_folder;
use super::{hash_of, train, RealFigures, Stage, Trained, Workbench, WorkbenchError};
use crate::dataset::real::PlaceSet;
use crate::model;
use crate::train::data::Sample;
use std::path::PathBuf;

/// The reference frames (indices of `n`) that fine-tuning on `fraction` of the walk
/// labels: every k-th, k = 1 / `fraction` rounded.
pub(super) fn labelled_references(n: usize, fraction: f64) -> Vec<usize> {
    (0..n).step_by(fraction_step(fraction)).collect()
}

/// Every how many frames or photos fine-tuning on `fraction` takes one.
fn fraction_step(fraction: f64) -> usize {
    (1.0 / fraction).round().max(1.0) as usize
}

/// What fine-tuning on one fraction learns from and is measured on.
struct Split {
    /// The labelled photos it trains on (path, class).
    chosen: Vec<(PathBuf, usize)>,
    /// The held-out rest of a labelled set (empty on the walks, where the query walk tests).
    rest: Vec<Sample>,
    /// What the labelled photos are drawn from, for the log.
    of: &'static str,
    /// On the walks, the labelled reference frames' indices.
    seen: Vec<usize>,
}

impl Workbench<'_> {
    /// Fine-tunes the main model on each `[finetune]` fraction of the real photos, with the
    /// lower layers frozen, and measures it on what it did not see ("after"): on the walks,
    /// every k-th reference frame trains and the query walk tests; on a labelled set,
    /// every k-th photo of each class trains and the others test. `seed` names a spread
    /// run's model (its own folders, `finetune-NN-seed-S`); None is the main model.
    /// `map`: the renders the query walk is localised against; `walk_map`: the walk map.
    pub(super) fn finetune(&mut self, main: &Trained, seed: Option<u64>, target: &Target, classes: &[String], map: super::target::Map, walk_map: &[Sample]) -> Result<Vec<(f64, RealFigures)>, WorkbenchError> {
        let mut after = Vec::new();
        for &fraction in &self.exp.finetune.fractions {
            let step = fraction_step(fraction);
            let Split { chosen, rest, of, seen } = match target {
                Target::Walks { walks, places } => {
                    let seen = labelled_references(walks.references.len(), fraction);
                    Split { chosen: seen.iter().map(|&i| (walks.references[i].clone(), PlaceSet::place_of(i, walks.references.len(), *places))).collect(), rest: Vec::new(), of: "ref", seen }
                }
                Target::Labelled(samples) => {
                    let mut seen = vec![0usize; classes.len()];
                    let (mut chosen, mut rest) = (Vec::new(), Vec::new());
                    for s in samples {
                        if seen[s.label].is_multiple_of(step) {
                            chosen.push((s.path.clone(), s.label));
                        } else {
                            rest.push(s.clone());
                        }
                        seen[s.label] += 1;
                    }
                    Split { chosen, rest, of: "the real photos", seen: Vec::new() }
                }
                Target::Renders(_) | Target::Absent => return Ok(after),
            };
            let tag = seed.map_or(String::new(), |s| format!("-seed-{s}"));
            let dir = format!("finetune-{:02}{tag}", (fraction * 100.0).round() as u32);
            let hash = hash_of(&serde_json::json!({"train": main.hash, "finetune": self.settings["finetune"], "fraction": fraction, "real": self.settings["real"]}));
            let ft = &self.exp.finetune;
            let ft_weights = self.exp.train.weights;
            let label = format!("fine-tune on {:.0} % of {of}{}", fraction * 100.0, seed.map_or(String::new(), |s| format!(", seed {s}")));
            self.stage(&dir, &label, Stage::Finetune, &hash, |d, _| {
                let links: Vec<(PathBuf, usize, String)> = chosen.iter().map(|(p, c)| (p.clone(), *c, p.file_name().unwrap_or_default().to_string_lossy().into_owned())).collect();
                link_folder(&d.join("real"), &links, classes)?;
                let mut recipe = train::finetune_recipe(&main.run_dir, &d.join("real"), &ft.freeze.to_string(), ft.epochs, ft.lr)?;
                recipe.warmup_epochs = 0;
                recipe.init = Some(main.run_dir.join(format!("{}.safetensors", ft_weights.name())));
                if recipe.classes != *classes {
                    return Err(WorkbenchError::Experiment(format!("{}: the fine-tuning folder's classes differ from the training classes", d.display())));
                }
                train::train(&recipe, &d.join("run"), false, |_, _, _| {}, |_| {})?;
                Ok(())
            })?;
            let run = self.out.join(&dir).join("run");
            let (_, tuned) = train::load_run(&run, "last", &model::device())?;
            (self.stages.log)(format!("evaluate after {label}"));
            let measured = match target {
                Target::Walks { .. } => target.measure(tuned.as_ref(), classes, true, std::slice::from_ref(&seen), map, walk_map)?,
                _ => target::classify(tuned.as_ref(), &rest, classes, true)?,
            };
            after.push((fraction, measured.walks.expect("real targets give real figures")));
        }
        Ok(after)
    }
}
