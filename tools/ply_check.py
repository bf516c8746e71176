#!/usr/bin/env python3
"""Renders a hislam map.ply with an independent INRIA-convention rasterizer and compares.

The renderer is gswarp (PyPI, Apache-2.0), a port of INRIA's diff-gaussian-rasterization to
NVIDIA Warp, run on Warp's CPU device (no GPU needed): gswarp's own preprocessing (INRIA
projection through the view and projection matrices, EWA covariance with the 0.3 px^2
dilation, SH degree 0 colour with the +0.5 and the clamp at 0, 3-sigma radius, 16x16 tile
binning and per-tile depth sort). Its tile renderer cannot run on the CPU (Warp runs tile kernels
with block_dim 1 there, so its cooperative 256-Gaussian batches see one Gaussian: a black image
for one Gaussian, 4.4 dB on the Replica map), so the blending is `blend_kernel` below, a line by
line port of INRIA's renderCUDA (per pixel, front to back over its tile's sorted list; skip
power > 0 and alpha < 1/255, alpha = min(0.99, o exp(power)), stop before T < 1e-4). On a CUDA
machine `--blend gswarp` uses gswarp's own renderer instead (not yet run: no CUDA machine was
available when this was written).

Input: the `views/` folder that `hislam fit-map --views` writes (views.json, per view the
target `NNNNNN_gt.npy` and hislam's render `NNNNNN_hislam.npy`). Output: per-view and mean
PSNR of gswarp vs hislam's render, gswarp vs the target and hislam vs the target, as a table on
stdout and as JSON with --json.

    tools/ply_check.py --setup VENV               # creates VENV, installs the pinned packages
    VENV/bin/python tools/ply_check.py VIEWS_DIR [--ply MAP] [--json OUT] [--principal K]

`--principal K` (default) offsets the INRIA projection matrix so that the principal point is the
views' (cx, cy) in hislam's convention (pixel centres at integers): the map rendered with the
views' poses and intrinsics. `--principal centred` is what an INRIA viewer does with a field of
view alone (cx = (W - 1) / 2, cy = (H - 1) / 2 in that convention; equal to K for Replica at full
size). `--principal hislam2` is HI-SLAM2's matrix from K (P[0,2] = (2 cx - W) / W), half a pixel
off in hislam's convention.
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
    py = os.path.join(venv, "bin", "python")
    if not os.path.exists(py):
        subprocess.check_call([sys.executable, "-m", "venv", venv])
    probe = "import gswarp, warp, torch; assert gswarp.__version__ == '1.1.0'"
    if subprocess.call([py, "-c", probe], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) == 0:
        return
    # One retry: a first install of the large wheels has failed once here for no lasting reason.
    if subprocess.call([py, "-m", "pip", "install", "-q", *PINS]) != 0:
        subprocess.check_call([py, "-m", "pip", "install", "-q", *PINS])
    # Compile gswarp's Warp kernels once (cached under ~/.cache/warp).
    subprocess.check_call([py, "-c", "import warp; warp.init()"], stdout=subprocess.DEVNULL)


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
        # ndc2Pix(v, S) = ((v + 1) S - 1) / 2, so this offset puts the principal point at
        # (cx, cy) in hislam's pixel-centre-at-integer convention: exactly hislam's camera.
        p[0, 2] = (2.0 * view["cx"] + 1.0 - w) / w
        p[1, 2] = (2.0 * view["cy"] + 1.0 - h) / h
    elif principal == "hislam2":
        # HI-SLAM2's getProjectionMatrix from K: the principal point lands at cx - 0.5.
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


_BLEND = None


def blend_kernel():
    """INRIA's renderCUDA, one thread per pixel (no shared memory), as a Warp kernel."""
    global _BLEND
    if _BLEND is not None:
        return _BLEND
    import warp as wp

    @wp.kernel
    def blend(
        ranges: wp.array(dtype=wp.int32),
        point_list: wp.array(dtype=wp.int32),
        xy: wp.array(dtype=wp.vec2),
        conic_opacity: wp.array(dtype=wp.vec4),
        rgb: wp.array(dtype=wp.vec3),
        width: int,
        grid_x: int,
        out: wp.array(dtype=wp.vec3),
    ):
        tid = wp.tid()
        px = tid % width
        py = tid // width
        tile = (py // 16) * grid_x + px // 16
        start = ranges[2 * tile]
        end = ranges[2 * tile + 1]
        t = float(1.0)
        c = wp.vec3(0.0, 0.0, 0.0)
        for k in range(start, end):
            gi = point_list[k]
            d = xy[gi] - wp.vec2(float(px), float(py))
            co = conic_opacity[gi]
            power = -0.5 * (co[0] * d[0] * d[0] + co[2] * d[1] * d[1]) - co[1] * d[0] * d[1]
            if power > 0.0:
                continue
            alpha = wp.min(0.99, co[3] * wp.exp(power))
            if alpha < 1.0 / 255.0:
                continue
            test_t = t * (1.0 - alpha)
            if test_t < 0.0001:
                break
            c = c + rgb[gi] * (alpha * t)
            t = test_t
        out[tid] = c

    _BLEND = blend
    return blend


def render_cpu(g, view, principal: str):
    """gswarp's preprocessing and binning on Warp's CPU device, then [`blend_kernel`]."""
    import numpy as np
    import torch
    import warp as wp
    from gswarp._internal.backends.warp.binning_ops import _build_binning_state
    from gswarp._internal.backends.warp.preprocess_ops import preprocess_gaussians

    wv, full, campos, tanx, tany = inria_camera(view, principal)
    w, h = int(view["width"]), int(view["height"])
    n = g["xyz"].shape[0]
    rot = g["rot"] / np.linalg.norm(g["rot"], axis=1, keepdims=True)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    with torch.no_grad():
        pre = preprocess_gaussians(
            t(g["xyz"]), wv, full, h, w, tanx, tany,
            scales=t(np.exp(g["scale"])), rotations=t(rot), scale_modifier=1.0,
            shs=t(g["f_dc"]).reshape(n, 1, 3), degree=0, campos=campos,
            opacities=t(1.0 / (1.0 + np.exp(-g["opacity"]))).reshape(n, 1), prefiltered=False,
        )
        b = _build_binning_state(pre, h, w)
    arr = lambda x, dt: wp.from_torch(x.detach().contiguous(), dtype=dt)  # noqa: E731
    out = wp.zeros(w * h, dtype=wp.vec3, device="cpu")
    wp.launch(
        blend_kernel(), dim=w * h, device="cpu",
        inputs=[
            arr(b.ranges.reshape(-1).to(torch.int32), wp.int32),
            arr(b.point_list.reshape(-1).to(torch.int32), wp.int32),
            arr(pre.points_xy_image.reshape(-1, 2).to(torch.float32), wp.vec2),
            arr(pre.conic_opacity.reshape(-1, 4).to(torch.float32), wp.vec4),
            arr(pre.rgb.reshape(-1, 3).to(torch.float32), wp.vec3),
            w, int(b.grid_x),
        ],
        outputs=[out],
    )
    return out.numpy().reshape(h, w, 3)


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
    ap.add_argument("--principal", choices=["K", "centred", "hislam2"], default="K")
    ap.add_argument("--blend", choices=["inria", "gswarp"], default="inria",
                    help="inria: gswarp preprocessing + the INRIA blend port on the CPU; "
                         "gswarp: gswarp's own tile renderer (CUDA only)")
    ap.add_argument("--setup", metavar="VENV", help="create VENV with the pinned packages and exit")
    a = ap.parse_args()
    if a.setup:
        setup(a.setup)
        return 0
    if not a.views:
        ap.error("VIEWS_DIR is required")
    import numpy as np
    import torch

    if a.blend == "gswarp" and not torch.cuda.is_available():
        print("ply_check: --blend gswarp needs a CUDA device (Warp's CPU device runs tile kernels "
              "with block_dim 1 and renders wrong images); use --blend inria", file=sys.stderr)
        return 3
    render = render_gswarp if a.blend == "gswarp" else render_cpu

    with open(os.path.join(a.views, "views.json")) as f:
        meta = json.load(f)
    ply = a.ply or os.path.join(a.views, meta["ply"])
    g = read_ply(ply)
    rows = []
    t0 = time.time()
    for v in meta["views"]:
        gt = np.load(os.path.join(a.views, v["gt"]))
        hs = np.load(os.path.join(a.views, v["hislam"]))
        gw = render(g, v, a.principal)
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
    print(f"{len(g['xyz'])} Gaussians, {len(rows)} views, principal point {a.principal}, blend {a.blend}, "
          f"render options {meta.get('render_options')}, {time.time() - t0:.1f} s")
    print("| frame | gswarp vs hislam (dB) | gswarp vs GT (dB) | hislam vs GT (dB) |")
    print("|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['frame']} | {r['gswarp_vs_hislam']:.2f} | {r['gswarp_vs_gt']:.2f} | {r['hislam_vs_gt']:.2f} |")
    print(f"| mean | {mean['gswarp_vs_hislam']:.2f} | {mean['gswarp_vs_gt']:.2f} | {mean['hislam_vs_gt']:.2f} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"mean": mean, "views": rows, "principal": a.principal, "blend": a.blend, "gaussians": len(g["xyz"])}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
