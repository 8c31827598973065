#!/usr/bin/env python3
"""Peer figures for the tracking stage on a capture's own frames: Pillow (libjpeg-turbo) decode
to luma, and OpenCV's calcOpticalFlowPyrLK forward and back over consecutive frames, with the
settings of flyscan's tracker (window 15x15, 4 levels, 30 iterations, epsilon 0.01 px, 2,000
features re-detected with goodFeaturesToTrack when 2 % are lost, forward-backward check 0.5 px).

usage: bench/klt/sequence_peer.py CAPTURE [--frames N] [--threads T]
Prints per-frame milliseconds (median and mean) of: Pillow decode to luma, OpenCV forward +
backward tracking (each call builds its two pyramids: the binding takes images), detection; and the wall time of the whole sequence.
OpenCV has no wrap-around at the panorama's seam (its borders replicate), so its tracks there
are not comparable; the timing is.
"""
import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from PIL import Image


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("capture", type=Path)
    ap.add_argument("--frames", type=int, default=0, help="first N frames (0 = all)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--features", type=int, default=2000)
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    files = sorted((args.capture / "frames").glob("*.jpg"))
    if args.frames:
        files = files[: args.frames]
    if len(files) < 2:
        print("need at least two frames", file=sys.stderr)
        return 2
    win, levels, crit = (15, 15), 3, (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    decode, track, detect = [], [], []
    alive = []
    t_all = time.perf_counter()
    prev_pyr = None
    pts = None
    for k, f in enumerate(files):
        t = time.perf_counter()
        im = Image.open(f)
        im.draft("L", im.size)  # libjpeg's own grey output at full size, no colour conversion
        img = np.asarray(im.convert("L"))
        decode.append(time.perf_counter() - t)
        # The Python binding takes images, not prebuilt pyramids: each call builds both
        # images' pyramids itself (as compare.py's "pair total" does).
        pyr = img
        if prev_pyr is not None and pts is not None and len(pts):
            t = time.perf_counter()
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev_pyr, pyr, pts, None, winSize=win,
                                                  maxLevel=levels, criteria=crit)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(pyr, prev_pyr, nxt, None, winSize=win,
                                                    maxLevel=levels, criteria=crit)
            fb = np.linalg.norm((back - pts).reshape(-1, 2), axis=1)
            keep = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < 0.5)
            pts = nxt[keep]
            track.append(time.perf_counter() - t)
        missing = args.features - (0 if pts is None else len(pts))
        if pts is None or missing >= 0.02 * args.features:
            t = time.perf_counter()
            mask = np.full(img.shape, 255, np.uint8)
            if pts is not None:
                for x, y in pts.reshape(-1, 2):
                    cv2.circle(mask, (int(x), int(y)), 6, 0, -1)
            new = cv2.goodFeaturesToTrack(img, missing, 0.001, 6, mask=mask, blockSize=3)
            if new is not None:
                pts = new.astype(np.float32) if pts is None else np.vstack([pts, new.astype(np.float32)])
            detect.append(time.perf_counter() - t)
        alive.append(0 if pts is None else len(pts))
        prev_pyr = pyr
    wall = time.perf_counter() - t_all

    def row(name, xs):
        if not xs:
            return f"{name}: none"
        ms = [1e3 * x for x in xs]
        return f"{name}: median {statistics.median(ms):.1f} ms, mean {statistics.mean(ms):.1f} ms, total {sum(ms) / 1e3:.2f} s"

    print(f"OpenCV {cv2.__version__} ({args.threads} threads), Pillow {Image.__version__}, "
          f"{len(files)} frames of {img.shape[1]}x{img.shape[0]}")
    print(row("Pillow decode to luma", decode))
    print(row("OpenCV track forward + back (pyramids built inside each call)", track))
    print(row("OpenCV detection (goodFeaturesToTrack)", detect) + f" ({len(detect)} times)")
    print(f"live tracks per frame: mean {statistics.mean(alive):.0f}")
    print(f"wall: {wall:.2f} s = {1e3 * wall / len(files):.1f} ms a frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
