#!/usr/bin/env python3
"""Decodes every FrameOfData of a NatNet pcapng capture with the independent `natnet` package
(PyPI, mje-nz/python_natnet) and prints JSON, one object per frame, for cross-checking
expressd's decoder.

usage: natnet_decode.py CAPTURE.pcapng MAJOR MINOR
"""
import json
import os
import struct
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pcap_replay import udp_payloads  # noqa: E402

from natnet.data_frame import DataFrame  # noqa: E402
from natnet.packet_buffer import PacketBuffer  # noqa: E402
from natnet.version import Version  # noqa: E402


def main():
    path, major, minor = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    out = []
    for _, d in udp_payloads(open(path, "rb").read()):
        if len(d) < 4 or struct.unpack_from("<H", d, 0)[0] != 7:
            continue
        f = DataFrame.read_from_buffer(PacketBuffer(d[4:]), Version(major, minor))
        out.append({
            "frame": f.prefix.frame_number,
            "rigid_bodies": [{"id": b.id_num, "pos": list(b.pos), "rot": list(b.rot), "tracked": bool(b.tracking_valid)} for b in f.rigid_bodies],
            "labeled_markers": [{"id": m.id_num, "pos": list(m.pos), "param": m.param, "residual": m.residual} for m in f.labeled_markers],
            "other": [list(p) for p in f.unlabeled_marker_pos],
            "stamps": [f.suffix.stamp_camera_mid_exposure, f.suffix.stamp_data_received, f.suffix.stamp_transmit],
        })
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
