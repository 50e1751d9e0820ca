#!/usr/bin/env bash
# Install mpc.pytorch (the LQR peer of the tests and benchmark) into the venv given as $1.
# Its only PyPI release (0.0.6, 2019) pins numpy<2 in setup.py, which conflicts with LeRobot's
# numpy 2; mpc itself runs on numpy 2, so we build it from the sdist with the pin removed.
# Optional: on failure the peer tests skip.
set -uo pipefail
venv=$1
"$venv/bin/python" -c "import mpc" 2>/dev/null && exit 0
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
if "$venv/bin/pip" download -q --no-deps --no-binary :all: "mpc==0.0.6" -d "$tmp" 2>/dev/null \
  && tar -xzf "$tmp"/mpc-0.0.6.tar.gz -C "$tmp" \
  && sed -i "s/'numpy>=1,<2', //" "$tmp/mpc-0.0.6/setup.py" \
  && rm -rf "$tmp/mpc-0.0.6/mpc.egg-info" \
  && "$venv/bin/pip" install -q --no-deps --no-build-isolation "$tmp/mpc-0.0.6"; then
  echo "installed mpc 0.0.6 (peer LQR)"
else
  echo "warning: could not install mpc (peer LQR); its comparisons will be skipped" >&2
fi
exit 0
