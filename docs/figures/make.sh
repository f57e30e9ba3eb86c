#!/usr/bin/env bash
# Regenerates the README's figures from the project's own output:
#   docs/figures/corridor.png — every camera of the corridor twin: RGB | depth | semantic |
#     instance (`simgap previews --sheet`; tests/readme_figure.rs checks it);
#   docs/figures/report.png — the top of the default experiment's report (its headline and
#     the three protocols), screenshotted by headless Chromium from REPORT (default
#     out/corridor-default/report.html, which `./simgap.sh demo` writes).
#     docs/figures/make.sh [REPORT]
set -euo pipefail
cd "$(dirname "$0")/../.."
report=${1:-out/corridor-default/report.html}
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp}
./target/release/simgap previews scenes/office_corridor.toml --out out/previews --sheet docs/figures/corridor.png
[ -f "$report" ] || { echo "docs/figures/make.sh: $report is missing: run ./simgap.sh demo first" >&2; exit 1; }
browser=$(command -v chromium || command -v chromium-browser || true)
[ -n "$browser" ] || { echo "docs/figures/make.sh: chromium is not installed (apt-get install chromium)" >&2; exit 1; }
profile=$(mktemp -d)
trap 'rm -rf "$profile"' EXIT
"$browser" --headless --no-sandbox --disable-gpu --hide-scrollbars --no-first-run \
    --user-data-dir="$profile" --window-size=1100,900 \
    --screenshot="$profile/report.png" "file://$(realpath "$report")" 2>/dev/null
mv "$profile/report.png" docs/figures/report.png
echo "written: docs/figures/corridor.png, docs/figures/report.png"
