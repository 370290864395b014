"""Training data from `zerobp synth --procedural` BOP datasets.

Per visible instance (mask_visib, visib_fract >= min_visib): back-projected
depth pixels (camera frame, metres), the CAD surface samples with face
normals (model frame, metres), the GT pose (mm -> metres), and both sides'
pyramids with normals, exactly as the Rust host builds them (models/IO.md).
"""
from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass

import numpy as np
from PIL import Image

from . import pyramid as pyr

# ----------------------------------------------------------------- meshes


def read_ply(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Binary little-endian or ASCII PLY with float/double x y z and a face
    list. Returns (vertices [n,3] float64 in file units, faces [m,3] int64)."""
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header") + len(b"end_header")
    while data[end:end + 1] in (b"\r", b"\n"):
        end += 1
        if data[end - 1:end] == b"\n":
            break
    header = data[:end].decode("ascii", "replace").splitlines()
    fmt = "ascii"
    elements = []  # (name, count, [(prop, type, list_types)])
    for line in header:
        t = line.split()
        if not t:
            continue
        if t[0] == "format":
            fmt = t[1]
        elif t[0] == "element":
            elements.append((t[1], int(t[2]), []))
        elif t[0] == "property":
            if t[1] == "list":
                elements[-1][2].append((t[4], t[3], t[2]))
            else:
                elements[-1][2].append((t[2], t[1], None))
    sizes = {"char": "b", "uchar": "B", "int8": "b", "uint8": "B", "short": "h", "ushort": "H", "int16": "h",
             "uint16": "H", "int": "i", "uint": "I", "int32": "i", "uint32": "I", "float": "f", "float32": "f",
             "double": "d", "float64": "d"}
    verts = None
    faces = []
    if fmt == "ascii":
        body = data[end:].decode().split()
        pos = 0
        for name, count, props in elements:
            rows = []
            for _ in range(count):
                row = {}
                for pname, ptype, ltype in props:
                    if ltype is None:
                        row[pname] = float(body[pos]); pos += 1
                    else:
                        n = int(body[pos]); pos += 1
                        row[pname] = [int(x) for x in body[pos:pos + n]]; pos += n
                rows.append(row)
            if name == "vertex":
                verts = np.array([[r["x"], r["y"], r["z"]] for r in rows], dtype=np.float64)
            elif name == "face":
                key = [p[0] for p in props if p[2] is not None][0]
                faces = [r[key] for r in rows]
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        pos = end
        for name, count, props in elements:
            if all(p[2] is None for p in props):
                dt = np.dtype([(p[0], endian + sizes[p[1]]) for p in props])
                arr = np.frombuffer(data, dtype=dt, count=count, offset=pos)
                pos += dt.itemsize * count
                if name == "vertex":
                    verts = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
            else:
                rows = []
                for _ in range(count):
                    row = {}
                    for pname, ptype, ltype in props:
                        if ltype is None:
                            c = sizes[ptype]
                            row[pname] = struct.unpack_from(endian + c, data, pos)[0]
                            pos += struct.calcsize(c)
                        else:
                            lc, ic = sizes[ltype], sizes[ptype]
                            n = struct.unpack_from(endian + lc, data, pos)[0]
                            pos += struct.calcsize(lc)
                            row[pname] = list(struct.unpack_from(endian + ic * n, data, pos))
                            pos += struct.calcsize(ic) * n
                    rows.append(row)
                if name == "face":
                    key = [p[0] for p in props if p[2] is not None][0]
                    faces = [r[key] for r in rows]
    tris = []
    for f in faces:
        for k in range(1, len(f) - 1):
            tris.append((f[0], f[k], f[k + 1]))
    return verts, np.array(tris, dtype=np.int64).reshape(-1, 3)


def sample_surface(verts: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator):
    """Area-weighted surface samples with their (outward, by winding) face normals."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    cr = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cr, axis=1)
    p = area / area.sum()
    k = rng.choice(len(faces), size=count, p=p)
    r1 = np.sqrt(rng.random(count))[:, None]
    r2 = rng.random(count)[:, None]
    pts = a[k] * (1 - r1) + b[k] * (r1 * (1 - r2)) + c[k] * (r1 * r2)
    n = cr[k] / np.maximum(np.linalg.norm(cr[k], axis=1, keepdims=True), 1e-30)
    return pts, n


# ----------------------------------------------------------------- normals


def knn_brute(points: np.ndarray, k: int) -> np.ndarray:
    d2 = ((points[:, None, :] - points[None, :, :]) ** 2).sum(-1)
    k = min(k, len(points))
    idx = np.argpartition(d2, k - 1, axis=1)[:, :k]
    return idx


def normals_pca(points: np.ndarray, k: int = 10, viewpoint=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Like core::geometry::cloud::normals_pca: least-variance direction of the k nearest
    points, flipped to face the viewpoint."""
    idx = knn_brute(points, k)
    nb = points[idx]  # [n,k,3]
    mean = nb.mean(1, keepdims=True)
    x = nb - mean
    cov = np.einsum("nki,nkj->nij", x, x)
    w, v = np.linalg.eigh(cov)
    n = v[:, :, 0]
    to_view = np.asarray(viewpoint)[None, :] - points
    flip = (n * to_view).sum(1) < 0
    n[flip] *= -1
    bad = ~np.isfinite(n).all(1) | (w[:, 1] <= 0)
    if bad.any():
        tv = to_view[bad] / np.maximum(np.linalg.norm(to_view[bad], axis=1, keepdims=True), 1e-12)
        n[bad] = tv
    return n


def model_voxel_normals(samples: np.ndarray, sample_normals: np.ndarray, voxel: float) -> np.ndarray:
    """Normalised sum of the CAD sample normals per stage-0 voxel (IO.md)."""
    pts, assign = pyr.voxel_subsample(samples, voxel)
    s = np.zeros((len(pts), 3))
    ok = assign >= 0
    np.add.at(s, assign[ok], sample_normals[ok])
    nrm = np.linalg.norm(s, axis=1, keepdims=True)
    out = np.where(nrm > 1e-12, s / np.maximum(nrm, 1e-12), np.array([0.0, 0.0, 1.0]))
    return out


# ----------------------------------------------------------------- sides


@dataclass
class Side:
    """One cloud with its pyramid, in metres (float64), plus normals of stage 0."""
    pyramid: pyr.Pyramid
    normals0: np.ndarray
    centre: np.ndarray  # mean of stage-0 points

    def sizes(self):
        return [len(s.points) for s in self.pyramid.stages]


def make_scene_side(points_m: np.ndarray, diameter: float) -> Side:
    p = pyr.build_pyramid(points_m, diameter)
    p0 = p.stages[0].points
    return Side(p, normals_pca(p0, 10, (0.0, 0.0, 0.0)), p0.mean(0))


def make_model_side(samples_m: np.ndarray, sample_normals: np.ndarray, diameter: float) -> Side:
    p = pyr.build_pyramid(samples_m, diameter)
    n0 = model_voxel_normals(samples_m, sample_normals, p.stages[0].voxel)
    assert len(n0) == len(p.stages[0].points)
    return Side(p, n0, p.stages[0].points.mean(0))


# ----------------------------------------------------------------- BOP


def _read_json(path):
    with open(path) as f:
        return json.load(f)


def backproject(depth_mm: np.ndarray, mask: np.ndarray, K: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(mask & (depth_mm > 0))
    z = depth_mm[v, u] * 1e-3
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], 1)


@dataclass
class Instance:
    key: str
    obj_id: int
    diameter: float  # metres
    scene_points: np.ndarray  # camera frame, metres
    R: np.ndarray  # camera_from_model
    t: np.ndarray  # metres


class BopDataset:
    """Indexes the visible instances of every image of a synth dataset."""

    def __init__(self, root: str, split: str = "test", min_visib: float = 0.3, min_pixels: int = 300,
                 model_samples: int = 20000):
        self.root, self.split = root, split
        self.min_visib, self.min_pixels, self.model_samples = min_visib, min_pixels, model_samples
        info = _read_json(os.path.join(root, "models", "models_info.json"))
        self.diam = {int(k): v["diameter"] * 1e-3 for k, v in info.items()}
        # Parts whose models_info.json lists symmetries: ADD-S scores them.
        self.symmetric = {int(k) for k, v in info.items()
                          if v.get("symmetries_discrete") or v.get("symmetries_continuous")}
        self.items = []
        sdir = os.path.join(root, split)
        for scene in sorted(os.listdir(sdir)):
            gt = _read_json(os.path.join(sdir, scene, "scene_gt.json"))
            ginfo = _read_json(os.path.join(sdir, scene, "scene_gt_info.json"))
            for im, objs in gt.items():
                for k, o in enumerate(objs):
                    gi = ginfo[im][k]
                    if gi["visib_fract"] >= min_visib and gi["px_count_valid"] >= min_pixels:
                        self.items.append((scene, int(im), k, o["obj_id"]))
        self._models = {}
        self._cams = {}

    def __len__(self):
        return len(self.items)

    def model(self, obj_id: int, seed: int = 0):
        """(samples m, normals, verts m) of obj_id, cached."""
        if obj_id not in self._models:
            v, f = read_ply(os.path.join(self.root, "models", f"obj_{obj_id:06d}.ply"))
            v = v * 1e-3
            pts, n = sample_surface(v, f, self.model_samples, np.random.default_rng(1000 + obj_id + seed))
            self._models[obj_id] = (pts, n, v)
        return self._models[obj_id]

    def instance(self, i: int) -> Instance:
        scene, im, k, obj_id = self.items[i]
        sdir = os.path.join(self.root, self.split, scene)
        if scene not in self._cams:
            self._cams[scene] = (_read_json(os.path.join(sdir, "scene_camera.json")),
                                 _read_json(os.path.join(sdir, "scene_gt.json")))
        cams, gts = self._cams[scene]
        cam = cams[str(im)]
        K = np.array(cam["cam_K"], dtype=np.float64).reshape(3, 3)
        depth = np.asarray(Image.open(os.path.join(sdir, "depth", f"{im:06d}.png")), dtype=np.float64)
        depth_mm = depth * cam["depth_scale"]
        mask = np.asarray(Image.open(os.path.join(sdir, "mask_visib", f"{im:06d}_{k:06d}.png"))) > 0
        pts = backproject(depth_mm, mask, K)
        o = gts[str(im)][k]
        R = np.array(o["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
        t = np.array(o["cam_t_m2c"], dtype=np.float64) * 1e-3
        return Instance(f"{scene}/{im}/{k}", obj_id, self.diam[obj_id], pts, R, t)
