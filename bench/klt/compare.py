#!/usr/bin/env python3
"""Runs OpenCV's calcOpticalFlowPyrLK on the frames and points that `flyscan-bench-klt prepare`
wrote, then scores every engine (the Rust ones from rust_results.json, and OpenCV) against the
exact truth and prints one markdown table, plus errors by latitude band.

Positions in the files use flyscan's convention (pixel (i, j) centred at (i + 0.5, j + 0.5));
OpenCV centres pixels at integers, so its input points are shifted by -0.5 and its output by
+0.5 here, at the boundary.

usage: compare.py DIR [--repeat 5]
"""
import json
import math
import sys
import time

import cv2
import numpy as np


def main():
    d = sys.argv[1]
    repeat = int(sys.argv[sys.argv.index("--repeat") + 1]) if "--repeat" in sys.argv else 5
    cfg = json.load(open(f"{d}/config.json"))
    w, h = cfg["width"], cfg["height"]
    pts = np.loadtxt(f"{d}/points.csv", delimiter=",", skiprows=1, ndmin=2)
    p0, truth = pts[:, 0:2], pts[:, 2:4]
    a = cv2.imread(f"{d}/a.png", cv2.IMREAD_GRAYSCALE)
    b = cv2.imread(f"{d}/b.png", cv2.IMREAD_GRAYSCALE)
    win = cfg["window"]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg["max_iterations"], cfg["epsilon_px"])
    cv_in = (p0 - 0.5).astype(np.float32).reshape(-1, 1, 2)
    times, pyr_times = [], []
    for _ in range(repeat):
        t = time.perf_counter()
        out, st, _err = cv2.calcOpticalFlowPyrLK(a, b, cv_in, None, winSize=(win, win),
                                                 maxLevel=cfg["levels"] - 1, criteria=crit)
        times.append((time.perf_counter() - t) * 1e3)
        t = time.perf_counter()
        cv2.buildOpticalFlowPyramid(a, (win, win), cfg["levels"] - 1, withDerivatives=True)
        cv2.buildOpticalFlowPyramid(b, (win, win), cfg["levels"] - 1, withDerivatives=True)
        pyr_times.append((time.perf_counter() - t) * 1e3)
    cv_pos = out.reshape(-1, 2).astype(np.float64) + 0.5
    cv_ok = st.reshape(-1) == 1
    # OpenCV keeps points it pushed past the right or left edge; fold them for scoring.
    cv_pos[:, 0] = np.mod(cv_pos[:, 0], w)
    engines = []
    for r in json.load(open(f"{d}/rust_results.json")):
        res = np.loadtxt(f"{d}/{r['file']}", delimiter=",", skiprows=1, ndmin=2)
        engines.append((r["name"], r["pyramid_ms"], r["pyramid_ms"] + r["track_ms"],
                        r["threads"], res[:, 0:2], res[:, 2] == 1))
    pyr = float(np.median(pyr_times))
    engines.append((f"OpenCV {cv2.__version__} calcOpticalFlowPyrLK", pyr, float(np.median(times)),
                    cv2.getNumThreads(), cv_pos, cv_ok))

    lat = (0.5 - p0[:, 1] / h) * 180.0
    n = len(p0)
    print(f"\n{w}x{h}, {n} points (|lat| <= {np.abs(lat).max():.1f} deg), window {win}x{win}, "
          f"{cfg['levels']} levels, {cfg['max_iterations']} iterations, eps {cfg['epsilon_px']} px; "
          f"median of {repeat} runs\n")
    print("| engine | threads | 2 pyramids ms | pair total ms (2 pyramids + track) | tracked | "
          "median err px | p95 err px | tracked with err > 1 px |")
    print("|---|---|---|---|---|---|---|---|")
    bands = [(0, 30), (30, 50), (50, 60), (60, 70), (70, 80), (80, 90)]
    band_rows = []
    for name, pyr_ms, total_ms, threads, pos, ok in engines:
        du = np.mod(pos[:, 0] - truth[:, 0] + w / 2, w) - w / 2
        err = np.hypot(du, pos[:, 1] - truth[:, 1])
        e = err[ok]
        med = float(np.median(e)) if len(e) else math.nan
        p95 = float(np.percentile(e, 95)) if len(e) else math.nan
        bad = int(np.sum(e > 1.0))
        print(f"| {name} | {threads} | {pyr_ms:.1f} | {total_ms:.1f} | {ok.mean() * 100:.1f}% | "
              f"{med:.4f} | {p95:.4f} | {bad} |")
        cells = []
        for lo, hi in bands:
            m = (np.abs(lat) >= lo) & (np.abs(lat) < hi)
            em = err[m & ok]
            cells.append(f"{np.median(em):.3f} / {np.percentile(em, 95):.3f} ({m.sum()}, "
                         f"{(m & ok).sum() / max(m.sum(), 1) * 100:.0f}%)" if len(em) else "-")
        band_rows.append((name, cells))
    print("\nError by |latitude| band: median / p95 px (points, tracked)\n")
    print("| engine | " + " | ".join(f"{lo}-{hi} deg" for lo, hi in bands) + " |")
    print("|---|" + "---|" * len(bands))
    for name, cells in band_rows:
        print(f"| {name} | " + " | ".join(cells) + " |")
    # Near the seam: points within one window of u = 0 or u = W.
    seam = (p0[:, 0] < win) | (p0[:, 0] > w - win)
    print(f"\nPoints within {win} px of the seam: {int(seam.sum())}; tracked there: " + ", ".join(
        f"{name}: {int((ok & seam).sum())}" for name, _, _, _, _, ok in engines))


if __name__ == "__main__":
    main()
