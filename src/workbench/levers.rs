//! The `[[levers]]` of an experiment: variants of the render and training recipe, each
//! trained with every seed of the main recipe and measured like the main model, so that
//! the report can show what each change does as mean ± sd beside the main recipe's spread.

use super::{recipe_of, row_of, EvalSet, ModelRow, RenderSpec, Stage, Workbench, WorkbenchError};
use crate::train::Recipe;
use serde::{Deserialize, Serialize};

/// One lever's row: what it changes and its model for each seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LeverRow {
    /// The lever's name.
    pub name: String,
    /// What it changes, one line (`render.per_class = 200; train.crop = [1, 1]`).
    pub changes: String,
    /// One model per seed of the main recipe, in order (`seed` set on each).
    pub runs: Vec<ModelRow>,
}

impl Workbench<'_> {
    /// Renders (when the lever changes `[render]`) and trains every lever with every seed
    /// of `main` (its `seed`, then `[train] spread_seeds`), measured on `on`.
    /// `main_render_hash` is the main render's stage hash (levers that render nothing
    /// train on it).
    pub(super) fn levers(&mut self, main: &Recipe, main_render_hash: &str, on: &EvalSet) -> Result<Vec<LeverRow>, WorkbenchError> {
        let exp = self.exp;
        let mut rows = Vec::new();
        // Levers that differ only in which weights they measure share their runs: the
        // first lever's folder for each (render, recipe) is cached and loaded again.
        // The main recipe's own runs count among them, under the stages that trained them (a
        // lever that only measures other weights, e.g. `interpolate`, trains nothing, and
        // `--from levers` does not retrain the main model).
        let run_key = |render_hash: &str, recipe: &Recipe| super::hash_of(&serde_json::json!({"render": render_hash, "recipe": recipe}));
        let mut folders: std::collections::HashMap<String, (String, Stage)> = std::iter::once((main.seed, "train".to_string(), Stage::Train))
            .chain(exp.train.spread_seeds.iter().map(|&s| (s, format!("train-seed-{s}"), Stage::Compare)))
            .map(|(seed, dir, stage)| (run_key(main_render_hash, &Recipe { seed, ..main.clone() }), (dir, stage)))
            .collect();
        let mut renders: std::collections::HashMap<String, String> = std::collections::HashMap::new();
        for lever in &exp.levers {
            let (render, train) = lever.apply(&exp.render, &exp.train).map_err(WorkbenchError::Experiment)?;
            let slug = lever.slug();
            let fitted = self.fitted(&render)?;
            let (data, render_hash) = if render == exp.render {
                (self.out.join("render/data"), main_render_hash.to_string())
            } else {
                // Levers with the same render settings share the first one's render.
                let scene = fitted.as_deref().or((render.scene != exp.render.scene).then_some(render.scene.as_path()));
                let spec = RenderSpec { scene, ..RenderSpec::of(&render) };
                let dir = renders.entry(self.render_hash(&spec)?).or_insert_with(|| format!("render-lever-{slug}")).clone();
                let (_, hash) = self.render(&dir, &format!("render lever {}", lever.name), Stage::Levers, &spec)?;
                (self.out.join(dir).join("data"), hash)
            };
            let mut runs = Vec::new();
            for seed in std::iter::once(main.seed).chain(exp.train.spread_seeds.iter().copied()) {
                let recipe = Recipe { seed, ..recipe_of(&train, &main.classes, data.clone())? };
                let (dir, stage) = folders.entry(run_key(&render_hash, &recipe)).or_insert_with(|| (format!("train-lever-{slug}-seed-{seed}"), Stage::Levers)).clone();
                let trained = self.train(&dir, &format!("train lever {} seed {seed}", lever.name), stage, &recipe, &render_hash, train.weights)?;
                if let Some(alpha) = train.interpolate {
                    crate::train::interpolate_to_start(trained.model.as_ref(), &recipe, alpha)?;
                }
                let mut row = row_of(&train.model, None, &trained, on)?.0;
                row.seed = Some(seed);
                if fitted.is_some() && render.fit.contains(&crate::twin::run::Part::Texture) {
                    row.real_data = Some(super::with_photo_textures(row.real_data.as_deref()));
                }
                runs.push(row);
            }
            rows.push(LeverRow { name: lever.name.clone(), changes: lever.changes(), runs });
        }
        Ok(rows)
    }
}
