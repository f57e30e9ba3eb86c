//! The workbench's photo-textured twin (`[render] fit`, a lever's `render.fit`) end to end
//! on a tiny walk. Its own test binary: its bake and renders would otherwise share the cores
//! with `tests/workbench.rs`, whose kill test reads a run's wall time.

use simgap::workbench::{self, experiment::Experiment};
use std::path::Path;

#[test]
fn a_lever_renders_the_twin_with_photo_textures_baked_from_the_reference_walk() {
    // `render = { fit = ["texture"] }`: the scene baked from the reference walk (flat colours
    // per place, red rising and blue falling along the walk, at the twin's 160×120) into
    // OUT/fit-texture/, and the lever's training set rendered from it: its renders take the
    // walk's colours place by place, where the hand-laid twin's do not.
    let tmp = tempfile::tempdir().unwrap();
    let real = tmp.path().join("real");
    for walk in ["ref", "query"] {
        std::fs::create_dir_all(real.join(walk)).unwrap();
        for i in 0..24u32 {
            let place = i / 2;
            image::RgbImage::from_pixel(160, 120, image::Rgb([20 + (place * 20) as u8, 120, 240 - (place * 20) as u8])).save(real.join(walk).join(format!("{i:07}.png"))).unwrap();
        }
    }
    let gt: String = std::iter::once("query,ref_matches\n".to_string()).chain((0..24).map(|q: i32| format!("query/{q:07}.png,{}\n", (q - 2..=q + 2).filter(|r| (0..24).contains(r)).map(|r| format!("ref/{r:07}.png")).collect::<Vec<_>>().join(" ")))).collect();
    std::fs::write(real.join("ground_truth.csv"), gt).unwrap();
    let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/office_corridor.toml");
    // The twin section's descriptor: a Lite0 of random weights (no ImageNet file needed).
    let m = simgap::model::build("efficientnet-lite0", 1000, simgap::model::InputSize { width: 64, height: 48 }, 5, &candle_core::Device::Cpu).unwrap();
    let weights = tmp.path().join("lite0.safetensors");
    m.params().save(&weights).unwrap();
    let text = |fit_main: &str, real_table: &str| {
        format!(
            "[experiment]\nname = \"photo\"\n[render]\nscene = \"{}\"\npose_set = \"places\"\nprofile = \"none\"\nper_class = 2\n{fit_main}[train]\nmodel = \"vil-micro\"\nsize = 32\nepochs = 1\n{real_table}[finetune]\nfractions = []\nfreeze = 1\nepochs = 1\nlr = 1e-3\n[twin]\npose_set = \"walk\"\nfit = [\"texture\"]\nweights = \"{}\"\nsize = [64, 48]\n[[levers]]\nname = \"photo\"\nrender = {{ fit = [\"texture\"] }}\n[[levers]]\nname = \"photo, 2 m tiles\"\nrender = {{ fit = [\"texture\"], texture_tile_m = 2.0 }}\n",
            scene.display(),
            weights.display()
        )
    };
    std::fs::write(tmp.path().join("exp.toml"), text("", &format!("[real]\ndata = \"{}\"\nplaces = 12\n", real.display()))).unwrap();
    let exp = Experiment::load(&tmp.path().join("exp.toml")).unwrap();
    let out = tmp.path().join("out");
    let r = workbench::run(&exp, &out, None, |_| {}).unwrap();
    let fitted = out.join("fit-texture/fitted.toml");
    assert!(simgap::scene::load(&fitted).unwrap().materials.iter().any(|m| m.photo));
    let run: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("render-lever-photo/data/run.json")).unwrap()).unwrap();
    assert!(run["scene"].as_str().unwrap().ends_with("fit-texture/fitted.toml"), "{}", run["scene"]);
    assert!(r.levers[0].runs[0].real_data.as_deref().unwrap().contains("photo textures"), "{:?}", r.levers[0].runs[0].real_data);
    assert!(r.comparison[0].real_data.as_deref() == Some("none"));
    // Mean red minus blue of a render set's first and last places.
    let red_minus_blue = |dir: &str, place: &str| {
        let folder = out.join(dir).join("data/images").join(place);
        let files: Vec<_> = std::fs::read_dir(&folder).unwrap().map(|e| e.unwrap().path()).collect();
        let mut sum = 0.0;
        for f in &files {
            let img = image::open(f).unwrap().to_rgb8();
            sum += img.pixels().filter(|p| p.0.iter().any(|&c| c > 10)).map(|p| f64::from(p.0[0]) - f64::from(p.0[2])).sum::<f64>() / img.pixels().filter(|p| p.0.iter().any(|&c| c > 10)).count() as f64;
        }
        sum / files.len() as f64
    };
    let (first, last) = (red_minus_blue("render-lever-photo", "place000"), red_minus_blue("render-lever-photo", "place011"));
    assert!(last - first > 60.0, "the photo twin's renders go from blue to red along the walk: {first:.1} → {last:.1}");
    let (plain_first, plain_last) = (red_minus_blue("render", "place000"), red_minus_blue("render", "place011"));
    assert!((plain_last - plain_first).abs() < 30.0, "the hand-laid twin's do not: {plain_first:.1} → {plain_last:.1}");
    // The twin section bakes the same walk again and scores the query walk on it.
    assert_eq!(r.twin.len(), 3);
    assert!(r.twin[2].scene.ends_with("twin/fit/fitted.toml"), "{}", r.twin[2].scene.display());
    assert_eq!(std::fs::read(out.join("twin/fit/photo-texture/atlas.json")).unwrap(), std::fs::read(out.join("fit-texture/photo-texture/atlas.json")).unwrap(), "one bake, deterministic");
    // `texture_tile_m`: the second lever's bake has 2 m tiles, in a folder of its own (the
    // first's keeps the default 4 m), and its renders come from it.
    let tile_m = |atlas: &Path| -> f64 { serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(atlas).unwrap()).unwrap()["tile_m"].as_f64().unwrap() };
    assert_eq!(tile_m(&out.join("fit-texture/photo-texture/atlas.json")), 4.0);
    let fine: Vec<_> = std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).filter(|n| n.starts_with("fit-texture-")).collect();
    let [fine] = &fine[..] else { panic!("one fit folder for 2 m tiles: {fine:?}") };
    assert_eq!(tile_m(&out.join(fine).join("photo-texture/atlas.json")), 2.0);
    let run: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("render-lever-photo--2-m-tiles/data/run.json")).unwrap()).unwrap();
    assert!(run["scene"].as_str().unwrap().ends_with(&format!("{fine}/fitted.toml")), "{}", run["scene"]);
    // A fit needs the reference walk.
    std::fs::write(tmp.path().join("no-real.toml"), text("fit = [\"texture\"]\n", "")).unwrap();
    let exp = Experiment::load(&tmp.path().join("no-real.toml")).unwrap();
    let e = workbench::run(&exp, &tmp.path().join("out2"), None, |_| {}).unwrap_err().to_string();
    assert!(e.contains("[render] fit") && e.contains("[real]"), "{e}");
    // A reference walk that is not there (a machine without the real data): the scene
    // renders as written, the main model and the lever alike, and the target says so.
    std::fs::write(tmp.path().join("absent.toml"), text("fit = [\"texture\"]\n", "[real]\ndata = \"/nonexistent/realdata\"\nplaces = 12\n")).unwrap();
    let exp = Experiment::load(&tmp.path().join("absent.toml")).unwrap();
    let out3 = tmp.path().join("out3");
    let r = workbench::run(&exp, &out3, None, |_| {}).unwrap();
    assert!(r.target.contains("no real data") && r.target.contains("`[render] fit` skipped"), "{}", r.target);
    assert!(!out3.join("fit-texture").exists() && r.before.is_none() && r.twin.is_empty());
    for dir in ["render", "render-lever-photo"].into_iter().filter(|d| out3.join(d).exists()) {
        let run: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out3.join(dir).join("data/run.json")).unwrap()).unwrap();
        assert!(run["scene"].as_str().unwrap().ends_with("scenes/office_corridor.toml"), "{dir}: {}", run["scene"]);
    }
    assert!(r.levers[0].runs[0].real_data.as_deref().is_none_or(|d| !d.contains("photo textures")), "{:?}", r.levers[0].runs[0].real_data);
    // The camera and the layout are not fitted there: refused on load, naming the lever
    // and the part.
    for part in ["camera", "layout"] {
        std::fs::write(tmp.path().join("searched.toml"), text("", "").replace("fit = [\"texture\"] }", &format!("fit = [\"{part}\", \"texture\"] }}"))).unwrap();
        let e = Experiment::load(&tmp.path().join("searched.toml")).unwrap_err().to_string();
        assert!(e.contains("lever `photo`: render.fit") && e.contains(&format!("`{part}` needs the descriptor's search")) && e.contains("simgap twin fit"), "{e}");
    }
}
