#!/usr/bin/env python3
"""Replays the UDP datagrams of a pcapng capture to HOST:PORT at their original spacing (for
feeding a real OptiTrack NatNet session, e.g. shared/data/natnet/traffic.pcapng, into
`expressd serve` with `[input] format = "natnet"`).

usage: pcap_replay.py CAPTURE.pcapng HOST:PORT [--speed X]
"""
import socket
import struct
import sys
import time


def udp_payloads(data):
    links, at, out = [], 0, []
    while at + 12 <= len(data):
        kind, length = struct.unpack_from("<II", data, at)
        if length < 12 or at + length > len(data):
            break
        body = data[at + 8 : at + length - 4]
        if kind == 1:
            links.append(struct.unpack_from("<H", body, 0)[0])
        elif kind == 6:
            iface, hi, lo, cap = struct.unpack_from("<IIII", body, 0)
            pkt = body[20 : 20 + cap]
            link = links[iface] if iface < len(links) else None
            ip = {1: pkt[14:], 113: pkt[16:], 276: pkt[20:], 0: pkt[4:]}.get(link)
            if link == 1 and struct.unpack_from(">H", pkt, 12)[0] != 0x0800:
                ip = None
            if ip and ip[0] >> 4 == 4 and ip[9] == 17:
                ihl = (ip[0] & 15) * 4
                ulen = struct.unpack_from(">H", ip, ihl + 4)[0]
                out.append((((hi << 32) | lo) * 1e-6, ip[ihl + 8 : ihl + ulen]))
        at += length
    return out


def main():
    path, dest = sys.argv[1], sys.argv[2]
    speed = float(sys.argv[sys.argv.index("--speed") + 1]) if "--speed" in sys.argv else 1.0
    host, port = dest.rsplit(":", 1)
    grams = udp_payloads(open(path, "rb").read())
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0, start = grams[0][0], time.monotonic()
    for t, d in grams:
        due = (t - t0) / speed
        wait = due - (time.monotonic() - start)
        if wait > 0:
            time.sleep(wait)
        s.sendto(d, (host, int(port)))
    print(f"sent {len(grams)} datagrams over {time.monotonic() - start:.2f} s to {dest}")


if __name__ == "__main__":
    main()
