//! `simgap sensor fit`: fit the sensor model to a folder of real frames, write the profile
//! and, with `--report`, compare real frames and renders before and after the fit.

use crate::dataset::rng::stream;
use crate::dataset::sensor::apply;
use crate::dataset::sensor_fit::{self, Fitted, Frame, Measured};
use crate::render::frame::write_atomic;
use crate::workbench::plots::{lines, Series};
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use std::io::Write;
use std::path::{Path, PathBuf};

/// `simgap sensor ...`.
#[derive(Debug, Subcommand)]
pub enum SensorAction {
    /// Fit the sensor model to unlabelled real frames and write a `[randomization.sensor]`
    /// profile centred on the fitted values.
    Fit(FitArgs),
}

/// `simgap sensor fit` flags.
#[derive(Debug, Args)]
pub struct FitArgs {
    /// Folder of real frames (searched recursively; read in place).
    pub data: PathBuf,
    /// The profile to write (TOML, written atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Folder for report.md, report.json and SVG plots.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// A `simgap render` output (its `images/`) of the real frames' size: the reference
    /// for exposure, white balance, defocus and vignetting, and the "before" of the report.
    #[arg(long)]
    pub renders: Option<PathBuf>,
    /// Name of the `[[randomization]]` profile written.
    #[arg(long, default_value = "fitted-sensor")]
    pub name: String,
    /// Most frames read from each folder (evenly spaced in path order).
    #[arg(long, default_value_t = 400)]
    pub max_frames: usize,
}

/// Runs `simgap sensor ...`.
pub fn run(action: SensorAction) -> Result<()> {
    match action {
        SensorAction::Fit(args) => fit(args),
    }
}

/// The frames under `dir` (at most `max`), failing on an empty folder or a bad image.
fn frames(dir: &Path, max: usize) -> Result<Vec<Frame>> {
    let paths = sensor_fit::list_images(dir).map_err(anyhow::Error::msg)?;
    if paths.is_empty() {
        bail!("{}: no images found (searched recursively)", dir.display());
    }
    let (frames, left_out) = sensor_fit::load_frames(&paths, max).map_err(anyhow::Error::msg)?;
    if left_out > 0 {
        eprintln!("{}: left out {left_out} frames of another size than the most common {}×{}", dir.display(), frames[0].width, frames[0].height);
    }
    Ok(frames)
}

/// Runs `simgap sensor fit`.
fn fit(args: FitArgs) -> Result<()> {
    let real_frames = frames(&args.data, args.max_frames)?;
    let real = sensor_fit::measure(&real_frames).map_err(anyhow::Error::msg)?;
    let (before, after) = match &args.renders {
        None => (None, None),
        Some(dir) => {
            let images = if dir.join("images").is_dir() { dir.join("images") } else { dir.clone() };
            let mut renders = frames(&images, args.max_frames)?;
            if (renders[0].width, renders[0].height) != real.size {
                bail!("{}: renders are {}×{}, the real frames {}×{}; render with --size {}x{}", dir.display(), renders[0].width, renders[0].height, real.size.0, real.size.1, real.size.0, real.size.1);
            }
            let before = sensor_fit::measure(&renders).map_err(anyhow::Error::msg)?;
            let model = Fitted::new(&real, Some(&before)).model().map_err(anyhow::Error::msg)?;
            for (i, f) in renders.iter_mut().enumerate() {
                let params = model.draw(&mut stream(0, i as u64, "sensor-fit"));
                apply(&params, f.width as u32, f.height as u32, &mut f.rgb).map_err(anyhow::Error::msg)?;
                f.jpeg = params.jpeg_quality.map(|quality| sensor_fit::jpeg::Quality { quality, mismatch: 0.0 });
            }
            (Some(before), Some(sensor_fit::measure(&renders).map_err(anyhow::Error::msg)?))
        }
    };
    let fitted = Fitted::new(&real, before.as_ref());
    let toml = fitted.to_toml(&args.name, &format!("{} frames of {}", real.frames, args.data.display()));
    if let Some(dir) = &args.report {
        write_report(dir, &fitted, &[("real", Some(&real)), ("renders", before.as_ref()), ("renders + fit", after.as_ref())]).with_context(|| format!("writing the report into {}", dir.display()))?;
    }
    write_atomic(&args.out, |f| f.write_all(toml.as_bytes()))?;
    println!("{}: {} frames {}×{}; profile `{}` → {}", args.data.display(), real.frames, real.size.0, real.size.1, args.name, args.out.display());
    print!("{}", table(&fitted));
    Ok(())
}

/// The fitted values as a Markdown table.
fn table(f: &Fitted) -> String {
    let row = |name: &str, p: &sensor_fit::Param| format!("| {name} | {:.4} | [{:.4}, {:.4}] |\n", p.value, p.range.0, p.range.1);
    let mut t = String::from("| parameter | fitted | range |\n|---|---|---|\n");
    t += &row("exposure_ev", &f.exposure_ev);
    t += &row("white balance red", &f.white_balance[0]);
    t += &row("white balance blue", &f.white_balance[1]);
    t += &row("defocus_px", &f.defocus_px);
    t += &row("vignetting", &f.vignetting);
    t += &row("shot_noise", &f.shot_noise);
    t += &row("read_noise", &f.read_noise);
    t += &format!("| jpeg (probability) | {:.2} | |\n", f.jpeg);
    match &f.jpeg_quality {
        Some(q) => t += &row("jpeg_quality", q),
        None => t += "| jpeg_quality | not JPEG | |\n",
    }
    match &f.tone {
        Some([gamma, contrast]) => t += &(row("tone_gamma", gamma) + &row("tone_contrast", contrast)),
        None => t += "| tone curve | not fitted (needs --renders) | |\n",
    }
    match &f.circle {
        Some(c) => t += &format!("| image circle | centre ({:.1}, {:.1}), radius {:.1} px, ring {:.3} | |\n", c.centre[0], c.centre[1], c.radius, c.ring_level),
        None => t += "| image circle | none | |\n",
    }
    t
}

/// A statistics row of the report: its name and how to print it for one set.
type Row<'a> = (&'a str, &'a dyn Fn(&Measured) -> String);

/// report.md, report.json and the SVG plots comparing `sets` (name, measurements when
/// present) into `dir`.
fn write_report(dir: &Path, fitted: &Fitted, sets: &[(&str, Option<&Measured>)]) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let sets: Vec<(&str, &Measured)> = sets.iter().filter_map(|(n, m)| m.map(|m| (*n, m))).collect();
    let json = serde_json::json!({ "fitted": fitted, "sets": sets.iter().map(|(n, m)| serde_json::json!({ "name": n, "measured": m })).collect::<Vec<_>>() });
    let write = |name: &str, text: &str| write_atomic(&dir.join(name), |f| f.write_all(text.as_bytes()));
    write("report.json", &serde_json::to_string_pretty(&json)?)?;
    let hist = |h: &[f32]| h.iter().enumerate().map(|(k, v)| ((k as f64 + 0.5) / h.len() as f64, *v as f64)).collect::<Vec<_>>();
    let y_max = |s: &[Series]| s.iter().flat_map(|s| s.2.iter().map(|p| p.1)).fold(1e-9, f64::max) * 1.05;
    let luminance: Vec<Series> = sets.iter().enumerate().map(|(i, (n, m))| (n.to_string(), i, hist(&m.spectrum.luminance))).collect();
    let mut channels: Vec<Series> = Vec::new();
    for (i, (n, m)) in sets.iter().enumerate() {
        for (c, name) in ["R", "G", "B"].iter().enumerate() {
            channels.push((format!("{n} {name}"), i * 3 + c, hist(&m.spectrum.channels[c])));
        }
    }
    let floor = sets.iter().flat_map(|(_, m)| m.spectrum.spectrum.iter().map(|p| p.1 as f64)).fold(f64::INFINITY, f64::min);
    let spectrum: Vec<Series> = sets.iter().enumerate().map(|(i, (n, m))| (n.to_string(), i, m.spectrum.spectrum.iter().map(|(f, p)| (*f as f64, *p as f64 - floor)).collect())).collect();
    let noise: Vec<Series> = sets.iter().enumerate().map(|(i, (n, m))| (n.to_string(), i, m.noise.points.iter().map(|p| (p.mean as f64, p.variance.sqrt() as f64)).collect())).collect();
    let plots = [
        ("luminance.svg", lines("Luminance histogram", "sRGB-encoded luminance", "fraction", (0.0, 1.0), y_max(&luminance), &luminance)),
        ("channels.svg", lines("Channel histograms", "code / 255", "fraction", (0.0, 1.0), y_max(&channels), &channels)),
        ("spectrum.svg", lines("Radially averaged power spectrum", "cycles / pixel", "log10 power (offset)", (0.0, 0.5), y_max(&spectrum), &spectrum)),
        ("noise.svg", lines("Noise against signal (flat patches)", "linear mean", "noise σ (linear)", (0.0, 1.0), y_max(&noise), &noise)),
    ];
    for (name, svg) in plots {
        write(name, &svg.map_err(anyhow::Error::msg)?)?;
    }
    let mut md = format!("# Sensor fit\n\nReference: {}.\n\n## Fitted parameters\n\n{}\n## Statistics\n\n| statistic |", fitted.reference, table(fitted));
    for (n, _) in &sets {
        md += &format!(" {n} |");
    }
    md += &format!("\n|---|{}\n", "---|".repeat(sets.len()));
    let rows: [Row; 11] = [
        ("frames", &|m| m.frames.to_string()),
        ("mean linear luminance", &|m| format!("{:.4}", m.tone.mean_luminance)),
        ("luminance p5 / p50 / p95 (sRGB)", &|m| format!("{:.3} / {:.3} / {:.3}", m.tone.percentiles[1].1, m.tone.percentiles[3].1, m.tone.percentiles[5].1)),
        ("tone CDF at codes 32 / 64 / 128 / 192", &|m| format!("{:.3} / {:.3} / {:.3} / {:.3}", m.tone.cdf[1].1, m.tone.cdf[2].1, m.tone.cdf[4].1, m.tone.cdf[6].1)),
        ("clipped pixels", &|m| format!("{:.4}", m.tone.clipped)),
        ("gray-world R/G, B/G", &|m| format!("{:.3}, {:.3}", m.white_balance.gains[0], m.white_balance.gains[1])),
        ("noise shot, read", &|m| format!("{:.5}, {:.5}", m.noise.shot, m.noise.read)),
        ("noise σ at 0.18", &|m| format!("{:.4}", m.noise.sigma_at(0.18))),
        ("edge σ (px)", &|m| format!("{:.3} ± {:.3}", m.sharpness.sigma_px, m.sharpness.spread_px)),
        ("vignetting k (raw)", &|m| format!("{:.3}", m.vignetting.corner_loss)),
        ("JPEG quality", &|m| m.jpeg.as_ref().map_or("not JPEG".into(), |j| format!("{}–{} ({} frames)", j.min, j.max, j.frames))),
    ];
    for (name, f) in rows {
        md += &format!("| {name} |");
        for (_, m) in &sets {
            md += &format!(" {} |", f(m));
        }
        md += "\n";
    }
    md += "\n![luminance](luminance.svg)\n![channels](channels.svg)\n![spectrum](spectrum.svg)\n![noise](noise.svg)\n";
    write("report.md", &md)?;
    Ok(())
}
