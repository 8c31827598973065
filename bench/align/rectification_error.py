#!/usr/bin/env python3
"""A rectification's own trajectory error: its estimated t_world_camera (OUT/trajectory.tum)
against the simulator's truth in the same W, after one rigid motion fitted to the whole
trajectory (rotations, then positions): what remains deforms the rectified cloud, and bounds
how well any alignment of it can agree with the truth.
usage: rectification_error.py CAPTURE RECTIFY_OUT
"""
import sys
import numpy as np
from truth import world_of, pose_at, quat_to_rot


def rows(tum):
    return [list(map(float, l.split())) for l in open(tum) if l.strip() and not l.startswith("#")]


def main():
    cap, out = sys.argv[1], sys.argv[2]
    w_inv = np.linalg.inv(world_of(cap))
    est = rows(f"{out}/trajectory.tum")
    P, Q, Re, Rt = [], [], [], []
    for r in est:
        T = w_inv @ pose_at(f"{cap}/truth/trajectory.tum", r[0])
        P.append(r[1:4]); Q.append(T[:3, 3])
        Re.append(quat_to_rot(*r[4:8])); Rt.append(T[:3, :3])
    P, Q = np.array(P), np.array(Q)
    # One rigid motion for the whole trajectory: the rotation is the chordal mean of the
    # per-pose differences (the positions of a swaying rig span too little to fix it), the
    # translation then the mean offset.
    U, _, Vt = np.linalg.svd(sum(b @ a.T for a, b in zip(Re, Rt)))
    R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    t = (Q - P @ R.T).mean(0)
    res = P @ R.T + t - Q
    ate = np.sqrt((res ** 2).sum(1).mean())
    raw = np.sqrt(((P - Q) ** 2).sum(1).mean())
    angs = [np.degrees(np.arccos(np.clip((np.trace((R @ a).T @ b) - 1) / 2, -1, 1))) for a, b in zip(Re, Rt)]
    print(f"{out:<24} trajectory ATE {ate * 1e3:8.2f} mm (unaligned {raw * 1e3:8.2f} mm), "
          f"rotation error median {np.median(angs):.4f} max {np.max(angs):.4f} deg, {len(P)} poses")


if __name__ == "__main__":
    main()
