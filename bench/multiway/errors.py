#!/usr/bin/env python3
"""Errors of each scan's transform into the first scan's frame against the simulator's truth,
for flyscan (transforms.json) and Open3D (open3d_multiway.py's output), and the table; with
--survey, also the `survey` job's (its artifacts as `flyscan submit -o` downloads them).

usage: errors.py FLYSCAN_OUT OPEN3D.json [--survey SURVEY_OUT] CAPTURE0 CAPTURE1 ...
"""
import json, os, sys
import numpy as np
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "align"))
from truth import world_of, quat_to_rot  # noqa: E402


def err(T, truth):
    d = np.linalg.inv(truth) @ T
    ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(T[:3, 3] - truth[:3, 3])), float(ang)


def transforms(out_dir):
    """Each scan's transform in a transforms.json, as 4 x 4 matrices."""
    poses = []
    for e in json.load(open(os.path.join(out_dir, "transforms.json")))["scans"]:
        w, x, y, z = e["rotation_wxyz"]
        T = np.eye(4)
        T[:3, :3] = quat_to_rot(x, y, z, w)
        T[:3, 3] = e["translation_m"]
        poses.append(T)
    return poses


def main():
    fly_dir, o3d_path, caps = sys.argv[1], sys.argv[2], sys.argv[3:]
    survey_dir = None
    if caps[:1] == ["--survey"]:
        survey_dir, caps = caps[1], caps[2:]
    w0 = world_of(caps[0])
    truths = [np.linalg.inv(w0) @ world_of(c) for c in caps]
    fly = transforms(fly_dir)
    survey = transforms(survey_dir) if survey_dir else None
    if survey is not None and len(survey) != len(caps):
        raise SystemExit(f"the survey job has {len(survey)} scans, not {len(caps)}")
    o = json.load(open(o3d_path))
    peer = [np.array(p) for p in o["poses"]]
    diag = json.load(open(os.path.join(fly_dir, "diagnostics.json")))
    mw = diag.get("multiway", {})
    job_head = " `survey` job error |" if survey else ""
    print(f"| scan | flyscan align error |{job_head} Open3D multiway error | flyscan σ (formal) |")
    print("|---|---|---|---|" + ("---|" if survey else ""))
    worst = {"flyscan": [0, 0], "open3d": [0, 0], "survey": [0, 0]}
    cell = lambda t, r: f"{t * 1e3:.2f} mm, {r:.4f}°"
    for k, c in enumerate(caps):
        ft, fr = err(fly[k], truths[k])
        ot, orr = err(peer[k], truths[k])
        st_, sr_ = err(survey[k], truths[k]) if survey else (0, 0)
        for key, (t, r) in (("flyscan", (ft, fr)), ("open3d", (ot, orr)), ("survey", (st_, sr_))):
            worst[key] = [max(worst[key][0], t), max(worst[key][1], r)]
        s = mw.get("scans", [{}] * len(caps))[k]
        st = s.get("sigma_translation_m") or [0, 0, 0]
        sr = s.get("sigma_rotation_deg") or [0, 0, 0]
        job = f" {cell(st_, sr_)} |" if survey else ""
        print(f"| {os.path.basename(c)} | {cell(ft, fr)} |{job} {cell(ot, orr)} "
              f"| {max(st) * 1e3:.3f} mm, {max(sr):.5f}° |")
    job = f" **{cell(*worst['survey'])}** |" if survey else ""
    print(f"| **worst** | **{cell(*worst['flyscan'])}** |{job} {cell(*worst['open3d'])} | |")
    if survey:
        # The job aligned the clouds it rectified itself (from the same captures and their
        # trajectories): how far its transforms are from flyscan align's on the PLY files.
        gap = [err(survey[k], fly[k]) for k in range(len(caps))]
        print(f"\nsurvey job vs flyscan align: largest difference {max(g[0] for g in gap) * 1e3:.2f} mm, "
              f"{max(g[1] for g in gap):.4f}°")
        sd = json.load(open(os.path.join(survey_dir, "diagnostics.json")))
        smw = sd.get("multiway", {})
        kept = [p for p in smw.get("pairs", []) if p.get("verdict") in ("kept", "kept_bridge")]
        t = sd.get("timings_s", {})
        print(f"survey job: {smw.get('registered_pairs')} of {smw.get('candidate_pairs')} pairs "
              f"registered, {len(kept)} kept; load {t.get('load', 0):.1f} s, align "
              f"{t.get('align', 0):.1f} s wall")
    # Each pair's own registration against the truth, as the tools registered it.
    # Open3D's pairs map its "source" (the earlier scan) into its "target" (the later one).
    o3d_pairs = {(p["source"], p["target"]): p for p in o["pairs"]}
    print("\n| pair (source → target) | flyscan registration error | flyscan score, conflicts, verdict "
          "| Open3D registration error | Open3D fitness |")
    print("|---|---|---|---|---|")
    for p in mw.get("pairs", []):
        i, j = p["target"], p["source"]
        truth = np.linalg.inv(truths[i]) @ truths[j]
        cell = "not registered"
        if p.get("t_target_source"):
            t = p["t_target_source"]
            T = np.eye(4)
            T[:3, :3] = quat_to_rot(*t["rotation"])
            T[:3, 3] = t["translation"]
            dt, dr = err(T, truth)
            cell = f"{dt * 1e3:.2f} mm, {dr:.4f}°"
        c = p.get("free_space_conflicts")
        fly_note = f"{p.get('score', 0):.3f}, {'–' if c is None else f'{c:.4f}'}, {p.get('verdict')}"
        q = o3d_pairs.get((i, j))
        o_cell, o_fit = "–", "–"
        if q and "t_target_source" in q:
            dt, dr = err(np.linalg.inv(np.array(q["t_target_source"])), truth)
            o_cell, o_fit = f"{dt * 1e3:.2f} mm, {dr:.4f}°", f"{q['fitness']:.3f}"
        print(f"| {os.path.basename(caps[j])} → {os.path.basename(caps[i])} | {cell} | {fly_note} "
              f"| {o_cell} | {o_fit} |")
    kept = [p for p in mw.get("pairs", []) if p.get("verdict") in ("kept", "kept_bridge")]
    cut = [p for p in mw.get("pairs", []) if p.get("verdict") == "cut"]
    print(f"\nflyscan: {mw.get('registered_pairs')} of {mw.get('candidate_pairs')} pairs registered, "
          f"{len(kept)} kept, {len(cut)} cut")
    print(f"Open3D: {len(o['pairs'])} pairs registered, {o['edges_kept']} edges kept after pruning")
    print(f"Open3D time: prepare {o['prepare_s']:.1f} s wall / {o['prepare_cpu_s']:.1f} s CPU, "
          f"pairs {o['pairs_s']:.1f} / {o['pairs_cpu_s']:.1f} s, graph {o['graph_s']:.2f} / "
          f"{o['graph_cpu_s']:.2f} s")
    t = diag.get("timings_s", {})
    print(f"flyscan time: load {t.get('load', 0):.1f} s, align {t.get('align', 0):.1f} s wall")


if __name__ == "__main__":
    main()
