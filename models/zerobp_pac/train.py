"""Training of the PAC network on procedural synth data.

CPU (default):   python -m zerobp_pac.train --config configs/pac_small.toml
resume:          the same command resumes from <out>/last.pt when it exists
                 (--fresh starts over)
multi-GPU (DDP): torchrun --nproc_per_node=N -m zerobp_pac.train --config ... --device cuda
Progress lines: iteration, loss, it/s, ETA; validation every val_every
iterations (coarse inlier ratio, registration recall of the WSVD pose at
0.1·d by ADD and ADD-S, on held-out procedural parts).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
import tomllib

import numpy as np
import torch

from . import data as D
from .model import PACNet
from .pipeline import forward_pair


def load_config(path):
    with open(path, "rb") as f:
        cfg = tomllib.load(f)
    flat = {}
    for sec in ("net", "loss"):
        flat.update(cfg[sec])
    return cfg, flat


def rewrite_config(src, dst, sets, who):
    """Writes `src` to `dst` with each key of `sets` given its value (TOML
    text); every key stands once in the config, whatever its section, and a
    key it lacks is an error naming it."""
    lines, found = [], set()
    for ln in open(src).read().splitlines():
        key = ln.split("=", 1)[0].strip()
        if "=" in ln and key in sets:
            ln = f"{key} = {sets[key]}"
            found.add(key)
        lines.append(ln)
    if found != set(sets):
        raise SystemExit(f"{who}: {src} has no {', '.join(sorted(set(sets) - found))} key to set")
    with open(dst, "w") as f:
        f.write("\n".join(lines) + "\n")


def git_commit(root):
    try:
        return subprocess.check_output(["git", "-C", root, "rev-parse", "HEAD"], text=True).strip()
    except Exception:
        return "unknown"


class SideCache:
    """Pyramids of CAD models (fixed samples per obj_id) cached in memory."""

    def __init__(self, ds: D.BopDataset):
        self.ds, self.cache = ds, {}

    def model(self, obj_id):
        if obj_id not in self.cache:
            pts, n, verts = self.ds.model(obj_id)
            d = self.ds.diam[obj_id]
            self.cache[obj_id] = (D.make_model_side(pts, n, d), verts)
        return self.cache[obj_id]


def make_pair(ds, cache, i, cfg):
    inst = ds.instance(i)
    if len(inst.scene_points) < 50:
        return None
    try:
        scene = D.make_scene_side(inst.scene_points, inst.diameter)
    except ValueError:
        return None
    sz = scene.sizes()
    lim = cfg["export"]["scene_sizes"]  # instances the exported scene graphs could not take are skipped
    if any(a > b for a, b in zip(sz, lim)) or sz[2] < 4:
        return None
    model, verts = cache.model(inst.obj_id)
    return inst, scene, model, verts


def validate(net, vds, vcache, cfg, flat, n):
    net.eval()
    gen = torch.Generator().manual_seed(123)
    keys = ["inlier_ratio", "inlier_ratio_l0", "rr_add", "rr_adds", "rr_add_l0", "rr_adds_l0"]
    acc = {k: [] for k in keys}
    idx = np.linspace(0, len(vds) - 1, min(n, len(vds))).astype(int)
    with torch.no_grad():
        for i in idx:
            p = make_pair(vds, vcache, int(i), cfg)
            if p is None:
                continue
            inst, scene, model, verts = p
            _, st = forward_pair(net, scene, model, inst.R, inst.t, inst.diameter, flat, gen, train=False,
                                 verts=verts)
            for k in keys:
                acc[k].append(st[k])
    net.train()
    return {k: float(np.mean(v)) if v else float("nan") for k, v in acc.items()} | {"n": len(acc["rr_add"])}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--root", default=None, help="repository root (paths in the config are relative to it)")
    ap.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint")
    ap.add_argument("--iters", type=int, default=None, help="override train.iters (smoke tests)")
    ap.add_argument("--stop-after", type=int, default=None, help="stop after this many iterations this run")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--init", default=None,
                    help="weights to start from when <out>/last.pt does not exist (e.g. the committed "
                         "models/checkpoints/pac_small.pt): training adds up over runs and machines; "
                         "the optimiser and the schedule start afresh")
    ap.add_argument("--minutes", type=float, default=None,
                    help="stop (and checkpoint) once this run has trained this many minutes of wall time")
    args = ap.parse_args(argv)
    cfg, flat = load_config(args.config)
    root = args.root or os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
    rel = lambda p: p if os.path.isabs(p) else os.path.join(root, p)
    tc = cfg["train"]
    if args.iters:
        tc["iters"] = args.iters

    ddp = "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1
    rank, world = 0, 1
    if ddp:  # torchrun: one process per GPU, DistributedSampler-style sharding
        import torch.distributed as dist
        dist.init_process_group("nccl" if args.device == "cuda" else "gloo")
        rank, world = dist.get_rank(), dist.get_world_size()
        if args.device == "cuda":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    torch.set_num_threads(tc["threads"])
    device = torch.device(args.device if args.device == "cpu" else f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
    torch.manual_seed(tc["seed"] + rank)
    gen = torch.Generator().manual_seed(tc["seed"] + 1000 * rank)

    dcfg = cfg["data"]
    ds = D.BopDataset(rel(dcfg["train"]), dcfg["split"], dcfg["min_visib"], dcfg["min_pixels"], dcfg["model_samples"])
    vds = D.BopDataset(rel(dcfg["val"]), dcfg["split"], dcfg["min_visib"], dcfg["min_pixels"], dcfg["model_samples"])
    cache, vcache = SideCache(ds), SideCache(vds)
    out = rel(tc["out"])
    os.makedirs(out, exist_ok=True)

    net = PACNet(flat).to(device)
    model = net
    if ddp:
        from torch.nn.parallel import DistributedDataParallel
        # gradients are all-reduced by hand after accumulation (one pair per
        # forward, variable shapes), so DDP's wrapper is only used for its
        # initial parameter broadcast from rank 0
        model = DistributedDataParallel(net, find_unused_parameters=True)
    opt = torch.optim.AdamW(net.parameters(), lr=tc["lr"], weight_decay=tc["weight_decay"])
    it, epoch, best = 0, 0, None
    history = []
    init_from = None
    ck = os.path.join(out, "last.pt")
    if os.path.exists(ck) and not args.fresh:
        state = torch.load(ck, map_location="cpu", weights_only=False)
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        it, epoch, history = state["iter"], state["epoch"], state.get("history", [])
        best = state.get("best")
        init_from = state.get("init_from")
        gen.set_state(state["gen"])
        if rank == 0:
            print(f"resumed from {ck} at iteration {it}", flush=True)
    elif args.init:
        if not os.path.exists(args.init):
            raise SystemExit(f"train: --init {args.init}: no such checkpoint (models/checkpoints/ holds the "
                             f"shipped network's weights; zerobp_pac.recover makes them from its graphs)")
        state = torch.load(args.init, map_location="cpu", weights_only=False)
        try:
            net.load_state_dict(state["model"])
        except RuntimeError as e:
            raise SystemExit(f"train: --init {args.init} does not fit this config's network: {e}")
        init_from = dict(path=args.init, iter=state.get("iter"), total=state.get("total_iter", state.get("iter")))
        if rank == 0:
            print(f"initialised from {args.init} (trained {init_from['total']} steps before)", flush=True)
    n_params = sum(p.numel() for p in net.parameters())
    if rank == 0:
        print(f"train instances {len(ds)}, val instances {len(vds)}, params {n_params}", flush=True)

    def save(tag="last"):
        if rank != 0:
            return
        total = it + ((init_from or {}).get("total") or 0)
        state = dict(model=net.state_dict(), opt=opt.state_dict(), iter=it, epoch=epoch, history=history, best=best,
                     gen=gen.get_state(), config=cfg, commit=git_commit(root), params=n_params,
                     init_from=init_from, total_iter=total)
        tmp = os.path.join(out, f"{tag}.pt.tmp")
        torch.save(state, tmp)
        os.replace(tmp, os.path.join(out, f"{tag}.pt"))

    def lr_at(i):
        if i < tc["warmup_iters"]:
            return tc["lr"] * (i + 1) / tc["warmup_iters"]
        return tc["lr"] * 0.5 * (1 + math.cos(math.pi * min(1.0, i / tc["iters"]))) + 1e-6

    def validate_and_save():
        nonlocal best, t_ck
        v = validate(net, vds, vcache, cfg, flat, dcfg["val_instances"])
        v["iter"] = it
        history.append(v)
        print("val " + json.dumps(v), flush=True)
        if best is None or v["rr_adds"] + v["inlier_ratio"] > best["rr_adds"] + best["inlier_ratio"]:
            best = v
            save("best")
        save()
        t_ck = time.time()

    t_ck = time.time()
    if init_from is not None and not history and rank == 0:
        # The starting weights' own validation: best.pt is replaced only by
        # a step that does better than what training started from.
        print("validating the starting weights", flush=True)
        validate_and_save()
    t0, it0, run_count = time.time(), it, 0
    loss_avg = None
    acc_n = 0
    order_rng = np.random.default_rng(tc["seed"] + epoch)
    order = order_rng.permutation(len(ds))[rank::world]  # DistributedSampler equivalent
    pos = it * tc["accumulate"] // world % max(1, len(order))
    opt.zero_grad()
    while it < tc["iters"]:
        if pos >= len(order):
            epoch += 1
            order = np.random.default_rng(tc["seed"] + epoch).permutation(len(ds))[rank::world]
            pos = 0
        i = int(order[pos])
        pos += 1
        p = make_pair(ds, cache, i, cfg)
        if p is None:
            continue
        inst, scene, mdl, verts = p
        loss, st = forward_pair(model.module if ddp else model, scene, mdl, inst.R, inst.t, inst.diameter, flat, gen,
                                train=True)
        if loss is None or not torch.isfinite(loss):
            continue
        (loss / tc["accumulate"]).backward()
        acc_n += 1
        loss_avg = loss.item() if loss_avg is None else 0.95 * loss_avg + 0.05 * loss.item()
        if acc_n < tc["accumulate"]:
            continue
        acc_n = 0
        if ddp:
            import torch.distributed as dist
            for prm in net.parameters():  # every rank reduces every tensor (no deadlock on unused ones)
                if prm.grad is None:
                    prm.grad = torch.zeros_like(prm)
                dist.all_reduce(prm.grad)
                prm.grad /= world
        torch.nn.utils.clip_grad_norm_(net.parameters(), tc["grad_clip"])
        for g in opt.param_groups:
            g["lr"] = lr_at(it)
        opt.step()
        opt.zero_grad()
        it += 1
        run_count += 1
        if rank == 0 and it % tc["log_every"] == 0:
            el = time.time() - t0
            ips = (it - it0) / max(el, 1e-9)
            eta = (tc["iters"] - it) / max(ips, 1e-9)
            print(f"iter {it}/{tc['iters']} loss {loss_avg:.4f} inlier {st['inlier_ratio']:.2f} "
                  f"lr {lr_at(it):.2e} {ips:.2f} it/s eta {eta / 3600:.1f} h", flush=True)
        if rank == 0 and it % tc["val_every"] == 0:
            validate_and_save()
        if time.time() - t_ck > 60 * tc["checkpoint_minutes"]:
            save()
            t_ck = time.time()
        if args.stop_after and run_count >= args.stop_after:
            break
        if args.minutes is not None:
            out_of_time = time.time() - t0 > 60 * args.minutes
            if ddp:  # every rank stops at the same step (rank 0's clock), or the all-reduce hangs
                import torch.distributed as dist
                flag = torch.tensor([float(out_of_time)], device=device)
                dist.broadcast(flag, 0)
                out_of_time = bool(flag.item())
            if out_of_time:
                if rank == 0:
                    print(f"time budget of {args.minutes:g} min reached", flush=True)
                break
    if rank == 0 and args.minutes is not None and run_count > 0 and (not history or history[-1]["iter"] != it):
        # A timed run (a burst on a lent machine) ends validated, so that
        # best.pt holds the better of what it started from and reached.
        validate_and_save()
    save()
    if rank == 0:
        print(f"stopped at iteration {it}; checkpoint {ck}", flush=True)
    if ddp:
        import torch.distributed as dist
        dist.destroy_process_group()


if __name__ == "__main__":
    main(sys.argv[1:])
