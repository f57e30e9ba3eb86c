#!/usr/bin/env bash
# simgap's two entry points on a fresh Debian 12 machine with the Rust toolchain:
#   ./simgap.sh demo   run the default experiment (render, train, real-photo evaluation,
#                      fine-tuning) and write its report; also the scene's previews
#   ./simgap.sh test   run the test suite
# Both install the Vulkan CPU driver (Mesa lavapipe) with apt when no Vulkan driver is
# installed, then build in release mode (the renderer and the models are far too slow
# unoptimised).
set -euo pipefail
cd "$(dirname "$0")"

have_vulkan() {
    # The loader plus lavapipe's driver manifest: lavapipe is the adapter that is always
    # there (a GPU driver, when installed, is used in addition).
    ldconfig -p 2>/dev/null | grep -q 'libvulkan\.so\.1' &&
        ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1
}

ensure_vulkan() {
    if have_vulkan; then
        return
    fi
    echo "simgap: no Vulkan driver found; installing mesa-vulkan-drivers libvulkan1" >&2
    local sudo=""
    if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
    $sudo apt-get update -q
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q mesa-vulkan-drivers libvulkan1
}

# The webdataset test reads simgap's tar shards with the Python `webdataset` package.
ensure_webdataset() {
    if ! command -v python3 >/dev/null; then
        local sudo=""
        if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
        $sudo apt-get update -q
        DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q python3 python3-pip
    fi
    if ! python3 -c 'import webdataset' 2>/dev/null; then
        echo "simgap: installing the Python webdataset package (used by one test)" >&2
        python3 -m pip install --quiet webdataset 2>/dev/null ||
            python3 -m pip install --quiet --break-system-packages webdataset
    fi
}

# The report test opens report.html in headless Chromium (Debian's `chromium` package).
ensure_chromium() {
    if ! command -v chromium >/dev/null; then
        echo "simgap: installing chromium (the report's browser test)" >&2
        local sudo=""
        if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
        $sudo apt-get update -q
        DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q chromium
    fi
    # With the browser installed, the report test must run (not skip).
    export SIMGAP_REQUIRE_BROWSER=1
}

# The Vulkan loader complains when this is unset (harmless, but noisy).
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-${TMPDIR:-/tmp}}"

case "${1:-}" in
    demo)
        ensure_vulkan
        cargo build --release --locked
        ./target/release/simgap adapters
        ./target/release/simgap previews scenes/office_corridor.toml --out out/demo
        # The DigitalHub office building read from its IFC model: what it holds, its corridor
        # preview, and a small labelled training set (instance ids traced to IFC GlobalIds).
        ./target/release/simgap ifc info scenes/digitalhub/FM_ARC_DigitalHub_v1.ifc.gz > out/demo/digitalhub-ifc.txt
        ./target/release/simgap previews scenes/digitalhub.toml --out out/demo/digitalhub
        ./target/release/simgap render scenes/digitalhub.toml --poses corridor --per-class 4 --size 160x120 --with depth,masks --out out/demo/digitalhub-set --resume
        # The main job: render the corridor twin, train, measure on the real corridor photos
        # (../shared/realdata/corridor when present), fine-tune, report (a few minutes).
        ./target/release/simgap workbench experiments/default.toml --out out/corridor-default
        echo "reports: out/corridor-default/report.html (report.md, metrics.json); previews: out/demo/index.html, out/demo/digitalhub/index.html; IFC training set: out/demo/digitalhub-set"
        ;;
    test)
        ensure_vulkan
        ensure_webdataset
        ensure_chromium
        cargo test --release --locked
        ;;
    *)
        echo "usage: $0 demo|test" >&2
        exit 2
        ;;
esac
