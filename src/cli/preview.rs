//! `simgap preview` and `simgap previews`: single views and a scene's preview set with
//! its report.

use super::PreviewArgs;
use crate::render::{self, Outputs, Renderer, View};
use crate::scene::{self, Scene};
use anyhow::{bail, Context, Result};
use image::{Rgb, RgbImage};
use std::path::Path;

/// Opens the adapter and prints which one is in use.
pub(super) fn open_renderer(scene: &Scene, adapter: Option<&str>) -> Result<Renderer> {
    let gpu = render::device::open(adapter)?;
    eprintln!("adapter: {}", render::device::describe(&gpu.info));
    Ok(Renderer::new(gpu, scene)?)
}

/// Creates the folder `path` is to be written into, when it names one.
pub(super) fn ensure_parent(path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create output folder {}", dir.display()))?;
    }
    Ok(())
}

/// `simgap preview`: one view of a scene (a camera, or a pose through it) with its outputs
/// beside `--out`.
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

/// `simgap previews`: renders every camera of the scene with all outputs into `out`, writes
/// the preview report, and with `sheet` also the contact sheet of the first `sheet_rows`
/// cameras ([`contact_sheet`]). A bad sheet path fails before anything is rendered or written.
pub(super) fn previews(scene_path: &Path, out: &Path, sheet: Option<&Path>, sheet_rows: usize, adapter: Option<&str>) -> Result<()> {
    if let Some(path) = sheet {
        check_sheet_path(path, out)?;
    }
    let s = scene::load(scene_path)?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create output folder {}", out.display()))?;
    let mut renderer = open_renderer(&s, adapter)?;
    let views: Vec<View> = s.cameras.iter().map(View::of).collect();
    let started = std::time::Instant::now();
    let mut rows = Vec::new();
    let mut tiles = Vec::new();
    renderer.render_batch(&views, Outputs::ALL, |i, frame| -> Result<()> {
        let stem = out.join(&s.cameras[i].name);
        frame.write_all(&stem).with_context(|| format!("writing {}", stem.display()))?;
        rows.push(PreviewRow::of(&s.cameras[i].name, &frame));
        if sheet.is_some() && i < sheet_rows {
            tiles.push(SheetRow::of(&frame));
        }
        println!("{}.png", stem.display());
        Ok(())
    })?;
    let seconds = started.elapsed().as_secs_f64();
    write_preview_report(out, &s, renderer.adapter(), &rows, seconds)?;
    if let Some(path) = sheet {
        let image = contact_sheet(&tiles);
        let png = encode_sheet(&image).with_context(|| format!("encoding {}", path.display()))?;
        render::frame::write_atomic(path, |f| std::io::Write::write_all(f, &png)).with_context(|| format!("writing {}", path.display()))?;
        println!("{}", path.display());
    }
    Ok(())
}

/// How many cameras the contact sheet shows unless `--sheet-rows` says otherwise.
pub(super) const SHEET_ROWS: u32 = 4;

/// The contact sheet's columns, left to right: RGB, depth, semantic mask, instance mask.
pub(super) const SHEET_COLUMNS: u32 = 4;

/// Grey behind a tile narrower than its column (a camera with another aspect).
const SHEET_PAD: Rgb<u8> = Rgb([40, 40, 40]);

/// Refuses a contact-sheet path that cannot be written: not a `.png` name, an existing
/// folder, or in a folder that does not exist and is not the preview folder `out` (which
/// `simgap previews` creates). The sheet's folder is not created for it, so that a mistyped
/// path fails at once instead of leaving a stray tree.
fn check_sheet_path(path: &Path, out: &Path) -> Result<()> {
    if path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() != Some("png") {
        bail!("--sheet {}: the contact sheet is a PNG; give a file name ending in .png", path.display());
    }
    if path.is_dir() {
        bail!("--sheet {}: is a folder; give a file name ending in .png", path.display());
    }
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    if !dir.is_dir() && dir != out {
        bail!("--sheet {}: the folder {} does not exist (create it first); nothing was rendered or written", path.display(), dir.display());
    }
    Ok(())
}

/// One camera's outputs as the contact sheet needs them (copied out of the frame, which the
/// renderer reuses).
struct SheetRow {
    /// Image width in pixels.
    width: u32,
    /// Image height in pixels.
    height: u32,
    /// RGB8, row-major.
    rgb: Vec<u8>,
    /// Distance from the camera along each pixel's ray (m; +∞ where nothing was hit).
    distance: Vec<f32>,
    /// Semantic class id per pixel.
    semantic: Vec<u16>,
    /// Instance id per pixel (0 = background).
    instance: Vec<u16>,
}

impl SheetRow {
    /// Copies a frame rendered with every output.
    fn of(frame: &render::Frame) -> Self {
        let n = (frame.width * frame.height) as usize;
        SheetRow {
            width: frame.width,
            height: frame.height,
            rgb: frame.rgb.clone(),
            distance: frame.depth.as_deref().map_or_else(|| vec![f32::INFINITY; n], |depth| ray_distances(&frame.camera.intrinsics, depth)),
            semantic: frame.semantic.clone().unwrap_or_else(|| vec![0; n]),
            instance: frame.instance.clone().unwrap_or_else(|| vec![0; n]),
        }
    }
}

/// Each pixel's distance from the camera along its ray, from the depth along the optical
/// axis and the lens (the pixel centre's ray): what a reader takes for "near". A fisheye's
/// depth falls to zero towards 90° off the axis whatever the distance, so the axis cosine
/// is kept at least 0.02 there; pixels the lens does not cover keep their |depth|.
fn ray_distances(intrinsics: &crate::scene::Intrinsics, depth: &[f32]) -> Vec<f32> {
    let w = intrinsics.width.max(1) as usize;
    depth
        .iter()
        .enumerate()
        .map(|(i, &z)| {
            let centre = glam::Vec2::new((i % w) as f32 + 0.5, (i / w) as f32 + 0.5);
            let cos = intrinsics.unproject(centre).map_or(1.0, |ray| (-ray.z).abs().max(0.02));
            z.abs() / cos
        })
        .collect()
}

/// The width of a `width × height` image scaled to `height_to` rows (rounded, at least 1).
fn scaled_width(width: u32, height: u32, height_to: u32) -> u32 {
    ((u64::from(width) * u64::from(height_to) + u64::from(height) / 2) / u64::from(height.max(1))).max(1) as u32
}

/// The contact sheet: one row per camera, top to bottom; columns RGB | depth | semantic |
/// instance ([`SHEET_COLUMNS`]). Every tile is its camera's image scaled to the tallest
/// camera's height (RGB and depth with a triangle filter, the masks by nearest pixel, so
/// that every mask colour is an id's); a column is as wide as the widest scaled tile, a
/// narrower tile centred in it on [`SHEET_PAD`] grey. Depth is shown as the distance along
/// each pixel's ray ([`ray_distances`]), colour-mapped on a log scale over the view's own
/// range ([`depth_range`]), the nearest surface brightest ([`depth_colour`]), black
/// where nothing was hit; semantic ids by a fixed palette ([`semantic_colour`]), instance
/// ids by a hash palette ([`instance_colour`]).
fn contact_sheet(rows: &[SheetRow]) -> RgbImage {
    use image::imageops::{resize, FilterType};
    let tile_h = rows.iter().map(|r| r.height).max().unwrap_or(1);
    let tile_w = rows.iter().map(|r| scaled_width(r.width, r.height, tile_h)).max().unwrap_or(1);
    let mut sheet = RgbImage::from_pixel(SHEET_COLUMNS * tile_w, tile_h * rows.len().max(1) as u32, SHEET_PAD);
    for (row, r) in rows.iter().enumerate() {
        let (w, h) = (r.width, r.height);
        let image = |pixels: Vec<u8>| RgbImage::from_raw(w, h, pixels).expect("w × h × 3 bytes");
        let (near, far) = depth_range(&r.distance);
        let tiles = [
            (image(r.rgb.clone()), FilterType::Triangle),
            (image(r.distance.iter().flat_map(|&d| depth_colour(d, near, far).0).collect()), FilterType::Triangle),
            (image(r.semantic.iter().flat_map(|&id| semantic_colour(id).0).collect()), FilterType::Nearest),
            (image(r.instance.iter().flat_map(|&id| instance_colour(id).0).collect()), FilterType::Nearest),
        ];
        let sw = scaled_width(w, h, tile_h);
        let y0 = row as u32 * tile_h;
        for (col, (tile, filter)) in tiles.into_iter().enumerate() {
            let tile = if (sw, tile_h) == (w, h) { tile } else { resize(&tile, sw, tile_h, filter) };
            let x0 = col as u32 * tile_w + (tile_w - sw) / 2;
            image::imageops::replace(&mut sheet, &tile, i64::from(x0), i64::from(y0));
        }
    }
    sheet
}

/// The range a view's depth colours span: the 2nd and 98th percentiles of its surfaces'
/// absolute distances (finite, positive values only), so that a few pixels do not squeeze
/// the rest of the view into one colour; (1, 1) when nothing was hit.
fn depth_range(depth: &[f32]) -> (f32, f32) {
    let mut hits: Vec<f32> = depth.iter().map(|d| d.abs()).filter(|d| d.is_finite() && *d > 0.0).collect();
    if hits.is_empty() {
        return (1.0, 1.0);
    }
    hits.sort_unstable_by(f32::total_cmp);
    let at = |q: f64| hits[((q * (hits.len() - 1) as f64).round() as usize).min(hits.len() - 1)];
    (at(0.02), at(0.98))
}

/// A distance's colour: its logarithm between the view's `near` and `far` (clamped to
/// them) mapped through an inferno-like ramp from dark purple (farthest) to pale yellow
/// (nearest); black where nothing was hit (+∞, NaN or 0). Negative values count by their
/// magnitude.
fn depth_colour(depth: f32, near: f32, far: f32) -> Rgb<u8> {
    let d = depth.abs();
    if !d.is_finite() || d <= 0.0 {
        return Rgb([0, 0, 0]);
    }
    let t = if far > near { ((far.ln() - d.ln()) / (far.ln() - near.ln())).clamp(0.0, 1.0) } else { 1.0 };
    // Control points of matplotlib's inferno at 0, 1/4, 1/2, 3/4, 1; the farthest surface
    // starts a tenth up the ramp so that it stays apart from the black of no surface.
    const RAMP: [[f32; 3]; 5] = [[0.0, 0.0, 4.0], [87.0, 16.0, 110.0], [188.0, 55.0, 84.0], [249.0, 142.0, 9.0], [252.0, 255.0, 164.0]];
    let x = (0.1 + 0.9 * t) * (RAMP.len() - 1) as f32;
    let i = (x.floor() as usize).min(RAMP.len() - 2);
    let f = x - i as f32;
    Rgb(std::array::from_fn(|c| (RAMP[i][c] + f * (RAMP[i + 1][c] - RAMP[i][c])).round() as u8))
}

/// A semantic class id's colour: a fixed palette, one colour per [`scene::SemanticClass`]
/// (background black); an id beyond the palette takes the hash palette.
fn semantic_colour(id: u16) -> Rgb<u8> {
    const PALETTE: [[u8; 3]; 27] = [
        [0, 0, 0],       // background
        [102, 102, 156], // wall
        [128, 64, 128],  // floor
        [70, 130, 180],  // ceiling
        [250, 170, 30],  // door
        [145, 230, 255], // window
        [190, 153, 153], // column
        [220, 220, 0],   // fixture
        [255, 255, 190], // light
        [220, 20, 60],   // sign
        [0, 130, 90],    // locker
        [140, 140, 140], // road
        [255, 255, 255], // lane marking
        [244, 35, 232],  // sidewalk
        [200, 120, 80],  // kerb
        [70, 70, 70],    // building
        [255, 120, 0],   // pole
        [107, 142, 35],  // vegetation
        [0, 60, 100],    // object
        [0, 255, 0],     // distractor
        [120, 40, 30],   // roof
        [160, 100, 200], // beam
        [80, 200, 120],  // stair
        [200, 200, 120], // railing
        [40, 180, 200],  // curtain wall
        [180, 110, 40],  // furniture
        [100, 100, 255], // proxy
    ];
    PALETTE.get(usize::from(id)).map_or_else(|| instance_colour(id), |c| Rgb(*c))
}

/// An instance id's colour: the id's bits mixed (a 32-bit integer hash) into a colour with
/// every channel at least 48, so that no instance looks like the background's black (id 0).
fn instance_colour(id: u16) -> Rgb<u8> {
    if id == 0 {
        return Rgb([0, 0, 0]);
    }
    let mut x = u32::from(id).wrapping_mul(0x9e37_79b9);
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    Rgb(std::array::from_fn(|c| 48 + (((x >> (8 * c)) & 0xff) % 208) as u8))
}

/// Encodes the sheet as an RGB8 PNG with the best compression (a figure kept in the
/// repository, written once).
fn encode_sheet(image: &RgbImage) -> std::io::Result<Vec<u8>> {
    use image::ImageEncoder;
    let mut buf = Vec::new();
    let encoder = image::codecs::png::PngEncoder::new_with_quality(&mut buf, image::codecs::png::CompressionType::Best, image::codecs::png::FilterType::Adaptive);
    encoder.write_image(image.as_raw(), image.width(), image.height(), image::ExtendedColorType::Rgb8).map_err(std::io::Error::other)?;
    Ok(buf)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiles_scale_to_the_common_height_and_keep_their_aspect() {
        assert_eq!(scaled_width(160, 120, 256), 341);
        assert_eq!(scaled_width(256, 256, 256), 256);
        assert_eq!(scaled_width(160, 120, 120), 160);
        let row = |w: u32, h: u32| SheetRow {
            width: w,
            height: h,
            rgb: vec![7; (3 * w * h) as usize],
            distance: (0..w * h).map(|i| 1.0 + i as f32).collect(),
            semantic: (0..w * h).map(|i| (i % 3) as u16).collect(),
            instance: (0..w * h).map(|i| (i % 5) as u16).collect(),
        };
        let sheet = contact_sheet(&[row(8, 6), row(4, 4)]);
        assert_eq!(sheet.dimensions(), (SHEET_COLUMNS * 8, 2 * 6));
        // The 4 × 4 camera scaled to 6 × 6, centred in its 8-wide columns on grey.
        assert_eq!(*sheet.get_pixel(0, 6), SHEET_PAD);
        assert_eq!(*sheet.get_pixel(1, 6), Rgb([7, 7, 7]));
        assert_eq!(*sheet.get_pixel(7, 6), SHEET_PAD);
        // The first row's first pixel: semantic id 0 and instance id 0 are black.
        assert_eq!(*sheet.get_pixel(16, 0), Rgb([0, 0, 0]));
        assert_eq!(*sheet.get_pixel(24, 0), Rgb([0, 0, 0]));
        assert_eq!(*sheet.get_pixel(17, 0), semantic_colour(1));
    }

    #[test]
    fn near_is_bright_and_nothing_is_black() {
        let lum = |c: Rgb<u8>| c.0.iter().map(|&v| u32::from(v)).sum::<u32>();
        let (near, far) = depth_range(&[2.0, f32::INFINITY, 8.0, -4.0]);
        assert_eq!((near, far), (2.0, 8.0));
        assert!(lum(depth_colour(2.0, near, far)) > lum(depth_colour(4.0, near, far)));
        assert!(lum(depth_colour(4.0, near, far)) > lum(depth_colour(8.0, near, far)));
        assert_eq!(depth_colour(-4.0, near, far), depth_colour(4.0, near, far));
        assert!(lum(depth_colour(8.0, near, far)) > 0);
        assert_eq!(depth_colour(f32::INFINITY, near, far), Rgb([0, 0, 0]));
        assert_eq!(depth_range(&[f32::INFINITY]), (1.0, 1.0));
    }

    #[test]
    fn palettes_tell_ids_apart() {
        let semantic: std::collections::HashSet<_> = (0..27).map(|id| semantic_colour(id).0).collect();
        assert_eq!(semantic.len(), 27);
        let instance: std::collections::HashSet<_> = (1..=200).map(|id| instance_colour(id).0).collect();
        assert_eq!(instance.len(), 200);
        assert!((1..=1000).all(|id| instance_colour(id).0.iter().all(|&c| c >= 48)));
        assert_eq!(instance_colour(0), Rgb([0, 0, 0]));
    }

    #[test]
    fn bad_sheet_paths_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("previews");
        assert!(check_sheet_path(&dir.path().join("sheet.png"), &out).is_ok());
        assert!(check_sheet_path(&out.join("sheet.png"), &out).is_ok(), "the preview folder is made by the command");
        let e = check_sheet_path(&dir.path().join("missing/sheet.png"), &out).unwrap_err().to_string();
        assert!(e.contains("does not exist") && e.contains("missing"), "{e}");
        assert!(check_sheet_path(&dir.path().join("sheet.jpg"), &out).unwrap_err().to_string().contains(".png"));
        std::fs::create_dir(dir.path().join("d.png")).unwrap();
        assert!(check_sheet_path(&dir.path().join("d.png"), &out).unwrap_err().to_string().contains("folder"));
        assert!(!dir.path().join("missing").exists() && !out.exists());
    }
}
