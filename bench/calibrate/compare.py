"""Rotation and translation error of an estimated rig.json against the truth, one table row."""
import json
import math
import sys

est, truth, diag, scene, scale, seed, seconds = sys.argv[1:8]
a = json.load(open(est))["extrinsic"]
b = json.load(open(truth))["extrinsic"]
d = json.load(open(diag))["diagnostics"]
qa, qb = a["rotation_wxyz"], b["rotation_wxyz"]
dot = abs(sum(x * y for x, y in zip(qa, qb)))
rot = math.degrees(2 * math.acos(min(1.0, dot)))
tr = math.dist(a["translation_m"], b["translation_m"]) * 1000
print(f"{scene:<7} {scale:<5} {seed:<5} {rot:12.4f} {tr:12.2f} {d['sigma_rotation_deg']:10.4f} "
      f"{d['sigma_translation_m'] * 1000:10.2f} {d['matches_before_ransac']:8d} {d['matches_after_ransac']:8d} "
      f"{d['refine_patches']:8d} {float(seconds):8.1f}")
