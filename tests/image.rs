//! The OCI image of `deploy/image/build.sh`: unpacked with umoci, its simgap lists the
//! lavapipe adapter and renders a view of a shipped scene inside the image's own root file
//! system (chroot). Skipped, saying why, unless the image has been built
//! (`target/image/simgap-<version>.oci.tar`, or `$SIMGAP_OCI_TAR`) and this runs as root with
//! umoci; `SIMGAP_REQUIRE_IMAGE=1` turns the skip into a failure.

use std::path::{Path, PathBuf};
use std::process::Command;

fn skip(why: &str) {
    assert!(std::env::var("SIMGAP_REQUIRE_IMAGE").is_err(), "SIMGAP_REQUIRE_IMAGE is set but {why}");
    eprintln!("skipped: {why}");
}

#[test]
fn the_image_lists_lavapipe_and_renders_a_scene() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let version = env!("CARGO_PKG_VERSION");
    let tar = std::env::var("SIMGAP_OCI_TAR").map(PathBuf::from).unwrap_or_else(|_| root.join(format!("target/image/simgap-{version}.oci.tar")));
    if !tar.is_file() {
        return skip(&format!("no image at {} (build it with `sudo deploy/image/build.sh`)", tar.display()));
    }
    if !Command::new("id").arg("-u").output().is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0") {
        return skip("chroot needs root");
    }
    if Command::new("umoci").arg("--version").output().is_err() {
        return skip("umoci is not installed");
    }
    let tmp = tempfile::tempdir().unwrap();
    let (layout, bundle) = (tmp.path().join("oci"), tmp.path().join("bundle"));
    std::fs::create_dir_all(&layout).unwrap();
    assert!(Command::new("tar").arg("-xf").arg(&tar).arg("-C").arg(&layout).status().unwrap().success());
    let o = Command::new("umoci").arg("unpack").arg("--image").arg(format!("{}:{version}", layout.display())).arg(&bundle).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(bundle.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["process"]["args"][0], "/usr/local/bin/simgap", "{}", config["process"]);
    let rootfs = bundle.join("rootfs");
    let run = |args: &[&str]| Command::new("chroot").arg(&rootfs).arg("/usr/bin/env").arg("XDG_RUNTIME_DIR=/tmp").arg("/usr/local/bin/simgap").args(args).output().unwrap();
    let o = run(&["adapters"]);
    let listed = String::from_utf8_lossy(&o.stdout).to_lowercase();
    assert!(o.status.success() && listed.contains("llvmpipe"), "{listed}{}", String::from_utf8_lossy(&o.stderr));
    let o = run(&["preview", "/opt/simgap/scenes/office_corridor.toml", "--camera", "pinhole", "--rgb-only", "--out", "/tmp/view.png"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let img = image::open(rootfs.join("tmp/view.png")).unwrap().to_rgb8();
    let first = *img.get_pixel(0, 0);
    assert!(img.pixels().any(|p| *p != first), "the render inside the image is uniform");
}
