#!/usr/bin/env python3
"""Reads a C3D that expressd wrote with py-c3d and ezc3d, and checks it against the values
expressd meant to write (a raw little-endian f32 dump, frames x markers x 3, NaN = occluded).

usage: c3d_readback.py TAKE.c3d VALUES.f32 META.json
META.json: {"labels": [...], "rate_hz": f, "first_frame": n, "frames": n}
Exits 0 when both readers agree exactly, 1 with a message otherwise.
"""
import json
import sys
import warnings

import numpy as np


def fail(msg):
    print(f"c3d_readback: {sys.argv[1]}: {msg}", file=sys.stderr)
    sys.exit(1)


def main():
    path, values, meta = sys.argv[1], sys.argv[2], json.load(open(sys.argv[3]))
    frames, labels = meta["frames"], meta["labels"]
    want = np.fromfile(values, dtype="<f4").reshape(frames, len(labels), 3)
    occluded = np.isnan(want).any(axis=2)

    import c3d  # py-c3d

    with open(path, "rb") as h, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = c3d.Reader(h)
        got_labels = [s.strip() for s in r.point_labels]
        if got_labels != labels:
            fail(f"py-c3d labels differ: {got_labels[:5]}...")
        if abs(r.point_rate - meta["rate_hz"]) > 1e-6:
            fail(f"py-c3d rate {r.point_rate}")
        if r.first_frame != meta["first_frame"] or r.frame_count != frames:
            fail(f"py-c3d frames {r.first_frame}..{r.last_frame} ({r.frame_count}), want {frames}")
        n = 0
        for i, points, _analog in r.read_frames():
            f = n
            bad = points[:, 3] < 0
            if not np.array_equal(bad, occluded[f]):
                fail(f"py-c3d occlusion differs in frame {f}")
            ok = ~bad
            if not np.array_equal(points[ok, :3].astype(np.float32), want[f][ok]):
                fail(f"py-c3d values differ in frame {f}")
            n += 1
        if n != frames:
            fail(f"py-c3d read {n} frames, want {frames}")
    print(f"py-c3d: {frames} frames x {len(labels)} markers identical")

    try:
        import ezc3d
    except ImportError:
        fail("ezc3d is not installed")
    e = ezc3d.c3d(path)
    pts = e["data"]["points"]  # 4 x markers x frames
    if pts.shape[2] != frames or pts.shape[1] != len(labels):
        fail(f"ezc3d shape {pts.shape}")
    if list(e["parameters"]["POINT"]["LABELS"]["value"])[: len(labels)] != labels:
        fail("ezc3d labels differ")
    got = np.transpose(pts[:3], (2, 1, 0)).astype(np.float32)
    ez_occ = np.isnan(got).any(axis=2)
    if not np.array_equal(ez_occ, occluded):
        fail("ezc3d occlusion differs")
    if not np.array_equal(got[~ez_occ], want[~occluded]):
        fail("ezc3d values differ")
    print(f"ezc3d: {frames} frames x {len(labels)} markers identical")


if __name__ == "__main__":
    main()
