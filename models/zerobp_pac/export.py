"""Export of the trained PAC network to split ONNX graphs (any row count)
(models/IO.md), int8 quantization (static QDQ calibrated on synth scenes,
and dynamic), golden I/O, and models/manifest.json.

  python -m zerobp_pac.export --config configs/pac_small.toml \
      --checkpoint ../target/zerobp-models/run/best.pt --out artifacts
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import time

import numpy as np
import onnx
import torch
import torch.nn as nn

from . import data as D
from .model import PACNet
from .pipeline import directions, side_tensors, top_k_pose
from .train import SideCache, load_config, make_pair

BACKBONE_IN = ["points0", "points1", "points2", "normals0", "neigh0", "neigh1", "neigh2", "pool1", "pool2", "up0", "up1"]
BACKBONE_OUT = ["feats_c", "desc_c", "feats_f"]
PA_IN = ["feats_s", "feats_o", "dir_s", "dir_o", "valid_s", "valid_o"]
PA_OUT = ["feats_s_out", "feats_o_out", "sim"]
FINE_IN = ["feats_f", "dir_f"]
FINE_OUT = ["desc_f"]


class BackboneG(nn.Module):
    def __init__(self, bb):
        super().__init__()
        self.bb = bb

    def forward(self, *a):
        return self.bb(*a)


class PAG(nn.Module):
    def __init__(self, layer):
        super().__init__()
        self.layer = layer

    def forward(self, *a):
        return self.layer(*a)


class FineG(nn.Module):
    def __init__(self, fine):
        super().__init__()
        self.fine = fine

    def forward(self, f, v):
        return self.fine(f, v)


def padded_backbone_inputs(side: D.Side, diameter: float, sizes):
    """Numpy graph inputs of one side padded to `sizes` (IO.md rules)."""
    t = {k: v.numpy() for k, v in side_tensors(side, diameter).items()}
    n = [len(t["points0"]), len(t["points1"]), len(t["points2"])]
    if any(a > b for a, b in zip(n, sizes)):
        raise ValueError(f"stage sizes {n} exceed the fixed sizes {sizes}")
    N0, N1, N2 = sizes

    def rows(a, N, fill):
        out = np.full((N,) + a.shape[1:], fill, dtype=a.dtype)
        out[:len(a)] = a
        return out

    def idx(a, real_pad, fixed_pad, N):
        a = np.where(a == real_pad, fixed_pad, a)
        return rows(a, N, fixed_pad).astype(np.int64)

    return {
        "points0": rows(t["points0"], N0, 0.0), "points1": rows(t["points1"], N1, 0.0),
        "points2": rows(t["points2"], N2, 0.0), "normals0": rows(t["normals0"], N0, 0.0),
        "neigh0": idx(t["neigh0"], n[0], N0, N0), "neigh1": idx(t["neigh1"], n[1], N1, N1),
        "neigh2": idx(t["neigh2"], n[2], N2, N2),
        "pool1": idx(t["pool1"], n[0], N0, N1), "pool2": idx(t["pool2"], n[1], N1, N2),
        "up0": idx(t["up0"], n[1], N1, N0), "up1": idx(t["up1"], n[2], N2, N1),
    }, n


def pad_rows_np(a, N, fill):
    out = np.full((N,) + a.shape[1:], fill, dtype=np.float32)
    out[:len(a)] = a
    return out


def chain_inputs(net, inst, scene, model, cfg, flat):
    """All graphs' inputs for one pair, by running the PyTorch model on the
    padded inputs with the alternate refinement (as the host would)."""
    ssz, msz = cfg["export"]["scene_sizes"], cfg["export"]["model_sizes"]
    d = inst.diameter
    bs, ns = padded_backbone_inputs(scene, d, ssz)
    bo, no = padded_backbone_inputs(model, d, msz)
    tt = lambda x: {k: torch.from_numpy(v) for k, v in x.items()}
    with torch.no_grad():
        fc_s, dc_s, ff_s = net.backbone(**tt(bs))
        fc_o, dc_o, ff_o = net.backbone(**tt(bo))
    p2 = torch.from_numpy(scene.pyramid.stages[2].points)
    q2 = torch.from_numpy(model.pyramid.stages[2].points - model.centre)
    p0 = torch.from_numpy(scene.pyramid.stages[0].points)
    q0 = torch.from_numpy(model.pyramid.stages[0].points - model.centre)
    Ms, Mo = ssz[2], msz[2]
    vs_ = np.zeros(Ms, np.float32); vs_[:ns[2]] = 1
    vo_ = np.zeros(Mo, np.float32); vo_[:no[2]] = 1
    sim = dc_s[:ns[2]] @ dc_o[:no[2]].T
    (R, t), _ = top_k_pose(sim, p2, q2, flat["top_k"])
    fs, fo = fc_s, fc_o
    pa = []
    for layer in net.layers:
        v_s, v_o = directions(p2, q2, R, t)
        inp = {"feats_s": fs.numpy(), "feats_o": fo.numpy(),
               "dir_s": pad_rows_np(v_s.numpy(), Ms, 0.0), "dir_o": pad_rows_np(v_o.numpy(), Mo, 0.0),
               "valid_s": vs_, "valid_o": vo_}
        inp["dir_s"][ns[2]:, 2] = 1.0
        inp["dir_o"][no[2]:, 2] = 1.0
        pa.append(inp)
        with torch.no_grad():
            fs, fo, s = layer(*[torch.from_numpy(inp[k]) for k in PA_IN])
        (R, t), _ = top_k_pose(s[:ns[2], :no[2]], p2, q2, flat["top_k"])
    vfs, vfo = directions(p0, q0, R, t)
    fine_s = {"feats_f": ff_s.numpy(), "dir_f": pad_rows_np(vfs.numpy(), ssz[0], 0.0)}
    fine_s["dir_f"][ns[0]:, 2] = 1.0
    fine_o = {"feats_f": ff_o.numpy(), "dir_f": pad_rows_np(vfo.numpy(), msz[0], 0.0)}
    fine_o["dir_f"][no[0]:, 2] = 1.0
    return {"backbone_scene": bs, "backbone_model": bo, "pa": pa, "fine_scene": fine_s, "fine_model": fine_o,
            "real": {"scene": ns, "model": no}}


def graph_inputs(chain, name):
    if name.startswith("pa_layer"):
        return chain["pa"][int(name[-1]) - 1]
    return chain[name]


def torch_outputs(net, name, inputs):
    mod = module_for(net, name)
    with torch.no_grad():
        out = mod(*[torch.from_numpy(v) for v in inputs.values()])
    if not isinstance(out, tuple):
        out = (out,)
    return [o.numpy() for o in out]


def module_for(net, name):
    if name.startswith("backbone"):
        return BackboneG(net.backbone).eval()
    if name.startswith("pa_layer"):
        return PAG(net.layers[int(name[-1]) - 1]).eval()
    return FineG(net.fine).eval()


def io_names(name):
    if name.startswith("backbone"):
        return BACKBONE_IN, BACKBONE_OUT
    if name.startswith("pa_layer"):
        return PA_IN, PA_OUT
    return FINE_IN, FINE_OUT


# Row axes of every graph input and output: each stage (or side) is its own
# symbol, so the host feeds any row count up to the manifest's sizes (it
# pads to buckets of them, IO.md "Row padding"). Index lists name the rows
# they belong to, not the set they index.
BACKBONE_ROWS = {"points0": "n0", "points1": "n1", "points2": "n2", "normals0": "n0", "neigh0": "n0", "neigh1": "n1",
                 "neigh2": "n2", "pool1": "n1", "pool2": "n2", "up0": "n0", "up1": "n1",
                 "feats_c": "n2", "desc_c": "n2", "feats_f": "n0"}


def row_axes(name):
    """`dynamic_axes` of graph `name` for torch.onnx.export."""
    if name.startswith("backbone"):
        return {k: {0: v} for k, v in BACKBONE_ROWS.items()}
    if name.startswith("pa_layer"):
        ax = {k: {0: "ms"} for k in ("feats_s", "dir_s", "valid_s", "feats_s_out")}
        ax.update({k: {0: "mo"} for k in ("feats_o", "dir_o", "valid_o", "feats_o_out")})
        ax["sim"] = {0: "ms", 1: "mo"}
        return ax
    return {k: {0: "n"} for k in FINE_IN + FINE_OUT}


def graph_names(net):
    return ["backbone_scene", "backbone_model"] + [f"pa_layer{i + 1}" for i in range(len(net.layers))] + [
        "fine_scene", "fine_model"]


def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        h.update(f.read())
    return h.hexdigest()


class Reader:
    """onnxruntime CalibrationDataReader over precomputed input dicts."""

    def __init__(self, feeds):
        self.feeds, self.i = feeds, 0

    def get_next(self):
        if self.i >= len(self.feeds):
            return None
        self.i += 1
        return self.feeds[self.i - 1]

    def rewind(self):
        self.i = 0


def calibration_pairs(cfg, n, split_key="train", skip=0):
    ds = D.BopDataset(cfg["data"][split_key], cfg["data"]["split"], cfg["data"]["min_visib"],
                      cfg["data"]["min_pixels"], cfg["data"]["model_samples"])
    cache = SideCache(ds)
    out = []
    idx = np.random.default_rng(99).permutation(len(ds))
    for i in idx[skip:]:
        p = make_pair(ds, cache, int(i), cfg)
        if p is None:
            continue
        inst, scene, model, verts = p
        try:
            padded_backbone_inputs(model, inst.diameter, cfg["export"]["model_sizes"])
        except ValueError:
            continue
        out.append(p)
        if len(out) >= n:
            break
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--out", required=True, help="artifact folder (models/artifacts)")
    ap.add_argument("--golden", default=None, help="write golden I/O here (models/golden/io)")
    ap.add_argument("--calib", type=int, default=None, help="calibration pairs (default: export.calib_instances)")
    ap.add_argument("--no-quant", action="store_true")
    ap.add_argument("--manifest", default=None, help="manifest path (default <out>/manifest.json; "
                    "models/manifest.json for the shipped artifacts); file paths in it are relative to it")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg, flat = load_config(args.config)
    root = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
    for k in ("train", "val"):
        if not os.path.isabs(cfg["data"][k]):
            cfg["data"][k] = os.path.join(root, cfg["data"][k])
    net = PACNet(flat)
    if net.pe != "direction":
        raise SystemExit(f"export: {args.config} sets net.pe = {net.pe!r}, an ablation variant; the Rust host "
                         f"feeds the graphs directions, so only net.pe = \"direction\" exports")
    state = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    net.load_state_dict(state["model"])
    net.eval()
    os.makedirs(args.out, exist_ok=True)
    opset = cfg["export"]["opset"]
    ncal = args.calib or cfg["export"]["calib_instances"]
    t0 = time.time()
    # calibration from training scenes; the golden pair from a held-out scene
    cal = calibration_pairs(cfg, ncal, "train")
    gold = calibration_pairs(cfg, 1, "val")[0]
    chains = [chain_inputs(net, p[0], p[1], p[2], cfg, flat) for p in cal]
    gchain = chain_inputs(net, gold[0], gold[1], gold[2], cfg, flat)
    print(f"calibration chains: {len(chains)} in {time.time() - t0:.1f} s", flush=True)
    graphs = {}
    for name in graph_names(net):
        ins, outs = io_names(name)
        feed = graph_inputs(gchain, name)
        path = os.path.join(args.out, f"{name}.onnx")
        torch.onnx.export(module_for(net, name), tuple(torch.from_numpy(feed[k]) for k in ins), path,
                          input_names=ins, output_names=outs, opset_version=opset, dynamo=False,
                          do_constant_folding=True, dynamic_axes=row_axes(name))
        entry = {"file": f"{name}.onnx", "inputs": {k: {"dtype": str(feed[k].dtype), "shape": list(feed[k].shape)}
                                                    for k in ins}}
        outs_np = torch_outputs(net, name, {k: feed[k] for k in ins})
        entry["outputs"] = {k: {"dtype": str(o.dtype), "shape": list(o.shape)} for k, o in zip(outs, outs_np)}
        graphs[name] = entry
        if name.startswith("backbone"):
            entry["quantized"] = ("none shipped: int8 KPConv matmuls ruin the coarse descriptor ranking (measured "
                                  "e2e coarse inlier ratio 0.107 -> 0.014 with a static-int8 backbone); run fp32")
        elif not args.no_quant:
            from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_dynamic, \
                quantize_static
            from onnxruntime.quantization.shape_inference import quant_pre_process
            pre = os.path.join(args.out, f"{name}.pre.onnx")
            quant_pre_process(path, pre, skip_symbolic_shape=True)
            feeds = [{k: graph_inputs(c, name)[k] for k in ins} for c in chains]
            q8 = os.path.join(args.out, f"{name}.int8.onnx")
            quantize_static(pre, q8, Reader(feeds), quant_format=QuantFormat.QDQ, per_channel=True,
                            activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                            op_types_to_quantize=["MatMul", "Gemm"], calibrate_method=CalibrationMethod.MinMax,
                            extra_options={"ActivationSymmetric": True})
            d8 = os.path.join(args.out, f"{name}.dyn8.onnx")
            quantize_dynamic(pre, d8, weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"],
                             extra_options={"DefaultTensorType": onnx.TensorProto.FLOAT})
            os.remove(pre)
            entry["int8"] = f"{name}.int8.onnx"
            entry["dyn8"] = f"{name}.dyn8.onnx"
        print(f"exported {name}", flush=True)
    if args.golden:
        write_golden(net, gchain, args.golden, gold)
    manifest = {
        "format": "zerobp-pac-onnx v1",
        "io_spec": "models/IO.md",
        "opset": opset,
        "training_commit": state.get("commit", "unknown"),
        "training_iterations": state.get("total_iter", state.get("iter")),
        "params": sum(p.numel() for p in net.parameters()),
        "sizes": {"scene": cfg["export"]["scene_sizes"], "model": cfg["export"]["model_sizes"]},
        # every graph takes any row count up to `sizes` (IO.md "Row padding")
        "rows": "dynamic",
        "pyramid": {"first_voxel_frac": flat["first_voxel_frac"], "radius_factor": flat["radius_factor"],
                    "neighbour_limits": [24, 28, 28]},
        "units": "points: (p - centre) / diameter; directions: unit vectors; indices: int64, pad = the fed row count",
        "graphs": graphs,
        "validation": state.get("history", [])[-1] if state.get("history") else None,
        "validation_best": state.get("best"),
        "config": state.get("config"),
    }
    mpath = args.manifest or os.path.join(args.out, "manifest.json")
    mdir = os.path.dirname(os.path.abspath(mpath))
    art = os.path.relpath(os.path.abspath(args.out), mdir)
    manifest["artifact_dir"] = art
    for g in graphs.values():
        for k in ("file", "int8", "dyn8"):
            if k in g:
                g[k] = os.path.join(art, g[k]) if art != "." else g[k]
    files = {}
    manifest["recommended_precision"] = {
        "backbone_scene": "fp32", "backbone_model": "fp32",
        "pa_layer1..3": "fp32, or int8/dyn8 (the mixed recipe passes parity)", "fine_scene/fine_model": "fp32, or int8/dyn8"}
    for fn in sorted(os.listdir(args.out)):
        if fn.endswith(".onnx"):
            p = os.path.join(args.out, fn)
            files[os.path.relpath(os.path.abspath(p), mdir)] = {"sha256": sha256(p), "bytes": os.path.getsize(p)}
    manifest["files"] = files
    with open(mpath, "w") as f:
        json.dump(manifest, f, indent=1)
    print(f"wrote {len(files)} files + manifest.json to {args.out}", flush=True)


def golden_graphs(net):
    """The graphs whose I/O the golden set holds: the scene backbone, every PA
    layer (the host chains them) and the scene fine graph."""
    return ["backbone_scene"] + [f"pa_layer{i + 1}" for i in range(len(net.layers))] + ["fine_scene"]


def golden_file(name, k):
    """File of one golden tensor. A tensor that is another golden graph's
    output (or an identical earlier input) is stored once, under that name:
    fine_scene.feats_f = backbone_scene.feats_f, pa_layer{l+1}.feats_* =
    pa_layer{l}.feats_*_out, the PA layers' valid_* = pa_layer1's."""
    if name == "fine_scene" and k == "feats_f":
        return "backbone_scene.feats_f.bin"
    if name.startswith("pa_layer") and name != "pa_layer1":
        if k in ("feats_s", "feats_o"):
            return f"pa_layer{int(name[len('pa_layer'):]) - 1}.{k}_out.bin"
        if k in ("valid_s", "valid_o"):
            return f"pa_layer1.{k}.bin"
    return f"{name}.{k}.bin"


def golden_entry(name, feed, outs, out, written):
    """Writes one graph's inputs (dict) and outputs ((name, array) pairs) as
    raw little-endian files into `out` and returns its golden.json entry.
    `written` (file -> bytes) makes sure a shared file gets one content."""
    g = {"inputs": {}, "outputs": {}}
    for kind, items in (("inputs", feed.items()), ("outputs", outs)):
        for k, a in items:
            a = np.ascontiguousarray(a)
            store = a.astype("<i4") if a.dtype == np.int64 else a.astype("<f4")
            fn = golden_file(name, k)
            raw = store.tobytes()
            if fn in written:
                if written[fn] != raw:
                    raise ValueError(f"golden {name}.{k}: differs from the shared file {fn}")
            else:
                with open(os.path.join(out, fn), "wb") as f:
                    f.write(raw)
                written[fn] = raw
            g[kind][k] = {"file": fn, "dtype": str(a.dtype), "stored": "int32" if a.dtype == np.int64 else "float32",
                          "shape": list(a.shape)}
    return g


def write_golden(net, chain, out, gold):
    """Golden inputs and fp32 PyTorch outputs of backbone_scene, pa_layer1..3
    and fine_scene as raw little-endian arrays + golden.json (names, dtypes,
    shapes, files). Index tensors are stored as int32 (cast to int64 for the
    graph) to keep the files small; tensors shared between graphs are stored
    once (`golden_file`)."""
    os.makedirs(out, exist_ok=True)
    index = {"pair": gold[0].key, "real": chain["real"], "graphs": {}}
    written = {}
    for name in golden_graphs(net):
        ins, outs = io_names(name)
        feed = {k: graph_inputs(chain, name)[k] for k in ins}
        res = torch_outputs(net, name, feed)
        index["graphs"][name] = golden_entry(name, feed, zip(outs, res), out, written)
    with open(os.path.join(out, "golden.json"), "w") as f:
        json.dump(index, f, indent=1)


if __name__ == "__main__":
    main()
