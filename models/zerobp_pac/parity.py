"""Parity and latency of the exported graphs.

  python -m zerobp_pac.parity --config configs/pac_small.toml \
      --checkpoint CK --artifacts artifacts --golden golden/io [--pairs 20]

Checks (exit status 1 if any fails):
1. padding: the PyTorch backbone on padded inputs equals the unpadded run
   on the real rows;
2. golden: onnxruntime fp32 on the committed golden inputs vs the committed
   PyTorch fp32 outputs;
3. fp32 vs PyTorch and int8 (static QDQ, dynamic) vs fp32 on every graph,
   over held-out pairs (the descriptor cosine bound per graph, named in the
   failure with the measured value: `bounds.INT8_DESC_COS_MIN`, or
   `--int8-min-cos`), plus the end-to-end coarse registration (top-K +
   WSVD through the 3 PA layers) with each precision;
4. latency per instance (scene backbone + 3 PA layers + 3 fine steps on
   both sides; the model backbone is once per CAD model, reported apart).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import onnxruntime as ort
import torch

from .bounds import INT8_DESC_COS_MIN, rel_err
from .export import (chain_inputs, graph_inputs, graph_names, io_names, padded_backbone_inputs, torch_outputs,
                     calibration_pairs, pad_rows_np)
from .model import PACNet
from .pipeline import PairGT, directions, side_tensors, top_k_pose
from .train import load_config

# Tolerances (stated in models/README.md).
TOL_FP32_ABS = 2e-4        # |ort fp32 - torch| max over every output, relative to max(1, |torch|max)
TOL_PAD_ABS = 1e-4         # padded vs unpadded PyTorch backbone, real rows
TOL_INT8_DESC_COS = INT8_DESC_COS_MIN  # mean cosine of L2-normalised descriptors, int8 vs fp32, per graph
TOL_INT8_SIM_ABS = 0.25    # max |sim int8 - sim fp32| over real entries
TOL_E2E_RR = 0.15          # end-to-end coarse RR (ADD-S) of the mixed int8 chain >= fp32 - this
TOL_E2E_INLIER = 0.7       # ... and its coarse inlier ratio >= this x fp32
# The full-int8 chain (backbone included) is reported, not checked: static or
# dynamic int8 KPConv matmuls ruin the coarse descriptors' ranking (measured
# inlier ratio 0.10 -> 0.01), so the shipped recipe keeps the backbone fp32.


def session(path, threads=1):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def ort_chain(sess, inst, scene, model, cfg, flat, verts, timing=None):
    """The host's coarse pipeline with onnxruntime sessions: returns metrics."""
    ssz, msz = cfg["export"]["scene_sizes"], cfg["export"]["model_sizes"]
    d = inst.diameter
    bs, ns = padded_backbone_inputs(scene, d, ssz)
    bo, no = padded_backbone_inputs(model, d, msz)
    t = time.perf_counter()
    fc_s, dc_s, ff_s = sess["backbone_scene"].run(None, bs)
    t_bb = time.perf_counter() - t
    fc_o, dc_o, ff_o = sess["backbone_model"].run(None, bo)
    gt = PairGT(scene, model, inst.R, inst.t, d, flat)
    p2, q2 = gt.p2, gt.q2
    Ms, Mo = ssz[2], msz[2]
    vs_ = np.zeros(Ms, np.float32); vs_[:ns[2]] = 1
    vo_ = np.zeros(Mo, np.float32); vo_[:no[2]] = 1
    sim = torch.from_numpy(dc_s[:ns[2]] @ dc_o[:no[2]].T)
    (R, tt), _ = top_k_pose(sim, p2, q2, flat["top_k"])
    fs, fo = fc_s, fc_o
    t_pa = 0.0
    for li in range(flat["pa_layers"]):
        v_s, v_o = directions(p2, q2, R, tt)
        ds_ = pad_rows_np(v_s.numpy(), Ms, 0.0); ds_[ns[2]:, 2] = 1
        do_ = pad_rows_np(v_o.numpy(), Mo, 0.0); do_[no[2]:, 2] = 1
        t = time.perf_counter()
        fs, fo, s = sess[f"pa_layer{li + 1}"].run(None, {"feats_s": fs, "feats_o": fo, "dir_s": ds_, "dir_o": do_,
                                                      "valid_s": vs_, "valid_o": vo_})
        t_pa += time.perf_counter() - t
        (R, tt), (ii, jj) = top_k_pose(torch.from_numpy(s[:ns[2], :no[2]]), p2, q2, flat["top_k"])
    t_f = 0.0
    for _ in range(3):  # the paper's N = 3 fine steps (directions of the current pose)
        vfs, vfo = directions(gt.p0, gt.q0, R, tt)
        a = pad_rows_np(vfs.numpy(), ssz[0], 0.0); a[ns[0]:, 2] = 1
        b = pad_rows_np(vfo.numpy(), msz[0], 0.0); b[no[0]:, 2] = 1
        t = time.perf_counter()
        sess["fine_scene"].run(None, {"feats_f": ff_s, "dir_f": a})
        sess["fine_model"].run(None, {"feats_f": ff_o, "dir_f": b})
        t_f += time.perf_counter() - t
    if timing is not None:
        timing.append((t_bb, t_pa, t_f))
    vc = torch.from_numpy(verts - model.centre)
    add_ok, adds_ok, _ = gt.pose_error_ok(R, tt, vc)
    return {"inlier_ratio": float((gt.overlap[ii, jj] > 0).float().mean()), "rr_add": float(add_ok),
            "rr_adds": float(adds_ok), "top": set(zip(ii.tolist(), jj.tolist()))}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--artifacts", required=True)
    ap.add_argument("--golden", default=None)
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--report", default=None, help="write the measured numbers as JSON here")
    ap.add_argument("--manifest", default=None, help="record the results in this manifest (models/manifest.json)")
    ap.add_argument("--int8-min-cos", type=float, default=TOL_INT8_DESC_COS,
                    help="bound on the int8/dyn8 vs fp32 mean descriptor cosine of every graph (default: the "
                         f"documented {TOL_INT8_DESC_COS}, models/README.md; only smoke tests pass another)")
    ap.add_argument("--quant-report-only", action="store_true",
                    help="report the int8 similarity and end-to-end numbers without failing on them (smoke tests: "
                         "an untrained net has near-constant descriptors, so int8 noise reorders everything); "
                         "the descriptor cosine is still checked against --int8-min-cos")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg, flat = load_config(args.config)
    root = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
    for k in ("train", "val"):
        if not os.path.isabs(cfg["data"][k]):
            cfg["data"][k] = os.path.join(root, cfg["data"][k])
    state = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    net = PACNet(flat)
    net.load_state_dict(state["model"])
    net.eval()
    report, fails = {}, []

    def check(name, value, ok, info=False):
        report[name] = value
        if info or (args.quant_report_only and (name.startswith("int8") or name.startswith("dyn8")
                                                or name.startswith("mixed"))):
            print(f"info {name} = {value}", flush=True)
            return
        print(f"{'ok  ' if ok else 'FAIL'} {name} = {value}", flush=True)
        if not ok:
            fails.append(name)

    pairs = calibration_pairs(cfg, args.pairs, "val", skip=1)
    # 1. padding invariance of the backbone
    inst, scene, model, verts = pairs[0]
    with torch.no_grad():
        un = net.backbone(**side_tensors(scene, inst.diameter))
        bs, ns = padded_backbone_inputs(scene, inst.diameter, cfg["export"]["scene_sizes"])
        pa = net.backbone(**{k: torch.from_numpy(v) for k, v in bs.items()})
    err = max(rel_err(pa[0][:ns[2]].numpy(), un[0].numpy()), rel_err(pa[2][:ns[0]].numpy(), un[2].numpy()))
    check("padding_backbone_rel_err", err, err <= TOL_PAD_ABS)

    names = graph_names(net)
    precisions = {"fp32": "{}.onnx", "int8": "{}.int8.onnx", "dyn8": "{}.dyn8.onnx"}
    # a graph without a quantized file (the backbone) runs fp32 in that precision's chain
    pick = lambda f, n: f.format(n) if os.path.exists(os.path.join(args.artifacts, f.format(n))) else f"{n}.onnx"
    sess = {p: {n: session(os.path.join(args.artifacts, pick(f, n)), args.threads) for n in names}
            for p, f in precisions.items() if os.path.exists(os.path.join(args.artifacts, f.format(names[-1])))}
    full_int8 = all(os.path.exists(os.path.join(args.artifacts, f"{n}.int8.onnx")) for n in names)

    # 2. golden I/O
    if args.golden:
        with open(os.path.join(args.golden, "golden.json")) as f:
            gj = json.load(f)
        worst = 0.0
        for g, spec in gj["graphs"].items():
            feed = {}
            for k, s in spec["inputs"].items():
                a = np.fromfile(os.path.join(args.golden, s["file"]), dtype="<i4" if s["stored"] == "int32" else "<f4")
                feed[k] = a.reshape(s["shape"]).astype(s["dtype"])
            outs = sess["fp32"][g].run(None, feed)
            tout = torch_outputs(net, g, feed)
            for (k, s), o, to in zip(spec["outputs"].items(), outs, tout):
                want = np.fromfile(os.path.join(args.golden, s["file"]), dtype="<f4").reshape(s["shape"])
                worst = max(worst, rel_err(o, want))
                # the checkpoint still reproduces the committed golden outputs
                worst = max(worst, rel_err(to, want))
        check("golden_fp32_rel_err", worst, worst <= TOL_FP32_ABS)

    # 3. per-graph parity over held-out pairs
    fp_err = {n: 0.0 for n in names}
    q = {p: {"desc_cos": [], "sim_abs": 0.0} for p in sess if p != "fp32"}
    for inst, scene, model, verts in pairs:
        chain = chain_inputs(net, inst, scene, model, cfg, flat)
        real = chain["real"]
        for n in names:
            ins, outs = io_names(n)
            feed = {k: graph_inputs(chain, n)[k] for k in ins}
            ref = sess["fp32"][n].run(None, feed)
            tout = torch_outputs(net, n, feed)
            side = "model" if n.endswith("model") else "scene"
            rows_c, rows_f = real[side][2], real[side][0]
            if n.startswith("backbone"):
                fp_err[n] = max(fp_err[n], rel_err(ref[0][:rows_c], tout[0][:rows_c]),
                                rel_err(ref[2][:rows_f], tout[2][:rows_f]))
            elif n.startswith("pa"):
                a, b = real["scene"][2], real["model"][2]
                fp_err[n] = max(fp_err[n], rel_err(ref[0][:a], tout[0][:a]), rel_err(ref[1][:b], tout[1][:b]),
                                rel_err(ref[2][:a, :b], tout[2][:a, :b]))
            else:
                fp_err[n] = max(fp_err[n], rel_err(ref[0][:rows_f], tout[0][:rows_f]))
            for p in q:
                o = sess[p][n].run(None, feed)
                if n.startswith("backbone"):
                    x, y = o[1][:rows_c], ref[1][:rows_c]
                    q[p]["desc_cos"].append(float((x * y).sum(1).mean()))
                    q[p].setdefault("per_graph", {}).setdefault(n, []).append(q[p]["desc_cos"][-1])
                elif n.startswith("pa"):
                    a, b = real["scene"][2], real["model"][2]
                    q[p]["sim_abs"] = max(q[p]["sim_abs"], float(np.abs(o[2][:a, :b] - ref[2][:a, :b]).max()))
                else:
                    x, y = o[0][:rows_f], ref[0][:rows_f]
                    q[p]["desc_cos"].append(float((x * y).sum(1).mean()))
                    q[p].setdefault("per_graph", {}).setdefault(n, []).append(q[p]["desc_cos"][-1])
    worst = max(fp_err.values())
    check("fp32_vs_torch_rel_err", worst, worst <= TOL_FP32_ABS)
    report["fp32_vs_torch_per_graph"] = fp_err
    min_cos = args.int8_min_cos
    report["int8_desc_cos_bound"] = min_cos
    for p, r in q.items():
        # the documented bound, per graph: mean over the pairs of the mean cosine over the real rows
        per_graph = {k: float(np.mean(v)) for k, v in r.get("per_graph", {}).items()}
        report[f"{p}_desc_cos_per_graph"] = per_graph
        report[f"{p}_desc_cos_mean"] = float(np.mean(r["desc_cos"]))  # all graphs together, for the record
        for n, c in per_graph.items():
            out = "desc_c" if n.startswith("backbone") else "desc_f"
            fp32_file = pick(precisions[p], n) == f"{n}.onnx"
            ok = c >= min_cos
            print(f"{'ok  ' if ok else 'FAIL'} {p} {n}.{out}: mean cosine vs fp32 = {c:.4f} "
                  f"({'>=' if ok else '<'} bound {min_cos}, {len(pairs)} pairs)"
                  f"{' [no quantized file: runs fp32]' if fp32_file else ''}", flush=True)
            if not ok:
                fails.append(f"{p} {n}.{out} mean cosine vs fp32 {c:.4f} < bound {min_cos}")
        check(f"{p}_sim_abs_max", r["sim_abs"], r["sim_abs"] <= TOL_INT8_SIM_ABS)
    # the shipped mixed recipe: backbone fp32, PA layers and fine level quantized
    if full_int8:  # older exports with an int8 backbone: also the mixed recipe
        for p in [p for p in ("int8", "dyn8") if p in sess]:
            sess[f"mixed_{p}"] = {n: (sess["fp32"][n] if n.startswith("backbone") else sess[p][n]) for n in names}
    # end-to-end coarse registration and latency per precision
    e2e = {}
    for p in sess:
        res, timing = [], []
        for inst, scene, model, verts in pairs:
            res.append(ort_chain(sess[p], inst, scene, model, cfg, flat, verts, timing))
        tm = np.array(timing)
        # the model backbone (once per CAD model)
        bo, _ = padded_backbone_inputs(pairs[0][2], pairs[0][0].diameter, cfg["export"]["model_sizes"])
        t = time.perf_counter()
        for _ in range(3):
            sess[p]["backbone_model"].run(None, bo)
        t_model = (time.perf_counter() - t) / 3
        e2e[p] = {"inlier_ratio": float(np.mean([r["inlier_ratio"] for r in res])),
                  "rr_add": float(np.mean([r["rr_add"] for r in res])),
                  "rr_adds": float(np.mean([r["rr_adds"] for r in res])),
                  "latency_ms": {"backbone_scene": 1e3 * float(np.median(tm[:, 0])),
                                 "pa_layers_3": 1e3 * float(np.median(tm[:, 1])),
                                 "fine_3_steps_both_sides": 1e3 * float(np.median(tm[:, 2])),
                                 "per_instance": 1e3 * float(np.median(tm.sum(1))),
                                 "backbone_model_once_per_cad": 1e3 * t_model},
                  "_top": [r["top"] for r in res]}
    for p in e2e:
        if p == "fp32":
            continue
        share = float(np.mean([len(a & b) / max(1, len(b)) for a, b in zip(e2e[p]["_top"], e2e["fp32"]["_top"])]))
        report[f"{p}_top64_shared_with_fp32"] = share
        if p.startswith("mixed") or not full_int8:
            rr, ir = e2e[p]["rr_adds"], e2e[p]["inlier_ratio"]
            check(f"{p}_e2e_rr_adds", rr, rr >= e2e["fp32"]["rr_adds"] - TOL_E2E_RR)
            check(f"{p}_e2e_inlier_ratio", ir, ir >= TOL_E2E_INLIER * e2e["fp32"]["inlier_ratio"])
        else:
            check(f"{p}_e2e_rr_adds", e2e[p]["rr_adds"], True, info=True)
    for p in e2e:
        e2e[p].pop("_top")
        print(p, json.dumps(e2e[p]), flush=True)
    report["e2e"] = e2e
    report["pairs"] = len(pairs)
    report["threads"] = args.threads
    if args.report:
        with open(args.report, "w") as f:
            json.dump(report, f, indent=1)
    if args.manifest:
        with open(args.manifest) as f:
            man = json.load(f)
        man["parity"] = {k: v for k, v in report.items()}
        man["parity"]["passed"] = not fails
        man["recommended_precision"] = {"backbone_scene": "fp32", "backbone_model": "fp32",
                                        "pa_layer*": "fp32 or dyn8/int8 (mixed recipe passes)",
                                        "fine_*": "fp32 or dyn8/int8"}
        with open(args.manifest, "w") as f:
            json.dump(man, f, indent=1)
    if fails:
        print("parity FAILED:", "; ".join(fails))
        sys.exit(1)
    print("parity ok")


if __name__ == "__main__":
    main()
