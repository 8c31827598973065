#!/usr/bin/env python3
"""Errors of an alignment of rectified (estimated-trajectory) captures, two ways:
against the truth, and against the truth moved by each rectified cloud's own offset (the
transform that registers it onto the same capture rectified by its TRUE trajectory), which
takes the rectification's error out and leaves the alignment's.
usage: estimated_errors.py ALIGN/transforms.json CAPTURE1 CAPTURE2 SELF1/transforms.json [SELF2/transforms.json]
(SELF2 omitted for a static capture, which needs no rectification.)
"""
import json, sys
import numpy as np
from truth import world_of, quat_to_rot


def second(path):
    e = json.load(open(path))["scans"][1]
    w, x, y, z = e["rotation_wxyz"]
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(x, y, z, w)
    T[:3, 3] = e["translation_m"]
    return T


def err(A, B):
    d = np.linalg.inv(B) @ A
    ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return np.linalg.norm(A[:3, 3] - B[:3, 3]) * 1e3, ang


def main():
    align, c1, c2, self1 = sys.argv[1:5]
    a1 = second(self1)
    a2 = second(sys.argv[5]) if len(sys.argv) > 5 else np.eye(4)
    truth = np.linalg.inv(world_of(c1)) @ world_of(c2)
    T = second(align)
    own = np.linalg.inv(a1) @ truth @ a2
    o1, o2 = err(a1, np.eye(4)), err(a2, np.eye(4))
    print(f"{align:<28} vs truth {err(T, truth)[0]:7.1f} mm {err(T, truth)[1]:.4f} deg | "
          f"vs truth moved by the clouds' offsets {err(T, own)[0]:6.1f} mm {err(T, own)[1]:.4f} deg | "
          f"offsets {o1[0]:.1f} mm {o1[1]:.4f} deg, {o2[0]:.1f} mm {o2[1]:.4f} deg")


if __name__ == "__main__":
    main()
