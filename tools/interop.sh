#!/usr/bin/env bash
# Interop checks against independent implementations: installs the Python readers
# (py-c3d, ezc3d, praatio), reads back C3D files and a corpus that expressd wrote, and makes
# the tests that compare expressd's files with them mandatory rather than skipped.
set -euo pipefail
cd "$(dirname "$0")/.."

python3 -m pip install --quiet --disable-pip-version-check c3d==0.6.0 ezc3d numpy praatio python-osc natnet pylivelinkface timecode prometheus_client jsonschema websocket-client 2>&1 \
  | grep -v "Running pip as the 'root' user" || true
python3 -c "import c3d, ezc3d, praatio, numpy, pythonosc, natnet, pylivelinkface, prometheus_client, jsonschema, websocket" || { echo "interop: python readers failed to install" >&2; exit 1; }
if ! command -v oscdump >/dev/null; then
  (apt-get install -y -q liblo-tools || { apt-get update -q && apt-get install -y -q liblo-tools; }) >/dev/null 2>&1
fi
command -v oscdump >/dev/null || { echo "interop: liblo-tools (oscdump) failed to install" >&2; exit 1; }
if ! command -v socat >/dev/null; then
  (apt-get install -y -q socat || { apt-get update -q && apt-get install -y -q socat; }) >/dev/null 2>&1
fi
command -v socat >/dev/null || { echo "interop: socat failed to install" >&2; exit 1; }
# Debian's Chromium, for the monitor page's test in a real browser (tests/monitor.rs).
if ! command -v chromium >/dev/null; then
  (apt-get install -y -q chromium || { apt-get update -q && apt-get install -y -q chromium; }) >/dev/null 2>&1
fi
command -v chromium >/dev/null || { echo "interop: chromium failed to install" >&2; exit 1; }

cargo build --release --quiet
bin=target/release/expressd
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

# A corpus from the synthetic performer, read by py-c3d and praatio.
"$bin" corpus -o "$work/corpus" --utterances 4 --seed 2 >/dev/null
python3 tools/corpus_readback.py "$work/corpus" "$bin"

# The daemon's VMC output, decoded by python-osc and by liblo's oscdump.
export EXPRESSD_CACHE="$work/cache"
python3 tools/osc_readback.py 39601 14 &
reader=$!
sleep 0.5
"$bin" demo --seconds 6 --osc 127.0.0.1:39601 2>"$work/demo.log" || { cat "$work/demo.log" >&2; exit 1; }
wait "$reader"
# The demo's status line names the expression and the intensity its control messages set.
grep -Eq 'expressd: in [0-9]+/s out [0-9]+/s \| drops in-ring 0 out-ring 0 .*\| expression happy [01]\.[0-9]{2}$' "$work/demo.log" \
  || { echo "interop: no status line with the expression in the demo's log" >&2; cat "$work/demo.log" >&2; exit 1; }
# The demo says where its monitor is.
grep -q 'expressd: monitor on http://127.0.0.1:39580/' "$work/demo.log" \
  || { echo "interop: the demo did not print the monitor's address" >&2; cat "$work/demo.log" >&2; exit 1; }
oscdump 39602 >"$work/oscdump.txt" 2>&1 &
dumper=$!
sleep 0.5
"$bin" demo --seconds 3 --osc 127.0.0.1:39602 2>>"$work/demo.log"
sleep 0.3
kill "$dumper" 2>/dev/null || true
wait "$dumper" 2>/dev/null || true
vals=$(grep -c '/VMC/Ext/Blend/Val sf' "$work/oscdump.txt" || true)
applies=$(grep -c '/VMC/Ext/Blend/Apply' "$work/oscdump.txt" || true)
[ "$vals" -ge $((52 * 100)) ] && [ "$applies" -ge 100 ] || { echo "interop: oscdump saw $vals values, $applies frames" >&2; head "$work/oscdump.txt" >&2; exit 1; }
oks=$(grep -c '/VMC/Ext/OK i 1' "$work/oscdump.txt" || true)
[ "$oks" -ge 2 ] || { echo "interop: oscdump saw /VMC/Ext/OK $oks times in 3 s" >&2; exit 1; }
# Each frame after the first Apply: T, then the values, then Apply.
awk '/\/VMC\/Ext\/T /{t=1} /Blend\/Val/{if(seen && !t) bad=1} /Blend\/Apply/{if(seen && !t) bad=1; t=0; seen=1} END{exit bad}' "$work/oscdump.txt" \
  || { echo "interop: oscdump saw a frame out of VMC's order" >&2; exit 1; }
echo "oscdump: $applies frames, $vals blend values decoded, in VMC's order; OK $oks times"

# The serial fader through a socat pty pair, unplugged and plugged back in.
python3 tools/fader_check.py "$bin" "$work"

# The real NatNet capture replayed by tools/pcap_replay.py parses (the same datagrams the
# Rust tests feed the daemon).
if [ -f ../shared/data/natnet/traffic.pcapng ]; then
  python3 -c "
import socket, subprocess, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(('127.0.0.1', 39631)); s.settimeout(3)
p = subprocess.Popen([sys.executable, 'tools/pcap_replay.py', '../shared/data/natnet/traffic.pcapng', '127.0.0.1:39631', '--speed', '4'])
n = 0
try:
    while True:
        d, _ = s.recvfrom(65536); n += 1
except socket.timeout:
    pass
p.wait()
assert n == 550, n
print('pcap_replay: 550 datagrams of the NatNet session received')
"
fi

# The systemd unit: verified and rated by systemd-analyze (with the binary that was built).
sed "s#/usr/local/bin/expressd#$PWD/$bin#g" systemd/expressd.service >"$work/expressd.service"
systemd-analyze verify "$work/expressd.service"
score=$(systemd-analyze security --offline=true "$work/expressd.service" 2>/dev/null | sed -n 's/.*Overall exposure level for expressd.service: \([0-9.]*\).*/\1/p')
echo "systemd-analyze: unit verifies; exposure $score"
awk -v s="$score" 'BEGIN { exit !(s != "" && s <= 2.0) }' || { echo "interop: exposure $score is above 2.0" >&2; exit 1; }
# Every system call the daemon makes with its documented options is allowed by the unit's
# filter or fails with EPERM (never SIGSYS).
bash tools/syscall_check.sh "$bin"

# A 70,000-frame take read back by py-c3d and ezc3d, value for value.
export EXPRESSD_REQUIRE_INTEROP=1
cargo test --release --quiet --test interop_c3d -- --nocapture 2>&1 | grep -E "py-c3d|ezc3d|test result|FAILED|panicked"
test "${PIPESTATUS[0]}" -eq 0
