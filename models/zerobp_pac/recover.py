"""Weights of a shipped network read back out of its fp32 ONNX graphs, as a
PyTorch checkpoint that training can start from (`train --init`).

The checkpoints of the runs that made models/artifacts lived in those
machines' target/ folders and are gone; the fp32 graphs hold every weight
the network has but one (the fine matching's dustbin score, which only the
training loss uses: it is left at its initial value and said so). Each
parameter is found by name where the export kept it (`bb.*` in the
backbones, `layer.*` in the PA layers, `fine.*` in the fine graphs) and,
where ONNX constant folding renamed a Linear weight to `onnx::MatMul_N`
(the transposed weight), through the graph: the MatMul that multiplies by
it feeds the Add of the layer's named bias. The result is then checked:
the network with the recovered weights must reproduce the golden outputs
of every graph (models/golden/io, PyTorch fp32 at export time) to the
golden tolerance, or nothing is written.

  python -m zerobp_pac.recover --config models/configs/pac_small.toml \
      --artifacts models/artifacts --manifest models/manifest.json \
      --golden models/golden/io --out models/checkpoints/pac_small.pt
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from .bounds import rel_err
from .check_golden import TOL_FP32, load
from .export import sha256, torch_outputs
from .model import PACNet
from .train import load_config

# graph file stem -> (state_dict prefix of the PACNet module, prefix inside the graph)
GRAPHS = {"backbone_model": ("backbone.", "bb."), "fine_model": ("fine.", "fine.")}


class RecoverError(Exception):
    pass


def initializers(path):
    """The graph's weights by name, and for each weight that a MatMul
    multiplies by, the first weight named like a module's (`….weight`,
    `….bias`) that the MatMul's output meets downstream (its bias, or the
    norm after a bias-free Linear)."""
    m = onnx.load(path)
    init = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    # The exporter keeps one copy of equal weights and names the others
    # through Identity nodes (a residual block's two norm biases, which get
    # the same gradient and so stay equal).
    for n in m.graph.node:
        if n.op_type == "Identity" and n.input[0] in init:
            init.setdefault(n.output[0], init[n.input[0]])
    consumers = {}
    for n in m.graph.node:
        for x in n.input:
            consumers.setdefault(x, []).append(n)
    named = lambda x: x in init and (x.endswith(".weight") or x.endswith(".bias"))
    meets = {}
    for n in m.graph.node:
        if n.op_type != "MatMul" or len(n.input) != 2 or n.input[1] not in init or named(n.input[1]):
            continue
        frontier, seen, found = [n.output[0]], set(), None
        for _ in range(10):
            nxt = []
            for t in frontier:
                for c in consumers.get(t, []):
                    if id(c) in seen:
                        continue
                    seen.add(id(c))
                    hit = [x for x in c.input if named(x)]
                    if hit and found is None:
                        found = hit[0]
                    nxt.extend(c.output)
            if found is not None:
                break
            frontier = nxt
        if found is not None:
            meets[n.input[1]] = found
    return init, meets


def owner(name):
    """The module a weight named like `a.b.norm.weight` or `a.b.bias`
    belongs to, with its trailing dot (`a.b.`)."""
    parent = name.rsplit(".", 1)[0]
    if parent.endswith(".norm"):
        parent = parent[: -len(".norm")]
    return parent + "."


def recover_graph(path, module_prefix, graph_prefix, want, fixed):
    """State entries of `want` (name -> tensor, the module's own names
    without `module_prefix`) read from the graph at `path`; those named in
    `fixed` (buffers the config determines, such as the KPConv kernel
    points, which the export folds into constants) are taken from `want`
    when the graph does not name them."""
    init, meets = initializers(path)
    base = os.path.basename(path)
    # Renamed MatMul weights (x @ Wᵀ of a Linear): to the one unfound
    # weight of the module they lead to with as many entries.
    renamed = {}
    for w, hit in meets.items():
        mod = owner(hit)
        cands = [k for k, ref in want.items() if (graph_prefix + k).startswith(mod) and k.endswith("weight")
                 and graph_prefix + k not in init and ref.numel() == init[w].size]
        if len(cands) != 1:
            raise RecoverError(f"{base}: {w} (met at {hit}) fits {len(cands)} weights of the network: {cands}")
        if cands[0] in renamed:
            raise RecoverError(f"{base}: two renamed weights lead to {module_prefix}{cands[0]}")
        renamed[cands[0]] = init[w].T
    out = {}
    for name, ref in want.items():
        a = init.get(graph_prefix + name)
        if a is None:
            a = renamed.get(name)
        if a is None and module_prefix + name in fixed:
            out[module_prefix + name] = ref.clone()
            continue
        if a is None:
            raise RecoverError(f"{base}: no weight for {module_prefix}{name} ({graph_prefix}{name})")
        if a.size != ref.numel():
            raise RecoverError(f"{base}: {graph_prefix}{name} holds {a.shape}, the network wants {tuple(ref.shape)}")
        out[module_prefix + name] = torch.from_numpy(np.array(a)).reshape(ref.shape).to(ref.dtype)
    return out


def recover(net, artifacts):
    """Every entry of `net.state_dict()` but the dustbin, from `artifacts`."""
    sd = net.state_dict()
    fixed = {k for k, _ in net.named_buffers()}
    got = {}
    for stem, (mp, gp) in GRAPHS.items():
        want = {k[len(mp):]: v for k, v in sd.items() if k.startswith(mp)}
        got.update(recover_graph(os.path.join(artifacts, f"{stem}.onnx"), mp, gp, want, fixed))
    for i in range(len(net.layers)):
        mp = f"layers.{i}."
        want = {k[len(mp):]: v for k, v in sd.items() if k.startswith(mp)}
        got.update(recover_graph(os.path.join(artifacts, f"pa_layer{i + 1}.onnx"), mp, "layer.", want, fixed))
    missing = [k for k in sd if k not in got and k != "dustbin"]
    if missing:
        raise RecoverError(f"not found in the graphs: {', '.join(missing)}")
    got["dustbin"] = sd["dustbin"].clone()
    return got


def check(net, golden):
    """Worst relative error of the network against each golden graph."""
    with open(os.path.join(golden, "golden.json")) as f:
        gj = json.load(f)
    errs = {}
    for g, spec in gj["graphs"].items():
        feed = {k: load(golden, s) for k, s in spec["inputs"].items()}
        want = [load(golden, s) for s in spec["outputs"].values()]
        outs = torch_outputs(net, g, feed)
        errs[g] = max(rel_err(o, w) for o, w in zip(outs, want))
    return errs


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--artifacts", required=True, help="the folder of the fp32 graphs")
    ap.add_argument("--manifest", required=True, help="the graphs' manifest (its training step is recorded)")
    ap.add_argument("--golden", required=True, help="golden I/O of those graphs (models/golden/io)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    cfg, flat = load_config(args.config)
    with open(args.manifest) as f:
        man = json.load(f)
    net = PACNet(flat).eval()
    try:
        state = recover(net, args.artifacts)
    except (RecoverError, OSError) as e:
        print(f"recover: {e}; the graphs do not hold this config's network "
              f"(export them from the same config, or pass the config they were trained with)", file=sys.stderr)
        return 1
    net.load_state_dict(state)
    errs = check(net, args.golden)
    bad = {g: e for g, e in errs.items() if not e <= TOL_FP32}
    for g, e in errs.items():
        print(f"{'ok  ' if g not in bad else 'FAIL'} {g}: recovered weights vs golden, rel err {e:.2e} (tol {TOL_FP32})")
    if bad:
        print("recover: the recovered network does not reproduce the golden outputs; nothing written", file=sys.stderr)
        return 1
    n_params = sum(p.numel() for p in net.parameters())
    files = {fn: meta["sha256"] for fn, meta in man.get("files", {}).items() if fn.endswith(".onnx") and ".int8" not in fn
             and ".dyn8" not in fn}
    ck = dict(model=net.state_dict(), iter=int(man.get("training_iterations", 0)), config=cfg, params=n_params,
              commit=man.get("training_commit", "unknown"),
              recovered_from=dict(manifest=os.path.relpath(args.manifest), graphs=files, golden_rel_err=errs,
                                  note="weights read from the fp32 ONNX graphs; no optimiser state; "
                                       "dustbin at its initial value (training-only)"))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    tmp = args.out + ".tmp"
    torch.save(ck, tmp)
    os.replace(tmp, args.out)
    print(f"wrote {args.out} ({os.path.getsize(args.out)} bytes, sha256 {sha256(args.out)}): "
          f"{n_params} parameters of training step {ck['iter']}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
