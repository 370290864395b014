"""Adds the golden I/O of PA layers 2.. to an existing golden set whose export
wrote only `pa_layer1` (models/golden/io of the step-4400 export), without
the training checkpoint. New exports write every PA layer themselves
(`export.write_golden`); this is for the committed set.

  python -m zerobp_pac.golden_pa --golden models/golden/io --manifest models/manifest.json

What it does, refusing to write anything if a check fails:
1. regenerates the golden pair's scene and CAD model with `zerobp synth`
   (one procedural part, the validation set's seeds: README's val command),
   and requires the padded scene backbone inputs to equal the committed
   `backbone_scene` inputs bit for bit and the real row counts to match;
2. rebuilds each PA layer in PyTorch (`model.PALayer`) from the weights of
   its fp32 ONNX file (sha256 checked against the manifest) and requires
   layer 1 to reproduce the committed PyTorch outputs of `pa_layer1`;
3. runs the host chain (top-64 + WSVD of the initial cosine similarity,
   directions) and requires it to reproduce `pa_layer1`'s committed
   direction inputs;
4. continues the chain as the export does: layer l+1's features are layer
   l's outputs (layer 1: the committed ones), its directions those of the
   pose of layer l's `sim`; writes the inputs and PyTorch fp32 outputs of
   layers 2.. (shared tensors as one file, see `export.golden_file`) and
   checks onnxruntime fp32 against them (<= 2e-4 relative, as IO.md).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import tempfile

import numpy as np
import onnx
import onnxruntime as ort
import torch
import torch.nn.functional as F
from onnx import numpy_helper

from . import data as D
from .bounds import rel_err
from .export import PA_IN, PA_OUT, golden_entry, pad_rows_np, padded_backbone_inputs
from .model import PALayer
from .pipeline import directions, top_k_pose

# README.md's validation set: `zerobp synth --procedural 24 --procedural-start 100000 --images 2
# --count 5..15 --seed 12345 --width 640 --height 512 --focal 541.5 --threads 1 --no-gray`
VAL_PROCEDURAL_START = 100000
VAL_SEED = 12345
VAL_SYNTH = ["--count", "5..15", "--width", "640", "--height", "512", "--focal", "541.5", "--threads", "1",
             "--no-gray", "--log", "warn"]
# daemon/src/cli/synth.rs: image seed = seed ^ obj_id * OBJ_MUL ^ im_id * IM_MUL (wrapping)
OBJ_MUL = 0x1000_0000_01B3
MASK64 = (1 << 64) - 1
TOL_FP32 = 2e-4       # IO.md: onnxruntime fp32 vs PyTorch, max |d| / max(1, max |ref|)
TOL_REPRO = 1e-5      # reproduction of the committed PyTorch tensors (measured ~1e-6)


def load(golden, spec):
    a = np.fromfile(os.path.join(golden, spec["file"]), dtype="<i4" if spec["stored"] == "int32" else "<f4")
    return a.reshape(spec["shape"]).astype(spec["dtype"])


def pa_layer_from_onnx(path, d, heads, ffn):
    """A PALayer with the weights of an exported pa_layer*.onnx: biases and
    LayerNorm keep their parameter names; each MatMul weight (stored
    transposed, unnamed) is named by the bias its MatMul's output is added to."""
    m = onnx.load(path)
    init = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    consumers = {}
    for n in m.graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    state = {k: torch.from_numpy(v.copy()) for k, v in init.items() if k.startswith("layer.")}
    for n in m.graph.node:
        w = [i for i in n.input if i in init and not i.startswith("layer.")]
        if n.op_type != "MatMul" or not w:
            continue
        bias = [i for c in consumers.get(n.output[0], []) if c.op_type == "Add" for i in c.input
                if i.startswith("layer.") and i.endswith(".bias")]
        if len(bias) != 1:
            raise ValueError(f"{path}: MatMul {n.name} has no unique bias ({bias})")
        key = bias[0][: -len("bias")] + "weight"
        weight = torch.from_numpy(init[w[0]].T.copy())
        if key in state and not torch.equal(state[key], weight):
            raise ValueError(f"{path}: two weights for {key}")
        state[key] = weight
    layer = PALayer(d, heads, ffn)
    layer.load_state_dict({k[len("layer."):]: v for k, v in state.items()}, strict=True)
    return layer.eval()


def regenerate_pair(key, zerobp, work, procedural_start, seed):
    """(instance, scene side, model side) of the golden pair `scene/im/k`."""
    scene_id, im, k = (int(x) for x in key.split("/"))
    obj_id = scene_id  # synth: scene id = obj_id = part index + 1
    one_seed = (seed ^ ((obj_id * OBJ_MUL) & MASK64) ^ OBJ_MUL) & MASK64  # the same image seeds as obj_id 1
    subprocess.run([zerobp, "synth", "--out", work, "--procedural", "1", "--procedural-start",
                    str(procedural_start + obj_id - 1), "--images", str(im + 1), "--seed", str(one_seed)] + VAL_SYNTH,
                   check=True)
    ds = D.BopDataset(work)
    i = ds.items.index(("000001", im, k, 1))
    inst = ds.instance(i)
    scene = D.make_scene_side(inst.scene_points, inst.diameter)
    pts, normals, _ = ds.model(1, seed=obj_id - 1)  # the samples' rng is keyed by the original obj_id
    model = D.make_model_side(pts, normals, inst.diameter)
    return inst, scene, model


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--golden", required=True, help="golden I/O folder (models/golden/io); extended in place")
    ap.add_argument("--manifest", required=True, help="manifest of the graphs that produced it (models/manifest.json)")
    ap.add_argument("--zerobp", default=None, help="zerobp binary (default target/debug/zerobp)")
    ap.add_argument("--procedural-start", type=int, default=VAL_PROCEDURAL_START)
    ap.add_argument("--seed", type=int, default=VAL_SEED)
    ap.add_argument("--dry-run", action="store_true", help="run every check, write nothing")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    root = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
    zerobp = args.zerobp or os.path.join(root, "target", "debug", "zerobp")
    with open(args.manifest) as f:
        man = json.load(f)
    mdir = os.path.dirname(os.path.abspath(args.manifest))
    with open(os.path.join(args.golden, "golden.json")) as f:
        gj = json.load(f)
    net = man["config"]["net"]
    layers = net["pa_layers"]
    ssz, msz = man["sizes"]["scene"], man["sizes"]["model"]
    top_k = man["config"]["loss"]["top_k"]
    g = lambda graph, kind, k: load(args.golden, gj["graphs"][graph][kind][k])

    # 1. the golden pair, regenerated
    with tempfile.TemporaryDirectory() as work:
        inst, scene, model = regenerate_pair(gj["pair"], zerobp, os.path.join(work, "val"), args.procedural_start,
                                             args.seed)
    bs, ns = padded_backbone_inputs(scene, inst.diameter, ssz)
    _, no = padded_backbone_inputs(model, inst.diameter, msz)
    if [ns, no] != [gj["real"]["scene"], gj["real"]["model"]]:
        raise SystemExit(f"regenerated real rows {ns}/{no} != golden {gj['real']}")
    for k, a in bs.items():
        if not np.array_equal(a, g("backbone_scene", "inputs", k)):
            raise SystemExit(f"regenerated backbone_scene.{k} differs from the golden input")
    print(f"ok   pair {gj['pair']} regenerated: backbone_scene inputs identical, real rows {ns} / {no}")

    # 2. PA layers from the fp32 graphs
    pa = []
    for li in range(1, layers + 1):
        fn = man["graphs"][f"pa_layer{li}"]["file"]
        path = os.path.join(mdir, fn)
        with open(path, "rb") as f:
            if hashlib.sha256(f.read()).hexdigest() != man["files"][fn]["sha256"]:
                raise SystemExit(f"{fn}: sha256 differs from the manifest")
        pa.append((path, pa_layer_from_onnx(path, net["d_coarse"], net["heads"], net["ffn"])))
    feed1 = {k: g("pa_layer1", "inputs", k) for k in PA_IN}
    with torch.no_grad():
        outs1 = pa[0][1](*[torch.from_numpy(feed1[k]) for k in PA_IN])
    ref1 = [g("pa_layer1", "outputs", k) for k in PA_OUT]
    err = max(rel_err(o.numpy(), r) for o, r in zip(outs1, ref1))
    if err > TOL_REPRO:
        raise SystemExit(f"PyTorch layer 1 from {pa[0][0]} vs golden pa_layer1 outputs: {err:.2e} > {TOL_REPRO}")
    print(f"ok   PyTorch pa_layer1 from the ONNX weights reproduces the golden outputs: {err:.2e}")

    # 3. the host chain up to layer 1's directions
    p2 = torch.from_numpy(scene.pyramid.stages[2].points)
    q2 = torch.from_numpy(model.pyramid.stages[2].points - model.centre)
    fc_s, fc_o = torch.from_numpy(feed1["feats_s"]), torch.from_numpy(feed1["feats_o"])
    if not np.array_equal(feed1["feats_s"], g("backbone_scene", "outputs", "feats_c")):
        raise SystemExit("pa_layer1.feats_s is not backbone_scene.feats_c")
    dc_s = torch.from_numpy(g("backbone_scene", "outputs", "desc_c"))
    dc_o = F.normalize(fc_o, dim=1, eps=1e-8)  # the backbone's desc_c of the model side
    (R, t), _ = top_k_pose(dc_s[:ns[2]] @ dc_o[:no[2]].T, p2, q2, top_k)

    def dirs(R, t):
        v_s, v_o = directions(p2, q2, R, t)
        ds_ = pad_rows_np(v_s.numpy(), ssz[2], 0.0); ds_[ns[2]:, 2] = 1.0
        do_ = pad_rows_np(v_o.numpy(), msz[2], 0.0); do_[no[2]:, 2] = 1.0
        return ds_, do_

    ds_, do_ = dirs(R, t)
    err = max(float(np.abs(ds_ - feed1["dir_s"]).max()), float(np.abs(do_ - feed1["dir_o"]).max()))
    if err > TOL_REPRO:
        raise SystemExit(f"chain directions of layer 1 vs golden pa_layer1.dir_*: max |d| {err:.2e} > {TOL_REPRO}")
    print(f"ok   host chain reproduces pa_layer1's directions: max |d| {err:.2e}")

    # 4. layers 2.., PyTorch fp32, and onnxruntime against them
    written = {}
    for spec in (s for graph in gj["graphs"].values() for kind in ("inputs", "outputs") for s in graph[kind].values()):
        with open(os.path.join(args.golden, spec["file"]), "rb") as f:
            written[spec["file"]] = f.read()
    entries = {}
    fs, fo, sim = (torch.from_numpy(r) for r in ref1)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    for li in range(2, layers + 1):
        (R, t), _ = top_k_pose(sim[:ns[2], :no[2]], p2, q2, top_k)
        ds_, do_ = dirs(R, t)
        feed = {"feats_s": fs.numpy(), "feats_o": fo.numpy(), "dir_s": ds_, "dir_o": do_,
                "valid_s": feed1["valid_s"], "valid_o": feed1["valid_o"]}
        path, layer = pa[li - 1]
        with torch.no_grad():
            fs, fo, sim = layer(*[torch.from_numpy(feed[k]) for k in PA_IN])
        res = [fs.numpy(), fo.numpy(), sim.numpy()]
        got = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"]).run(None, feed)
        err = max(rel_err(a, b) for a, b in zip(got, res))
        if err > TOL_FP32:
            raise SystemExit(f"onnxruntime fp32 pa_layer{li} vs PyTorch: {err:.2e} > {TOL_FP32}")
        name = f"pa_layer{li}"
        if args.dry_run:
            entries[name] = None
        else:
            entries[name] = golden_entry(name, feed, zip(PA_OUT, res), args.golden, written)
        real_sim = res[2][:ns[2], :no[2]]
        print(f"ok   {name}: onnxruntime fp32 vs PyTorch {err:.2e}; sim over the real block in "
              f"[{real_sim.min():.3f}, {real_sim.max():.3f}]")
    if args.dry_run:
        print("dry run: nothing written")
        return
    order = ["backbone_scene"] + [f"pa_layer{li}" for li in range(1, layers + 1)] + [
        k for k in gj["graphs"] if k not in ("backbone_scene",) and not k.startswith("pa_layer")]
    graphs = {**gj["graphs"], **entries}
    gj["graphs"] = {k: graphs[k] for k in order}
    gj["pa_layers_added_by"] = ("zerobp_pac.golden_pa: PyTorch PALayer with the weights of the fp32 graphs, inputs by "
                                "the host chain from pa_layer1's golden outputs")
    with open(os.path.join(args.golden, "golden.json"), "w") as f:
        json.dump(gj, f, indent=1)
    print(f"wrote {', '.join(entries)} into {args.golden}")


if __name__ == "__main__":
    main()
