//! The `[compare]` models: other networks trained on the main render beside the main model
//! (the seed paper's ViL), each from random weights with its own recipe or, with
//! `distill`, from a student distilled from the frozen ImageNet EfficientNet-Lite0
//! ([`crate::train::distill`]) in a stage of its own.

use super::experiment::DistillSettings;
use super::target::Target;
use super::{hash_of, io, row_of, EvalSet, ModelRow, Stage, Workbench, WorkbenchError};
use crate::dataset;
use crate::model;
use crate::train::data::ImageSet;
use crate::train::{self, Recipe};
use std::path::PathBuf;

impl Workbench<'_> {
    /// Trains every `[compare]` model on `set` (the main render, hash `render_hash`), the
    /// main recipe `main` with each entry's own settings, and measures it on `on`: one row
    /// each, in order.
    pub(super) fn compare(&mut self, main: &Recipe, set: &ImageSet, render_hash: &str, target: &Target, on: &EvalSet) -> Result<Vec<ModelRow>, WorkbenchError> {
        let exp = self.exp;
        let mut rows = Vec::new();
        for entry in &exp.compare.models {
            let (other, mut r) = (entry.model(), entry.recipe(main));
            let Some(d) = entry.distill() else {
                let trained = self.train(&format!("train-{other}"), &format!("train {other}"), Stage::Compare, &r, render_hash, exp.train.weights)?;
                rows.push(row_of(other, None, &trained, on)?.0);
                continue;
            };
            let references = match target {
                Target::Walks { walks, .. } if d.real => walks.references.clone(),
                _ => Vec::new(),
            };
            r.init = Some(self.distill(&r, d, set, &references, render_hash)?);
            let mut trained = self.train(&format!("train-{other}-distilled"), &format!("train {other}, distilled"), Stage::Compare, &r, render_hash, exp.train.weights)?;
            trained.real_data = if references.is_empty() { "none (distilled on renders)".into() } else { "ref walk, unlabelled (distillation)".into() };
            rows.push(row_of(&format!("{other}, distilled"), None, &trained, on)?.0);
        }
        Ok(rows)
    }

    /// Distils `recipe`'s model from the frozen ImageNet EfficientNet-Lite0 on `set`'s
    /// training split and `real` frames (unlabelled) into `out/distill-<model>/run`
    /// ([`train::distill`]); returns the student's weights, whose stage hash recipes
    /// starting from them count.
    fn distill(&mut self, recipe: &Recipe, d: DistillSettings, set: &ImageSet, real: &[PathBuf], render_hash: &str) -> Result<PathBuf, WorkbenchError> {
        let images = set.split("train").into_iter().map(|s| s.path).chain(real.iter().cloned()).collect();
        let distill = train::distill::DistillRecipe {
            student: recipe.model.clone(),
            size: recipe.size,
            teacher: PathBuf::from(model::pretrained::IMAGENET),
            teacher_block: 12,
            teacher_size: model::InputSize { width: 224, height: 168 },
            images,
            epochs: d.epochs,
            batch: d.batch,
            lr: d.lr,
            warmup_epochs: 1,
            seed: recipe.seed,
        };
        let teacher = model::pretrained::resolve(&distill.teacher, "efficientnet-lite0")?;
        let teacher_hash = dataset::manifest::sha256_hex(&std::fs::read(&teacher).map_err(|e| io(&teacher, e))?);
        let hash = hash_of(&serde_json::json!({"render": render_hash, "distill": distill, "teacher": teacher_hash}));
        let (dir, label) = (format!("distill-{}", recipe.model), format!("distill {}", recipe.model));
        self.stage(&dir, &label, Stage::Compare, &hash, |d, log| {
            train::distill::distill(&distill, &d.join("run"), false, |e| log(format!("  {label}: epoch {}: cell cosine {:.4}", e.epoch, e.cosine)))?;
            Ok(())
        })?;
        let student = self.out.join(dir).join("run").join("student.safetensors");
        self.init_hashes.insert(student.clone(), hash);
        Ok(student)
    }
}
