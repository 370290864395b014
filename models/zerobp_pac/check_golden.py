"""Committed artifacts vs committed golden I/O, without PyTorch weights:
onnxruntime fp32 (and int8, looser) on models/golden/io inputs against the
stored PyTorch fp32 outputs; also checks the manifest's sha256 sums.

  python -m zerobp_pac.check_golden --artifacts models/artifacts --golden models/golden/io \
      --manifest models/manifest.json
"""
import argparse
import hashlib
import json
import os
import sys

import numpy as np
import onnxruntime as ort

from .bounds import INT8_DESC_COS_MIN

TOL_FP32 = 2e-4   # max |ort - torch| / max(1, max|torch|)
TOL_INT8_COS = INT8_DESC_COS_MIN  # mean cosine of normalised descriptor rows (desc_f), int8 vs torch


def load(golden, spec):
    a = np.fromfile(os.path.join(golden, spec["file"]), dtype="<i4" if spec["stored"] == "int32" else "<f4")
    return a.reshape(spec["shape"]).astype(spec["dtype"])


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--artifacts", required=True)
    ap.add_argument("--golden", required=True)
    ap.add_argument("--manifest", default=None, help="default <artifacts>/manifest.json")
    ap.add_argument("--fp32-only", action="store_true", help="skip the int8 check (untrained smoke-test nets)")
    args = ap.parse_args(argv)
    mpath = args.manifest or os.path.join(args.artifacts, "manifest.json")
    with open(mpath) as f:
        man = json.load(f)
    bad = []
    for fn, meta in man["files"].items():
        with open(os.path.join(os.path.dirname(os.path.abspath(mpath)), fn), "rb") as f:
            if hashlib.sha256(f.read()).hexdigest() != meta["sha256"]:
                bad.append(f"sha256 {fn}")
    with open(os.path.join(args.golden, "golden.json")) as f:
        gj = json.load(f)
    real = gj["real"]["scene"]
    for g, spec in gj["graphs"].items():
        feed = {k: load(args.golden, s) for k, s in spec["inputs"].items()}
        want = [load(args.golden, s) for s in spec["outputs"].values()]
        # the backbone ships fp32 only (int8 KPConv breaks descriptor ranking, see README)
        quant = () if args.fp32_only or g.startswith("backbone") else ("int8.onnx",)
        for prec in ("onnx",) + quant:
            path = os.path.join(args.artifacts, f"{g}.{prec}")
            if not os.path.exists(path):
                continue
            so = ort.SessionOptions()
            so.intra_op_num_threads = 1
            outs = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"]).run(None, feed)
            if prec == "onnx":
                err = max(float(np.abs(o - w).max()) / max(1.0, float(np.abs(w).max())) for o, w in zip(outs, want))
                ok = err <= TOL_FP32
                print(f"{'ok  ' if ok else 'FAIL'} {g} fp32 rel err {err:.2e} (tol {TOL_FP32})")
            else:
                names = list(spec["outputs"])
                cos = []
                for k, o, w in zip(names, outs, want):
                    if k in ("desc_c", "desc_f"):
                        rows = real[2] if k == "desc_c" else real[0]
                        cos.append(float((o[:rows] * w[:rows]).sum(1).mean()))
                if not cos:
                    continue
                err = min(cos)
                ok = err >= TOL_INT8_COS
                print(f"{'ok  ' if ok else 'FAIL'} {g} int8 descriptor cosine {err:.4f} (tol {TOL_INT8_COS})")
            if not ok:
                bad.append(f"{g} {prec}")
    if bad:
        print("golden check FAILED:", ", ".join(bad))
        sys.exit(1)
    print("golden check ok")


if __name__ == "__main__":
    main()
