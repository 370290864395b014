"""Export of the boundary network to ONNX (fp32), its manifest with the
SHA-256, and a parity check against PyTorch through ONNX Runtime.

    python -m zerobp_seg.export --checkpoint RUN/last.pt --out models/boundary
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os

import numpy as np
import torch

from .model import BoundaryNet


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--out", required=True, help="folder for boundary.onnx and manifest.json")
    ap.add_argument("--checkpoint-out", default=None,
                    help="also write the weights, optimizer state and history here (models/checkpoints/boundary.pt), "
                         "so a later run can --init from them")
    args = ap.parse_args(argv)
    if not os.path.exists(args.checkpoint):
        raise SystemExit(f"export: no checkpoint {args.checkpoint}; train first (python -m zerobp_seg.train)")
    st = torch.load(args.checkpoint, weights_only=False)
    net = BoundaryNet(st["args"]["width"])
    net.load_state_dict(st["net"])
    net.eval()
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "boundary.onnx")
    depth = torch.rand(1, 1, 96, 128) * 0.2 + 0.3
    fx = torch.full((1, 1, 1, 1), 541.5)
    torch.onnx.export(net, (depth, fx), path, input_names=["depth", "fx"], output_names=["boundary"],
                      dynamic_axes={"depth": {2: "h", 3: "w"}, "boundary": {2: "h", 3: "w"}}, opset_version=17,
                      dynamo=False)
    import onnxruntime as ort
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    z = (torch.rand(1, 1, 130, 174) * 0.2 + 0.3) * (torch.rand(1, 1, 130, 174) > 0.05)
    with torch.no_grad():
        ref = net(z, fx).numpy()
    got = sess.run(None, {"depth": z.numpy(), "fx": fx.numpy()})[0]
    err = float(np.abs(ref - got).max())
    if err > 1e-3:
        raise SystemExit(f"export: ONNX Runtime differs from PyTorch by {err}")
    sha = hashlib.sha256(open(path, "rb").read()).hexdigest()
    manifest = {
        "format": "zerobp-boundary-onnx v1",
        "file": "boundary.onnx",
        "sha256": sha,
        "io_spec": "models/IO.md#boundary-network",
        "recipe": "models/train_boundary.sh (procedural synth scenes of the training families only)",
        "training_iterations": int(st["iter"]),
        "training_history": st["history"],
        "training_args": st["args"],
        "validation": st["history"][-1] if st["history"] else None,
        "parity_max_abs": err,
    }
    with open(os.path.join(args.out, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=1)
    print(f"wrote {path} ({os.path.getsize(path)} bytes, sha256 {sha[:12]}…), parity {err:.2e}")
    if args.checkpoint_out:
        keep = {k: st[k] for k in ("net", "opt", "iter", "history", "args")}
        torch.save(keep, args.checkpoint_out)
        print(f"wrote {args.checkpoint_out} ({os.path.getsize(args.checkpoint_out)} bytes)")


if __name__ == "__main__":
    main()
