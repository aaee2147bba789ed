#!/usr/bin/env python3
"""Listens for expressd's VMC OSC with python-osc and checks every message it decodes.

usage: osc_readback.py PORT SECONDS
Exits 0 when at least one complete frame arrived and every message was a well-formed VMC
message (Blend/Val ,sf; Blend/Apply; T ,f; Bone/Pos ,sfffffff with weights in 0..1)."""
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
    frames, vals, msgs = 0, 0, 0
    names = set()
    while time.time() < end:
        try:
            d, _ = s.recvfrom(65536)
        except socket.timeout:
            continue
        for m in OscPacket(d).messages:
            msg = m.message
            msgs += 1
            a = msg.params
            if msg.address == "/VMC/Ext/Blend/Val":
                assert len(a) == 2 and isinstance(a[0], str) and isinstance(a[1], float), a
                assert 0.0 <= a[1] <= 1.0, a
                names.add(a[0])
                vals += 1
            elif msg.address == "/VMC/Ext/Blend/Apply":
                assert a == [], a
                frames += 1
            elif msg.address == "/VMC/Ext/T":
                assert len(a) == 1 and isinstance(a[0], float), a
            elif msg.address == "/VMC/Ext/Bone/Pos":
                assert len(a) == 8 and a[0] == "Head" and all(isinstance(x, float) for x in a[1:]), a
            else:
                raise AssertionError(f"unexpected address {msg.address}")
    if frames == 0 or len(names) != 52:
        print(f"osc_readback: {frames} frames, {len(names)} shape names", file=sys.stderr)
        sys.exit(1)
    print(f"python-osc: {msgs} messages decoded, {frames} frames of {len(names)} shapes, all valid VMC")


if __name__ == "__main__":
    main()
