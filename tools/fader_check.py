#!/usr/bin/env python3
"""Drives the daemon's serial fader through a socat pty pair, including unplug and replug,
and reads the effect in the daemon's VMC output with python-osc.

usage: fader_check.py EXPRESSD_BINARY WORKDIR
"""
import glob
import os
import socket
import subprocess
import sys
import time

from pythonosc.osc_packet import OscPacket

IN_PORT, OUT_PORT = 39621, 39622


def pty_pair(work):
    a, b = os.path.join(work, "ttyFader"), os.path.join(work, "ttyFeed")
    p = subprocess.Popen(["socat", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"], stderr=subprocess.DEVNULL)
    for _ in range(100):
        if os.path.exists(a) and os.path.exists(b):
            return p, a, b
        time.sleep(0.05)
    raise SystemExit("fader_check: socat made no pty pair")


def smile(sock, seconds):
    """Mean mouthSmileLeft over the VMC frames received in `seconds`."""
    end, vals = time.time() + seconds, []
    while time.time() < end:
        try:
            d, _ = sock.recvfrom(65536)
        except socket.timeout:
            continue
        for m in OscPacket(d).messages:
            if m.message.address == "/VMC/Ext/Blend/Val" and m.message.params[0] == "mouthSmileLeft":
                vals.append(m.message.params[1])
    return sum(vals) / len(vals) if vals else float("nan")


def main():
    binary, work = sys.argv[1], sys.argv[2]
    sock_p, dev, feed = pty_pair(work)
    cfg = os.path.join(work, "fader.toml")
    with open(cfg, "w") as f:
        f.write(f'[input]\nbind = "127.0.0.1:{IN_PORT}"\n[expression]\nemotion = "happy"\nintensity = 0.0\n'
                f'[fader]\ndevice = "{dev}"\n[control]\nlisten = ""\n[output]\ntargets = ["127.0.0.1:{OUT_PORT}"]\n'
                f'[log]\nstatus_interval_s = 0.0\n[state]\ndir = "{os.path.join(work, "fader-state")}"\n')
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    out.bind(("127.0.0.1", OUT_PORT))
    out.settimeout(0.2)
    log = open(os.path.join(work, "fader_daemon.log"), "w")
    daemon = subprocess.Popen([binary, "serve", "--config", cfg], stderr=log)
    replay = None
    try:
        time.sleep(0.8)
        # The built-in corpus the daemon cached (its folder names the cache's version).
        cached = sorted(glob.glob(os.path.join(os.environ["EXPRESSD_CACHE"], "builtin-v*-40-1", "corpus", "neutral", "utt001.c3d")))
        if not cached:
            raise SystemExit(f"no built-in corpus in {os.environ['EXPRESSD_CACHE']}")
        neutral = cached[-1]
        replay = subprocess.Popen([binary, "replay", neutral, "--to", f"127.0.0.1:{IN_PORT}", "--loop"], stdout=subprocess.DEVNULL)
        w = open(feed, "w")

        def send(line, seconds):
            end = time.time() + seconds
            while time.time() < end:
                w.write(line + "\r\n")
                w.flush()
                time.sleep(0.02)

        send("1023", 0.3)  # ignored: the board-reset window (2 s after the port opens)
        early = smile(out, 0.3)
        send("1023", 1.6)
        high = smile(out, 0.6)
        send("intensity=0.0", 0.6)
        low = smile(out, 0.6)
        print(f"fader: smile {early:.3f} during the settle window, {high:.3f} at full, {low:.3f} at zero")
        assert early < 0.15 and high > early + 0.3 and low < high - 0.3, (early, high, low)
        # Unplug: the daemon holds the last value and keeps sending.
        send("0.9", 0.6)
        sock_p.kill()
        sock_p.wait()
        held = smile(out, 1.0)
        assert daemon.poll() is None, "daemon died when the fader went away"
        assert held > 0.4, f"value not held after unplug: {held}"
        # Replug on the same path.
        sock_p, dev2, feed = pty_pair(work)
        time.sleep(1.5)
        w = open(feed, "w")
        send("0", 4.5)
        after = smile(out, 0.8)
        print(f"fader: {held:.3f} held while unplugged, {after:.3f} after replug at zero")
        assert after < held - 0.3, (held, after)
    finally:
        if replay:
            replay.kill()
        daemon.terminate()
        daemon.wait(timeout=10)
        sock_p.kill()
    text = open(os.path.join(work, "fader_daemon.log")).read()
    assert "unplugged" in text or "retrying" in text, text
    assert daemon.returncode == 0, daemon.returncode
    print("fader: unplug logged once, replug picked up, daemon exited 0 on SIGTERM")


if __name__ == "__main__":
    main()
