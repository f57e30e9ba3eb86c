//! The command line: the only place that knows about flags and files on the command line.

mod dataset;
mod ifc;
mod learn;
mod model;
mod preview;
mod sensor;
mod twin;

use crate::render;
use crate::scene::{self, Pose, Scene};
use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use glam::Vec3;
use std::path::PathBuf;
use std::process::ExitCode;

/// simgap: render labelled synthetic views of BIM/CAD scenes and measure the sim-to-real gap.
#[derive(Debug, Parser)]
#[command(name = "simgap", version, about)]
pub struct Cli {
    /// Adapter to render with: an index from `simgap adapters` or part of its name.
    #[arg(long, global = true, env = "SIMGAP_ADAPTER")]
    pub adapter: Option<String>,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// List the Vulkan adapters wgpu sees.
    Adapters,
    /// Scene-file commands.
    Scene {
        /// What to do with the scene.
        #[command(subcommand)]
        action: SceneAction,
    },
    /// IFC building-model commands.
    Ifc {
        /// What to do with the IFC file.
        #[command(subcommand)]
        action: ifc::IfcAction,
    },
    /// Render one view of a scene (RGB, depth, normals, ids and camera JSON).
    Preview(PreviewArgs),
    /// Render the preview set of a scene: every camera, all outputs, into a folder.
    Previews {
        /// The scene file.
        scene: PathBuf,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Also write one contact-sheet PNG here: a row per camera (the scene's first
        /// `--sheet-rows`), columns RGB | depth (near bright) | semantic mask | instance
        /// mask, every tile scaled to the rows' common height. Its folder must exist (or be
        /// `--out`).
        #[arg(long, value_name = "FILE.png")]
        sheet: Option<PathBuf>,
        /// How many cameras (the scene's first, in file order) the contact sheet shows.
        #[arg(long, value_name = "N", default_value_t = preview::SHEET_ROWS, requires = "sheet", value_parser = clap::value_parser!(u32).range(1..=64))]
        sheet_rows: u32,
    },
    /// Render a training set from a scene file: poses, randomisation, sensor model,
    /// manifest; sharded, resumable.
    Render(dataset::RenderArgs),
    /// Join the shard folders of one `simgap render --shard` run into one dataset.
    Merge {
        /// The shard folders.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// The merged dataset's folder (new or empty).
        #[arg(long)]
        out: PathBuf,
    },
    /// Image models: parameter counts, one forward pass on a given input.
    Model {
        /// What to do.
        #[command(subcommand)]
        action: model::ModelAction,
    },
    /// Train a model on a rendered training set (or an ImageFolder tree).
    Train(learn::TrainArgs),
    /// Distil a student network (ViL) from the frozen ImageNet EfficientNet-Lite0: it
    /// learns to reproduce the teacher's 4×4 grid of block features on renders and
    /// unlabelled real frames; its weights then start `simgap train --init`.
    Distill(learn::DistillArgs),
    /// Fine-tune a trained run on a little (real) data with its lower layers frozen.
    Finetune(learn::FinetuneArgs),
    /// Classification metrics (and embeddings) of a run on a dataset split.
    Eval(learn::EvalArgs),
    /// Run an experiment end to end: render, train, evaluate on synthetic and real data,
    /// fine-tune on real fractions, report; cached per stage.
    Workbench {
        /// The experiment file (`experiments/*.toml`).
        experiment: PathBuf,
        /// Output folder (default `out/<experiment name>`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Rerun every stage, ignoring the cache (the same as `--from render`).
        #[arg(long)]
        force: bool,
        /// Rerun this stage and every later one even when cached: render, train, compare,
        /// ablation, levers, held-out, finetune (a junction experiment: render, encoder,
        /// features, temporal, baseline).
        #[arg(long, value_name = "STAGE", conflicts_with = "force")]
        from: Option<String>,
    },
    /// Check a real-data folder (place-recognition walks, ImageFolder tree or `path,class`
    /// CSV) and summarise it; images are read in place, nothing is copied.
    Import {
        /// The folder (or CSV file).
        data: PathBuf,
        /// Leave out undecodable images (listed) instead of failing.
        #[arg(long)]
        skip_corrupt: bool,
    },
    /// Sensor-model commands: `simgap sensor fit DIR --out profile.toml` fits the sensor
    /// model to real frames.
    Sensor {
        /// What to do.
        #[command(subcommand)]
        action: sensor::SensorAction,
    },
    /// Twin fidelity: `simgap twin score SCENE --real DIR --out OUT` renders the twin at
    /// the poses of a real walk and scores it with frozen features.
    Twin {
        /// What to do.
        #[command(subcommand)]
        action: twin::TwinAction,
    },
    /// Compare two workbench results: `simgap report --compare OLD.json NEW.json`.
    Report {
        /// The two metrics.json files, old then new.
        #[arg(long, num_args = 2, required = true, value_names = ["OLD", "NEW"])]
        compare: Vec<PathBuf>,
        /// Exit non-zero when a headline figure got worse by more than this (a fall, or a
        /// rise of an error or a domain gap), naming each; e.g. 0.05 in a user's CI.
        #[arg(long, value_name = "DELTA")]
        fail_on_drop: Option<f64>,
    },
    /// Regenerate the procedural textures shipped in `textures/`.
    Textures {
        /// Output folder.
        #[arg(long, default_value = "textures")]
        out: PathBuf,
    },
}

/// `simgap scene ...`.
#[derive(Debug, Subcommand)]
pub enum SceneAction {
    /// Validate a scene file and print a summary.
    Check {
        /// The scene file.
        scene: PathBuf,
    },
}

/// `simgap preview` flags.
#[derive(Debug, Args)]
pub struct PreviewArgs {
    /// The scene file.
    pub scene: PathBuf,
    /// Camera pose `x,y,z,yaw,pitch,roll` (metres, degrees); default: the camera's own.
    #[arg(long, value_parser = parse_pose, allow_hyphen_values = true)]
    pub pose: Option<Pose>,
    /// Camera name from the scene file; default: the scene's default camera.
    #[arg(long)]
    pub camera: Option<String>,
    /// Output PNG; the other outputs are written beside it (`.depth.exr`, `.semantic.png`...).
    #[arg(long)]
    pub out: PathBuf,
    /// Only write the RGB image and the camera JSON.
    #[arg(long)]
    pub rgb_only: bool,
    /// Anti-alias the RGB image with this many samples per pixel (1 or 4); labels stay exact.
    #[arg(long, default_value_t = 1, value_parser = parse_msaa)]
    pub msaa: u32,
}

/// Parses an MSAA sample count: 1 (off) or 4.
pub fn parse_msaa(s: &str) -> Result<u32, String> {
    match s.trim() {
        "1" => Ok(1),
        "4" => Ok(4),
        _ => Err(format!("`{s}`: MSAA takes 1 (off) or 4 samples per pixel")),
    }
}

/// Parses `x,y,z,yaw,pitch,roll`.
pub fn parse_pose(s: &str) -> Result<Pose, String> {
    let v: Vec<f32> = s.split(',').map(|p| p.trim().parse::<f32>().map_err(|_| format!("`{p}` is not a number"))).collect::<Result<_, _>>()?;
    if v.len() != 6 || v.iter().any(|x| !x.is_finite()) {
        return Err(format!("expected 6 finite numbers x,y,z,yaw,pitch,roll, got `{s}`"));
    }
    Ok(Pose::from_ypr_deg(Vec3::new(v[0], v[1], v[2]), v[3], v[4], v[5]))
}

/// Runs the command line and maps errors to a message and a non-zero exit.
pub fn main() -> ExitCode {
    quiet_vulkan_loader();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into());
    let ansi = colour(std::io::IsTerminal::is_terminal(&std::io::stderr()), std::env::var_os("NO_COLOR").as_deref());
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi).init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Whether warnings and log lines on stderr carry ANSI colour: only when stderr is a
/// terminal and `NO_COLOR` is unset or empty (<https://no-color.org>), so a log file or a
/// pipe gets plain text.
pub fn colour(stderr_is_terminal: bool, no_color: Option<&std::ffi::OsStr>) -> bool {
    stderr_is_terminal && no_color.is_none_or(|v| v.is_empty())
}

/// The Vulkan loader prints `error: XDG_RUNTIME_DIR is invalid` (harmless) when that
/// variable is unset, as it is under CI and `sudo`; point it at the temp folder instead.
fn quiet_vulkan_loader() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        // Single-threaded here: called first thing in `main`, before any thread exists.
        std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir());
    }
}

/// Runs one parsed command.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Adapters => {
            let adapters = render::list_adapters();
            if adapters.is_empty() {
                bail!(render::RenderError::NoAdapter);
            }
            for (i, a) in adapters.iter().enumerate() {
                println!("{i}: {}", render::device::describe(a));
            }
            Ok(())
        }
        Command::Scene { action: SceneAction::Check { scene } } => {
            let s = scene::load(&scene)?;
            print_summary(&s);
            Ok(())
        }
        Command::Ifc { action } => ifc::run(action),
        Command::Preview(args) => preview::preview(args, cli.adapter.as_deref()),
        Command::Previews { scene, out, sheet, sheet_rows } => preview::previews(&scene, &out, sheet.as_deref(), sheet_rows as usize, cli.adapter.as_deref()),
        Command::Render(args) => dataset::render(args, cli.adapter),
        Command::Merge { dirs, out } => dataset::merge(&dirs, &out),
        Command::Model { action } => model::run(action),
        Command::Train(args) => learn::train(args),
        Command::Distill(args) => learn::distill(args),
        Command::Finetune(args) => learn::finetune(args),
        Command::Eval(args) => learn::eval(args),
        Command::Import { data, skip_corrupt } => {
            use crate::dataset::real::{LabelledSet, OnCorrupt, PlaceSet};
            let policy = if skip_corrupt { OnCorrupt::Skip } else { OnCorrupt::Fail };
            if crate::dataset::real_clips::ClipFolder::detect(&data) {
                let f = crate::dataset::real_clips::ClipFolder::open(&data, policy)?;
                let frames: usize = f.clips.iter().map(|c| c.frames.len()).sum();
                println!("{}: clip folder: {} clips of {} junctions, {frames} frames ({} with approach and exit arms)", data.display(), f.clips.len(), f.junctions.len(), f.clips.iter().filter(|c| c.route.is_some()).count());
                for s in &f.skipped {
                    println!("  skipped (cannot decode): {}", s.display());
                }
            } else if PlaceSet::detect(&data) {
                let p = PlaceSet::open(&data, policy)?;
                let with_matches = p.matches.iter().filter(|m| !m.is_empty()).count();
                println!("{}: place-recognition layout: {} reference frames, {} query frames ({} with ground-truth matches)", data.display(), p.references.len(), p.queries.len(), with_matches);
                for s in &p.skipped {
                    println!("  skipped (cannot decode): {}", s.display());
                }
            } else {
                let l = LabelledSet::open(&data, policy)?;
                let posed = l.images.iter().filter(|i| i.pose.is_some()).count();
                println!("{}: {} images in {} classes ({}), {posed} with camera poses", data.display(), l.images.len(), l.classes.len(), l.classes.join(", "));
                for s in &l.skipped {
                    println!("  skipped (cannot decode): {}", s.display());
                }
            }
            Ok(())
        }
        Command::Sensor { action } => sensor::run(action),
        Command::Twin { action } => twin::run(action, cli.adapter.as_deref()),
        Command::Report { compare, fail_on_drop } => {
            let read = |p: &PathBuf| -> Result<crate::workbench::Results> { serde_json::from_str(&std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?).with_context(|| format!("{}: not a workbench metrics.json", p.display())) };
            let (old, new) = (read(&compare[0])?, read(&compare[1])?);
            println!("{}", crate::workbench::report::compare(&old, &new));
            if let Some(tolerance) = fail_on_drop {
                if tolerance.is_nan() || tolerance < 0.0 {
                    anyhow::bail!("--fail-on-drop must be a number ≥ 0, not {tolerance}");
                }
                let worse = crate::workbench::report::regressions(&old, &new, tolerance);
                if !worse.is_empty() {
                    anyhow::bail!("{} figure(s) of {} got worse than {}:\n  {}", worse.len(), compare[1].display(), compare[0].display(), worse.join("\n  "));
                }
            }
            Ok(())
        }
        Command::Workbench { experiment, out, force, from } if crate::workbench::experiment::Header::kind_of(&experiment)? == "junctions" => {
            use crate::workbench::junctions::{self, JunctionStage};
            let exp = junctions::experiment::JunctionsExperiment::load(&experiment)?;
            let out = out.unwrap_or_else(|| PathBuf::from("out").join(&exp.experiment.name));
            let from = if force { Some(JunctionStage::Render) } else { from.as_deref().map(str::parse).transpose().map_err(anyhow::Error::msg)? };
            let started = std::time::Instant::now();
            let results = junctions::run(&exp, &out, from, |line| eprintln!("[{:>6.1} s] {line}", started.elapsed().as_secs_f64()))?;
            println!("{}", junctions::report::markdown(&results));
            println!("report: {}", out.join("report.html").display());
            if let Some((name, v, min, _)) = results.gates.iter().find(|g| !g.3) {
                bail!("gate failed: {name} = {v:.3} < {min:.3}");
            }
            Ok(())
        }
        Command::Workbench { experiment, out, force, from } => {
            let exp = crate::workbench::experiment::Experiment::load(&experiment)?;
            let from = from.as_deref().map(str::parse::<crate::workbench::Stage>).transpose().map_err(anyhow::Error::msg)?;
            let out = out.unwrap_or_else(|| PathBuf::from("out").join(&exp.experiment.name));
            let started = std::time::Instant::now();
            let results = crate::workbench::run(&exp, &out, if force { Some(crate::workbench::Stage::Render) } else { from }, |line| eprintln!("[{:>6.1} s] {line}", started.elapsed().as_secs_f64()))?;
            println!("{}", crate::workbench::report::markdown(&results));
            println!("report: {}", out.join("report.html").display());
            if let Some((name, v, min, _)) = results.gates.iter().find(|g| !g.3) {
                bail!("gate failed: {name} = {v:.3} < {min:.3}");
            }
            Ok(())
        }
        Command::Textures { out } => {
            scene::texgen::write_all(&out).with_context(|| format!("writing textures to {}", out.display()))?;
            println!("wrote {} textures to {}", scene::texgen::NAMES.len(), out.display());
            Ok(())
        }
    }
}

fn print_summary(s: &Scene) {
    let lamps = s.lights.len();
    println!("scene `{}` ({})", s.name, s.source.display());
    println!("  elements:  {}", s.elements.len());
    println!("  triangles: {}", s.triangle_count());
    println!("  materials: {} ({} textures)", s.materials.len(), s.textures.len());
    println!("  lights:    {lamps} (+ ambient sky {:.0} lux){}", s.ambient.sky.max_element(), if s.fog.is_some() { ", fog" } else { "" });
    println!("  cameras:   {}", s.cameras.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", "));
    if let Some((lo, hi)) = s.bounds() {
        println!("  bounds:    [{:.2}, {:.2}, {:.2}] .. [{:.2}, {:.2}, {:.2}] m", lo.x, lo.y, lo.z, hi.x, hi.y, hi.z);
    }
    let mut per_class: Vec<(String, usize)> = Vec::new();
    for e in &s.elements {
        match per_class.iter_mut().find(|(c, _)| *c == e.class.name()) {
            Some((_, n)) => *n += 1,
            None => per_class.push((e.class.name(), 1)),
        }
    }
    println!("  classes:   {}", per_class.iter().map(|(c, n)| format!("{c} {n}")).collect::<Vec<_>>().join(", "));
}


#[cfg(test)]
mod tests {
    use super::colour;
    use std::ffi::OsStr;

    #[test]
    fn colour_only_on_a_terminal_without_no_color() {
        assert!(colour(true, None));
        assert!(colour(true, Some(OsStr::new(""))), "an empty NO_COLOR is unset");
        assert!(!colour(true, Some(OsStr::new("1"))));
        assert!(!colour(false, None), "a file or a pipe gets no escapes");
        assert!(!colour(false, Some(OsStr::new("1"))));
    }
}
