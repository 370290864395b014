"""Training pairs from BOP-layout synth datasets: half-resolution depth and
the boundary label.

The half-resolution depth is the exact rule the Rust side applies
(`zerobp_learned::boundary::half_depth`): each 2x2 block's mean over its
pixels with depth, 0 where none has depth. The label of a half-resolution
pixel is 1 when any full-resolution pixel of its block has an 8-neighbour
of another instance (the bin and the floor are instance 0); pixels without
depth get weight 0.
"""
from __future__ import annotations

import glob
import json
import os
import sys
import time

import numpy as np
from PIL import Image


def half_depth(z):
    """(H, W) metres, 0 = no depth -> (H//2, W//2), the mean of each 2x2
    block over the pixels with depth."""
    h, w = z.shape[0] // 2 * 2, z.shape[1] // 2 * 2
    z = z[:h, :w].astype(np.float64)
    valid = (z > 0).astype(np.float64)
    s = z.reshape(h // 2, 2, w // 2, 2).sum(axis=(1, 3))
    n = valid.reshape(h // 2, 2, w // 2, 2).sum(axis=(1, 3))
    return np.where(n > 0, s / np.maximum(n, 1), 0.0).astype(np.float32)


def boundary_label(inst):
    """(H, W) instance ids -> (H//2, W//2) uint8 boundary label."""
    h, w = inst.shape
    p = np.pad(inst, 1, mode="edge")
    b = np.zeros((h, w), dtype=bool)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv or du:
                b |= p[1 + dv:1 + dv + h, 1 + du:1 + du + w] != inst
    h2, w2 = h // 2 * 2, w // 2 * 2
    return b[:h2, :w2].reshape(h2 // 2, 2, w2 // 2, 2).any(axis=(1, 3)).astype(np.uint8)


def read_image(scene_dir, im_id, cam):
    """Depth (metres), instance map, fx of one image; raises naming the file."""
    dpath = os.path.join(scene_dir, "depth", f"{im_id:06d}.png")
    try:
        raw = np.asarray(Image.open(dpath), dtype=np.float64)
    except Exception as e:  # noqa: BLE001 - any unreadable file is named
        raise SystemExit(f"boundary data: cannot read depth {dpath}: {e}; re-run zerobp synth for it")
    z = raw * float(cam["depth_scale"]) / 1000.0
    inst = np.zeros(z.shape, dtype=np.int32)
    for m in sorted(glob.glob(os.path.join(scene_dir, "mask_visib", f"{im_id:06d}_*.png"))):
        k = int(os.path.basename(m).split("_")[1].split(".")[0])
        mask = np.asarray(Image.open(m)) > 0
        if mask.shape != z.shape:
            raise SystemExit(f"boundary data: {m} is {mask.shape}, its depth {z.shape}; the dataset is torn")
        inst[mask] = k + 1
    return z, inst, float(cam["cam_K"][0])


def load_dataset(roots, cache=None):
    """Every image under the BOP datasets `roots` (their `test/` scenes) as
    (depth_half, label, fx_half) arrays; cached in `cache` (.npz) when given."""
    if cache and os.path.exists(cache):
        d = np.load(cache)
        print(f"boundary data: {len(d['fx'])} images from cache {cache}", flush=True)
        return d["depth"], d["label"], d["fx"]
    items = []
    for root in roots:
        for scene in sorted(glob.glob(os.path.join(root, "test", "*"))):
            with open(os.path.join(scene, "scene_camera.json")) as f:
                cams = json.load(f)
            for k, cam in cams.items():
                items.append((scene, int(k), cam))
    if not items:
        raise SystemExit(f"boundary data: no images under {roots}; make them with zerobp synth --procedural N --out DIR")
    depth, label, fx = [], [], []
    t0 = time.time()
    shape = None
    for i, (scene, k, cam) in enumerate(items):
        z, inst, f = read_image(scene, k, cam)
        if shape is None:
            shape = z.shape
        if z.shape != shape:
            print(f"boundary data: skipping {scene} image {k}: {z.shape} is not {shape}", file=sys.stderr)
            continue
        depth.append(half_depth(z))
        label.append(boundary_label(inst))
        fx.append(f / 2.0)
        if (i + 1) % 25 == 0 or i + 1 == len(items):
            el = time.time() - t0
            print(f"boundary data: [{i + 1}/{len(items)}] {el:.0f} s, eta {el / (i + 1) * (len(items) - i - 1):.0f} s",
                  flush=True)
    depth, label, fx = np.stack(depth), np.stack(label), np.asarray(fx, dtype=np.float32)
    if cache:
        np.savez(cache, depth=depth, label=label, fx=fx)
    return depth, label, fx
