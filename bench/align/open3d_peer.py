#!/usr/bin/env python3
"""Open3D on the same clouds and settings as flyscan's alignment benchmark (bench/align/run.sh).

usage: open3d_peer.py TARGET.ply SOURCE.ply TRUTH.json OUT.json [--icp-only]
TRUTH.json: {"t_target_source": 4x4, "icp_init": 4x4}. Prints and writes timings and errors.
Threads: OpenMP's (OMP_NUM_THREADS), all cores by default.
"""
import json, sys, time
from time import process_time as cpu
import numpy as np
import open3d as o3d

reg = o3d.pipelines.registration


def errors(T, truth):
    d = np.linalg.inv(truth) @ T
    ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(T[:3, 3] - truth[:3, 3])), float(ang)


def main():
    tgt_path, src_path, truth_path, out_path = sys.argv[1:5]
    cfg = json.load(open(truth_path))
    truth = np.array(cfg["t_target_source"])
    init = np.array(cfg["icp_init"])
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    target = o3d.io.read_point_cloud(tgt_path)
    source = o3d.io.read_point_cloud(src_path)
    out = {"open3d": o3d.__version__, "points": [len(target.points), len(source.points)]}

    # ICP: point-to-plane, Geman-McClure, one pairing distance, from a perturbed truth.
    icp_voxel, d = 0.05, 0.5
    t0, c0 = time.perf_counter(), cpu()
    tv = target.voxel_down_sample(icp_voxel)
    sv = source.voxel_down_sample(icp_voxel)
    tv.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=20))
    tv.orient_normals_towards_camera_location(np.zeros(3))
    t1, c1 = time.perf_counter(), cpu()
    r = reg.registration_icp(
        sv, tv, d, init,
        reg.TransformationEstimationPointToPlane(reg.GMLoss(k=0.5 * d)),
        reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=30),
    )
    t2, c2 = time.perf_counter(), cpu()
    dt, dr = errors(r.transformation, truth)
    out["icp"] = {"prepare_s": t1 - t0, "icp_s": t2 - t1,
                  "prepare_cpu_s": c1 - c0, "icp_cpu_s": c2 - c1, "translation_error_m": dt,
                  "rotation_error_deg": dr, "fitness": r.fitness, "rmse_m": r.inlier_rmse,
                  "points": [len(tv.points), len(sv.points)]}

    if "--icp-only" in sys.argv[5:]:
        json.dump(out, open(out_path, "w"), indent=1)
        print(json.dumps(out, indent=1))
        return

    # Global: FPFH + RANSAC (Open3D's recipe), then the same ICP refinement.
    v = 0.5
    t0, c0 = time.perf_counter(), cpu()
    feats = []
    for pc in (source, target):
        down = pc.voxel_down_sample(v)
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
        down.orient_normals_towards_camera_location(np.zeros(3))
        f = reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100))
        feats.append((down, f))
    (sd, sf), (td, tf) = feats
    g = reg.registration_ransac_based_on_feature_matching(
        sd, td, sf, tf, True, 1.5 * v,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * v)],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    t1, c1 = time.perf_counter(), cpu()
    gt, gr = errors(g.transformation, truth)
    r = reg.registration_icp(
        sv, tv, d, g.transformation,
        reg.TransformationEstimationPointToPlane(reg.GMLoss(k=0.5 * d)),
        reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=30),
    )
    t2, c2 = time.perf_counter(), cpu()
    ft, fr = errors(r.transformation, truth)
    out["global"] = {"global_s": t1 - t0, "icp_s": t2 - t1,
                     "global_cpu_s": c1 - c0, "icp_cpu_s": c2 - c1,
                     "global_translation_error_m": gt, "global_rotation_error_deg": gr,
                     "translation_error_m": ft, "rotation_error_deg": fr, "fitness": r.fitness}
    json.dump(out, open(out_path, "w"), indent=1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
