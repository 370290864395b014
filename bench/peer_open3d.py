#!/usr/bin/env python3
"""The Open3D peer of the zerobp pipeline: FPFH + RANSAC + point-to-plane
ICP (Open3D's reference global registration) on exactly the instance clouds
zerobp's segmentation produced (`zerobp estimate --export-segments DIR`),
writing a BOP result CSV that `zerobp eval` scores like zerobp's own.

    python bench/peer_open3d.py DATASET SEGMENTS_DIR OUT.csv

Parameters follow Open3D's global-registration tutorial, scaled like
zerobp's: voxel 0.03·diameter, normals at 2 voxels, FPFH at 5 voxels,
RANSAC correspondence distance 1.5 voxels with 100 000 iterations, ICP at
1.5 voxels. Score = ICP fitness × (1 − RMSE / threshold).
"""
import collections
import pathlib
import sys
import time

import numpy as np
import open3d as o3d


def load_model(dataset: pathlib.Path, obj_id: int):
    mesh = o3d.io.read_triangle_mesh(str(dataset / "models" / f"obj_{obj_id:06d}.ply"))
    if mesh.is_empty():
        raise SystemExit(f"error: model obj_{obj_id:06d}.ply missing or empty in {dataset / 'models'}")
    verts = np.asarray(mesh.vertices)
    # Diameter as BOP defines it (max vertex distance), on a subsample for speed.
    sub = verts[np.random.default_rng(0).choice(len(verts), min(len(verts), 3000), replace=False)]
    diameter = max(np.linalg.norm(sub[:, None] - sub[None], axis=-1).max(), 1e-6)
    mesh.compute_vertex_normals()
    cloud = mesh.sample_points_uniformly(number_of_points=20000)
    voxel = 0.03 * diameter
    down = cloud.voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
    return down, fpfh, voxel


def register(model, segment_path: pathlib.Path):
    down_m, fpfh_m, voxel = model
    scene = o3d.io.read_point_cloud(str(segment_path))
    if len(scene.points) < 20:
        return None
    down_s = scene.voxel_down_sample(voxel)
    if len(down_s.points) < 20:
        return None
    down_s.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    down_s.orient_normals_towards_camera_location(np.zeros(3))
    fpfh_s = o3d.pipelines.registration.compute_fpfh_feature(down_s, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
    reg = o3d.pipelines.registration
    ransac = reg.registration_ransac_based_on_feature_matching(
        down_m, down_s, fpfh_m, fpfh_s, True, 1.5 * voxel,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    icp = reg.registration_icp(down_m, down_s, 1.5 * voxel, ransac.transformation, reg.TransformationEstimationPointToPlane())
    score = icp.fitness * max(0.0, 1.0 - icp.inlier_rmse / (1.5 * voxel))
    return icp.transformation, score


def main() -> int:
    if len(sys.argv) != 4:
        print(__doc__, file=sys.stderr)
        return 2
    dataset, segs, out = map(pathlib.Path, sys.argv[1:])
    files = sorted(segs.glob("*.ply"))
    if not files:
        print(f"error: no segment clouds in {segs}: run zerobp estimate --export-segments {segs} first", file=sys.stderr)
        return 1
    o3d.utility.random.seed(0)
    by_frame = collections.defaultdict(list)
    for f in files:
        scene_id, im_id, obj_id, _ = (int(x) for x in f.stem.split("_"))
        by_frame[(scene_id, im_id)].append((obj_id, f))
    models = {}
    rows = ["scene_id,im_id,obj_id,score,R,t,time"]
    total = 0.0
    for n, ((scene_id, im_id), segments) in enumerate(sorted(by_frame.items())):
        t0 = time.perf_counter()
        estimates = []
        for obj_id, f in segments:
            if obj_id not in models:
                models[obj_id] = load_model(dataset, obj_id)
            r = register(models[obj_id], f)
            if r is not None:
                estimates.append((obj_id, *r))
        dt = time.perf_counter() - t0
        total += dt
        for obj_id, T, score in estimates:
            R = " ".join(f"{v:.9f}" for v in T[:3, :3].reshape(-1))
            t = " ".join(f"{v:.6f}" for v in T[:3, 3])
            rows.append(f"{scene_id},{im_id},{obj_id},{score:.6f},{R},{t},{dt:.6f}")
        print(f"[{n + 1}/{len(by_frame)}] scene {scene_id} image {im_id}: {len(estimates)} poses, {dt:.2f} s", file=sys.stderr)
    out.write_text("\n".join(rows) + "\n")
    print(f"wrote {len(rows) - 1} estimates to {out}; {total / max(len(by_frame), 1):.2f} s per frame", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
