#!/usr/bin/env python3
"""The CPU `expressd demo` uses while it streams, as a user runs it: the release binary's demo
for 30 s, the whole process's user + system time read from /proc/PID/stat 3 s after start and
20 s later, then Ctrl-C. Prints "demo: X% of one core over 20.0 s" and the demo's closing line,
and exits 1 if the demo did not stream (no OSC frames out) or used 5% or more of one core.

usage: tools/demo_cpu.py [PATH-TO-EXPRESSD]   (default: target/release/expressd, built first)
"""
import os
import signal
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cpu_s(pid):
    with open(f"/proc/{pid}/stat") as f:
        stat = f.read()
    fields = stat[stat.rindex(")") + 2:].split()
    # utime and stime are fields 14 and 15 of stat, 12 and 13 after the name.
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv):
    if argv:
        exe = argv[0]
    else:
        subprocess.run(["cargo", "build", "--release", "--quiet"], cwd=ROOT, check=True)
        exe = os.path.join(ROOT, "target", "release", "expressd")
    p = subprocess.Popen([exe, "demo", "--seconds", "30"], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    time.sleep(3)
    c0, t0 = cpu_s(p.pid), time.monotonic()
    time.sleep(20)
    c1, t1 = cpu_s(p.pid), time.monotonic()
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=30)
    share = 100 * (c1 - c0) / (t1 - t0)
    print(f"demo: {share:.2f}% of one core over {t1 - t0:.1f} s")
    closing = [l for l in err.splitlines() if "OSC frames out" in l]
    print(closing[-1] if closing else "(the demo printed no closing line)")
    streamed = bool(closing) and " 0 OSC frames out" not in closing[-1]
    return 0 if streamed and share < 5 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
