"""Writes models/golden/pyramid_golden.txt: an input cloud and the pyramid
Python computes for it; core/tests/pyramid_golden.rs checks that
zerobp-core::registration::pyramid builds exactly the same (stage points bit for bit,
every index list entry for entry).

Text, one record per line (no JSON: core has no JSON dev-dependency and
decimal float parsing must not be in question):
  zerobp-pyramid-golden v1
  diameter_um D                     d = D as f64 * 1e-6 metres
  params FRAC RADIUS_FACTOR L0 L1 L2
  points N                          then N lines "x y z", integer micrometres
                                    (p = k as f64 * 1e-6)
  stage S COUNT                     then COUNT lines of 3 hex f64 bit patterns
  neighbours ROWS WIDTH             then ROWS lines of WIDTH indices
  pooling ROWS WIDTH | pooling none
  upsampling ROWS WIDTH | upsampling none
"""
import argparse
import os

import numpy as np

from . import data, pyramid as pyr


def golden_cloud():
    here = os.path.dirname(os.path.abspath(__file__))
    # a procedural bracket-like mesh: an L profile extruded, plus a lattice
    # patch whose points sit at exactly equal distances (ties broken by index)
    rng = np.random.default_rng(7)
    verts = np.array([[0, 0, 0], [60, 0, 0], [60, 8, 0], [8, 8, 0], [8, 40, 0], [0, 40, 0]], dtype=np.float64)
    top = verts + [0, 0, 25]
    v = np.concatenate([verts, top])
    faces = []
    for a, b, c in [(0, 1, 2), (0, 2, 3), (0, 3, 4), (0, 4, 5)]:
        faces.append((a, c, b)); faces.append((a + 6, b + 6, c + 6))
    for i in range(6):
        j = (i + 1) % 6
        faces.append((i, j, j + 6)); faces.append((i, j + 6, i + 6))
    f = np.array(faces)
    pts, _ = data.sample_surface(v, f, 2000, rng)
    lattice = np.array([[x, y, 25.0] for x in np.arange(20, 34, 2.0) for y in np.arange(0, 8, 2.0)])
    pts = np.concatenate([pts, lattice, pts[:5]])  # duplicates: zero distances
    um = np.round(pts * 1000.0).astype(np.int64)  # mm -> integer micrometres
    return um, 100000


def write(path):
    um, d_um = golden_cloud()
    pts = um.astype(np.float64) * 1e-6
    d = float(d_um) * 1e-6
    p = pyr.build_pyramid(pts, d)
    hx = lambda x: format(np.float64(x).view(np.uint64), "016x")
    lines = ["zerobp-pyramid-golden v1", f"diameter_um {d_um}",
             f"params {pyr.FIRST_VOXEL_FRAC!r} {pyr.RADIUS_FACTOR!r} " + " ".join(map(str, pyr.NEIGHBOUR_LIMITS)),
             f"points {len(um)}"]
    lines += [f"{a} {b} {c}" for a, b, c in um]
    for s, st in enumerate(p.stages):
        lines.append(f"stage {s} {len(st.points)}")
        lines += [" ".join(hx(v) for v in row) for row in st.points]
        for name, m in (("neighbours", st.neighbours), ("pooling", st.pooling), ("upsampling", st.upsampling)):
            if m is None:
                lines.append(f"{name} none")
            else:
                lines.append(f"{name} {m.shape[0]} {m.shape[1]}")
                lines += [" ".join(map(str, row)) for row in m]
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print(path, [len(s.points) for s in p.stages], os.path.getsize(path), "bytes")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "golden", "pyramid_golden.txt"))
    write(os.path.normpath(ap.parse_args().out))
