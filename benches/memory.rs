//! Peak memory against input size, so that a leak or a quadratic path shows: `simgap render`
//! at 60, 240 and 960 frames, `simgap train` (one epoch of `vil-micro`) on 60 and 240 frames,
//! and an IFC import meshing every element (`simgap scene check` of a scene placing the
//! model) of the 8.6 kB test fixture and of the 14 MB RWTH DigitalHub model. Each command
//! runs as its own process under GNU time (`/usr/bin/time -f %M`: peak resident set); the
//! table gives peak MiB, seconds, and MiB per unit of input above the smallest run.
//!
//!     cargo bench --bench memory
//!
//! Not a test: nothing is asserted; BENCHMARKS.md keeps the figures with date and machine.

use std::path::{Path, PathBuf};
use std::process::Command;

/// Runs `args` under GNU time; returns (peak MiB, wall seconds).
fn measure(args: &[&str]) -> (f64, f64) {
    let bin = env!("CARGO_BIN_EXE_simgap");
    let started = std::time::Instant::now();
    let o = Command::new("/usr/bin/time").args(["-f", "%M"]).arg(bin).args(args).env("XDG_RUNTIME_DIR", std::env::temp_dir()).output().expect("GNU time (/usr/bin/time, Debian's `time` package)");
    let seconds = started.elapsed().as_secs_f64();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "simgap {}: {stderr}", args.join(" "));
    let kib: f64 = stderr.lines().last().and_then(|l| l.trim().parse().ok()).unwrap_or_else(|| panic!("no peak RSS in: {stderr}"));
    (kib / 1024.0, seconds)
}

fn row(what: &str, size: f64, unit: &str, (mib, s): (f64, f64), base: Option<(f64, f64)>) {
    let slope = base.map_or("–".to_string(), |(b_size, b_mib)| format!("{:.3}", (mib - b_mib) / (size - b_size)));
    println!("| {what} | {size} {unit} | {mib:.1} | {s:.1} | {slope} |");
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let scene = root.join("scenes/office_corridor.toml");
    let tmp = tempfile::tempdir().unwrap();
    println!("| command | input | peak MiB | seconds | MiB per unit above the smallest |\n|---|---:|---:|---:|---:|");
    let mut sets: Vec<(u32, PathBuf)> = Vec::new();
    let mut base = None;
    for per_class in [5u32, 20, 80] {
        let out = tmp.path().join(format!("set-{per_class}"));
        let m = measure(&["render", scene.to_str().unwrap(), "--poses", "places", "--per-class", &per_class.to_string(), "--size", "160x120", "--seed", "1", "--out", out.to_str().unwrap()]);
        let frames = f64::from(per_class * 12);
        row("simgap render (places, 160×120)", frames, "frames", m, base);
        base.get_or_insert((frames, m.0));
        sets.push((per_class, out));
    }
    let mut base = None;
    for (per_class, set) in sets.iter().take(2) {
        let run = tmp.path().join(format!("run-{per_class}"));
        let m = measure(&["train", "--data", set.to_str().unwrap(), "--model", "vil-micro", "--size", "64", "--epochs", "1", "--out", run.to_str().unwrap()]);
        let frames = f64::from(per_class * 12);
        row("simgap train (vil-micro, 64², 1 epoch)", frames, "frames", m, base);
        base.get_or_insert((frames, m.0));
    }
    let mut base = None;
    for ifc in [root.join("tests/fixtures/geometry_kinds.ifc"), root.join("../shared/bim/FM_ARC_DigitalHub_v1.ifc")] {
        if !ifc.is_file() {
            println!("| (skipped: {} not found) | | | | |", ifc.display());
            continue;
        }
        let mb = std::fs::metadata(&ifc).unwrap().len() as f64 / 1e6;
        let s = tmp.path().join("ifc.toml");
        std::fs::write(&s, format!("[scene]\nname = \"ifc\"\n\n[[cameras]]\nname = \"cam\"\nresolution = [8, 8]\nhfov_deg = 60\nposition = [0, 1, 3]\n\n[[ifc]]\npath = \"{}\"\n", ifc.display())).unwrap();
        let m = measure(&["scene", "check", s.to_str().unwrap()]);
        row(&format!("IFC import, every element meshed ({})", ifc.file_name().unwrap().to_string_lossy()), (mb * 100.0).round() / 100.0, "MB", m, base);
        base.get_or_insert((mb, m.0));
    }
}
