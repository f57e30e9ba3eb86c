//! The README's figure: `simgap previews SCENE --out DIR --sheet FILE.png` writes a contact
//! sheet (a row per camera: RGB | depth | semantic | instance) whose tiles hold what the
//! renderer wrote beside it; a sheet path in a folder that does not exist fails before
//! anything is written (the preview folder itself may hold it); and
//! `docs/figures/corridor.png` is the sheet of the command the README gives.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The command the README shows for its figure (run from the repository root).
const README_COMMAND: &str = "simgap previews scenes/office_corridor.toml --out out/previews --sheet docs/figures/corridor.png";

/// Rows the sheet shows by default, and its columns.
const ROWS: usize = 4;
const COLUMNS: u32 = 4;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn previews(out: &Path, sheet: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_simgap"))
        .arg("previews")
        .arg(repo().join("scenes/office_corridor.toml"))
        .arg("--out")
        .arg(out)
        .arg("--sheet")
        .arg(sheet)
        .env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .output()
        .expect("run simgap")
}

/// One row of the sheet: the camera and its image size, and its tiles' width on the sheet.
struct Row {
    camera: String,
    width: u32,
    height: u32,
    scaled: u32,
}

/// Where each row's tiles lie: (tile height, column width, the rows).
fn layout(scene: &simgap::scene::Scene) -> (u32, u32, Vec<Row>) {
    let cams: Vec<_> = scene.cameras.iter().take(ROWS).collect();
    let tile_h = cams.iter().map(|c| c.intrinsics.height).max().unwrap();
    let rows: Vec<Row> = cams
        .iter()
        .map(|c| {
            let (width, height) = (c.intrinsics.width, c.intrinsics.height);
            let scaled = ((u64::from(width) * u64::from(tile_h) + u64::from(height) / 2) / u64::from(height)) as u32;
            Row { camera: c.name.clone(), width, height, scaled }
        })
        .collect();
    let tile_w = rows.iter().map(|r| r.scaled).max().unwrap();
    (tile_h, tile_w, rows)
}

/// The colours of one tile (its own pixels, not the grey around a narrower tile).
fn tile_colours(sheet: &image::RgbImage, x0: u32, y0: u32, w: u32, h: u32) -> Vec<[u8; 3]> {
    (y0..y0 + h).flat_map(|y| (x0..x0 + w).map(move |x| (x, y))).map(|(x, y)| sheet.get_pixel(x, y).0).collect()
}

fn distinct_ids(path: &Path) -> usize {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).into_luma16();
    img.pixels().map(|p| p.0[0]).collect::<HashSet<_>>().len()
}

#[test]
fn the_sheet_shows_every_output_of_the_first_cameras() {
    let tmp = tempfile::tempdir().unwrap();
    let (out, sheet_path) = (tmp.path().join("previews"), tmp.path().join("sheet.png"));
    let run = previews(&out, &sheet_path);
    assert!(run.status.success(), "simgap previews failed: {}", String::from_utf8_lossy(&run.stderr));
    assert!(String::from_utf8_lossy(&run.stdout).contains(&*sheet_path.to_string_lossy()), "the sheet's path is not printed");

    let scene = simgap::scene::load(&repo().join("scenes/office_corridor.toml")).unwrap();
    let (tile_h, tile_w, rows) = layout(&scene);
    let sheet = image::open(&sheet_path).unwrap().into_rgb8();
    assert_eq!(sheet.dimensions(), (COLUMNS * tile_w, tile_h * rows.len() as u32), "columns × tile width, rows × tile height");
    // The shipped corridor has cameras of two aspects (4:3 fisheyes, a square pinhole), so
    // the layout's scaling and centring are exercised.
    assert!(rows.iter().any(|r| r.scaled < tile_w) && rows.iter().any(|r| r.scaled == tile_w));

    for (row, Row { camera, scaled: sw, .. }) in rows.iter().enumerate() {
        let y0 = row as u32 * tile_h;
        let x0 = |col: u32| col * tile_w + (tile_w - sw) / 2;
        let rgb = tile_colours(&sheet, x0(0), y0, *sw, tile_h);
        let depth = tile_colours(&sheet, x0(1), y0, *sw, tile_h);
        let semantic = tile_colours(&sheet, x0(2), y0, *sw, tile_h);
        let instance = tile_colours(&sheet, x0(3), y0, *sw, tile_h);
        for (name, tile) in [("RGB", &rgb), ("depth", &depth), ("semantic", &semantic), ("instance", &instance)] {
            let colours: HashSet<_> = tile.iter().collect();
            assert!(colours.len() > 2, "{camera}: the {name} tile is (nearly) uniform: {} colours", colours.len());
        }
        assert_ne!(depth, rgb, "{camera}: the depth tile repeats the RGB one");
        // The masks are scaled by nearest pixel and every tile here is scaled up (or kept),
        // so each id of the written mask shows as exactly one colour of its palette.
        let semantic_ids = distinct_ids(&out.join(format!("{camera}.semantic.png")));
        let instance_ids = distinct_ids(&out.join(format!("{camera}.instance.png")));
        assert_eq!(semantic.iter().collect::<HashSet<_>>().len(), semantic_ids, "{camera}: semantic colours ≠ classes in the mask");
        assert_eq!(instance.iter().collect::<HashSet<_>>().len(), instance_ids, "{camera}: instance colours ≠ instances in the mask");
        assert!(instance_ids > semantic_ids, "{camera}: fewer instances than classes");
    }

    // Near is bright: in the tile of a camera shown at its own size (the pinhole), the
    // nearest tenth of surface pixels (by the depth map written beside it) is brighter on
    // average than the farthest tenth.
    let (row, Row { camera, width: w, height: h, .. }) = rows.iter().enumerate().find(|(_, r)| r.scaled == r.width && r.height == tile_h).expect("a camera at the sheet's height");
    let (dw, dh, depth) = simgap::render::frame::read_depth_exr(&out.join(format!("{camera}.depth.exr"))).unwrap();
    assert_eq!((dw, dh), (*w, *h));
    let mut hits: Vec<(f32, u32, u32)> = (0..dh)
        .flat_map(|y| (0..dw).map(move |x| (x, y)))
        .filter_map(|(x, y)| {
            let d = depth[(y * dw + x) as usize];
            (d.is_finite() && d > 0.0).then_some((d, x, y))
        })
        .collect();
    hits.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (x0, y0) = (tile_w + (tile_w - w) / 2, row as u32 * tile_h);
    let brightness = |part: &[(f32, u32, u32)]| part.iter().map(|&(_, x, y)| sheet.get_pixel(x0 + x, y0 + y).0.iter().map(|&c| f64::from(c)).sum::<f64>()).sum::<f64>() / part.len() as f64;
    let tenth = hits.len() / 10;
    assert!(tenth > 100, "{camera}: too few surface pixels");
    let (near, far) = (brightness(&hits[..tenth]), brightness(&hits[hits.len() - tenth..]));
    assert!(near > far + 150.0, "{camera}: near surfaces not brighter than far ones ({near:.0} vs {far:.0})");

    // The README's figure is this command's sheet: same layout (regenerate it with the
    // README's command after changing the sheet or the scene's cameras).
    let readme = std::fs::read_to_string(repo().join("README.md")).unwrap();
    assert!(readme.contains(README_COMMAND), "README.md does not give the figure's command `{README_COMMAND}`");
    assert!(readme.contains("docs/figures/corridor.png"));
    let figure = image::open(repo().join("docs/figures/corridor.png")).expect("docs/figures/corridor.png").into_rgb8();
    assert_eq!(figure.dimensions(), sheet.dimensions(), "docs/figures/corridor.png is not the current sheet's layout");
}

#[test]
fn a_sheet_in_a_missing_folder_fails_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("previews");
    let sheet = tmp.path().join("no-such-folder").join("sheet.png");
    let run = previews(&out, &sheet);
    assert!(!run.status.success(), "a sheet in a missing folder was accepted");
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("--sheet") && err.contains("no-such-folder") && err.contains("does not exist"), "unclear error: {err}");
    assert!(!out.exists(), "the preview folder was created");
    assert!(!tmp.path().join("no-such-folder").exists(), "the sheet's folder was created");
    let left: Vec<_> = std::fs::read_dir(tmp.path()).unwrap().collect();
    assert!(left.is_empty(), "files were written: {left:?}");

    let run = previews(&out, &tmp.path().join("sheet.jpg"));
    assert!(!run.status.success() && String::from_utf8_lossy(&run.stderr).contains(".png"), "a .jpg sheet was accepted");
    assert!(!out.exists());

    // The preview folder itself may hold the sheet: the command makes it.
    let run = previews(&out, &out.join("sheet.png"));
    assert!(run.status.success(), "a sheet in the new preview folder failed: {}", String::from_utf8_lossy(&run.stderr));
    assert!(out.join("sheet.png").is_file() && out.join("report.md").is_file());
}
