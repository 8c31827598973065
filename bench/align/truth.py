#!/usr/bin/env python3
"""Compare an alignment's transforms.json with the simulator's truth.

truth: T_W1_Wk = T_SC1(t1_mid0)^-1 * T_SCk(tk_mid0), W = the camera at each capture's first
frame exposure midpoint (a static capture's W is its C, the same at every time).
usage: truth.py OUT/transforms.json CAPTURE1 CAPTURE2 ...
"""
import json, sys
import numpy as np


def quat_to_rot(x, y, z, w):
    n = np.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def pose_at(tum, t):
    rows = [list(map(float, l.split())) for l in open(tum) if l.strip() and not l.startswith("#")]
    times = np.array([r[0] for r in rows])
    k = int(np.clip(np.searchsorted(times, t), 1, len(rows) - 1))
    a, b = rows[k - 1], rows[k]
    s = (t - a[0]) / (b[0] - a[0])
    p = np.array(a[1:4]) * (1 - s) + np.array(b[1:4]) * s
    qa, qb = np.array(a[4:8]), np.array(b[4:8])
    if qa @ qb < 0:
        qb = -qb
    q = qa * (1 - s) + qb * s  # nlerp: fine at 200 Hz
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(*q)
    T[:3, 3] = p
    return T


def world_of(capture):
    lines = open(f"{capture}/frames.csv").read().split("\n")[1:]
    first = lines[0].split(",")
    t_mid0 = float(first[2]) + 0.5 * float(first[3])
    return pose_at(f"{capture}/truth/trajectory.tum", t_mid0)


def main():
    est = json.load(open(sys.argv[1]))["scans"]
    caps = sys.argv[2:]
    w1 = world_of(caps[0])
    out = []
    for e, cap in zip(est, caps):
        truth = np.linalg.inv(w1) @ world_of(cap)
        w, x, y, z = e["rotation_wxyz"]
        T = np.eye(4)
        T[:3, :3] = quat_to_rot(x, y, z, w)
        T[:3, 3] = e["translation_m"]
        d = np.linalg.inv(truth) @ T
        ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
        dt = np.linalg.norm(T[:3, 3] - truth[:3, 3])
        out.append({"name": e["name"], "translation_error_m": dt, "rotation_error_deg": ang})
        print(f"{e['name']:<24} translation error {dt * 1e3:9.2f} mm   rotation error {ang:8.4f} deg")
    json.dump(out, open(sys.argv[1].replace("transforms.json", "truth_errors.json"), "w"), indent=1)


if __name__ == "__main__":
    main()
