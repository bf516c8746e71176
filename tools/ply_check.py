#!/usr/bin/env python3
"""Renders a hislam map.ply with an independent INRIA-convention rasterizer and compares.

The renderer is gswarp (PyPI, Apache-2.0): a port of INRIA's diff-gaussian-rasterization to
NVIDIA Warp. It needs a CUDA device: on Warp's CPU device gswarp's projection and binning
run, but its tile renderer does not (Warp runs tile kernels with block_dim 1 on the CPU, so the
cooperative 256-pixel tile loads see one Gaussian per batch: measured 4.4 dB against hislam's
render on the Replica map, a black image for a single Gaussian). Without CUDA the script says so
and exits with status 3, so a caller can report the check as skipped. It reads the PLY exactly as an INRIA viewer does (f_dc through SH degree 0,
sigmoid opacity, exp scales, normalised wxyz quaternions) and builds the INRIA camera from the
field of view only (principal point at the image centre, like every INRIA viewer), so it sees
what a standard splat viewer shows.

Input: the `views/` folder that `hislam fit-map --views` writes (views.json, per view the
target `NNNNNN_gt.npy` and hislam's render `NNNNNN_hislam.npy`). Output: per-view and mean
PSNR of gswarp vs hislam's render, gswarp vs the target and hislam vs the target, as a table on
stdout and as JSON with --json.

    tools/ply_check.py --setup VENV               # creates VENV, installs the pinned packages
    VENV/bin/python tools/ply_check.py VIEWS_DIR [--ply MAP] [--json OUT] [--principal K]

`--principal centred` (default) is the INRIA camera (cx = (W - 1) / 2 in hislam's
pixel-centre-at-integer convention, cy likewise); `--principal K` shifts the INRIA projection
matrix to the views' (cx, cy) as HI-SLAM2 does (its P[0,2] = (2 cx - W) / W, which puts the
principal point at cx - 0.5 in hislam's convention): a measure of the half-pixel convention.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

# Exact versions the check was measured with (torch pulls its CUDA libraries from PyPI; none of
# them needs a GPU to load, and Warp runs the kernels on the CPU).
PINS = ["gswarp==1.1.0", "warp-lang==1.20.1", "torch==2.16.0", "numpy"]


def setup(venv: str) -> None:
    if not os.path.exists(os.path.join(venv, "bin", "python")):
        subprocess.check_call([sys.executable, "-m", "venv", venv])
    py = os.path.join(venv, "bin", "python")
    subprocess.check_call([py, "-m", "pip", "install", "-q", *PINS])


def read_ply(path: str):
    import numpy as np

    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: not a binary little-endian PLY")
    n = None
    fields = []
    types = {"float": "<f4", "float32": "<f4", "uint": "<u4", "uint32": "<u4", "int": "<i4", "int32": "<i4"}
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts[:1] == ["property"]:
            if parts[1] not in types:
                raise ValueError(f"{path}: property {parts[2]} has type {parts[1]}")
            fields.append((parts[2], types[parts[1]]))
    if n is None:
        raise ValueError(f"{path}: no vertex element")
    arr = np.frombuffer(data, dtype=np.dtype(fields), count=n, offset=end)
    col = {name: arr[name] for name, _ in fields}

    def stack(names):
        return np.stack([col[k] for k in names], axis=1).astype(np.float32)

    rest = sorted((k for k in col if k.startswith("f_rest_")), key=lambda k: int(k[7:]))
    if any(np.any(col[k] != 0) for k in rest):
        print("note: f_rest_* are not all zero; this check renders SH degree 0 only")
    return {
        "xyz": stack(["x", "y", "z"]),
        "f_dc": stack(["f_dc_0", "f_dc_1", "f_dc_2"]),
        "opacity": col["opacity"].astype(np.float32),
        "scale": stack(["scale_0", "scale_1", "scale_2"]),
        "rot": stack(["rot_0", "rot_1", "rot_2", "rot_3"]),
    }


def inria_camera(view, principal: str):
    """INRIA's world_view_transform, full_proj_transform and campos (row-vector convention)."""
    import torch

    w, h = view["width"], view["height"]
    fx, fy = view["fx"], view["fy"]
    rt = torch.eye(4, dtype=torch.float64)
    rt[:3, :3] = torch.tensor(view["rot_cw"], dtype=torch.float64)
    rt[:3, 3] = torch.tensor(view["t_cw"], dtype=torch.float64)
    znear, zfar = 0.01, 100.0
    tanx, tany = w / (2.0 * fx), h / (2.0 * fy)
    p = torch.zeros(4, 4, dtype=torch.float64)
    p[0, 0] = 1.0 / tanx
    p[1, 1] = 1.0 / tany
    if principal == "K":
        p[0, 2] = (2.0 * view["cx"] - w) / w
        p[1, 2] = (2.0 * view["cy"] - h) / h
    p[3, 2] = 1.0
    p[2, 2] = zfar / (zfar - znear)
    p[2, 3] = -(zfar * znear) / (zfar - znear)
    world_view = rt.T
    full = world_view @ p.T
    campos = torch.linalg.inv(world_view)[3, :3]
    f32 = lambda t: t.to(torch.float32).contiguous()  # noqa: E731
    return f32(world_view), f32(full), f32(campos), tanx, tany


def render_gswarp(g, view, principal: str):
    import numpy as np
    import torch
    import gswarp
    from gswarp._internal.frontend import common, standard_autograd
    from gswarp.methods.baseline_3dgs import METHOD

    wv, full, campos, tanx, tany = inria_camera(view, principal)
    settings = gswarp.GaussianRasterizationSettings(
        image_height=int(view["height"]),
        image_width=int(view["width"]),
        tanfovx=tanx,
        tanfovy=tany,
        bg=torch.zeros(3, device="cuda"),
        scale_modifier=1.0,
        viewmatrix=wv.cuda(),
        projmatrix=full.cuda(),
        sh_degree=0,
        campos=campos.cuda(),
        prefiltered=False,
        debug=False,
        antialiasing=False,
        auto_tune=False,
        auto_tune_verbose=False,
    )
    n = g["xyz"].shape[0]
    rot = g["rot"] / np.linalg.norm(g["rot"], axis=1, keepdims=True)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).cuda()  # noqa: E731
    dev = torch.device("cuda")
    with torch.no_grad():
        out = standard_autograd.rasterize_gaussians(
            common.plan_for(METHOD),
            t(g["xyz"]),
            torch.zeros(n, 3, device=dev),
            t(g["f_dc"]).reshape(n, 1, 3),
            torch.empty(0, device=dev),
            t(1.0 / (1.0 + np.exp(-g["opacity"]))).reshape(n, 1),
            t(np.exp(g["scale"])),
            t(rot),
            torch.empty(0, device=dev),
            settings,
        )
    return out[0].permute(1, 2, 0).cpu().numpy()


def psnr(a, b) -> float:
    import numpy as np

    a = np.clip(a, 0.0, 1.0).astype(np.float64)
    b = np.clip(b, 0.0, 1.0).astype(np.float64)
    mse = float(np.mean((a - b) ** 2))
    return 10.0 * math.log10(1.0 / mse) if mse > 0 else float("inf")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("views", nargs="?", help="the views/ folder of `hislam fit-map --views`")
    ap.add_argument("--ply", help="map to render (default: views.json's, ../map.ply)")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--principal", choices=["centred", "K"], default="centred")
    ap.add_argument("--setup", metavar="VENV", help="create VENV with the pinned packages and exit")
    a = ap.parse_args()
    if a.setup:
        setup(a.setup)
        return 0
    if not a.views:
        ap.error("VIEWS_DIR is required")
    import numpy as np
    import torch

    if not torch.cuda.is_available():
        print("ply_check: skipped: gswarp's tile renderer needs a CUDA device (Warp's CPU device "
              "runs tile kernels with block_dim 1 and renders wrong images)", file=sys.stderr)
        return 3

    with open(os.path.join(a.views, "views.json")) as f:
        meta = json.load(f)
    ply = a.ply or os.path.join(a.views, meta["ply"])
    g = read_ply(ply)
    rows = []
    t0 = time.time()
    for v in meta["views"]:
        gt = np.load(os.path.join(a.views, v["gt"]))
        hs = np.load(os.path.join(a.views, v["hislam"]))
        gw = render_gswarp(g, v, a.principal)
        if gw.shape != hs.shape:
            raise ValueError(f"frame {v['frame']}: gswarp {gw.shape} vs hislam {hs.shape}")
        rows.append(
            {
                "frame": v["frame"],
                "gswarp_vs_hislam": psnr(gw, hs),
                "gswarp_vs_gt": psnr(gw, gt),
                "hislam_vs_gt": psnr(hs, gt),
            }
        )
    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("gswarp_vs_hislam", "gswarp_vs_gt", "hislam_vs_gt")}
    print(f"{len(g['xyz'])} Gaussians, {len(rows)} views, principal point {a.principal}, "
          f"render options {meta.get('render_options')}, {time.time() - t0:.1f} s")
    print("| frame | gswarp vs hislam (dB) | gswarp vs GT (dB) | hislam vs GT (dB) |")
    print("|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['frame']} | {r['gswarp_vs_hislam']:.2f} | {r['gswarp_vs_gt']:.2f} | {r['hislam_vs_gt']:.2f} |")
    print(f"| mean | {mean['gswarp_vs_hislam']:.2f} | {mean['gswarp_vs_gt']:.2f} | {mean['hislam_vs_gt']:.2f} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"mean": mean, "views": rows, "principal": a.principal, "gaussians": len(g["xyz"])}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
