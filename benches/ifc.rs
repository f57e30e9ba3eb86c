//! IFC import of the shipped DigitalHub model (RWTH Aachen, 14 MB IFC4, 266 k entities):
//! time to read and mesh every building element, triangles, and peak memory, each run in
//! its own child process; then IfcOpenShell's geometry iterator on the same file in the
//! same run where python3 has `ifcopenshell` (pip install ifcopenshell).
//!
//! `cargo bench --bench ifc` (figures recorded in BENCHMARKS.md).

use simgap::scene::ifc;
use std::path::PathBuf;
use std::time::Instant;

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status").ok().and_then(|s| s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())).unwrap_or(0.0) / 1024.0
}

fn model_path() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/digitalhub/FM_ARC_DigitalHub_v1.ifc.gz"))
}

/// One import in this process: prints its JSON line.
fn one(path: &std::path::Path) {
    let t = Instant::now();
    let model = ifc::read(path, &ifc::Filter::default()).expect("the model reads");
    let secs = t.elapsed().as_secs_f64();
    let triangles: usize = model.products.iter().map(|p| p.triangle_count()).sum();
    println!("{{\"importer\":\"simgap (ifc-lite)\",\"file\":\"{}\",\"read_and_mesh_s\":{secs:.3},\"elements\":{},\"triangles\":{triangles},\"peak_rss_mib\":{:.0}}}", path.display(), model.products.len(), peak_rss_mib());
}

fn main() {
    if let Ok(p) = std::env::var("SIMGAP_BENCH_IFC") {
        one(std::path::Path::new(&p));
        return;
    }
    let gz = model_path();
    // The peer reads plain STEP: decompress once into a temporary file, and time simgap on
    // both the compressed and the plain file.
    let dir = tempfile::tempdir().unwrap();
    let plain = dir.path().join("DigitalHub.ifc");
    let mut raw = Vec::new();
    std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(std::fs::File::open(&gz).unwrap()), &mut raw).unwrap();
    std::fs::write(&plain, &raw).unwrap();
    for p in [&gz, &plain] {
        for _ in 0..2 {
            let out = std::process::Command::new(std::env::current_exe().unwrap()).env("SIMGAP_BENCH_IFC", p).output().unwrap();
            print!("{}", String::from_utf8_lossy(&out.stdout));
        }
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/peers/ifcopenshell_geometry.py");
    match std::process::Command::new("python3").arg(script).arg(&plain).output() {
        Ok(o) if o.status.success() => print!("{}", String::from_utf8_lossy(&o.stdout)),
        Ok(o) => println!("IfcOpenShell peer skipped: {}", String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or("")),
        Err(e) => println!("IfcOpenShell peer skipped: {e}"),
    }
}
