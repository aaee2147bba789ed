#!/usr/bin/env bash
# Interop checks against independent implementations: installs the Python readers
# (py-c3d, ezc3d, praatio), reads back C3D files and a corpus that expressd wrote, and makes
# the tests that compare expressd's files with them mandatory rather than skipped.
set -euo pipefail
cd "$(dirname "$0")/.."

python3 -m pip install --quiet --disable-pip-version-check c3d==0.6.0 ezc3d numpy praatio 2>&1 \
  | grep -v "Running pip as the 'root' user" || true
python3 -c "import c3d, ezc3d, praatio, numpy" || { echo "interop: python readers failed to install" >&2; exit 1; }

cargo build --release --quiet
bin=target/release/expressd
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

# A corpus from the synthetic performer, read by py-c3d and praatio.
"$bin" corpus -o "$work/corpus" --utterances 4 --seed 2 >/dev/null
python3 tools/corpus_readback.py "$work/corpus" "$bin"

# A 70,000-frame take read back by py-c3d and ezc3d, value for value.
export EXPRESSD_REQUIRE_INTEROP=1
cargo test --release --quiet --test interop_c3d -- --nocapture 2>&1 | grep -E "py-c3d|ezc3d|test result|FAILED|panicked"
test "${PIPESTATUS[0]}" -eq 0
