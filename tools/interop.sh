#!/usr/bin/env bash
# Interop checks against independent implementations: installs the Python readers
# (py-c3d, ezc3d, praatio) and makes the tests that compare expressd's files with them
# mandatory rather than skipped.
set -euo pipefail
cd "$(dirname "$0")/.."

python3 -m pip install --quiet --disable-pip-version-check c3d==0.6.0 ezc3d numpy praatio 2>&1 | grep -v "Running pip as the 'root' user" || true
python3 -c "import c3d, ezc3d, praatio, numpy" || { echo "interop: python readers failed to install" >&2; exit 1; }

export EXPRESSD_REQUIRE_INTEROP=1
cargo test --release --test interop_c3d -- --nocapture 2>&1 | grep -E "py-c3d|ezc3d|praatio|test result|FAILED|panicked" 
test "${PIPESTATUS[0]}" -eq 0
