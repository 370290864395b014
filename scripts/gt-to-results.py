#!/usr/bin/env python3
"""Writes a BOP result CSV made from a dataset's own ground truth: the
measuring stick's sanity check (every pose correct → AR 100) and, with
--offset-mm, a known error (a shift beyond 0.1·d → AR 0). Standard library
only.

    scripts/gt-to-results.py target/dev-suite oracle.csv [--offset-mm 5] [--split test]
"""
import argparse
import json
import pathlib
import sys


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=pathlib.Path)
    ap.add_argument("out", type=pathlib.Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--offset-mm", type=float, default=0.0, help="shift every pose along camera x")
    args = ap.parse_args()
    split = args.dataset / args.split
    if not split.is_dir():
        print(f"error: {split} is not a BOP split folder", file=sys.stderr)
        return 1
    rows = ["scene_id,im_id,obj_id,score,R,t,time"]
    for scene in sorted(p for p in split.iterdir() if p.is_dir()):
        gt = json.loads((scene / "scene_gt.json").read_text())
        info_path = scene / "scene_gt_info.json"
        info = json.loads(info_path.read_text()) if info_path.exists() else {}
        for im_id, instances in sorted(gt.items(), key=lambda kv: int(kv[0])):
            for k, g in enumerate(instances):
                score = info.get(im_id, [{}] * len(instances))[k].get("visib_fract", 1.0)
                t = list(g["cam_t_m2c"])
                t[0] += args.offset_mm
                r = " ".join(f"{v:.9f}" for v in g["cam_R_m2c"])
                rows.append(f"{int(scene.name)},{im_id},{g['obj_id']},{score:.6f},{r},{' '.join(f'{v:.6f}' for v in t)},0.5")
    args.out.write_text("\n".join(rows) + "\n")
    print(f"wrote {len(rows) - 1} estimates to {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
