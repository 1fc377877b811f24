#!/usr/bin/env bash
# Set up a fresh Debian/Ubuntu machine (system packages, virtual environment, this package) and run a job.
#
#   bash run.sh demo     # generate the demo scene, train cues3d-tiny on CPU (or GPU), print what was measured
#   bash run.sh test     # the test suite (what CI runs)
#   bash run.sh setup    # only set up
#
# Idempotent: a second call skips what is already installed. PYTHON picks the interpreter (default python3.11,
# else python3); VENV the environment folder (default .venv next to this file).
set -euo pipefail
cd "$(dirname "$0")"
ROOT=$(pwd)
VENV=${VENV:-$ROOT/.venv}
PY=${PYTHON:-$(command -v python3.11 || command -v python3)}

as_root() { if [ "$(id -u)" = 0 ]; then "$@"; else sudo "$@"; fi; }

setup_system() {
    # libusb: open3d 0.20 links it even headless; python3-venv: Debian's python3 ships without venv;
    # ffmpeg: ns-render writes videos through it (mediapy). With "browser": chromium, for the test that opens
    # the viser viewer in a headless browser.
    local need=()
    ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0 || need+=(libusb-1.0-0)
    "$PY" -c "import ensurepip, venv" 2>/dev/null || need+=(python3-venv)
    command -v ffmpeg >/dev/null || need+=(ffmpeg)
    if [ "${1:-}" = browser ] && [ -z "${CUES3D_BROWSER:-}" ]; then
        command -v chromium >/dev/null || command -v chromium-browser >/dev/null || \
            command -v google-chrome >/dev/null || need+=(chromium)
    fi
    if [ ${#need[@]} -gt 0 ]; then
        echo "[run.sh] installing system packages: ${need[*]}"
        as_root apt-get update -qq
        DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq "${need[@]}" >/dev/null
    fi
}

setup_python() {
    [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
    local stamp="$VENV/.cues3d-installed" want
    want=$(cat pyproject.toml run.sh | sha256sum | cut -d' ' -f1)
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
        return
    fi
    echo "[run.sh] installing torch, nerfstudio 1.1.5 and cues3d-ns into $VENV (a few minutes, ~8 GB)"
    # torch first and pinned: nerfstudio would otherwise pull an arbitrary (multi-GB) build, and PyPI's
    # torchvision must match the torch build exactly.
    "$VENV/bin/python" -m pip install -q "torch==2.14.1" "torchvision==0.29.1"
    "$VENV/bin/python" -m pip install -q -e ".[test]"
    echo "$want" > "$stamp"
}

cmd=${1:-}
case "$cmd" in
    setup) setup_system; setup_python ;;
    demo) setup_system; setup_python; shift; exec "$VENV/bin/cues3d" demo "$@" ;;
    test)
        setup_system browser; setup_python; shift
        set +e
        "$VENV/bin/python" -m pytest tests "$@"
        rc=$?
        # pytest exits 5 when it collected nothing: that is a failure here, not a pass.
        exit $rc ;;
    *) echo "usage: bash run.sh {setup|demo|test} [args...]" >&2; exit 2 ;;
esac
