//! `simgap preview` and `simgap previews`: single views and a scene's preview set with
//! its report.

use super::PreviewArgs;
use crate::render::{self, Outputs, Renderer, View};
use crate::scene::{self, Scene};
use anyhow::{bail, Context, Result};
use std::path::Path;

/// Opens the adapter and prints which one is in use.
pub(super) fn open_renderer(scene: &Scene, adapter: Option<&str>) -> Result<Renderer> {
    let gpu = render::device::open(adapter)?;
    eprintln!("adapter: {}", render::device::describe(&gpu.info));
    Ok(Renderer::new(gpu, scene)?)
}

pub(super) fn ensure_parent(path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create output folder {}", dir.display()))?;
    }
    Ok(())
}

pub(super) fn preview(args: PreviewArgs, adapter: Option<&str>) -> Result<()> {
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

pub(super) fn previews(scene_path: &Path, out: &Path, adapter: Option<&str>) -> Result<()> {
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
