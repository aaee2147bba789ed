#!/usr/bin/env bash
# Runs the daemon with every documented [realtime] option on (synth_cpu, cpu_dma_latency_us,
# a fader device, a MIDI device, a weights recording) under strace while a take streams through it, and checks each system call it
# made against systemd/expressd.service's filter (expanded by systemd-analyze syscall-filter):
# each is allowed, or the unit makes it fail with an error (SystemCallErrorNumber) rather than
# kill the daemon.
# usage: tools/syscall_check.sh EXPRESSD_BINARY
set -euo pipefail
cd "$(dirname "$0")/.."
bin=$1
unit=systemd/expressd.service
work=$(mktemp -d); [ -n "${KEEP:-}" ] && echo "syscall_check: keeping $work"
trap '[ -n "${KEEP:-}" ] || rm -rf "$work"; kill $(jobs -p) 2>/dev/null || true' EXIT
command -v strace >/dev/null || { (apt-get install -y -q strace || { apt-get update -q && apt-get install -y -q strace; }) >/dev/null 2>&1; }
command -v strace >/dev/null || { echo "syscall_check: strace failed to install" >&2; exit 1; }

export EXPRESSD_CACHE="${EXPRESSD_CACHE:-$work/cache}"
"$bin" corpus -o "$work/corpus" --utterances 2 --seed 3 >/dev/null
mkfifo "$work/midi"
cat >"$work/c.toml" <<TOML
[input]
bind = "127.0.0.1:39661"
[rig]
path = "$work/corpus/rig.json"
[fader]
device = "$work/no-such-fader"
[midi]
device = "$work/midi"
[record]
weights = "$work/weights.csv"
[control]
listen = "127.0.0.1:39662"
[output]
targets = ["127.0.0.1:39663"]
[realtime]
synth_cpu = 0
cpu_dma_latency_us = 0
[log]
status_interval_s = 0.5
[state]
dir = "$work/state"
TOML
strace -f -qq -o "$work/trace" "$bin" serve --config "$work/c.toml" 2>"$work/log" &
daemon=$!
for _ in $(seq 100); do grep -q "listening" "$work/log" 2>/dev/null && break; sleep 0.1; done
"$bin" replay "$work/corpus/neutral/utt001.c3d" --to 127.0.0.1:39661 --speed 4 >/dev/null
# A MIDI fader message (control change 7 on channel 1) through the FIFO standing in for the
# device; its writer closing reads as an unplug, so the daemon reopens it.
printf '\260\007\100' > "$work/midi"
# An intensity change, so the daemon writes the actor's state file (within a second).
python3 -c 'import socket,struct; socket.socket(socket.AF_INET,socket.SOCK_DGRAM).sendto(b"/expressd/intensity\0,f\0\0"+struct.pack(">f",0.5),("127.0.0.1",39662))'
for _ in $(seq 30); do [ -f "$work/state/default.json" ] && break; sleep 0.1; done
[ -f "$work/state/default.json" ] || { echo "syscall_check: no state file written" >&2; cat "$work/log" >&2; exit 1; }
kill -HUP "$(pgrep -P $daemon -x expressd || echo $daemon)" 2>/dev/null || true
sleep 0.5
kill -TERM "$(pgrep -P $daemon -x expressd || echo $daemon)" 2>/dev/null || true
wait $daemon || true

used=$(sed -nE 's/^[0-9]+ +([a-z_0-9]+)\(.*/\1/p' "$work/trace" | sort -u)
# A filter group's system calls, its nested groups expanded.
expand() {
  local g
  for g in "$@"; do
    systemd-analyze syscall-filter "$g" 2>/dev/null | sed -n '2,$p' | grep -E '^    [@a-z_0-9-]+$' | tr -d ' ' |
      while read -r x; do case $x in @*) expand "$x" ;; *) echo "$x" ;; esac; done
  done | sort -u
}
allowed=$(comm -23 <(expand @system-service) <(expand @privileged @resources))
allowed=$(printf '%s\n%s\n' "$allowed" "$(sed -nE 's/^SystemCallFilter=([a-z_0-9 ]+)$/\1/p' $unit | tr ' ' '\n')" | sort -u)
errno=$(sed -nE 's/^SystemCallErrorNumber=(.*)$/\1/p' $unit)
denied=$(comm -23 <(echo "$used") <(echo "$allowed") || true)
n_used=$(echo "$used" | grep -c . || true)
if [ -n "$denied" ]; then
  if [ -z "$errno" ]; then
    echo "syscall_check: the unit kills the daemon on: $(echo $denied)" >&2
    exit 1
  fi
  echo "syscall-filter: $n_used system calls made; refused with $errno under the unit (the daemon reports and runs on): $(echo $denied)"
else
  echo "syscall-filter: all $n_used system calls the daemon made are allowed by the unit"
fi
grep -q "pinned to processor 0\|realtime.synth_cpu" "$work/log" || { echo "syscall_check: no word on synth_cpu" >&2; cat "$work/log" >&2; exit 1; }
grep -q "midi .* open" "$work/log" || { echo "syscall_check: the MIDI device was not opened" >&2; cat "$work/log" >&2; exit 1; }
[ -s "$work/weights.csv" ] || { echo "syscall_check: no weights recorded" >&2; cat "$work/log" >&2; exit 1; }
grep -q "stopped:" "$work/log" || { echo "syscall_check: the daemon did not stop cleanly" >&2; cat "$work/log" >&2; exit 1; }
