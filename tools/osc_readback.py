#!/usr/bin/env python3
"""Listens for expressd's VMC OSC with python-osc and checks every message it decodes.

usage: osc_readback.py PORT SECONDS
Exits 0 when at least one complete frame arrived, every message was a well-formed VMC
message (OK ,i 1; T ,f; Blend/Val ,sf with weights in 0..1; Bone/Pos ,sfffffff; Blend/Apply),
every frame came in VMC's order (OK when it is sent, T, the values, the head, Apply last), and
OK came once a second."""
import socket
import sys
import time

from pythonosc.osc_packet import OscPacket


def main():
    port, seconds = int(sys.argv[1]), float(sys.argv[2])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.settimeout(0.5)
    end = time.time() + seconds
    frames, vals, msgs, oks = 0, 0, 0, 0
    names = set()
    # Where in a frame the last message was: 0 before OK/T, 1 after T, 2 in the values,
    # 3 after the head; Apply ends the frame. A reader may start inside a frame.
    at, started, ok_frames = None, False, []
    while time.time() < end:
        try:
            d, _ = s.recvfrom(65536)
        except socket.timeout:
            continue
        for m in OscPacket(d).messages:
            msg = m.message
            msgs += 1
            a = msg.params
            if msg.address == "/VMC/Ext/OK":
                assert a == [1], a
                assert not started or at == 0, f"OK inside a frame (after step {at})"
                oks += 1
                if started:
                    ok_frames.append(frames)
            elif msg.address == "/VMC/Ext/T":
                assert len(a) == 1 and isinstance(a[0], float), a
                assert not started or at == 0, f"T inside a frame (after step {at})"
                at = 1
            elif msg.address == "/VMC/Ext/Blend/Val":
                assert len(a) == 2 and isinstance(a[0], str) and isinstance(a[1], float), a
                assert 0.0 <= a[1] <= 1.0, a
                assert not started or at in (1, 2), f"a value out of place (after step {at})"
                at = 2
                names.add(a[0])
                vals += 1
            elif msg.address == "/VMC/Ext/Bone/Pos":
                assert len(a) == 8 and a[0] == "Head" and all(isinstance(x, float) for x in a[1:]), a
                assert not started or at == 2, f"the head out of place (after step {at})"
                at = 3
            elif msg.address == "/VMC/Ext/Blend/Apply":
                assert a == [], a
                assert not started or at in (2, 3), f"Apply out of place (after step {at})"
                if started:
                    frames += 1
                started, at = True, 0
            else:
                raise AssertionError(f"unexpected address {msg.address}")
    if frames == 0 or len(names) != 52:
        print(f"osc_readback: {frames} frames, {len(names)} shape names", file=sys.stderr)
        sys.exit(1)
    # OK once a second: every 60th frame at the demo's 60 Hz.
    gaps = {b - a for a, b in zip(ok_frames, ok_frames[1:])}
    if oks < 2 or gaps != {60}:
        print(f"osc_readback: OK {oks} times, frames between: {sorted(gaps)}", file=sys.stderr)
        sys.exit(1)
    print(f"python-osc: {msgs} messages decoded, {frames} frames of {len(names)} shapes in VMC's order (T, values, head, Apply), OK {oks} times, once every 60 frames")


if __name__ == "__main__":
    main()
