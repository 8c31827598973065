#!/usr/bin/env python3
"""Open3D's multiway registration (its tutorial's recipe) on the same clouds as flyscan's
multiway benchmark (bench/multiway/run.sh): every pair registered by FPFH + RANSAC and
point-to-plane ICP, a pose graph with odometry edges (k, k+1) and loop-closure edges (the rest,
uncertain), solved by global_optimization (Levenberg-Marquardt with line processes, edge prune
threshold 0.25, reference node 0).

usage: open3d_multiway.py OUT.json CLOUD0.ply CLOUD1.ply ...   (clouds in their own frames)
Writes per-scan transforms into the first scan's frame and timings. Threads: OpenMP's.
"""
import json, sys, time
from time import process_time as cpu
import numpy as np
import open3d as o3d

reg = o3d.pipelines.registration
VOXEL_FEATURES = 0.5   # as bench/align: normals 1 m, features 2.5 m, inliers 0.75 m
VOXEL_ICP = 0.05
ICP_DISTANCE = 0.5


def prepare(path):
    pc = o3d.io.read_point_cloud(path)
    down = pc.voxel_down_sample(VOXEL_FEATURES)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * VOXEL_FEATURES, max_nn=30))
    feat = reg.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * VOXEL_FEATURES, max_nn=100))
    fine = pc.voxel_down_sample(VOXEL_ICP)
    fine.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=20))
    return {"points": len(pc.points), "down": down, "feat": feat, "fine": fine}


def pair(src, tgt):
    g = reg.registration_ransac_based_on_feature_matching(
        src["down"], tgt["down"], src["feat"], tgt["feat"], True, 1.5 * VOXEL_FEATURES,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(1.5 * VOXEL_FEATURES)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    r = reg.registration_icp(
        src["fine"], tgt["fine"], ICP_DISTANCE, g.transformation,
        reg.TransformationEstimationPointToPlane(reg.GMLoss(k=0.5 * ICP_DISTANCE)),
        reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=30))
    info = reg.get_information_matrix_from_point_clouds(
        src["fine"], tgt["fine"], ICP_DISTANCE, r.transformation)
    return r.transformation, info, r.fitness, r.inlier_rmse


def main():
    out_path, paths = sys.argv[1], sys.argv[2:]
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    t0, c0 = time.perf_counter(), cpu()
    clouds = [prepare(p) for p in paths]
    t1, c1 = time.perf_counter(), cpu()
    graph = reg.PoseGraph()
    odometry = np.eye(4)
    graph.nodes.append(reg.PoseGraphNode(odometry))
    pairs = []
    n = len(clouds)
    for s in range(n):
        for t in range(s + 1, n):
            # Open3D's convention: the transform maps the source (s) into the target (t)...
            T, info, fit, rmse = pair(clouds[s], clouds[t])
            pairs.append({"source": s, "target": t, "fitness": fit, "rmse_m": rmse,
                          "t_target_source": np.asarray(T).tolist()})
            if t == s + 1:
                odometry = T @ odometry
                graph.nodes.append(reg.PoseGraphNode(np.linalg.inv(odometry)))
                graph.edges.append(reg.PoseGraphEdge(s, t, T, info, uncertain=False))
            else:
                graph.edges.append(reg.PoseGraphEdge(s, t, T, info, uncertain=True))
    t2, c2 = time.perf_counter(), cpu()
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=ICP_DISTANCE, edge_prune_threshold=0.25,
        preference_loop_closure=1.0, reference_node=0)
    reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                            reg.GlobalOptimizationConvergenceCriteria(), option)
    t3, c3 = time.perf_counter(), cpu()
    # ...and a node's pose maps scan k into the reference (scan 0) frame.
    poses = [np.asarray(node.pose).tolist() for node in graph.nodes]
    json.dump({"open3d": o3d.__version__, "points": [c["points"] for c in clouds],
               "poses": poses, "pairs": pairs, "edges_kept": len(graph.edges),
               "prepare_s": t1 - t0, "pairs_s": t2 - t1, "graph_s": t3 - t2,
               "prepare_cpu_s": c1 - c0, "pairs_cpu_s": c2 - c1, "graph_cpu_s": c3 - c2},
              open(out_path, "w"), indent=1)


if __name__ == "__main__":
    main()
