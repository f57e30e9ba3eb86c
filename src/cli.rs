//! The command line: the only place that knows about flags and files on the command line.

use crate::render::{self, Outputs, Renderer, View};
use crate::scene::{self, Pose, Scene};
use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use glam::Vec3;
use std::path::{Path, PathBuf};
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
    /// Render one view of a scene (RGB, depth, normals, ids and camera JSON).
    Preview(PreviewArgs),
    /// Render the preview set of a scene: every camera, all outputs, into a folder.
    Previews {
        /// The scene file.
        scene: PathBuf,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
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
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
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
        Command::Preview(args) => preview(args, cli.adapter.as_deref()),
        Command::Previews { scene, out } => previews(&scene, &out, cli.adapter.as_deref()),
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

/// Opens the adapter and prints which one is in use.
fn open_renderer(scene: &Scene, adapter: Option<&str>) -> Result<Renderer> {
    let gpu = render::device::open(adapter)?;
    eprintln!("adapter: {}", render::device::describe(&gpu.info));
    Ok(Renderer::new(gpu, scene)?)
}

fn ensure_parent(path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create output folder {}", dir.display()))?;
    }
    Ok(())
}

fn preview(args: PreviewArgs, adapter: Option<&str>) -> Result<()> {
    let s = scene::load(&args.scene)?;
    let cam = match &args.camera {
        Some(name) => s.camera(name).with_context(|| format!("{}: no camera named `{name}` (have: {})", args.scene.display(), s.cameras.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", ")))?,
        None => &s.cameras[s.default_camera],
    };
    if args.out.extension().and_then(|e| e.to_str()) != Some("png") {
        bail!("--out {}: the output file must end in .png", args.out.display());
    }
    ensure_parent(&args.out)?;
    let view = View { pose: args.pose.unwrap_or(cam.pose), ..View::of(cam) };
    let mut renderer = open_renderer(&s, adapter)?;
    renderer.set_msaa(args.msaa)?;
    let outputs = if args.rgb_only { Outputs::RGB } else { Outputs::ALL };
    let frame = renderer.render(&view, outputs)?;
    let written = frame.write_all(&args.out.with_extension("")).with_context(|| format!("writing {}", args.out.display()))?;
    for p in written {
        println!("{}", p.display());
    }
    Ok(())
}

fn previews(scene_path: &Path, out: &Path, adapter: Option<&str>) -> Result<()> {
    let s = scene::load(scene_path)?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create output folder {}", out.display()))?;
    let mut renderer = open_renderer(&s, adapter)?;
    let views: Vec<View> = s.cameras.iter().map(View::of).collect();
    let started = std::time::Instant::now();
    let mut rows = Vec::new();
    renderer.render_batch(&views, Outputs::ALL, |i, frame| -> Result<()> {
        let stem = out.join(&s.cameras[i].name);
        frame.write_all(&stem).with_context(|| format!("writing {}", stem.display()))?;
        rows.push(PreviewRow::of(&s.cameras[i].name, &frame));
        println!("{}.png", stem.display());
        Ok(())
    })?;
    let seconds = started.elapsed().as_secs_f64();
    write_preview_report(out, &s, renderer.adapter(), &rows, seconds)
}

/// One camera's line in the preview report.
#[derive(Debug, serde::Serialize)]
struct PreviewRow {
    camera: String,
    width: u32,
    height: u32,
    /// Fraction of pixels that hit geometry.
    coverage: f64,
    /// Nearest and farthest depth seen (m).
    depth_range: [f32; 2],
    /// Pixel count per semantic class seen.
    classes: std::collections::BTreeMap<String, usize>,
}

impl PreviewRow {
    fn of(camera: &str, frame: &render::Frame) -> Self {
        let depth = frame.depth.as_deref().unwrap_or(&[]);
        let hits: Vec<f32> = depth.iter().copied().filter(|d| d.is_finite()).collect();
        let mut classes = std::collections::BTreeMap::new();
        for id in frame.semantic.as_deref().unwrap_or(&[]) {
            let name = scene::SemanticClass::from_id(*id).map_or_else(|| format!("class {id}"), |c| c.name());
            *classes.entry(name).or_insert(0) += 1;
        }
        PreviewRow {
            camera: camera.to_string(),
            width: frame.width,
            height: frame.height,
            coverage: hits.len() as f64 / depth.len().max(1) as f64,
            depth_range: [hits.iter().copied().fold(f32::INFINITY, f32::min), hits.iter().copied().fold(0.0, f32::max)],
            classes,
        }
    }
}

/// Writes `report.json`, `report.md` and `index.html` for a preview set (atomically).
fn write_preview_report(out: &Path, s: &Scene, adapter: &wgpu::AdapterInfo, rows: &[PreviewRow], seconds: f64) -> Result<()> {
    let json = serde_json::json!({
        "scene": s.name, "source": s.source, "adapter": render::device::describe(adapter),
        "elements": s.elements.len(), "triangles": s.triangle_count(), "lights": s.lights.len(),
        "seconds": seconds, "views": rows,
    });
    let mut md = format!("# Preview of scene `{}`\n\nSource `{}`; {} elements, {} triangles, {} lights; adapter {}; {} views in {seconds:.2} s.\n\n", s.name, s.source.display(), s.elements.len(), s.triangle_count(), s.lights.len(), render::device::describe(adapter), rows.len());
    md += "| camera | size | coverage | depth range (m) | classes (pixels) |\n|---|---|---|---|---|\n";
    let mut html = format!("<!doctype html><meta charset=utf-8><title>simgap preview: {0}</title><h1>Preview of scene <code>{0}</code></h1><p>{1} elements, {2} triangles; adapter {3}.</p>", s.name, s.elements.len(), s.triangle_count(), render::device::describe(adapter));
    for r in rows {
        let classes: Vec<String> = r.classes.iter().map(|(k, v)| format!("{k} {v}")).collect();
        md += &format!("| {} | {}×{} | {:.1} % | {:.2} – {:.2} | {} |\n", r.camera, r.width, r.height, 100.0 * r.coverage, r.depth_range[0], r.depth_range[1], classes.join(", "));
        html += &format!("<h2>{0}</h2><p>{1}×{2}, coverage {3:.1} %</p><img src=\"{0}.png\" alt=\"{0} RGB\"> <img src=\"{0}.normals.png\" alt=\"{0} normals\">", r.camera, r.width, r.height, 100.0 * r.coverage);
    }
    for (name, text) in [("report.json", serde_json::to_string_pretty(&json)?), ("report.md", md), ("index.html", html)] {
        let path = out.join(name);
        render::frame::write_atomic(&path, |f| std::io::Write::write_all(f, text.as_bytes())).with_context(|| format!("writing {}", path.display()))?;
        println!("{}", path.display());
    }
    Ok(())
}
