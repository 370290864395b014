"""Carry the calibrated int8 scales of an earlier export of the same network
over to a new export of it, so that re-exporting (say, with dynamic row
axes) does not also re-calibrate: the int8 network stays the one that was
measured.

Static QDQ calibration of the same weights on the same synth pairs gives
activation scales that agree only to ~1e-7 relative between exports (float
summation order); rounding then flips some int8 values, and the learned
backend's estimates move (the dev suite's AR by 0.006 when the graphs were
re-exported with dynamic rows). For every `*.int8.onnx` of `--new`, each
initializer that the graph of `--old` has under the same name, shape and
dtype, and that is within 1e-4 relative of it (the same scale calibrated
again, not another tensor that happens to share a generated name), takes
the old value; one whose name does not match takes the one old value
within 1e-4 of it, when there is exactly one. The new graphs are then checked against the old on the
golden inputs (outputs must be equal) and the manifest's SHA-256 entries
are refreshed.

  python -m zerobp_pac.keep_scales --old OLD/artifacts --new models/artifacts \\
      --golden models/golden/io --manifest models/manifest.json
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper

from .check_golden import load
from .export import sha256

GRAPHS = ["pa_layer1", "pa_layer2", "pa_layer3", "fine_scene", "fine_model"]


def golden_inputs(golden: str, index: dict, name: str):
    if name not in index["graphs"]:
        return None
    return {k: load(golden, m) for k, m in index["graphs"][name]["inputs"].items()}


def recalibrated(a, name, old):
    """The old value `a` was calibrated from: the old tensor of the same name
    when it is within 1e-4 relative, else the one old value of that shape
    within 1e-4 (generated names shift between exports: a scale's name can
    belong to another tensor in the other graph); None when there is none
    or more than one."""
    close = lambda b: b.shape == a.shape and b.dtype == a.dtype and np.allclose(a, b, rtol=1e-4, atol=0)
    same = old.get(name)
    if same is not None and close(same):
        return same
    values = []
    for b in old.values():
        if close(b) and not any(np.array_equal(b, v) for v in values):
            values.append(b)
    return values[0] if len(values) == 1 else None


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--old", required=True, help="folder of the earlier export's graphs")
    ap.add_argument("--new", required=True, help="folder of the new export's graphs (rewritten in place)")
    ap.add_argument("--golden", required=True, help="golden I/O folder (golden.json)")
    ap.add_argument("--manifest", required=True, help="manifest whose file entries are refreshed")
    args = ap.parse_args(argv)
    with open(os.path.join(args.golden, "golden.json")) as f:
        index = json.load(f)
    for name in GRAPHS:
        f_old, f_new = (os.path.join(d, f"{name}.int8.onnx") for d in (args.old, args.new))
        for p in (f_old, f_new):
            if not os.path.isfile(p):
                raise SystemExit(f"keep_scales: {p} is missing: both exports need every int8 graph")
        old = {i.name: numpy_helper.to_array(i) for i in onnx.load(f_old).graph.initializer}
        model = onnx.load(f_new)
        taken = 0
        for k, init in enumerate(model.graph.initializer):
            a = numpy_helper.to_array(init)
            if a.dtype.kind != "f":
                continue
            b = recalibrated(a, init.name, old)
            if b is not None and not np.array_equal(a, b):
                model.graph.initializer[k].CopyFrom(numpy_helper.from_array(b, init.name))
                taken += 1
        onnx.save(model, f_new)
        feed = golden_inputs(args.golden, index, name)
        if feed is None:
            print(f"{name}.int8: {taken} scales taken from {f_old} (no golden inputs to compare)", flush=True)
            continue
        a, b = ort.InferenceSession(f_old), ort.InferenceSession(f_new)
        outs = [o.name for o in a.get_outputs()]
        diff = max(float(np.abs(x - y).max()) for x, y in zip(a.run(outs, feed), b.run(outs, feed)))
        if diff != 0.0:
            raise SystemExit(f"keep_scales: {f_new} still differs from {f_old} on the golden inputs "
                             f"(max |diff| {diff}): not the same network, or another quantization recipe")
        print(f"{name}.int8: {taken} scales taken from {f_old}; golden outputs equal", flush=True)
    with open(args.manifest) as f:
        manifest = json.load(f)
    mdir = os.path.dirname(os.path.abspath(args.manifest))
    for rel, entry in manifest["files"].items():
        p = os.path.join(mdir, rel)
        entry["sha256"] = sha256(p)
        entry["bytes"] = os.path.getsize(p)
    with open(args.manifest, "w") as f:
        json.dump(manifest, f, indent=1)
    print(f"refreshed {len(manifest['files'])} file entries of {args.manifest}", flush=True)


if __name__ == "__main__":
    main()
