"""Training of the boundary network on procedural synth scenes.

    python -m zerobp_seg.train --data DIR [DIR ...] --val DIR --out RUN
resumes from RUN/last.pt when it exists (--fresh starts over); --init PT
starts from a committed checkpoint (models/checkpoints/boundary.pt), so
training adds up over runs. Progress: iteration, loss, it/s, ETA; every
--val-every iterations the held-out images' boundary precision and recall
at logit 0 and the best F1 over thresholds.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch
import torch.nn.functional as F

from . import data as D
from .model import BoundaryNet


def crops(depth, label, fx, rng, n, size):
    """`n` random `size` crops (half-resolution pixels) of random images,
    each with a random flip; most centred on depth (the bin)."""
    N, H, W = depth.shape
    zs, ls, fs = [], [], []
    for _ in range(n):
        i = rng.integers(N)
        for _try in range(10):
            v, u = rng.integers(0, H - size + 1), rng.integers(0, W - size + 1)
            if label[i, v:v + size, u:u + size].mean() > 0.01:
                break
        z = depth[i, v:v + size, u:u + size]
        lab = label[i, v:v + size, u:u + size]
        if rng.random() < 0.5:
            z, lab = z[:, ::-1], lab[:, ::-1]
        if rng.random() < 0.5:
            z, lab = z[::-1], lab[::-1]
        # Sensor dropouts beyond the simulator's: random speckle.
        if rng.random() < 0.3:
            z = z * (rng.random(z.shape) > rng.uniform(0.0, 0.05))
        # Other camera heights: scale depth and focal length together.
        s = rng.uniform(0.8, 1.4)
        zs.append(np.ascontiguousarray(z) * s)
        ls.append(np.ascontiguousarray(lab))
        fs.append(fx[i])
    z = torch.from_numpy(np.stack(zs)[:, None].astype(np.float32))
    lab = torch.from_numpy(np.stack(ls)[:, None].astype(np.float32))
    f = torch.from_numpy(np.asarray(fs, dtype=np.float32)).view(-1, 1, 1, 1)
    return z, lab, f


def loss_fn(logits, lab, depth, pos_weight):
    w = (depth > 0).float()
    l = F.binary_cross_entropy_with_logits(logits, lab, reduction="none",
                                           pos_weight=torch.tensor(pos_weight))
    return (l * w).sum() / w.sum().clamp(min=1)


@torch.no_grad()
def evaluate(net, depth, label, fx):
    net.eval()
    tp = np.zeros(9)
    fp = np.zeros(9)
    fn = np.zeros(9)
    ths = np.linspace(-2, 2, 9)
    for i in range(len(fx)):
        z = torch.from_numpy(depth[i][None, None])
        y = net(z, torch.tensor(fx[i]).view(1, 1, 1, 1))[0, 0].numpy()
        valid = depth[i] > 0
        lab = label[i].astype(bool) & valid
        for k, t in enumerate(ths):
            p = (y > t) & valid
            tp[k] += (p & lab).sum()
            fp[k] += (p & ~lab).sum()
            fn[k] += (~p & lab).sum()
    net.train()
    prec = tp / np.maximum(tp + fp, 1)
    rec = tp / np.maximum(tp + fn, 1)
    f1 = 2 * prec * rec / np.maximum(prec + rec, 1e-9)
    k0 = 4
    kb = int(np.argmax(f1))
    return {"precision": float(prec[k0]), "recall": float(rec[k0]), "f1": float(f1[k0]),
            "best_f1": float(f1[kb]), "best_threshold": float(ths[kb])}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", nargs="+", required=True, help="BOP synth datasets of procedural parts")
    ap.add_argument("--val", nargs="+", required=True, help="held-out procedural synth datasets")
    ap.add_argument("--out", required=True, help="run directory (last.pt, metrics.json)")
    ap.add_argument("--init", default=None, help="start from this checkpoint's weights")
    ap.add_argument("--fresh", action="store_true")
    ap.add_argument("--iters", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--crop", type=int, default=160)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--width", type=int, default=16)
    ap.add_argument("--pos-weight", type=float, default=3.0)
    ap.add_argument("--val-every", type=int, default=500)
    ap.add_argument("--minutes", type=float, default=None, help="stop (and checkpoint) after this much wall time")
    ap.add_argument("--stop-after", type=int, default=None, help="stop (and checkpoint) after this many iterations this run")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    torch.manual_seed(args.seed)
    depth, label, fx = D.load_dataset(args.data, os.path.join(args.out, "train-cache.npz"))
    vdepth, vlabel, vfx = D.load_dataset(args.val, os.path.join(args.out, "val-cache.npz"))
    print(f"train {len(fx)} images, boundary share {label[depth > 0].mean():.3f}; val {len(vfx)} images", flush=True)
    net = BoundaryNet(args.width)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    ck = os.path.join(args.out, "last.pt")
    it, history = 0, []
    if os.path.exists(ck) and not args.fresh:
        st = torch.load(ck, weights_only=False)
        net.load_state_dict(st["net"])
        opt.load_state_dict(st["opt"])
        it, history = st["iter"], st["history"]
        print(f"resumed from {ck} at iteration {it}", flush=True)
    elif args.init:
        if not os.path.exists(args.init):
            raise SystemExit(f"train: --init {args.init}: no such checkpoint")
        net.load_state_dict(torch.load(args.init, weights_only=False)["net"])
        print(f"initialised from {args.init}", flush=True)
    rng = np.random.default_rng(args.seed + it)
    sched = lambda i: args.lr * 0.5 * (1 + np.cos(np.pi * min(i, args.iters) / args.iters))  # noqa: E731
    t0, i0, t_ck = time.time(), it, time.time()

    def save():
        torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "iter": it, "history": history,
                    "args": vars(args)}, ck + ".tmp")
        os.replace(ck + ".tmp", ck)

    net.train()
    while it < args.iters:
        for g in opt.param_groups:
            g["lr"] = sched(it)
        z, lab, f = crops(depth, label, fx, rng, args.batch, args.crop)
        loss = loss_fn(net(z, f), lab, z, args.pos_weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        it += 1
        if it % 25 == 0:
            rate = (it - i0) / (time.time() - t0)
            print(f"iter {it}/{args.iters} loss {loss.item():.4f} {rate:.2f} it/s eta {(args.iters - it) / rate / 60:.1f} min",
                  flush=True)
        if it % args.val_every == 0 or it == args.iters:
            m = evaluate(net, vdepth, vlabel, vfx)
            m["iter"] = it
            history.append(m)
            print(f"val at {it}: " + ", ".join(f"{k} {v:.3f}" for k, v in m.items() if k != "iter"), flush=True)
            save()
            t_ck = time.time()
        elif time.time() - t_ck > 120:
            save()
            t_ck = time.time()
        if args.minutes and time.time() - t0 > 60 * args.minutes:
            break
        if args.stop_after and it - i0 >= args.stop_after:
            break
    save()
    with open(os.path.join(args.out, "metrics.json"), "w") as f:
        json.dump({"iterations": it, "history": history, "args": vars(args),
                   "train_images": int(len(fx)), "val_images": int(len(vfx))}, f, indent=1)
    print(f"stopped at iteration {it}; checkpoint {ck}", flush=True)


if __name__ == "__main__":
    main()
