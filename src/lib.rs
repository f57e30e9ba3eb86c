//! simgap: a synthetic-scene renderer and sim-to-real domain-gap workbench.
//!
//! Data flows one way: [`scene`] (scene files, builders, loaders) → [`render`] (headless
//! wgpu renderer) → [`dataset`] → model → train → eval → [`twin`] (twin fidelity, training-free)
//! → workbench → report. `cli` is the command line.

pub mod cli;
pub mod dataset;
pub mod model;
pub mod render;
pub mod scene;
pub mod train;
pub mod eval;
pub mod twin;
pub mod workbench;
