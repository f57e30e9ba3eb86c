//! IFC import: a wall with a door-sized opening written by the test (millimetre units)
//! meshes to its known dimensions, renders at the depth its placement gives and shows the
//! opening as a hole; an IfcOpenShell-written file per schema (IFC4, IFC2x3) with one
//! element per geometry kind meshes as IfcOpenShell meshes it; bad files (truncated,
//! another schema, dangling or looping references, absurd coordinates, too deep nesting)
//! fail with the file, the line and entity and the problem named; material names map to
//! scene materials; space pose sets follow the centre lines of a T corridor written by the
//! test; the shipped DigitalHub model reads with the counts its README lists, loads as a
//! scene, renders without holes, gives its corridor pose sets from its spaces and COCO
//! annotations that carry GlobalIds; an import warning is coloured only on a terminal.

mod common;
use common::*;
use simgap::scene::{ifc, SemanticClass};
use std::path::Path;

/// A 4 m × 0.2 m × 3 m wall (IFC x, y, z) centred on the origin in plan, with a 1 m × 2 m
/// opening through its middle from the floor up, styled orange; lengths in millimetres.
const WALL: &str = "ISO-10303-21;
HEADER;
FILE_DESCRIPTION(('ViewDefinition [CoordinationView]'),'2;1');
FILE_NAME('wall.ifc','2026-12-16T00:00:00',(''),(''),'simgap test','simgap test','');
FILE_SCHEMA(('IFC4'));
ENDSEC;
DATA;
#1=IFCPROJECT('0YvctVUKr0kugbFTf53O9L',$,'Test',$,$,$,$,(#20),#10);
#10=IFCUNITASSIGNMENT((#11));
#11=IFCSIUNIT(*,.LENGTHUNIT.,.MILLI.,.METRE.);
#20=IFCGEOMETRICREPRESENTATIONCONTEXT($,'Model',3,1.E-05,#21,$);
#21=IFCAXIS2PLACEMENT3D(#22,$,$);
#22=IFCCARTESIANPOINT((0.,0.,0.));
#40=IFCBUILDINGSTOREY('2FqdKk3kXCHhGX2ZaNo7oE',$,'Level 1',$,$,#41,$,$,.ELEMENT.,2500.);
#41=IFCLOCALPLACEMENT($,#21);
#50=IFCWALL('3vB2YO$MX4xv5uCqZZG05x',$,'Wall A',$,$,#51,#60,$,$);
#51=IFCLOCALPLACEMENT(#41,#21);
#60=IFCPRODUCTDEFINITIONSHAPE($,$,(#61));
#61=IFCSHAPEREPRESENTATION(#20,'Body','SweptSolid',(#62));
#62=IFCEXTRUDEDAREASOLID(#63,#21,#68,3000.);
#63=IFCRECTANGLEPROFILEDEF(.AREA.,$,#64,4000.,200.);
#64=IFCAXIS2PLACEMENT2D(#65,$);
#65=IFCCARTESIANPOINT((0.,0.));
#68=IFCDIRECTION((0.,0.,1.));
#70=IFCRELCONTAINEDINSPATIALSTRUCTURE('1Ykpz0A5X8kQ2bOc1mT2Ue',$,$,$,(#50),#40);
#80=IFCOPENINGELEMENT('0aB5uVq9T3EuQ4VqC0O8p1',$,'Opening',$,$,#81,#82,$,.OPENING.);
#81=IFCLOCALPLACEMENT(#51,#21);
#82=IFCPRODUCTDEFINITIONSHAPE($,$,(#83));
#83=IFCSHAPEREPRESENTATION(#20,'Body','SweptSolid',(#84));
#84=IFCEXTRUDEDAREASOLID(#85,#21,#68,2000.);
#85=IFCRECTANGLEPROFILEDEF(.AREA.,$,#64,1000.,400.);
#90=IFCRELVOIDSELEMENT('2b7Nq1aXv1OhV0n9l1tPq3',$,$,$,#50,#80);
#100=IFCSTYLEDITEM(#62,(#101),$);
#101=IFCSURFACESTYLE('Orange',.BOTH.,(#102));
#102=IFCSURFACESTYLERENDERING(#103,0.,$,$,$,$,$,$,.NOTDEFINED.);
#103=IFCCOLOURRGB($,1.,0.5,0.);
ENDSEC;
END-ISO-10303-21;
";

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn a_wall_meshes_to_its_dimensions_with_its_opening_cut() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "wall.ifc", WALL);
    let model = ifc::read(&path, &ifc::Filter::default()).unwrap();
    assert_eq!(model.info.schema, "IFC4");
    assert!((model.info.unit_scale - 0.001).abs() < 1e-12);
    assert_eq!(model.info.storeys, vec![ifc::Storey { name: "Level 1".into(), elevation_m: 2.5 }]);
    assert_eq!(model.products.len(), 1, "the opening is not rendered");
    let wall = &model.products[0];
    assert_eq!(wall.parts.len(), 1);
    let mesh = &wall.parts[0].mesh;
    // Its surface style: sRGB (1, 0.5, 0) is linear (1, 0.214, 0), opaque.
    let style = wall.parts[0].style.expect("the styled item's colour");
    assert!((style.color - glam::Vec3::new(1.0, 0.214_041, 0.0)).abs().max_element() < 1e-4 && style.opacity == 1.0, "{style:?}");
    let glassy = write(dir.path(), "glassy.ifc", &WALL.replace("IFCSURFACESTYLERENDERING(#103,0.,", "IFCSURFACESTYLERENDERING(#103,0.75,"));
    let glassy = ifc::read(&glassy, &ifc::Filter::default()).unwrap();
    assert_eq!(glassy.products[0].parts[0].style.unwrap().opacity, 0.25, "1 − Transparency");
    assert_eq!((wall.ifc_class.as_str(), wall.global_id.as_str(), wall.name.as_str(), wall.class), ("IfcWall", "3vB2YO$MX4xv5uCqZZG05x", "Wall A", SemanticClass::Wall));
    assert_eq!(wall.storey.as_deref(), Some("Level 1"));
    // Scene frame: IFC (x, y, z) → (x, z, −y), metres.
    let (lo, hi) = mesh.positions.iter().fold((glam::Vec3::splat(f32::MAX), glam::Vec3::splat(f32::MIN)), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
    for (got, want) in [(lo, [-2.0, 0.0, -0.1]), (hi, [2.0, 3.0, 0.1])] {
        assert!((got - glam::Vec3::from(want)).abs().max_element() < 1e-4, "bounds {lo} .. {hi}");
    }
    // The opening removes 1 m × 2 m of each face: the faces facing ±z (scene) cover
    // 4 × 3 − 1 × 2 = 10 m² each.
    let area: f32 = mesh.indices.chunks_exact(3).map(|t| {
        let (a, b, c) = (mesh.positions[t[0] as usize], mesh.positions[t[1] as usize], mesh.positions[t[2] as usize]);
        let n = (b - a).cross(c - a);
        if n.normalize().z.abs() > 0.99 { n.length() / 2.0 } else { 0.0 }
    }).sum();
    assert!((area - 20.0).abs() < 1e-3, "front and back faces {area} m²");
}

#[test]
fn renders_at_the_depth_its_placement_gives_with_the_opening_open() {
    let scene = TempScene::new(
        r#"
[scene]
name = "ifc-wall"
default_camera = "upper"

[[ifc]]
path = "wall.ifc"

[[lights]]
kind = "ambient"
illuminance = 100

[[cameras]]
name = "upper"
model = "pinhole"
resolution = [64, 48]
hfov_deg = 40
position = [0.0, 2.5, 5.0]

[[cameras]]
name = "through"
model = "pinhole"
resolution = [64, 48]
hfov_deg = 10
position = [0.0, 1.0, 5.0]
"#,
    );
    write(scene.dir.path(), "wall.ifc", WALL);
    let s = scene.load();
    assert_eq!(s.elements.len(), 1);
    assert!(s.elements[0].name.contains("IfcWall#50 3vB2YO$MX4xv5uCqZZG05x"), "{}", s.elements[0].name);
    let mut r = renderer(&s);
    // Above the opening: the wall's front face, 5 − 0.1 m away, wall class.
    let f = render_camera(&mut r, &s, "upper");
    let centre = idx(&f, (32, 24));
    let depth = f.depth.as_ref().unwrap()[centre];
    assert!((depth - 4.9).abs() < 0.01, "depth {depth}");
    assert_eq!(f.semantic.as_ref().unwrap()[centre], SemanticClass::Wall.id());
    // In the file's orange, not the class's default grey.
    let px = &f.rgb[centre * 3..centre * 3 + 3];
    assert!(px[0] > 20 && px[0] as f32 > 1.5 * px[1] as f32 && px[1] > px[2], "{px:?}");
    // Through the opening (a 10° view at 1 m height sees only the hole): nothing is hit.
    let f = render_camera(&mut r, &s, "through");
    assert!(f.semantic.as_ref().unwrap().iter().all(|&c| c == SemanticClass::Background.id()), "the opening is not cut");
}

/// The storey's placement #41 at the end of a chain of 600 placements, each relative to
/// the next.
fn deep_placements() -> String {
    let mut lines = vec!["#41=IFCLOCALPLACEMENT(#1000,#21);".to_string()];
    for i in 0..600 {
        let rel = if i == 599 { "$".to_string() } else { format!("#{}", 1001 + i) };
        lines.push(format!("#{}=IFCLOCALPLACEMENT({rel},#21);", 1000 + i));
    }
    lines.join("\n")
}

#[test]
fn bad_files_name_the_file_and_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        ("truncated.ifc", WALL[..WALL.len() / 2].to_string(), "truncated"),
        ("schema.ifc", WALL.replace("FILE_SCHEMA(('IFC4'))", "FILE_SCHEMA(('IFC9'))"), "schema `IFC9`"),
        ("notstep.ifc", "solid cube\nendsolid\n".to_string(), "not an IFC STEP file"),
        ("twice.ifc", WALL.replace("#65=IFCCARTESIANPOINT((0.,0.));", "#65=IFCCARTESIANPOINT((0.,0.));\n#22=IFCCARTESIANPOINT((1.,0.,0.));"), "#22 is defined twice"),
        ("empty.ifc", "ISO-10303-21;\nHEADER;\nFILE_SCHEMA(('IFC4'));\nENDSEC;\nDATA;\nENDSEC;\nEND-ISO-10303-21;\n".to_string(), "no entities"),
        ("missing.ifc", WALL.replace("#62=IFCEXTRUDEDAREASOLID(#63,", "#62=IFCEXTRUDEDAREASOLID(#999,"), "line 20, entity #62 (IfcExtrudedAreaSolid): refers to #999, which the file does not define"),
        ("cycle.ifc", WALL.replace("#51=IFCLOCALPLACEMENT(#41,#21);", "#51=IFCLOCALPLACEMENT(#81,#21);"), "reference cycle"),
        ("absurd.ifc", WALL.replace("#65=IFCCARTESIANPOINT((0.,0.));", "#65=IFCCARTESIANPOINT((0.,1.E15));"), "entity #65 (IfcCartesianPoint): coordinate 1000000000000000 is not finite"),
        ("infinite.ifc", WALL.replace("#65=IFCCARTESIANPOINT((0.,0.));", "#65=IFCCARTESIANPOINT((0.,1.E400));"), "entity #65"),
        ("deep.ifc", WALL.replace("#41=IFCLOCALPLACEMENT($,#21);", &deep_placements()), "nest deeper than 512"),
    ];
    for (name, text, want) in cases {
        let path = write(dir.path(), name, &text);
        let err = ifc::read(&path, &ifc::Filter::default()).expect_err(name).to_string();
        assert!(err.contains(name) && err.contains(want), "{name}: {err}");
    }
    let gz = dir.path().join("corrupt.ifc.gz");
    std::fs::write(&gz, [0x1f, 0x8b, 8, 0, 1, 2, 3]).unwrap();
    let err = ifc::read(&gz, &ifc::Filter::default()).unwrap_err().to_string();
    assert!(err.contains("corrupt gzip"), "{err}");
    let wall = write(dir.path(), "wall.ifc", WALL);
    let err = ifc::read(&wall, &ifc::Filter { storeys: vec!["Roof".into()], skip: vec![], only: vec![] }).unwrap_err().to_string();
    assert!(err.contains("no storey `Roof`") && err.contains("Level 1"), "{err}");
    assert!(ifc::read(&wall, &ifc::Filter { storeys: vec![], skip: vec!["IfcWall".into()], only: vec![] }).unwrap().products.is_empty());
}

#[test]
fn the_shipped_digitalhub_model_reads_as_its_readme_counts() {
    let path = scenes_dir().join("digitalhub/FM_ARC_DigitalHub_v1.ifc.gz");
    let model = ifc::read(&path, &ifc::Filter::default()).unwrap();
    let info = &model.info;
    assert_eq!(info.schema, "IFC4");
    let names: Vec<(&str, f64)> = info.storeys.iter().map(|s| (s.name.as_str(), (s.elevation_m * 100.0).round() / 100.0)).collect();
    assert_eq!(names, [("B01_OKRD", -3.37), ("E00_OKRD", -0.15), ("E01_OKRD", 3.75)]);
    for (class, n) in [("IfcWall", 178), ("IfcSlab", 24), ("IfcDoor", 70), ("IfcWindow", 47), ("IfcColumn", 62), ("IfcStair", 5)] {
        assert_eq!(info.products.get(class), Some(&n), "{class}");
    }
    assert_eq!(info.spaces.len(), 64);
    let flur = info.spaces.iter().find(|s| s.long_name == "Flur - OG").expect("the upper corridor");
    assert_eq!(flur.storey.as_deref(), Some("E01_OKRD"));
    assert!((flur.area_m2.unwrap() - 286.7).abs() < 0.5, "{:?}", flur.area_m2);
    let walls = model.products.iter().filter(|p| p.ifc_class == "IfcWall").count();
    assert_eq!(walls, 178, "every wall meshes");
    assert!(model.products.iter().all(|p| p.global_id.len() == 22), "every element carries its GlobalId");
}

#[test]
fn the_digitalhub_scene_renders_a_corridor() {
    let s = simgap::scene::load(&scenes_dir().join("digitalhub.toml")).unwrap();
    let f = render_camera(&mut renderer(&s), &s, "corridor");
    let sem = f.semantic.as_ref().unwrap();
    let share = |c: SemanticClass| sem.iter().filter(|&&v| v == c.id()).count() as f32 / sem.len() as f32;
    // Walls on both sides, the floor below, doors along it.
    assert!(share(SemanticClass::Wall) > 0.3 && share(SemanticClass::Floor) > 0.05 && share(SemanticClass::Door) > 0.01, "wall {} floor {} door {}", share(SemanticClass::Wall), share(SemanticClass::Floor), share(SemanticClass::Door));
}

#[test]
fn a_training_set_from_the_digitalhub_traces_pixels_to_globalids() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("ds");
    let scene = scenes_dir().join("digitalhub.toml");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_simgap"))
        .args(["render", scene.to_str().unwrap(), "--poses", "corridor", "--per-class", "1", "--size", "64x48", "--with", "masks,coco", "--out", dir.to_str().unwrap()])
        .env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .output()
        .unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let table: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(dir.join("instances.json")).unwrap()).unwrap();
    let by_id: std::collections::HashMap<u64, &serde_json::Value> = table.iter().map(|e| (e["id"].as_u64().unwrap(), e)).collect();
    let (mut seen, mut holes) = (0, 0);
    for entry in std::fs::read_dir(dir.join("masks")).unwrap().flat_map(|d| std::fs::read_dir(d.unwrap().path()).unwrap()) {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        let Some(key) = name.strip_suffix(".instance.png") else { continue };
        let inst = image::open(&path).unwrap().into_luma16();
        let sem = image::open(path.with_file_name(format!("{key}.semantic.png"))).unwrap().into_luma16();
        for (i, s) in inst.pixels().zip(sem.pixels()) {
            if i.0[0] == 0 {
                holes += usize::from(s.0[0] == SemanticClass::Background.id());
                continue;
            }
            // Every instance id of the mask is in the table, with the class the semantic mask
            // shows, and names an IFC element by its 22-character GlobalId.
            let e = by_id.get(&u64::from(i.0[0])).expect("the instance is in the table");
            assert_eq!(e["class_id"].as_u64().unwrap(), u64::from(s.0[0]));
            let global_id = e["name"].as_str().unwrap().rsplit(' ').next().unwrap();
            assert_eq!(global_id.len(), 22, "{}", e["name"]);
            seen += 1;
        }
    }
    assert!(seen > 1000, "{seen} labelled pixels");
    // The COCO annotations carry each instance's element name and its GlobalId.
    let mut annotated = 0;
    for split in ["train", "val", "test"] {
        let coco: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join(format!("coco/instances_{split}.json"))).unwrap()).unwrap();
        for a in coco["annotations"].as_array().unwrap() {
            let e = by_id[&a["instance_id"].as_u64().unwrap()];
            let name = e["name"].as_str().unwrap();
            assert_eq!(a["element"].as_str().unwrap(), name);
            assert_eq!(a["category_id"], e["class_id"]);
            let global_id = a["ifc_global_id"].as_str().unwrap_or_else(|| panic!("{name}: no ifc_global_id"));
            assert!(global_id.len() == 22 && name.ends_with(&format!(" {global_id}")), "{name}: {global_id}");
            annotated += 1;
        }
    }
    assert!(annotated > 21 * 5, "{annotated} annotations over 21 corridor frames");
    // Inside the building every ray hits something: no hole in walls, floors or ceilings
    // (and the ground floor is there to see over the gallery's railing).
    assert_eq!(holes, 0, "{holes} pixels see through the building");
}

#[test]
fn lamps_follow_the_corridor_spaces() {
    let s = simgap::scene::load(&scenes_dir().join("digitalhub.toml")).unwrap();
    let lamps: Vec<glam::Vec3> = s.lights.iter().filter_map(|l| match l {
        simgap::scene::Light::Point { position, .. } => Some(*position),
        _ => None,
    }).collect();
    // `Flur - OG`: 286.7 m² of 1.2 m corridors round a central hall, lamps 3 m apart.
    assert!((25..=60).contains(&lamps.len()), "{} lamps", lamps.len());
    let model = ifc::read(&scenes_dir().join("digitalhub/FM_ARC_DigitalHub_v1.ifc.gz"), &ifc::Filter { storeys: vec!["E01_OKRD".into()], skip: vec![], only: vec![] }).unwrap();
    let flur = model.info.spaces.iter().find(|s| s.long_name == "Flur - OG").unwrap();
    let ceiling = flur.ceiling_m.unwrap() as f32;
    for (i, a) in lamps.iter().enumerate() {
        assert!((a.y - (ceiling - 0.1)).abs() < 1e-4, "lamp {a} under the ceiling at {ceiling}");
        for b in &lamps[i + 1..] {
            assert!(a.distance(*b) >= 3.0 - 1e-4, "lamps {a} and {b} closer than the spacing");
        }
    }
    // The north corridor (centre line z ≈ −20.3, 1.2 m wide) gets lamps on its centre line
    // where it runs between rooms (x < 21 and x > 50; between, the space opens into a hall).
    let on_line = lamps.iter().filter(|p| (p.z + 20.3).abs() < 0.05 && !(21.0..50.0).contains(&p.x)).count();
    assert!(on_line >= 6, "{on_line} lamps on the corridor's centre line");
    // A pattern no space matches is an error naming the field.
    let t = TempScene::new(&std::fs::read_to_string(scenes_dir().join("digitalhub.toml")).unwrap().replace("spaces = \"Flur*\"", "spaces = \"Hallway*\"").replace("digitalhub/FM_ARC", &format!("{}/digitalhub/FM_ARC", scenes_dir().display())));
    let err = simgap::scene::load(&t.path).unwrap_err().to_string();
    assert!(err.contains("ifc[0].lamps.spaces") && err.contains("Hallway*"), "{err}");
}

#[test]
fn light_fixtures_become_lamps() {
    // A 0.6 m square, 0.1 m thick fixture 2.8 m up, 2 m in front of the wall (IFC −y).
    let lamp = "#110=IFCLIGHTFIXTURE('1LgtFxt0000000000000aa',$,'Lamp',$,$,#111,#112,$,$);
#111=IFCLOCALPLACEMENT(#41,#113);
#113=IFCAXIS2PLACEMENT3D(#114,$,$);
#114=IFCCARTESIANPOINT((0.,-2000.,2800.));
#112=IFCPRODUCTDEFINITIONSHAPE($,$,(#115));
#115=IFCSHAPEREPRESENTATION(#20,'Body','SweptSolid',(#116));
#116=IFCEXTRUDEDAREASOLID(#117,#21,#68,100.);
#117=IFCRECTANGLEPROFILEDEF(.AREA.,$,#64,600.,600.);
ENDSEC;";
    let toml = |extra: &str| format!("[scene]\nname = \"lamp\"\n\n[[ifc]]\npath = \"lamp.ifc\"\n{extra}\n\n[[cameras]]\nname = \"c\"\nresolution = [16, 16]\nhfov_deg = 60\nposition = [0.0, 1.5, 5.0]\n");
    let t = TempScene::new(&toml(""));
    write(t.dir.path(), "lamp.ifc", &WALL.replacen("ENDSEC;\nEND-ISO", &format!("{lamp}\nEND-ISO"), 1));
    let s = t.load();
    assert!(s.elements.iter().any(|e| e.class == SemanticClass::Light && e.name.contains("1LgtFxt0000000000000aa")));
    let lamps: Vec<_> = s.lights.iter().filter_map(|l| match l {
        simgap::scene::Light::Point { position, intensity, .. } => Some((*position, *intensity)),
        _ => None,
    }).collect();
    assert_eq!(lamps.len(), 1);
    assert!((lamps[0].0 - glam::Vec3::new(0.0, 2.75, 2.0)).abs().max_element() < 1e-4 && lamps[0].1 == 300.0, "{lamps:?}");
    let t = TempScene::new(&toml("fixture_intensity = 0"));
    write(t.dir.path(), "lamp.ifc", &WALL.replacen("ENDSEC;\nEND-ISO", &format!("{lamp}\nEND-ISO"), 1));
    assert!(t.load().lights.iter().all(|l| !matches!(l, simgap::scene::Light::Point { .. })), "fixture_intensity = 0 adds none");
}

/// A T-shaped corridor space, `Flur - Test` (number `1-01`): a 12 m × 2 m bar along IFC x
/// with a 2 m wide stem from its middle to y = 8 m, 2.8 m high, on a 0.2 m floor slab whose
/// top is at 0 and which has a void under the bar's last 2.5 m (x 9.5–12 m). In the scene
/// (IFC y → −z) the junction is at (6, −1).
fn t_corridor() -> String {
    let head = &WALL[..WALL.find("#50=").unwrap()];
    format!("{head}#200=IFCSPACE('0Spc0000000000000000aa',$,'1-01',$,$,#201,#202,'Flur - Test',.ELEMENT.,.INTERNAL.,$);
#201=IFCLOCALPLACEMENT(#41,#21);
#202=IFCPRODUCTDEFINITIONSHAPE($,$,(#203));
#203=IFCSHAPEREPRESENTATION(#20,'Body','SweptSolid',(#204));
#204=IFCEXTRUDEDAREASOLID(#205,#21,#68,2800.);
#68=IFCDIRECTION((0.,0.,1.));
#64=IFCAXIS2PLACEMENT2D(#65,$);
#65=IFCCARTESIANPOINT((0.,0.));
#205=IFCARBITRARYCLOSEDPROFILEDEF(.AREA.,$,#206);
#206=IFCPOLYLINE((#210,#211,#212,#213,#214,#215,#216,#217,#210));
#210=IFCCARTESIANPOINT((0.,0.));
#211=IFCCARTESIANPOINT((12000.,0.));
#212=IFCCARTESIANPOINT((12000.,2000.));
#213=IFCCARTESIANPOINT((7000.,2000.));
#214=IFCCARTESIANPOINT((7000.,8000.));
#215=IFCCARTESIANPOINT((5000.,8000.));
#216=IFCCARTESIANPOINT((5000.,2000.));
#217=IFCCARTESIANPOINT((0.,2000.));
#220=IFCRELAGGREGATES('1Agg000000000000000000',$,$,$,#40,(#200));
#300=IFCSLAB('0Slb0000000000000000aa',$,'Floor',$,$,#301,#302,$,.FLOOR.);
#301=IFCLOCALPLACEMENT(#41,#303);
#303=IFCAXIS2PLACEMENT3D(#304,$,$);
#304=IFCCARTESIANPOINT((6000.,4000.,-200.));
#302=IFCPRODUCTDEFINITIONSHAPE($,$,(#305));
#305=IFCSHAPEREPRESENTATION(#20,'Body','SweptSolid',(#306));
#306=IFCEXTRUDEDAREASOLID(#307,#21,#68,200.);
#307=IFCRECTANGLEPROFILEDEF(.AREA.,$,#64,14000.,10000.);
#310=IFCRELCONTAINEDINSPATIALSTRUCTURE('2Cnt000000000000000000',$,$,$,(#300),#40);
#320=IFCOPENINGELEMENT('0Opn0000000000000000bb',$,'Void',$,$,#321,#322,$,.OPENING.);
#321=IFCLOCALPLACEMENT(#41,#323);
#323=IFCAXIS2PLACEMENT3D(#324,$,$);
#324=IFCCARTESIANPOINT((10750.,1000.,-500.));
#322=IFCPRODUCTDEFINITIONSHAPE($,$,(#325));
#325=IFCSHAPEREPRESENTATION(#20,'Body','SweptSolid',(#326));
#326=IFCEXTRUDEDAREASOLID(#327,#21,#68,1000.);
#327=IFCRECTANGLEPROFILEDEF(.AREA.,$,#64,2500.,3000.);
#330=IFCRELVOIDSELEMENT('3Vds000000000000000000',$,$,$,#300,#320);
ENDSEC;
END-ISO-10303-21;
")
}

/// The scene around [`t_corridor`] with `pose_sets` appended.
fn t_scene(pose_sets: &str) -> TempScene {
    let t = TempScene::new(&format!("[scene]\nname = \"t\"\n\n[[ifc]]\npath = \"t.ifc\"\n\n[[cameras]]\nname = \"c\"\nresolution = [16, 16]\nhfov_deg = 60\nposition = [1.0, 1.5, -1.0]\n\n{pose_sets}"));
    write(t.dir.path(), "t.ifc", &t_corridor());
    t
}

#[test]
fn space_pose_sets_follow_the_centre_lines_of_an_ifc_corridor() {
    use simgap::dataset::poses::PoseSetKind;
    let t = t_scene(
        "[[pose_sets]]\nname = \"places\"\nkind = \"space\"\nspace = \"Flur*\"\nclasses = \"places\"\nplace_length = 2.0\nper_class = 4\nheight = 1.5\nlateral = [-0.2, 0.2]\nswing_deg = 0\n\n\
         [[pose_sets]]\nname = \"views\"\nkind = \"space\"\nspace = \"1-01\"\nclasses = \"views\"\nper_class = 60\nheight = [1.2, 1.8]\n\n\
         [[pose_sets]]\nname = \"junctions\"\nkind = \"space\"\nspace = \"Flur - Test\"\nclasses = \"junctions\"\nper_class = 20\nradius = 0.5\nheight = 1.6\n",
    );
    let config = simgap::dataset::config::load(&t.path).unwrap();
    let scene = t.load();
    let collider = simgap::dataset::collide::Collider::new(&scene);
    let PoseSetKind::Space(spec) = &config.pose_sets[0].kind else { panic!("a space pose set") };
    // The medial axis of the T less the void: one junction of three lines at (6, −1); the
    // stem's line ends a clearance (1 m) short of its end at z = −8; the bar's right arm
    // stops 1 m short of the void at x = 9.5 (not at 11, where the space ends).
    assert_eq!(spec.junctions.len(), 1, "{:?}", spec.junctions);
    assert_eq!(spec.junctions[0].degree, 3);
    assert!(spec.junctions[0].at.distance(glam::Vec2::new(6.0, -1.0)) < 0.3, "{:?}", spec.junctions[0]);
    assert_eq!(spec.lines.len(), 3);
    let points: Vec<glam::Vec2> = spec.lines.iter().flat_map(|l| l.points.clone()).collect();
    let max_x = points.iter().map(|p| p.x).fold(f32::MIN, f32::max);
    let min_x = points.iter().map(|p| p.x).fold(f32::MAX, f32::min);
    let min_z = points.iter().map(|p| p.y).fold(f32::MAX, f32::min);
    assert!((max_x - 8.5).abs() < 0.3, "right arm ends at x = {max_x}");
    assert!((min_x - 1.0).abs() < 0.3, "left arm ends at x = {min_x}");
    assert!((min_z + 7.0).abs() < 0.3, "stem ends at z = {min_z}");
    let total: f32 = spec.lines.iter().map(|l| l.length()).sum();
    assert!((total - 13.5).abs() < 0.8, "{total} m of centre line");
    let distance_to_lines = |p: glam::Vec2| {
        spec.lines.iter().flat_map(|l| l.points.windows(2).map(|w| {
            let (a, b) = (w[0], w[1]);
            let t = ((p - a).dot(b - a) / (b - a).length_squared()).clamp(0.0, 1.0);
            p.distance(a + (b - a) * t)
        })).fold(f32::MAX, f32::min)
    };
    // Places: on the lines within the lateral offset, 1.5 m above the floor, each place's
    // frames together, every frame level and heading along its line.
    let places = &config.pose_sets[0];
    assert!(places.classes().len() >= 6, "{:?}", places.classes());
    for i in 0..places.len() {
        let f = places.frame(7, i, &collider).unwrap();
        let p = glam::Vec2::new(f.pose.position.x, f.pose.position.z);
        assert!(distance_to_lines(p) <= 0.21, "frame {i} at {p} is {} m off the centre lines", distance_to_lines(p));
        assert!((f.pose.position.y - 1.5).abs() < 1e-4, "height {}", f.pose.position.y);
        assert_eq!(f.class_index, (i / 4) as usize);
        assert_eq!(f, places.frame(7, i, &collider).unwrap(), "frame {i} depends on (seed, i) only");
    }
    // Views: inside the footprint, never over the void, heights drawn in range.
    let views = &config.pose_sets[1];
    assert_eq!(views.classes(), vec!["Flur - Test".to_string()]);
    for i in 0..views.len() {
        let p = views.frame(7, i, &collider).unwrap().pose.position;
        let in_bar = (0.0..=12.0).contains(&p.x) && (-2.0..=0.0).contains(&p.z);
        let in_stem = (5.0..=7.0).contains(&p.x) && (-8.0..=-2.0).contains(&p.z);
        assert!(in_bar || in_stem, "view {i} at {p} outside the space");
        assert!(p.x < 9.5, "view {i} at {p} over the void");
        assert!((1.2..=1.8).contains(&p.y), "{p}");
    }
    // Junction views: within the radius of the junction.
    let junctions = &config.pose_sets[2];
    assert_eq!(junctions.classes(), vec!["junction0".to_string()]);
    for i in 0..junctions.len() {
        let p = junctions.frame(7, i, &collider).unwrap().pose.position;
        assert!(glam::Vec2::new(p.x, p.z).distance(spec.junctions[0].at) <= 0.5 + 1e-4, "{p}");
    }
}

#[test]
fn junctions_where_corridor_spaces_meet() {
    // The T as two spaces: the bar `Flur A` and the stem `Flur B`, sharing the edge
    // x 5–7 m at IFC y = 2 m. Matched together (`Flur*`) their footprints join and the
    // junction is where the stem's centre line meets the bar's; each alone has none.
    let two = t_corridor()
        .replace("'1-01',$,$,#201,#202,'Flur - Test'", "'1-01',$,$,#201,#202,'Flur A'")
        .replace("(#210,#211,#212,#213,#214,#215,#216,#217,#210)", "(#210,#211,#212,#217,#210)")
        .replace("#220=IFCRELAGGREGATES('1Agg000000000000000000',$,$,$,#40,(#200));", "#220=IFCRELAGGREGATES('1Agg000000000000000000',$,$,$,#40,(#200,#230));
#230=IFCSPACE('0Spc0000000000000000bb',$,'1-02',$,$,#201,#231,'Flur B',.ELEMENT.,.INTERNAL.,$);
#231=IFCPRODUCTDEFINITIONSHAPE($,$,(#232));
#232=IFCSHAPEREPRESENTATION(#20,'Body','SweptSolid',(#233));
#233=IFCEXTRUDEDAREASOLID(#234,#21,#68,2800.);
#234=IFCARBITRARYCLOSEDPROFILEDEF(.AREA.,$,#235);
#235=IFCPOLYLINE((#216,#213,#214,#215,#216));");
    let set = |space: &str| format!("[[pose_sets]]\nname = \"j\"\nkind = \"space\"\nspace = \"{space}\"\nclasses = \"junctions\"\nper_class = 1\n");
    let t = t_scene(&set("Flur*"));
    write(t.dir.path(), "t.ifc", &two);
    let config = simgap::dataset::config::load(&t.path).unwrap();
    let simgap::dataset::poses::PoseSetKind::Space(spec) = &config.pose_sets[0].kind else { panic!() };
    assert_eq!(spec.areas.len(), 2);
    assert_eq!(spec.junctions.len(), 1, "{:?}", spec.junctions);
    assert!(spec.junctions[0].at.distance(glam::Vec2::new(6.0, -1.0)) < 0.3, "{:?}", spec.junctions[0]);
    for alone in ["Flur A", "Flur B"] {
        let t = t_scene(&set(alone));
        write(t.dir.path(), "t.ifc", &two);
        let e = simgap::dataset::config::load(&t.path).unwrap_err().to_string();
        assert!(e.contains("no junction"), "{alone}: {e}");
    }
}

#[test]
fn space_pose_sets_report_bad_input() {
    let err = |sets: &str| simgap::dataset::config::load(&t_scene(sets).path).unwrap_err().to_string();
    let e = err("[[pose_sets]]\nname = \"x\"\nkind = \"space\"\nspace = \"Hallway*\"\nclasses = \"places\"\nper_class = 1\n");
    assert!(e.contains("pose_sets[0].space") && e.contains("Hallway*") && e.contains("Flur - Test"), "{e}");
    let e = err("[[pose_sets]]\nname = \"x\"\nkind = \"space\"\nspace = \"Flur*\"\nclasses = \"places\"\nplace_length = -1\nper_class = 1\n");
    assert!(e.contains("pose_sets[0].place_length"), "{e}");
    let e = err("[[pose_sets]]\nname = \"x\"\nkind = \"space\"\nspace = \"Flur*\"\nifc = 3\nclasses = \"views\"\nper_class = 1\n");
    assert!(e.contains("pose_sets[0].ifc") && e.contains("no [[ifc]] element 3"), "{e}");
    let e = err("[[pose_sets]]\nname = \"x\"\nkind = \"space\"\nspace = \"*\"\nstoreys = [\"Roof\"]\nclasses = \"views\"\nper_class = 1\n");
    assert!(e.contains("pose_sets[0].storeys") && e.contains("Roof"), "{e}");
    // A straight corridor has no junction.
    let t = TempScene::new("[scene]\nname = \"w\"\n\n[[ifc]]\npath = \"w.ifc\"\n\n[[pose_sets]]\nname = \"x\"\nkind = \"space\"\nspace = \"*\"\nclasses = \"junctions\"\nper_class = 1\n");
    write(t.dir.path(), "w.ifc", &t_corridor().replace("#213=IFCCARTESIANPOINT((7000.,2000.));", "#213=IFCCARTESIANPOINT((7000.,2000.));\n").replace("(#210,#211,#212,#213,#214,#215,#216,#217,#210)", "(#210,#211,#212,#217,#210)"));
    let e = simgap::dataset::config::load(&t.path).unwrap_err().to_string();
    assert!(e.contains("pose_sets[0].classes") && e.contains("no junction"), "{e}");
    // A pose-set file of its own with no [[ifc]] element must name the IFC file.
    let t = TempScene::new("[[pose_sets]]\nname = \"x\"\nkind = \"space\"\nspace = \"*\"\nclasses = \"views\"\nper_class = 1\n");
    let e = simgap::dataset::config::load(&t.path).unwrap_err().to_string();
    assert!(e.contains("pose_sets[0].ifc") && e.contains("no [[ifc]] element"), "{e}");
}

#[test]
fn the_digitalhub_corridor_poses_come_from_its_spaces() {
    use simgap::dataset::poses::PoseSetKind;
    let path = scenes_dir().join("digitalhub.toml");
    let config = simgap::dataset::config::load(&path).unwrap();
    let set = config.pose_sets.iter().find(|s| s.name == "corridor").unwrap();
    let PoseSetKind::Space(spec) = &set.kind else { panic!("a space pose set") };
    // `Flur - OG` is two corridor rings joined through a gallery round the entrance hall's
    // void: ~125 m of centre line, branching where the rings meet the gallery.
    let total: f32 = spec.lines.iter().map(|l| l.length()).sum();
    assert!((100.0..150.0).contains(&total), "{total} m of centre line");
    assert!(spec.junctions.len() >= 2, "{:?}", spec.junctions);
    // The north corridor's centre line (z ≈ −20.3, where the old hand-placed path ran) is
    // one of them, from the gallery to the east end.
    let along_north = spec.lines.iter().flat_map(|l| l.points.windows(2)).filter(|w| (w[0].y + 20.35).abs() < 0.15 && (w[1].y + 20.35).abs() < 0.15).map(|w| (w[0].x.min(w[1].x), w[0].x.max(w[1].x))).any(|(a, b)| a <= 51.0 && b >= 62.0);
    assert!(along_north, "{:?}", spec.lines);
    let scene = simgap::scene::load(&path).unwrap();
    let collider = simgap::dataset::collide::Collider::new(&scene);
    for k in 0..set.classes().len() as u64 {
        let f = set.frame(3, k * 10, &collider).unwrap();
        let above = f.pose.position.y - 3.9;
        assert!((1.4 - 1e-4..=1.7 + 1e-4).contains(&above), "place {k}: {above} m above the floor");
        assert!(collider.drop_below(f.pose.position).unwrap() <= 1.7 + 0.35 + 1e-4, "place {k} stands on the floor");
    }
}

/// Checks simgap's meshes of an IfcOpenShell-written file against what IfcOpenShell's own
/// geometry kernel made of it (`geometry_kinds.json` beside it): every element meshed, with
/// the same bounds (to 2 mm) and, for closed meshes, the same volume (to 1 %), in IFC axes.
fn matches_ifcopenshell(ifc_file: &Path) {
    let expect: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(ifc_file.with_extension("json")).unwrap()).unwrap();
    let model = ifc::read(ifc_file, &ifc::Filter::default()).unwrap();
    let elements = expect["elements"].as_object().unwrap();
    assert_eq!(model.products.len(), elements.len(), "every element meshes: {:?}", model.skipped);
    for (global_id, e) in elements {
        let name = e["name"].as_str().unwrap();
        let p = model.products.iter().find(|p| &p.global_id == global_id).unwrap_or_else(|| panic!("{name} ({global_id}) not meshed"));
        assert_eq!(p.ifc_class, e["class"].as_str().unwrap());
        // Scene axes to IFC's: IFC x = x, IFC y = −z, IFC z = y.
        let ifc_point = |v: glam::Vec3| glam::Vec3::new(v.x, -v.z, v.y);
        let (mut lo, mut hi, mut volume) = (glam::Vec3::splat(f32::MAX), glam::Vec3::splat(f32::MIN), 0.0f64);
        for part in &p.parts {
            let m = &part.mesh;
            for t in m.indices.chunks_exact(3) {
                let [a, b, c] = [t[0], t[1], t[2]].map(|i| ifc_point(m.positions[i as usize]).as_dvec3());
                volume += a.dot(b.cross(c)) / 6.0;
            }
            for v in &m.positions {
                lo = lo.min(ifc_point(*v));
                hi = hi.max(ifc_point(*v));
            }
        }
        let want = |k: &str| glam::Vec3::from_slice(&e[k].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect::<Vec<_>>());
        assert!(lo.distance(want("lo")) < 0.002 && hi.distance(want("hi")) < 0.002, "{name}: bounds {lo}..{hi}, IfcOpenShell {}..{}", want("lo"), want("hi"));
        if let Some(v) = e["volume"].as_f64() {
            assert!((volume.abs() - v).abs() <= 0.01 * v, "{name}: volume {volume} m³, IfcOpenShell {v}");
        }
    }
}

#[test]
fn every_geometry_kind_meshes_as_ifcopenshell_meshes_it() {
    let fixtures = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures"));
    for (schema, file) in [("IFC4", "geometry_kinds.ifc"), ("IFC2X3", "geometry_kinds_ifc2x3.ifc")] {
        matches_ifcopenshell(&fixtures.join(file));
        // A fresh file from the script, where IfcOpenShell is installed (it is not in CI).
        let dir = tempfile::tempdir().unwrap();
        let fresh = std::process::Command::new("python3").arg(fixtures.join("geometry_kinds.py")).arg(dir.path()).arg(schema).output();
        match fresh {
            Ok(out) if out.status.success() => matches_ifcopenshell(&dir.path().join(file)),
            Ok(out) => eprintln!("IfcOpenShell not available, the committed {schema} file only: {}", String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("")),
            Err(e) => eprintln!("python3 not available, the committed {schema} file only: {e}"),
        }
    }
    // The wall with the door opening at its known distance: 3 m from a camera level with
    // it; through the opening nothing is hit. (IFC y 4.9 is scene z −4.9; the storey is 1 m up.)
    let scene = TempScene::new(&format!(
        "[scene]\nname = \"kinds\"\n\n[[ifc]]\npath = \"{}\"\n\n[[cameras]]\nname = \"wall\"\nresolution = [32, 24]\nhfov_deg = 20\nposition = [11.5, 2.5, -1.9]\n\n[[cameras]]\nname = \"door\"\nresolution = [32, 24]\nhfov_deg = 5\nposition = [9.0, 2.0, -1.9]\n",
        fixtures.join("geometry_kinds.ifc").display()
    ));
    let s = scene.load();
    let mut r = renderer(&s);
    let f = render_camera(&mut r, &s, "wall");
    let depth = f.depth.as_ref().unwrap()[idx(&f, (16, 12))];
    assert!((depth - 3.0).abs() < 0.01, "depth {depth}");
    let f = render_camera(&mut r, &s, "door");
    assert!(f.semantic.as_ref().unwrap().iter().all(|&c| c == SemanticClass::Background.id()), "the door opening is not cut");
}

#[test]
fn material_names_map_to_scene_materials() {
    // The wall gets a plaster-on-concrete layer set (its main material the first layer, the
    // plaster one sees); a column, unstyled, takes its type's material, steel, whose
    // definition representation styles it blue.
    let extra = "#120=IFCMATERIAL('Putz',$,$);
#121=IFCMATERIAL('Beton C25/30',$,$);
#122=IFCMATERIALLAYER(#120,15.,$,$,$,$,$);
#123=IFCMATERIALLAYER(#121,200.,$,$,$,$,$);
#124=IFCMATERIALLAYERSET((#122,#123),'Wand',$);
#125=IFCMATERIALLAYERSETUSAGE(#124,.AXIS2.,.POSITIVE.,-100.,$);
#126=IFCRELASSOCIATESMATERIAL('0Mat0000000000000000aa',$,$,$,(#50),#125);
#130=IFCMATERIAL('Stahl',$,$);
#131=IFCMATERIALDEFINITIONREPRESENTATION($,$,(#132),#130);
#132=IFCSTYLEDREPRESENTATION(#20,'Style','Material',(#133));
#133=IFCSTYLEDITEM($,(#134),$);
#134=IFCSURFACESTYLE('Blue',.BOTH.,(#135));
#135=IFCSURFACESTYLERENDERING(#136,0.,$,$,$,$,$,$,.NOTDEFINED.);
#136=IFCCOLOURRGB($,0.,0.,1.);
#140=IFCCOLUMNTYPE('0Typ0000000000000000aa',$,'Steel column',$,$,$,$,$,$,.COLUMN.);
#141=IFCRELASSOCIATESMATERIAL('0Mat0000000000000000bb',$,$,$,(#140),#130);
#142=IFCRELDEFINESBYTYPE('0Def0000000000000000aa',$,$,$,(#150),#140);
#150=IFCCOLUMN('1Col00000000000000000a',$,'Column',$,$,#151,#152,$,.COLUMN.);
#151=IFCLOCALPLACEMENT(#41,#153);
#153=IFCAXIS2PLACEMENT3D(#154,$,$);
#154=IFCCARTESIANPOINT((3000.,0.,0.));
#152=IFCPRODUCTDEFINITIONSHAPE($,$,(#155));
#155=IFCSHAPEREPRESENTATION(#20,'Body','SweptSolid',(#156));
#156=IFCEXTRUDEDAREASOLID(#157,#21,#68,2500.);
#157=IFCCIRCLEPROFILEDEF(.AREA.,$,#64,150.);
ENDSEC;";
    let dir = tempfile::tempdir().unwrap();
    let file = write(dir.path(), "m.ifc", &WALL.replacen("ENDSEC;\nEND-ISO", &format!("{extra}\nEND-ISO"), 1));
    let model = ifc::read(&file, &ifc::Filter::default()).unwrap();
    assert_eq!(model.info.materials.get("Putz"), Some(&1), "{:?}", model.info.materials);
    assert_eq!(model.info.materials.get("Stahl"), Some(&1));
    let wall = model.products.iter().find(|p| p.ifc_class == "IfcWall").unwrap();
    assert!(wall.parts.iter().all(|p| p.material.as_deref() == Some("Putz")), "{:?}", wall.parts.iter().map(|p| &p.material).collect::<Vec<_>>());
    let column = model.products.iter().find(|p| p.ifc_class == "IfcColumn").unwrap();
    assert_eq!(column.parts[0].material.as_deref(), Some("Stahl"));
    let blue = column.parts[0].style.expect("the material's style");
    assert!(blue.color.z > 0.99 && blue.color.x < 0.01, "{:?}", blue.color);
    // In a scene: the longest name glob that matches (case ignored) beats the wall's own
    // orange style; the column keeps its material's blue; a glob that matches no material
    // is an error naming it.
    let toml = |table: &str| format!("[scene]\nname = \"m\"\n\n[[materials]]\nname = \"grey\"\nbase_color = [0.5, 0.5, 0.5]\n\n[[materials]]\nname = \"white\"\nbase_color = [1.0, 1.0, 1.0]\n\n[[ifc]]\npath = \"m.ifc\"\n\n[ifc.materials]\n{table}\n\n[[cameras]]\nname = \"c\"\nresolution = [16, 16]\nhfov_deg = 60\nposition = [0.0, 1.5, 5.0]\n");
    let t = TempScene::new(&toml("\"putz\" = \"grey\"\n\"P*\" = \"white\""));
    write(t.dir.path(), "m.ifc", &std::fs::read_to_string(&file).unwrap());
    let s = t.load();
    let material_of = |class: SemanticClass| &s.materials[s.elements.iter().find(|e| e.class == class).unwrap().surfaces[0].0];
    assert_eq!(material_of(SemanticClass::Wall).name, "grey");
    assert!(material_of(SemanticClass::Column).base_color.z > 0.99);
    let t = TempScene::new(&toml("\"Holz*\" = \"grey\""));
    write(t.dir.path(), "m.ifc", &std::fs::read_to_string(&file).unwrap());
    let err = simgap::scene::load(&t.path).unwrap_err().to_string();
    assert!(err.contains("ifc[0].materials.Holz*") && err.contains("Stahl"), "{err}");
}

/// `ifc::coplanar::overlaps` with element names, for messages.
fn coplanar_overlaps(products: &[ifc::Product]) -> Vec<(f64, String, String)> {
    let name = |i: usize| format!("{}#{} {}", products[i].ifc_class, products[i].id, products[i].name);
    ifc::coplanar::overlaps(products).into_iter().map(|(area, a, b)| (area, name(a), name(b))).collect()
}

#[test]
fn coplanar_faces_are_found() {
    // Two 1 m boxes of different elements sharing their top face's plane, overlapping by
    // half: 0.5 m² of the top fights; the sides facing each other are opposite faces.
    let cube = |x: f32| simgap::scene::Mesh::cuboid(glam::Vec3::new(x, 0.0, 0.0), glam::Vec3::new(x + 1.0, 1.0, 1.0));
    let product = |id: u32, mesh| ifc::Product { id, ifc_class: "IfcSlab".into(), global_id: String::new(), name: String::new(), class: SemanticClass::Floor, storey: None, parts: vec![ifc::Part { style: None, material: None, mesh }] };
    let found = coplanar_overlaps(&[product(1, cube(0.0)), product(2, cube(0.5))]);
    // Top, bottom, front and back faces overlap by half (0.5 m² each).
    assert_eq!(found.len(), 1);
    assert!((found[0].0 - 2.0).abs() < 1e-6, "{found:?}");
    assert!(coplanar_overlaps(&[product(1, cube(0.0)), product(2, cube(1.0))]).is_empty(), "touching boxes share no face area");
    // A wall duplicated in the file: the first copy's faces are all covered by the second's
    // and left out (the element is listed as not meshed); the second is whole; nothing
    // coplanar is left.
    let twin = "#52=IFCWALL('3vB2YO$MX4xv5uCqZZG05y',$,'Wall B',$,$,#51,#60,$,$);\n#91=IFCRELVOIDSELEMENT('2b7Nq1aXv1OhV0n9l1tPq4',$,$,$,#52,#80);\nENDSEC;";
    let dir = tempfile::tempdir().unwrap();
    let file = write(dir.path(), "twin.ifc", &WALL.replacen("ENDSEC;\nEND-ISO", &format!("{twin}\nEND-ISO"), 1));
    let model = ifc::read(&file, &ifc::Filter::default()).unwrap();
    assert_eq!(model.products.len(), 1, "{:?}", model.products.iter().map(|p| &p.name).collect::<Vec<_>>());
    assert_eq!(model.products[0].name, "Wall B");
    let single = ifc::read(&write(dir.path(), "one.ifc", WALL), &ifc::Filter::default()).unwrap();
    assert_eq!(model.products[0].triangle_count(), single.products[0].triangle_count());
    assert_eq!(model.skipped.get("IfcWall").map(|s| s.0), Some(1));
    assert!(coplanar_overlaps(&model.products).is_empty());
    // A second, solid wall 2 m along x overlaps the first (with its opening) over x 0–2 m:
    // the first cedes exactly the shared area — front and back 2 × 3 m less the opening's
    // 0.5 × 2 m each, the top 2 × 0.2 m, the bottom 1.5 × 0.2 m (the opening reaches the
    // floor): 10.7 m²; the second keeps all of its surface.
    let shifted = "#52=IFCWALL('3vB2YO$MX4xv5uCqZZG05y',$,'Wall B',$,$,#53,#60,$,$);\n#53=IFCLOCALPLACEMENT(#41,#54);\n#54=IFCAXIS2PLACEMENT3D(#55,$,$);\n#55=IFCCARTESIANPOINT((2000.,0.,0.));\nENDSEC;";
    let model = ifc::read(&write(dir.path(), "shifted.ifc", &WALL.replacen("ENDSEC;\nEND-ISO", &format!("{shifted}\nEND-ISO"), 1)), &ifc::Filter::default()).unwrap();
    let surface = |p: &ifc::Product| -> f64 {
        p.parts.iter().flat_map(|part| part.mesh.indices.chunks_exact(3).map(|t| {
            let [a, b, c] = [t[0], t[1], t[2]].map(|i| part.mesh.positions[i as usize].as_dvec3());
            (b - a).cross(c - a).length() / 2.0
        })).sum()
    };
    let (a, b) = (&model.products[0], &model.products[1]);
    assert_eq!((a.name.as_str(), b.name.as_str()), ("Wall A", "Wall B"));
    assert!((surface(&single.products[0]) - surface(a) - 10.7).abs() < 1e-3, "ceded {} m²", surface(&single.products[0]) - surface(a));
    assert!((surface(b) - 2.0 * (4.0 * 3.0 + 4.0 * 0.2 + 3.0 * 0.2)).abs() < 1e-3, "{}", surface(b));
    assert!(coplanar_overlaps(&model.products).is_empty());
}

#[test]
fn the_digitalhub_storeys_have_no_coplanar_faces() {
    let model = ifc::read(&scenes_dir().join("digitalhub/FM_ARC_DigitalHub_v1.ifc.gz"), &ifc::Filter { storeys: vec!["E00_OKRD".into(), "E01_OKRD".into()], skip: vec![], only: vec![] }).unwrap();
    let found = coplanar_overlaps(&model.products);
    let total: f64 = found.iter().map(|f| f.0).sum();
    assert!(total < 0.01, "{total:.3} m² of coplanar faces (z-fighting), largest: {:?}", &found[..found.len().min(8)]);
}

/// Warnings (here: an IFC element that does not mesh) go to stderr without ANSI colour
/// when stderr is a pipe or a file; on a terminal they are coloured unless `NO_COLOR` is
/// set (checked through `script`'s pseudo-terminal where util-linux provides it).
#[test]
fn warnings_are_coloured_only_on_a_terminal() {
    let twin = "#52=IFCWALL('3vB2YO$MX4xv5uCqZZG05y',$,'Wall B',$,$,#51,#60,$,$);\n#91=IFCRELVOIDSELEMENT('2b7Nq1aXv1OhV0n9l1tPq4',$,$,$,#52,#80);\nENDSEC;";
    let t = TempScene::new("[scene]\nname = \"twin\"\n\n[[ifc]]\npath = \"twin.ifc\"\n\n[[cameras]]\nname = \"c\"\nresolution = [16, 16]\nhfov_deg = 60\nposition = [0.0, 1.5, 5.0]\n");
    write(t.dir.path(), "twin.ifc", &WALL.replacen("ENDSEC;\nEND-ISO", &format!("{twin}\nEND-ISO"), 1));
    let bin = env!("CARGO_BIN_EXE_simgap");
    let scene = t.path.to_str().unwrap();
    for no_color in [None, Some(""), Some("1")] {
        let mut cmd = std::process::Command::new(bin);
        cmd.args(["scene", "check", scene]).env_remove("NO_COLOR");
        if let Some(v) = no_color {
            cmd.env("NO_COLOR", v);
        }
        let out = cmd.output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("1 IfcWall without geometry"), "the duplicated wall warns: {err}");
        assert!(!out.stderr.contains(&0x1b), "NO_COLOR={no_color:?}: an escape in piped stderr: {err:?}");
    }
    // On a pseudo-terminal: coloured, and plain again with NO_COLOR.
    if std::process::Command::new("script").arg("--version").output().is_err() {
        eprintln!("no `script` (util-linux): the terminal half is skipped");
        return;
    }
    let on_terminal = |no_color: Option<&str>| {
        let mut cmd = std::process::Command::new("script");
        cmd.args(["-qec", &format!("'{bin}' scene check '{scene}'"), "/dev/null"]).env_remove("NO_COLOR");
        if let Some(v) = no_color {
            cmd.env("NO_COLOR", v);
        }
        let out = cmd.output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        assert!(String::from_utf8_lossy(&out.stdout).contains("1 IfcWall without geometry"), "{}", String::from_utf8_lossy(&out.stdout));
        out.stdout.contains(&0x1b)
    };
    assert!(on_terminal(None), "a terminal gets colour");
    assert!(!on_terminal(Some("1")), "NO_COLOR=1 turns it off");
}
