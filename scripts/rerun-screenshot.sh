#!/usr/bin/env bash
# A screenshot of a recording as the viewer shows it: scripts/rerun-screenshot.sh RRD OUT.png
# [--width 1600 --height 1000 --wait 40]. The pinned rerun's web viewer in headless Chromium
# (Debian's `chromium`; WebGL on SwiftShader), through envs/python/tools/rerun_screenshot.py.
# Installs the viewer venv on first use; Chromium it names (apt-get install chromium).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 2 ]; then
    echo "usage: scripts/rerun-screenshot.sh RRD OUT.png [--width W --height H --wait SECONDS]" >&2
    exit 2
fi
if ! command -v chromium > /dev/null; then
    echo "rerun-screenshot: needs Debian's chromium: apt-get install chromium" >&2
    exit 1
fi
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/geopredict-eval/target}"
export GEOPREDICT_ROOT="$PWD"
cargo run --release --quiet -p geopredict-harness -- setup --viewer > /dev/null
exec .venv/viewer/bin/python envs/python/tools/rerun_screenshot.py "$@"
