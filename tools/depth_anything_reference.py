#!/usr/bin/env python3
"""Makes the PyTorch reference fixtures of kernels/depth_anything (Depth Anything V2 in Rust).

Builds transformers' `DepthAnythingForDepthEstimation` (the V2 architecture: DINOv2 backbone,
DPT neck and relative-depth head) from a REDUCED config with seeded random weights, runs it on a
small seeded random image preprocessed like the original repository's `image2tensor`, and writes

    kernels/depth_anything/tests/fixtures/weights.safetensors    the weights, ORIGINAL key layout
    kernels/depth_anything/tests/fixtures/reference.safetensors  image (u8 HWC), input, output
    kernels/depth_anything/tests/fixtures/hf_keys.json           transformers' key names + shapes

The weights are random, not a trained model: the fixture checks the arithmetic only.

Setup (once; any torch CPU build works, e.g. from https://download.pytorch.org/whl/cpu):

    python3 -m venv VENV && VENV/bin/pip install torch transformers safetensors numpy
    VENV/bin/python tools/depth_anything_reference.py [--out DIR]

Made with torch 2.16.0, transformers 5.27.1 (December 2026).

Two choices that make the reference the ORIGINAL model rather than transformers' port:
* Position embeddings: the original DINOv2 (`interpolate_pos_encoding`) resamples them with
  `F.interpolate(scale_factor=((h0 + 0.1) / M, (w0 + 0.1) / M), mode="bicubic")`; transformers 5
  uses `size=(h0, w0)`, which maps coordinates slightly differently. The script replaces
  transformers' method by the original's (below, `original_interpolate_pos_encoding`).
* Preprocessing: the original resizes the [0, 1] float image with cv2.INTER_CUBIC (A = -0.75,
  half-pixel centres, replicated edges), which is `F.interpolate(mode="bicubic",
  align_corners=False)` with the output size; transformers' image processor uses PIL's
  antialiased bicubic instead, so it is not used.

Key mapping transformers -> original (also in kernels/depth_anything/src/keys.rs):
    backbone.embeddings.cls_token / mask_token / position_embeddings -> pretrained.cls_token / mask_token / pos_embed
    backbone.embeddings.patch_embeddings.projection -> pretrained.patch_embed.proj
    backbone.encoder.layer.N.{norm1,norm2,mlp.fc1,mlp.fc2} -> pretrained.blocks.N.(same)
    backbone.encoder.layer.N.attention.{q,k,v}_proj -> pretrained.blocks.N.attn.qkv (rows q, k, v)
    backbone.encoder.layer.N.attention.o_proj -> pretrained.blocks.N.attn.proj
    backbone.encoder.layer.N.layer_scale{1,2}.lambda1 -> pretrained.blocks.N.ls{1,2}.gamma
    backbone.layernorm -> pretrained.norm
    neck.reassemble_stage.layers.I.projection / resize -> depth_head.projects.I / resize_layers.I
    neck.convs.I -> depth_head.scratch.layer{I+1}_rn
    neck.fusion_stage.layers.I (I = 0..3) -> depth_head.scratch.refinenet{4-I}
        .projection -> .out_conv; .residual_layer{1,2}.convolution{1,2} -> .resConfUnit{1,2}.conv{1,2}
    head.conv1 / conv2 / conv3 -> depth_head.scratch.output_conv1 / output_conv2.0 / output_conv2.2
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re

import torch
import torch.nn.functional as F
from safetensors.torch import save_file
from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config
from transformers.models.dinov2 import modeling_dinov2

# The reduced architecture (kernels/depth_anything/tests/reference.rs builds the same Config).
EMBED_DIM, DEPTH, HEADS, POS_GRID = 24, 4, 2, 4
FEATURES, OUT_CHANNELS = 8, [4, 8, 16, 16]
# A 28x20 image at input_size 70: the lower-bound rule gives a 98x70 input (7x5 patches), so the
# 4x4 stored position embeddings are interpolated.
IMAGE_W, IMAGE_H, INPUT_SIZE = 28, 20, 70
SEED = 0
MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]


def original_interpolate_pos_encoding(self, embeddings, height, width):
    """The original DINOv2's interpolate_pos_encoding (interpolate_offset 0.1, no antialias)."""
    npatch = embeddings.shape[1] - 1
    n = self.position_embeddings.shape[1] - 1
    if npatch == n and height == width:
        return self.position_embeddings
    pos = self.position_embeddings.float()
    class_pos_embed = pos[:, :1]
    patch_pos_embed = pos[:, 1:]
    dim = embeddings.shape[-1]
    h0, w0 = height // 14, width // 14
    m = int(math.sqrt(n))
    assert n == m * m
    patch_pos_embed = F.interpolate(
        patch_pos_embed.reshape(1, m, m, dim).permute(0, 3, 1, 2),
        scale_factor=(float(h0 + 0.1) / m, float(w0 + 0.1) / m),
        mode="bicubic",
        antialias=False,
    )
    assert (h0, w0) == tuple(patch_pos_embed.shape[-2:])
    patch_pos_embed = patch_pos_embed.permute(0, 2, 3, 1).reshape(1, -1, dim)
    return torch.cat((class_pos_embed, patch_pos_embed), dim=1)


def input_size_for(w: int, h: int, input_size: int) -> tuple[int, int]:
    """The original's Resize(keep_aspect_ratio, ensure_multiple_of=14, lower_bound)."""
    s = max(input_size / h, input_size / w)

    def side(x: float) -> int:
        y = int(round(x / 14) * 14)  # Python's round is half-to-even, like np.round
        return int(math.ceil(x / 14) * 14) if y < input_size else y

    return side(s * w), side(s * h)


def seeded_init(model: torch.nn.Module, gen: torch.Generator) -> None:
    """Uniform weights of scale 1/sqrt(fan_in), norms near 1, small biases: random, not trained."""
    with torch.no_grad():
        for name, p in sorted(model.named_parameters()):
            u = torch.rand(p.shape, generator=gen, dtype=torch.float32) * 2 - 1
            if name.endswith(("cls_token", "mask_token", "position_embeddings")):
                p.copy_(0.5 * u)
            elif "lambda1" in name:
                p.copy_(0.5 + 0.2 * u)
            elif p.dim() == 1 and ("norm" in name):
                p.copy_(1.0 + 0.1 * u if name.endswith("weight") else 0.1 * u)
            elif p.dim() == 1:
                p.copy_(0.1 * u)
            else:
                fan_in = p[0].numel() if "resize" not in name or p.shape[2] == 3 else p.shape[0]
                p.copy_(u / math.sqrt(fan_in))
        # The last ReLU would zero the whole output of a random head: shift its input up, so
        # that the output is mostly positive (and still has some zeros).
        model.head.conv3.weight.mul_(20.0)
        model.head.conv3.bias.add_(1.0)


def hf_to_original(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out: dict[str, torch.Tensor] = {}
    qkv: dict[int, dict[str, torch.Tensor]] = {}
    for k, v in sd.items():
        m = re.fullmatch(r"backbone\.encoder\.layer\.(\d+)\.attention\.([qkv])_proj\.(weight|bias)", k)
        if m:
            qkv.setdefault(int(m[1]), {})[m[2] + m[3]] = v
            continue
        n = k
        n = n.replace("backbone.embeddings.position_embeddings", "pretrained.pos_embed")
        n = n.replace("backbone.embeddings.patch_embeddings.projection", "pretrained.patch_embed.proj")
        n = n.replace("backbone.embeddings.", "pretrained.")
        n = n.replace("backbone.layernorm", "pretrained.norm")
        n = re.sub(r"backbone\.encoder\.layer\.(\d+)\.", r"pretrained.blocks.\1.", n)
        n = n.replace("attention.o_proj", "attn.proj")
        n = re.sub(r"layer_scale(\d)\.lambda1", r"ls\1.gamma", n)
        n = re.sub(r"neck\.reassemble_stage\.layers\.(\d)\.projection", r"depth_head.projects.\1", n)
        n = re.sub(r"neck\.reassemble_stage\.layers\.(\d)\.resize", r"depth_head.resize_layers.\1", n)
        n = re.sub(r"neck\.convs\.(\d)", lambda m: f"depth_head.scratch.layer{int(m[1]) + 1}_rn", n)
        n = re.sub(
            r"neck\.fusion_stage\.layers\.(\d)\.",
            lambda m: f"depth_head.scratch.refinenet{4 - int(m[1])}.",
            n,
        )
        n = n.replace(".projection.", ".out_conv.")
        n = re.sub(r"residual_layer(\d)\.convolution(\d)", r"resConfUnit\1.conv\2", n)
        n = re.sub(r"^head\.conv1", "depth_head.scratch.output_conv1", n)
        n = re.sub(r"^head\.conv2", "depth_head.scratch.output_conv2.0", n)
        n = re.sub(r"^head\.conv3", "depth_head.scratch.output_conv2.2", n)
        out[n] = v
    for layer, d in qkv.items():
        for part in ("weight", "bias"):
            out[f"pretrained.blocks.{layer}.attn.qkv.{part}"] = torch.cat(
                [d["q" + part], d["k" + part], d["v" + part]], 0
            )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--out", default=os.path.join(here, "..", "kernels", "depth_anything", "tests", "fixtures"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    modeling_dinov2.Dinov2Embeddings.interpolate_pos_encoding = original_interpolate_pos_encoding
    torch.manual_seed(SEED)
    bc = Dinov2Config(
        hidden_size=EMBED_DIM,
        num_hidden_layers=DEPTH,
        num_attention_heads=HEADS,
        image_size=POS_GRID * 14,
        patch_size=14,
        layer_norm_eps=1e-6,
        hidden_act="gelu",
        out_indices=[1, 2, 3, 4],  # the outputs of blocks 0..3 (stage 0 is the embeddings)
        apply_layernorm=True,
        reshape_hidden_states=False,
    )
    cfg = DepthAnythingConfig(
        backbone_config=bc,
        fusion_hidden_size=FEATURES,
        neck_hidden_sizes=OUT_CHANNELS,
        reassemble_hidden_size=EMBED_DIM,
        head_hidden_size=32,
        patch_size=14,
        depth_estimation_type="relative",
    )
    model = DepthAnythingForDepthEstimation(cfg).eval()
    gen = torch.Generator().manual_seed(SEED)
    seeded_init(model, gen)

    image = (torch.rand((IMAGE_H, IMAGE_W, 3), generator=gen) * 256).floor().clamp(0, 255).to(torch.uint8)
    w, h = input_size_for(IMAGE_W, IMAGE_H, INPUT_SIZE)
    x = image.permute(2, 0, 1)[None].float() / 255.0
    x = F.interpolate(x, size=(h, w), mode="bicubic", align_corners=False)
    x = (x - torch.tensor(MEAN)[None, :, None, None]) / torch.tensor(STD)[None, :, None, None]
    with torch.no_grad():
        y = model(pixel_values=x).predicted_depth  # [1, H, W], relative inverse depth
    print(f"input {tuple(x.shape)}, output {tuple(y.shape)}, min {y.min():.4g} max {y.max():.4g}, "
          f"zero fraction {(y == 0).float().mean():.3f}")

    sd = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    orig = hf_to_original(sd)
    save_file({k: v.contiguous() for k, v in sorted(orig.items())}, os.path.join(args.out, "weights.safetensors"))
    save_file(
        {"image": image.contiguous(), "input": x.contiguous(), "output": y.contiguous()},
        os.path.join(args.out, "reference.safetensors"),
    )
    with open(os.path.join(args.out, "hf_keys.json"), "w") as f:
        json.dump({k: list(v.shape) for k, v in sorted(sd.items())}, f, indent=0)
        f.write("\n")
    for name in ("weights.safetensors", "reference.safetensors", "hf_keys.json"):
        print(name, os.path.getsize(os.path.join(args.out, name)), "bytes")


if __name__ == "__main__":
    main()
