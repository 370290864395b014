"""The paper's positional-encoding ablation (its Table 4), on this network.

Three networks differ only in `net.pe` and train from scratch with the
same config, data, seed, step budget and checkpoint rule (train.py's best
validation on held-out procedural parts):

  direction   the method: unit vectors from the object centre under the
              current pose, embedded and added to the features, their
              cosine (v_s·v_o + 1)/2 reweighting the attention map
  coord       centred 3D coordinates per radius under the same pose,
              embedded and added; plain attention
  none        plain cross-attention on the features

Each is scored like the paper's ablation, on ground-truth masks (so that
segmentation plays no part), here on a BOP dataset none of them trained on
(`zerobp synth --suite val`): the coarse pose after the alternate
refinement (top-K pairs + WSVD, no fine level, no ICP) within 0.1·d by ADD,
or by ADD-S for a part whose models_info.json lists symmetries; plus the
coarse inlier ratio. The direction network is scored a second time with
the reweighting switched off at inference on the same weights.

  python -m zerobp_pac.ablation train --variant coord --work W --iters 2000
  python -m zerobp_pac.ablation eval --work W --dataset target/val-suite

`train` resumes from W/<variant>[-seed<N>]/run/last.pt; `eval` scores
every variant under W, prints a markdown table and writes W/ablation.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

from . import data as D
from . import train as T
from .model import PACNet, PE_MODES
from .pipeline import forward_pair

ROOT = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))


def say(msg):
    print(f"[ablation {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def train(args):
    name = args.variant if args.seed is None else f"{args.variant}-seed{args.seed}"
    wdir = os.path.join(args.work, name)
    os.makedirs(wdir, exist_ok=True)
    sets = {"pe": f'"{args.variant}"', "iters": str(args.iters), "out": f'"{os.path.join(wdir, "run")}"',
            "threads": str(args.threads)}
    if args.seed is not None:
        sets["seed"] = str(args.seed)
    if args.train_data:
        sets["train"] = f'"{os.path.abspath(args.train_data)}"'
    if args.val_data:
        sets["val"] = f'"{os.path.abspath(args.val_data)}"'
    cfg_path = os.path.join(wdir, "config.toml")
    T.rewrite_config(args.config, cfg_path, sets, "ablation")
    say(f"{name}: {args.iters} steps from scratch, config {cfg_path}")
    T.main(["--config", cfg_path])


def score(net, ds, cache, cfg, flat, idx, sym, label):
    """Mean coarse inlier ratio and recall (ADD or ADD-S as the part
    requires) over the instances `idx` of `ds`, per part too."""
    net.eval()
    gen = torch.Generator().manual_seed(123)
    rows = []
    t0 = time.time()
    with torch.no_grad():
        for n, i in enumerate(idx):
            p = T.make_pair(ds, cache, int(i), cfg)
            if p is not None:
                inst, scene, model, verts = p
                _, st = forward_pair(net, scene, model, inst.R, inst.t, inst.diameter, flat, gen, train=False,
                                     verts=verts)
                s = inst.obj_id in sym
                rows.append(dict(obj_id=inst.obj_id, inlier=st["inlier_ratio"],
                                 rr=st["rr_adds"] if s else st["rr_add"],
                                 rr_l0=st["rr_adds_l0"] if s else st["rr_add_l0"], rr_adds=st["rr_adds"]))
            if (n + 1) % 50 == 0 or n + 1 == len(idx):
                say(f"{label}: {n + 1}/{len(idx)} instances ({len(rows)} scored), {time.time() - t0:.0f} s")
    mean = lambda k, rr: float(np.mean([r[k] for r in rr])) if rr else float("nan")
    parts = sorted({r["obj_id"] for r in rows})
    return dict(n=len(rows), inlier=mean("inlier", rows), rr=mean("rr", rows), rr_l0=mean("rr_l0", rows),
                rr_adds=mean("rr_adds", rows),
                per_part={str(o): mean("rr", [r for r in rows if r["obj_id"] == o]) for o in parts})


def load(path, flat):
    state = torch.load(path, map_location="cpu", weights_only=False)
    cfg_net = dict(flat)
    cfg_net.update((state.get("config") or {}).get("net", {}))
    net = PACNet(cfg_net)
    net.load_state_dict(state["model"])
    return net, state


def evaluate(args):
    torch.set_num_threads(args.threads)
    cfg, flat = T.load_config(args.config)
    ds = D.BopDataset(args.dataset, cfg["data"]["split"], cfg["data"]["min_visib"], cfg["data"]["min_pixels"],
                      cfg["data"]["model_samples"])
    if len(ds) == 0:
        raise SystemExit(f"ablation: {args.dataset} has no instance visible enough to score")
    cache = T.SideCache(ds)
    sym = ds.symmetric
    idx = np.linspace(0, len(ds) - 1, min(args.instances, len(ds))).astype(int)
    say(f"{args.dataset}: {len(ds)} instances, scoring {len(idx)}; ADD-S for parts {sorted(sym)}, ADD for the rest")
    results = {}
    # Every variant trained under --work (<variant> or <variant>-seed<N>).
    names = sorted(n for n in os.listdir(args.work)
                   if n.split("-seed")[0] in PE_MODES and os.path.isdir(os.path.join(args.work, n)))
    runs = [(n, os.path.join(args.work, n, "run", "best.pt")) for n in names]
    if args.shipped:
        runs.append(("shipped", args.shipped))
    for name, path in runs:
        if not os.path.exists(path):
            say(f"{name}: no {path} (no validated step yet), skipped")
            continue
        net, state = load(path, flat)
        meta = dict(steps=state.get("total_iter", state.get("iter")), best_val=state.get("best"), pe=net.pe)
        results[name] = dict(score(net, ds, cache, cfg, flat, idx, sym, name), **meta)
        if net.pe == "direction":
            for layer in net.layers:
                layer.factor = False
            results[name + ", reweighting off"] = dict(score(net, ds, cache, cfg, flat, idx, sym,
                                                             name + " reweighting off"), **meta)
    with open(os.path.join(args.work, "ablation.json"), "w") as f:
        json.dump(dict(dataset=os.path.abspath(args.dataset), instances=len(idx), results=results), f, indent=1)
    print("| network | steps | RR within 0.1·d (ADD or ADD-S as the part requires) | RR, backbone-only pose "
          "| coarse inlier ratio | RR ADD-S | instances |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, r in results.items():
        print(f"| {name} | {r['steps']} | {r['rr']:.3f} | {r['rr_l0']:.3f} | {r['inlier']:.3f} | {r['rr_adds']:.3f} "
              f"| {r['n']} |")
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train one variant from scratch (resumes)")
    t.add_argument("--variant", required=True, choices=PE_MODES)
    t.add_argument("--iters", type=int, required=True, help="the step budget (the cosine schedule's length)")
    t.add_argument("--seed", type=int, default=None,
                   help="override train.seed (initial weights, the order of the data); the run lives in "
                        "<work>/<variant>-seed<N>")
    t.add_argument("--train-data", default=None, help="override data.train")
    t.add_argument("--val-data", default=None, help="override data.val (the checkpoint rule's validation)")
    e = sub.add_parser("eval", help="score every trained variant on a BOP dataset's ground-truth masks")
    e.add_argument("--dataset", required=True, help="e.g. target/val-suite (zerobp synth --suite val)")
    e.add_argument("--instances", type=int, default=400, help="instances scored, evenly spaced")
    e.add_argument("--shipped", default=None, help="also score this checkpoint (models/checkpoints/pac_small.pt)")
    for p in (t, e):
        p.add_argument("--work", required=True, help="one folder per variant lives here")
        p.add_argument("--config", default=os.path.join(ROOT, "models/configs/pac_small.toml"))
        p.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    return train(args) if args.cmd == "train" else evaluate(args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
