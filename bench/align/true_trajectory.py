#!/usr/bin/env python3
"""Write a capture's true t_world_camera (W = camera at the first frame's exposure midpoint)
as TUM, for `flyscan rectify --trajectory`: isolates alignment error from rectification's.
usage: true_trajectory.py CAPTURE OUT.tum
"""
import sys
import numpy as np
from truth import world_of, quat_to_rot


def rot_to_quat(R):
    w = np.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
    y = np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2
    z = np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2
    x = np.copysign(x, R[2, 1] - R[1, 2])
    y = np.copysign(y, R[0, 2] - R[2, 0])
    z = np.copysign(z, R[1, 0] - R[0, 1])
    return x, y, z, w


def main():
    cap, out = sys.argv[1], sys.argv[2]
    w_inv = np.linalg.inv(world_of(cap))
    with open(out, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for line in open(f"{cap}/truth/trajectory.tum"):
            if not line.strip() or line.startswith("#"):
                continue
            r = line.split()
            T = np.eye(4)
            T[:3, :3] = quat_to_rot(*map(float, r[4:8]))
            T[:3, 3] = list(map(float, r[1:4]))
            W = w_inv @ T
            x, y, z, w = rot_to_quat(W[:3, :3])
            f.write(f"{r[0]} {W[0,3]:.9f} {W[1,3]:.9f} {W[2,3]:.9f} {x:.12f} {y:.12f} {z:.12f} {w:.12f}\n")


if __name__ == "__main__":
    main()
