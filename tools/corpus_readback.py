#!/usr/bin/env python3
"""Reads a corpus written by `expressd corpus` with independent tools (py-c3d for C3D,
praatio for TextGrid) and checks that they see what expressd's own `inspect --json` sees.

usage: corpus_readback.py CORPUS_DIR EXPRESSD_BINARY
"""
import json
import math
import os
import subprocess
import sys
import warnings

import c3d
from praatio import textgrid


def fail(msg):
    print(f"corpus_readback: {msg}", file=sys.stderr)
    sys.exit(1)


def inspect(binary, path):
    out = subprocess.run([binary, "inspect", "--json", path], capture_output=True, text=True)
    if out.returncode != 0:
        fail(f"expressd inspect {path}: {out.stderr}")
    return json.loads(out.stdout)


def main():
    root, binary = sys.argv[1], sys.argv[2]
    takes = 0
    for emotion in sorted(os.listdir(root)):
        folder = os.path.join(root, emotion)
        if not os.path.isdir(folder):
            continue
        for name in sorted(os.listdir(folder)):
            if not name.endswith(".c3d"):
                continue
            path = os.path.join(folder, name)
            ours = inspect(binary, path)
            with open(path, "rb") as h, warnings.catch_warnings():
                warnings.simplefilter("ignore")
                r = c3d.Reader(h)
                labels = [s.strip() for s in r.point_labels]
                if labels != ours["markers"] or r.frame_count != ours["frames"] or r.point_rate != ours["rate_hz"]:
                    fail(f"{path}: py-c3d sees {len(labels)} markers, {r.frame_count} frames at {r.point_rate} Hz")
                for _i, points, _a in r.read_frames():
                    for m, p in enumerate(points):
                        want = ours["frame0"][m]
                        if p[3] < 0:
                            if want is not None:
                                fail(f"{path}: marker {labels[m]} occluded in py-c3d only")
                        elif want is None or any(abs(float(p[k]) - want[k]) > 1e-4 for k in range(3)):
                            fail(f"{path}: marker {labels[m]} frame 0 differs: {p[:3]} vs {want}")
                    break
            tg_path = path[:-4] + ".TextGrid"
            tg = textgrid.openTextgrid(tg_path, includeEmptyIntervals=True)
            mine = inspect(binary, tg_path)
            if list(tg.tierNames) != [t["name"] for t in mine["tiers"]] or "phones" not in tg.tierNames:
                fail(f"{tg_path}: praatio tiers {tg.tierNames}")
            for t in mine["tiers"]:
                theirs = tg.getTier(t["name"]).entries
                if len(theirs) != len(t["entries"]):
                    fail(f"{tg_path}: tier {t['name']}: praatio {len(theirs)} intervals, expressd {len(t['entries'])}")
                for a, b in zip(theirs, t["entries"]):
                    if a.label != b[2] or not math.isclose(a.start, b[0], abs_tol=1e-9) or not math.isclose(a.end, b[1], abs_tol=1e-9):
                        fail(f"{tg_path}: {a} vs {b}")
            takes += 1
    if takes == 0:
        fail(f"no takes in {root}")
    print(f"py-c3d and praatio read all {takes} takes of {root} as expressd does")


if __name__ == "__main__":
    main()
