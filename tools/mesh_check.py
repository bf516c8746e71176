#!/usr/bin/env python3
"""Checks hislam's TSDF mesh (OUT/mesh.ply) against Open3D's TSDF fusion of the same inputs.

A run of the default graph writes renders/ (8-bit colour and 16-bit depth PNGs at the map's
intrinsics, renders.json with the intrinsics, the depth scale and each frame's camera-to-world
pose) and mesh.ply with mesh.json (the voxel, truncation, depth limit and weight threshold in the
run's SLAM units). This script fuses the same PNGs with the same intrinsics, poses and parameters
in Open3D's `VoxelBlockGrid` (the reference's fusion, spec 12.2: block resolution 16, the same
truncation and weight threshold), and prints the mean distance from each mesh's vertices to the
other mesh's surface, in voxels.

Two of VoxelBlockGrid's shortcuts are undone so that both fuse the same samples: its
`compute_unique_block_coordinates(depth, ...)` allocates blocks from every 4th pixel of every
4th row only (at the renders' low resolution whole strips of surface then stay unallocated),
so the blocks come from the point cloud of every pixel instead (`--depth-touch` keeps the
shortcut); and it reads a voxel's depth at pixel (int(u), int(v)), truncating, where hislam
(and Open3D's own pinhole convention, pixel centres at integers) takes the nearest pixel
(round(u), round(v)), so Open3D's integration gets the principal point moved by half a pixel
(`--no-half-pixel` keeps the truncation). (The legacy `ScalableTSDFVolume` of open3d 0.20.0 returns an
empty mesh here even for a single fronto-parallel plane, while `UniformTSDFVolume` meshes it, so
it is not used.)

    tools/mesh_check.py --setup VENV                  # creates VENV, installs the pinned packages
    VENV/bin/python tools/mesh_check.py OUT [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

PINS = ["open3d==0.20.0", "numpy"]


def setup(venv: str) -> None:
    py = os.path.join(venv, "bin", "python")
    if not os.path.exists(py):
        subprocess.check_call([sys.executable, "-m", "venv", venv])
    probe = "import open3d; assert open3d.__version__ == '0.20.0'"
    if subprocess.call([py, "-c", probe], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) == 0:
        return
    if subprocess.call([py, "-m", "pip", "install", "-q", *PINS]) != 0:
        subprocess.check_call([py, "-m", "pip", "install", "-q", *PINS])
    subprocess.check_call([py, "-c", probe])


def t_cw(q):
    """4x4 world-to-camera matrix of a TUM pose [tx ty tz qx qy qz qw] (camera-to-world)."""
    import numpy as np

    tx, ty, tz, x, y, z, w = q
    n = (x * x + y * y + z * z + w * w) ** 0.5
    x, y, z, w = x / n, y / n, z / n, w / n
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    m = np.eye(4)
    m[:3, :3] = r.T
    m[:3, 3] = -r.T @ np.array([tx, ty, tz])
    return m


def distances(src, dst):
    """Distances from the vertices of mesh `src` to the surface of mesh `dst` (legacy meshes)."""
    import numpy as np
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(dst))
    pts = o3d.core.Tensor(np.asarray(src.vertices, dtype=np.float32))
    return scene.compute_distance(pts).numpy()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", help="the run's output directory")
    ap.add_argument("--setup", metavar="VENV", help="create VENV with the pinned packages and exit")
    ap.add_argument("--json", help="write the figures as JSON here")
    ap.add_argument("--no-half-pixel", action="store_true", help="give Open3D the intrinsics as they are")
    ap.add_argument("--depth-touch", action="store_true", help="Open3D's block allocation from every 4th pixel")
    a = ap.parse_args()
    if a.setup:
        setup(a.setup)
        return 0
    if not a.out:
        ap.error("OUT is required")
    import numpy as np
    import open3d as o3d

    r = json.load(open(os.path.join(a.out, "renders", "renders.json")))
    m = json.load(open(os.path.join(a.out, "mesh.json")))
    voxel, trunc, dmax = m["voxel_slam"], m["trunc_slam"], m["depth_max_slam"]
    w, h = r["width"], r["height"]
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, r["fx"], r["fy"], r["cx"], r["cy"])
    # The nearest pixel in Open3D's integration too (module docstring).
    k_touch = o3d.core.Tensor(intr.intrinsic_matrix, o3d.core.Dtype.Float64)
    shift = 0.0 if a.no_half_pixel else 0.5
    kk = intr.intrinsic_matrix.copy()
    kk[0, 2] += shift
    kk[1, 2] += shift
    k = o3d.core.Tensor(kk, o3d.core.Dtype.Float64)
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3d.core.float32, o3d.core.float32, o3d.core.float32),  # colour 0..255
        attr_channels=((1), (1), (3)),
        voxel_size=voxel,
        block_resolution=16,
        block_count=200000,
        device=o3d.core.Device("CPU:0"),
    )
    for f in r["frames"]:
        name = os.path.join(a.out, "renders", f"{f['frame']:06d}")
        color = o3d.io.read_image(name + ".png")
        depth = o3d.io.read_image(name + "_depth.png")
        ext = t_cw(f["t_wc"])
        dt = o3d.t.geometry.Image.from_legacy(depth)
        ct = o3d.t.geometry.Image.from_legacy(color)
        e = o3d.core.Tensor(ext, o3d.core.Dtype.Float64)
        if a.depth_touch:
            blocks = vbg.compute_unique_block_coordinates(dt, k, e, r["depth_scale"], dmax, trunc / voxel)
        else:
            pcd = o3d.t.geometry.PointCloud.create_from_depth_image(dt, k_touch, e, r["depth_scale"], dmax, 1)
            blocks = vbg.compute_unique_block_coordinates(pcd, trunc / voxel)
        vbg.integrate(blocks, dt, ct, k, k, e, r["depth_scale"], dmax, trunc / voxel)
    ours = o3d.io.read_triangle_mesh(os.path.join(a.out, "mesh.ply"))
    result = {"voxel_slam": voxel, "frames": len(r["frames"]), "hislam_vertices": len(ours.vertices)}
    for tag, theirs in [
        ("voxel_block_grid", vbg.extract_triangle_mesh(weight_threshold=m["weight_threshold"]).to_legacy()),
    ]:
        d_ours = distances(ours, theirs) / voxel
        d_theirs = distances(theirs, ours) / voxel
        result[tag] = {
            "vertices": len(theirs.vertices),
            "hislam_to_open3d_mean_voxels": float(np.mean(d_ours)),
            "hislam_to_open3d_median_voxels": float(np.median(d_ours)),
            "open3d_to_hislam_mean_voxels": float(np.mean(d_theirs)),
            "open3d_to_hislam_median_voxels": float(np.median(d_theirs)),
        }
        x = result[tag]
        print(
            f"{tag}: {x['vertices']} vertices (hislam {len(ours.vertices)}); mean distance "
            f"hislam->open3d {x['hislam_to_open3d_mean_voxels']:.3f} voxel, "
            f"open3d->hislam {x['open3d_to_hislam_mean_voxels']:.3f} voxel (medians "
            f"{x['hislam_to_open3d_median_voxels']:.3f}, {x['open3d_to_hislam_median_voxels']:.3f})"
        )
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
