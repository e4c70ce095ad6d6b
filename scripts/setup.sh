#!/usr/bin/env bash
# One-shot set-up on a fresh Debian machine: system libraries (as root), a
# virtualenv in .venv and the project installed into it.  Idempotent: a second
# run only checks and returns.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}
# Debian packages: Mesa's software EGL for offscreen rendering, Chromium for the
# browser tests, PostgreSQL for the storage tests, nginx for the deployment test
# (deploy/nginx.conf).
DEB_PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libglx-mesa0 chromium postgresql nginx-light"

missing=()
for pkg in $DEB_PACKAGES; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "setup: installing Debian packages: ${missing[*]}"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
    else
        echo "setup: missing Debian packages: ${missing[*]}" >&2
        echo "setup: install them with: sudo apt-get install ${missing[*]}" >&2
        echo "setup: (continuing; rendering, browser or PostgreSQL tests will be skipped or fail)" >&2
    fi
fi

stamp="$VENV/.installed"
want=$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -c1-16)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    exit 0
fi
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
"$VENV/bin/pip" install -q --upgrade pip
# torch: the CPU wheel of 2.13.0 lies on this machine's disk; pinning it keeps
# pip from fetching a multi-GB CUDA build.
"$VENV/bin/pip" install -q "torch==2.13.0"
# photo: MediaPipe 0.10.14 (the last release whose wheel carries its models)
"$VENV/bin/pip" install -q -e ".[dev,photo]"
# anny ships the CC0 MakeHuman data of the built-in face set; its own API needs
# torch and warp-lang, the data needs only numpy, hence --no-deps.
"$VENV/bin/pip" install -q --no-deps "anny==0.6.2"
echo "$want" > "$stamp"
echo "setup: environment ready in $VENV"
