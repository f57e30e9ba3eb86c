//! Mutation fuzzing of every reader that takes a user's file, on stable Rust: each target's
//! seed corpus (the shipped scenes, textures and test fixtures, and small hand-made meshes
//! and tables) is mutated by a seeded generator — bit flips, interesting bytes, inserted,
//! deleted, duplicated and spliced ranges, truncation — and fed to the reader, which must
//! return `Ok` or an error, never panic. A panic writes the input to
//! `target/fuzz-crashes/<target>-<iteration>.bin` and fails the test naming it; every crash
//! found becomes a regression case in `tests/bad_input.rs`.
//!
//! `SIMGAP_FUZZ_ITERATIONS` sets the mutations per target (default 300, a few seconds each
//! in CI); a longer run: `SIMGAP_FUZZ_ITERATIONS=100000 cargo test --release --test fuzz`.
//! `SIMGAP_FUZZ_SEED` moves the generator (default 1): the same seed, the same inputs.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn iterations() -> usize {
    std::env::var("SIMGAP_FUZZ_ITERATIONS").ok().and_then(|v| v.parse().ok()).unwrap_or(300)
}

fn seed() -> u64 {
    std::env::var("SIMGAP_FUZZ_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(1)
}

/// One mutation of `input` (a seed), drawing on `others` for splices.
fn mutate(rng: &mut Pcg64, input: &[u8], others: &[Vec<u8>]) -> Vec<u8> {
    let mut v = input.to_vec();
    for _ in 0..rng.random_range(1..=4) {
        let n = v.len();
        match rng.random_range(0..8) {
            0 if n > 0 => {
                let i = rng.random_range(0..n);
                v[i] ^= 1 << rng.random_range(0..8);
            }
            1 if n > 0 => {
                let i = rng.random_range(0..n);
                v[i] = [0u8, 0xff, 0x7f, 0x80, b'"', b'[', b'=', b'\n', b'-', b'9'][rng.random_range(0..10)];
            }
            2 => {
                let i = rng.random_range(0..=n);
                let len = rng.random_range(1..=16);
                let bytes: Vec<u8> = (0..len).map(|_| rng.random()).collect();
                v.splice(i..i, bytes);
            }
            3 if n > 1 => {
                let a = rng.random_range(0..n);
                let b = (a + rng.random_range(1..=64.min(n - a))).min(n);
                v.drain(a..b);
            }
            4 if n > 0 => v.truncate(rng.random_range(0..n)),
            5 if n > 1 => {
                let a = rng.random_range(0..n);
                let b = (a + rng.random_range(1..=64.min(n - a))).min(n);
                let chunk = v[a..b].to_vec();
                let at = rng.random_range(0..=v.len());
                v.splice(at..at, chunk);
            }
            6 if !others.is_empty() => {
                let o = &others[rng.random_range(0..others.len())];
                if !o.is_empty() && n > 0 {
                    let a = rng.random_range(0..o.len());
                    let b = (a + rng.random_range(1..=256.min(o.len() - a))).min(o.len());
                    let at = rng.random_range(0..n);
                    let end = (at + (b - a)).min(n);
                    v.splice(at..end, o[a..b].iter().copied());
                }
            }
            7 if n > 0 => {
                // A number grown to an extreme: lengths, counts and indices.
                let i = rng.random_range(0..n);
                if v[i].is_ascii_digit() {
                    v.splice(i..i, *b"99999999999");
                }
            }
            _ => {}
        }
    }
    v
}

/// Runs `read` over `iterations()` mutations of `seeds`; a panic saves the input and fails.
fn fuzz(target: &str, seeds: &[Vec<u8>], mut read: impl FnMut(&[u8])) {
    assert!(!seeds.is_empty(), "{target}: no seeds");
    let mut rng = Pcg64::seed_from_u64(seed() ^ target.bytes().fold(0u64, |h, b| h.wrapping_mul(31).wrapping_add(u64::from(b))));
    let started = std::time::Instant::now();
    // The seeds themselves first: they must read without a panic too.
    let inputs = seeds.iter().cloned().chain((0..iterations()).map(|_| {
        let s = &seeds[rng.random_range(0..seeds.len())];
        mutate(&mut rng, s, seeds)
    }));
    let mut count = 0;
    for (i, input) in inputs.enumerate() {
        if catch_unwind(AssertUnwindSafe(|| read(&input))).is_err() {
            let dir = root().join("target/fuzz-crashes");
            std::fs::create_dir_all(&dir).unwrap();
            let path = dir.join(format!("{target}-{i}.bin"));
            std::fs::write(&path, &input).unwrap();
            panic!("{target}: the reader panicked on input {i}; saved as {}", path.display());
        }
        count += 1;
    }
    eprintln!("fuzz {target}: {count} inputs in {:.1} s, no panic", started.elapsed().as_secs_f64());
}

fn read_all(paths: impl IntoIterator<Item = PathBuf>) -> Vec<Vec<u8>> {
    paths.into_iter().map(|p| std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).collect()
}

fn files_with(dir: &Path, ext: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|e| e == ext)).collect();
    v.sort();
    v
}

#[test]
fn scene_toml() {
    let seeds = read_all(files_with(&root().join("scenes"), "toml"));
    let path = root().join("scenes/fuzzed.toml");
    fuzz("scene-toml", &seeds, |bytes| {
        let text = String::from_utf8_lossy(bytes);
        let _ = simgap::scene::load_str(&text, &path);
        let _ = simgap::dataset::config::parse(&text, &path);
    });
}

#[test]
fn textures() {
    // PNG (the shipped textures), and every other format the texture reader accepts. (simgap
    // writes EXR depth but reads no EXR.)
    let mut seeds = read_all(files_with(&root().join("textures"), "png").into_iter().take(3));
    let img = image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(16, 12, |x, y| image::Rgb([(x * 16) as u8, (y * 20) as u8, 128])));
    for format in [image::ImageFormat::Jpeg, image::ImageFormat::Bmp, image::ImageFormat::Tiff, image::ImageFormat::Gif, image::ImageFormat::Pnm, image::ImageFormat::WebP] {
        let mut bytes = std::io::Cursor::new(Vec::new());
        img.write_to(&mut bytes, format).unwrap_or_else(|e| panic!("{format:?}: {e}"));
        seeds.push(bytes.into_inner());
    }
    fuzz("texture", &seeds, |bytes| {
        let _ = simgap::scene::texture::load_bytes(Path::new("fuzzed.png"), bytes);
    });
}

/// A unit square as OBJ (with its MTL), glTF (buffer in a data URI) and GLB.
fn mesh_seeds() -> Vec<(&'static str, Vec<u8>)> {
    let obj = b"mtllib square.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\nusemtl red\nf 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n".to_vec();
    // Positions (4 × vec3 f32) then indices (6 × u16).
    let mut bin: Vec<u8> = [[0f32, 0., 0.], [1., 0., 0.], [1., 1., 0.], [0., 1., 0.]].iter().flatten().flat_map(|f| f.to_le_bytes()).collect();
    bin.extend([0u16, 1, 2, 0, 2, 3].iter().flat_map(|i| i.to_le_bytes()));
    let json = |uri: &str| format!(r#"{{"asset":{{"version":"2.0"}},"scenes":[{{"nodes":[0]}}],"nodes":[{{"mesh":0}}],"meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}},"indices":1}}]}}],"accessors":[{{"bufferView":0,"componentType":5126,"count":4,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}},{{"bufferView":1,"componentType":5123,"count":6,"type":"SCALAR"}}],"bufferViews":[{{"buffer":0,"byteOffset":0,"byteLength":48}},{{"buffer":0,"byteOffset":48,"byteLength":12}}],"buffers":[{{"byteLength":60{uri}}}]}}"#);
    use base64::Engine;
    let gltf = json(&format!(r#","uri":"data:application/octet-stream;base64,{}""#, base64::engine::general_purpose::STANDARD.encode(&bin))).into_bytes();
    let mut glb_json = json("").into_bytes();
    while !glb_json.len().is_multiple_of(4) {
        glb_json.push(b' ');
    }
    let mut glb_bin = bin.clone();
    while !glb_bin.len().is_multiple_of(4) {
        glb_bin.push(0);
    }
    let mut glb = Vec::new();
    glb.extend(b"glTF");
    glb.extend(2u32.to_le_bytes());
    glb.extend(((12 + 8 + glb_json.len() + 8 + glb_bin.len()) as u32).to_le_bytes());
    glb.extend((glb_json.len() as u32).to_le_bytes());
    glb.extend(b"JSON");
    glb.extend(&glb_json);
    glb.extend((glb_bin.len() as u32).to_le_bytes());
    glb.extend(b"BIN\0");
    glb.extend(&glb_bin);
    vec![("obj", obj), ("gltf", gltf), ("glb", glb)]
}

#[test]
fn meshes_gltf_glb_obj() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("square.mtl"), "newmtl red\nKd 0.8 0.1 0.1\n").unwrap();
    for (ext, seed) in mesh_seeds() {
        let mesh = tmp.path().join(format!("fuzzed.{ext}"));
        let scene = tmp.path().join(format!("scene-{ext}.toml"));
        std::fs::write(&scene, format!("[scene]\nname = \"fuzz\"\n\n[[cameras]]\nname = \"cam\"\nresolution = [8, 8]\nhfov_deg = 60\nposition = [0, 0, 3]\n\n[[meshes]]\npath = \"fuzzed.{ext}\"\n")).unwrap();
        std::fs::write(&mesh, &seed).unwrap();
        simgap::scene::load(&scene).unwrap_or_else(|e| panic!("the {ext} seed must load: {e}"));
        fuzz(&format!("mesh-{ext}"), &[seed], |bytes| {
            std::fs::write(&mesh, bytes).unwrap();
            let _ = simgap::scene::load(&scene);
        });
    }
}

#[test]
fn ifc_step() {
    let seeds = read_all([root().join("tests/fixtures/geometry_kinds.ifc"), root().join("tests/fixtures/geometry_kinds_ifc2x3.ifc")]);
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("fuzzed.ifc");
    let filter = simgap::scene::ifc::Filter { storeys: Vec::new(), skip: Vec::new(), only: Vec::new() };
    fuzz("ifc", &seeds, |bytes| {
        std::fs::write(&path, bytes).unwrap();
        let _ = simgap::scene::ifc::read(&path, &filter);
    });
}

#[test]
fn pose_csv() {
    let seeds = vec![b"x,y,z,yaw,pitch,roll,class\n0,1.1,0,0,0,0,a\n1,1.1,-2,90,-5,0,b\n".to_vec(), b"x,y,z,qx,qy,qz,qw,clip\n0,1,0,0,0,0,1,0\n0.5,1,-1,0,0.7071,0,0.7071,0\n".to_vec()];
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("fuzzed.csv");
    fuzz("pose-csv", &seeds, |bytes| {
        std::fs::write(&path, bytes).unwrap();
        let _ = simgap::dataset::poses::read_csv(&path, "fuzz");
    });
}

#[test]
fn checkpoints_safetensors_and_pth() {
    let dir = root().join("tests/fixtures/efficientnet");
    let device = candle_core::Device::Cpu;
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("fuzzed.safetensors");
    fuzz("safetensors", &read_all([dir.join("lite0-imagenet.safetensors"), dir.join("micro-io.safetensors")]), |bytes| {
        std::fs::write(&path, bytes).unwrap();
        let _ = simgap::model::weights::read(&path, &device);
    });
    // The zip layout of torch.save and the legacy pickle stream (the micro fixture).
    let mut pth = read_all([dir.join("micro.pth")]);
    pth.extend(read_all(files_with(&root().join("tests/assets/pickles"), "pth")));
    fuzz("pth", &pth, |bytes| {
        let _ = simgap::model::pickle::parse_state_dict(bytes, "fuzzed.pth", &["state_dict", "model"], &device);
    });
}

#[test]
fn real_photo_csv() {
    use simgap::dataset::real::{LabelledSet, OnCorrupt, PlaceSet};
    let tmp = tempfile::tempdir().unwrap();
    for dir in ["ref", "query"] {
        std::fs::create_dir_all(tmp.path().join(dir)).unwrap();
        for i in 0..3 {
            image::RgbImage::new(8, 6).save(tmp.path().join(dir).join(format!("{i:07}.png"))).unwrap();
        }
    }
    // A labelled CSV (paths relative to it, optional poses) and the walks' ground truth.
    let labelled = tmp.path().join("labels.csv");
    let seeds = vec![b"path,class\nref/0000000.png,a\nref/0000001.png,b\n".to_vec(), b"path,class,x,y,z,yaw,pitch,roll\nquery/0000002.png,c,0,1,0,10,0,0\n".to_vec()];
    fuzz("labelled-csv", &seeds, |bytes| {
        std::fs::write(&labelled, bytes).unwrap();
        let _ = LabelledSet::open(&labelled, OnCorrupt::Skip);
    });
    let truth = tmp.path().join("ground_truth.csv");
    fuzz("ground-truth-csv", &[b"0 1\n0 1 2\n1 2\n".to_vec()], |bytes| {
        std::fs::write(&truth, bytes).unwrap();
        let _ = PlaceSet::open(tmp.path(), OnCorrupt::Skip);
    });
}
