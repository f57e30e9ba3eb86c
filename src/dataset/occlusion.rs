//! `[randomization.occlusion]`: screen-space ambient occlusion ([`crate::render::occlusion`])
//! drawn per frame — how strongly creases, reveals and the space under objects are
//! darkened, and over what radius — so a model neither learns renders whose corners are
//! lit like open walls nor one fixed amount of occlusion.

use super::config::{span, Source, Span};
use crate::scene::error::SceneError;
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};
use std::ops::Range;

/// The ranges of the occlusion factor.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OcclusionRanges {
    /// Strength: 0 no darkening, 1 the full estimated occlusion.
    pub strength: Span,
    /// Sampling radius (m): how far from a crease the darkening reaches.
    pub radius_m: Span,
}

/// The occlusion drawn for one frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct OcclusionDraw {
    /// Strength.
    pub strength: f32,
    /// Radius (m).
    pub radius_m: f32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct OcclusionDef {
    enabled: Option<bool>,
    strength: Option<super::config::RangeDef>,
    radius_m: Option<super::config::RangeDef>,
}

impl OcclusionRanges {
    /// Reads `[randomization.occlusion]`; `None` when `enabled = false`.
    pub fn from_table(src: &Source, table: &toml::Table, sp: &Range<usize>, field: &str) -> Result<Option<Self>, SceneError> {
        let d: OcclusionDef = src.parse(table, sp, field)?;
        let f = |k: &str| format!("{field}.{k}");
        let ranges = OcclusionRanges {
            strength: span(src, sp, &f("strength"), d.strength, Span::fixed(1.0), 0.0, 1.0)?,
            radius_m: span(src, sp, &f("radius_m"), d.radius_m, Span::fixed(0.5), 0.01, 10.0)?,
        };
        Ok(d.enabled.unwrap_or(true).then_some(ranges))
    }

    /// Draws one frame's occlusion.
    pub fn draw(&self, rng: &mut Pcg64) -> OcclusionDraw {
        OcclusionDraw { strength: self.strength.sample(rng), radius_m: self.radius_m.sample(rng) }
    }
}
