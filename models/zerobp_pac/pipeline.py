"""Training/validation forward pass: tensors from pyramids, ground-truth
overlaps and patches, the alternate refinement (top-K + WSVD, like the Rust
host), the losses (overlap-aware circle loss, fine NLL, intermediate
supervision) and the validation metrics."""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from .data import Side


def side_tensors(side: Side, diameter: float, device="cpu"):
    """Backbone inputs of one side without padding (pad index = real count)."""
    st = side.pyramid.stages
    c = side.centre
    f = lambda a: torch.from_numpy(((a - c) / diameter).astype(np.float32))
    i = lambda a: torch.from_numpy(a.astype(np.int64))
    out = dict(points0=f(st[0].points), points1=f(st[1].points), points2=f(st[2].points),
                normals0=torch.from_numpy(side.normals0.astype(np.float32)),
                neigh0=i(st[0].neighbours), neigh1=i(st[1].neighbours), neigh2=i(st[2].neighbours),
                pool1=i(st[0].pooling), pool2=i(st[1].pooling), up0=i(st[0].upsampling), up1=i(st[1].upsampling))
    return {k: v.to(device) for k, v in out.items()}


def wsvd(src, dst, w):
    """dst ≈ R src + t, weighted (float64, no grad)."""
    w = w.clamp(min=0).double()
    src, dst = src.double(), dst.double()
    sw = w.sum()
    if sw <= 1e-12:
        w = torch.ones_like(w)
        sw = w.sum()
    cs = (w[:, None] * src).sum(0) / sw
    cd = (w[:, None] * dst).sum(0) / sw
    h = ((src - cs) * w[:, None]).T @ (dst - cd)
    u, _, vt = torch.linalg.svd(h)
    d = torch.sign(torch.det(vt.T @ u.T))
    D = torch.diag(torch.tensor([1.0, 1.0, float(d) if d != 0 else 1.0], dtype=torch.float64))
    R = vt.T @ D @ u.T
    return R, cd - R @ cs


def top_k_pose(sim, p_s, q_o, k):
    """Top-k similar superpoint pairs + WSVD: camera_from_centred."""
    flat = sim.detach().cpu().reshape(-1)
    k = min(k, flat.numel())
    val, idx = torch.topk(flat, k)
    i, j = idx // sim.shape[1], idx % sim.shape[1]
    return wsvd(q_o[j], p_s[i], val), (i, j)


def directions(p_s, q_o, R, t):
    vs = F.normalize((p_s.double() - t[None]).float(), dim=1, eps=1e-12)
    vo = F.normalize((q_o.double() @ R.T).float(), dim=1, eps=1e-12)
    return vs, vo


def encodings(p_s, q_o, R, t, pe, diameter):
    """The positional encodings of both sides under the pose (R, t):
    directions from the centre (the method), or, for the ablation, the
    centred coordinates per radius ("coord") or nothing ("none": zeros,
    which the network does not read)."""
    if pe == "direction":
        return directions(p_s, q_o, R, t)
    if pe == "coord":
        r = 0.5 * diameter
        return ((p_s.double() - t[None]) / r).float(), ((q_o.double() @ R.T) / r).float()
    return torch.zeros(len(p_s), 3), torch.zeros(len(q_o), 3)


def random_rotation(max_angle, gen):
    axis = torch.randn(3, generator=gen, dtype=torch.float64)
    axis = axis / axis.norm()
    ang = torch.rand(1, generator=gen, dtype=torch.float64).item() * max_angle
    K = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K


def circle_loss(desc_a, desc_b, overlap, cfg):
    """Overlap-aware circle loss (GeoTransformer's weighted circle loss)."""
    dist = torch.sqrt((2.0 - 2.0 * desc_a @ desc_b.T).clamp(min=1e-12))
    pos = overlap > cfg["pos_overlap"]
    neg = overlap == 0
    pos_scales = torch.sqrt(overlap * pos)
    pw = (dist - 1e5 * (~pos).float() - cfg["pos_optimal"]).clamp(min=0).detach() * pos_scales
    nw = (cfg["neg_optimal"] - (dist + 1e5 * (~neg).float())).clamp(min=0).detach()
    ls = cfg["log_scale"]
    lp = ls * (dist - cfg["pos_margin"]) * pw
    ln = ls * (cfg["neg_margin"] - dist) * nw
    rows = (pos.sum(1) > 0) & (neg.sum(1) > 0)
    cols = (pos.sum(0) > 0) & (neg.sum(0) > 0)
    if rows.sum() == 0 or cols.sum() == 0:
        return None
    lr = F.softplus(torch.logsumexp(lp, 1) + torch.logsumexp(ln, 1)) / ls
    lc = F.softplus(torch.logsumexp(lp, 0) + torch.logsumexp(ln, 0)) / ls
    return 0.5 * (lr[rows].mean() + lc[cols].mean())


class PairGT:
    """Ground truth of one scene/model pair (metres; model centred)."""

    def __init__(self, scene: Side, model: Side, R, t, diameter, cfg):
        self.d = diameter
        p0 = torch.from_numpy(scene.pyramid.stages[0].points)
        q0 = torch.from_numpy(model.pyramid.stages[0].points - model.centre)
        self.p2 = torch.from_numpy(scene.pyramid.stages[2].points)
        self.q2 = torch.from_numpy(model.pyramid.stages[2].points - model.centre)
        self.R = torch.from_numpy(R)
        self.t = torch.from_numpy(R @ model.centre + t)  # camera_from_centred
        q0c = q0 @ self.R.T + self.t
        dist, nn_idx = torch.cdist(p0, q0c).min(1)
        tau = cfg["corr_voxels"] * scene.pyramid.stages[0].voxel
        self.corr = torch.where(dist < tau, nn_idx, torch.full_like(nn_idx, -1))  # scene fine -> model fine
        self.patch_s = torch.cdist(p0, self.p2).argmin(1)
        self.patch_o = torch.cdist(q0, self.q2).argmin(1)
        ms, mo = len(self.p2), len(self.q2)
        ok = self.corr >= 0
        pair = self.patch_s[ok] * mo + self.patch_o[self.corr[ok]]
        cnt = torch.bincount(pair, minlength=ms * mo).reshape(ms, mo).double()
        size_s = torch.bincount(self.patch_s, minlength=ms).double().clamp(min=1)
        self.overlap = (cnt / size_s[:, None]).clamp(max=1.0).float()
        self.p0, self.q0 = p0, q0
        self.K = cfg["patch_points"]
        self.members_s = self._members(p0, self.p2, self.patch_s)
        self.members_o = self._members(q0, self.q2, self.patch_o)

    def _members(self, pts, nodes, assign):
        """[M, K] indices of each node's patch points nearest the node, -1 padded."""
        m = len(nodes)
        d = (pts - nodes[assign]).norm(dim=1)
        out = torch.full((m, self.K), -1, dtype=torch.long)
        order = torch.argsort(assign * 1e3 + d / (d.max() + 1e-12))
        a_sorted = assign[order]
        start = torch.searchsorted(a_sorted, torch.arange(m))
        end = torch.searchsorted(a_sorted, torch.arange(m), right=True)
        for k in range(m):
            sel = order[start[k]:min(end[k], start[k] + self.K)]
            out[k, :len(sel)] = sel
        return out

    def pose_error_ok(self, R, t, verts_centred, thr_frac=0.1):
        """ADD and ADD-S of camera_from_centred (R, t) against GT, < thr·d."""
        v = verts_centred
        a = v @ R.T + t
        b = v @ self.R.T + self.t
        add = (a - b).norm(dim=1).mean().item()
        adds = torch.cdist(a, b).min(1).values.mean().item()
        return add < thr_frac * self.d, adds < thr_frac * self.d, add / self.d


def fine_nll(desc_s, desc_o, gt: PairGT, pairs, temp, dustbin):
    """NLL of the GT fine matches inside GT superpoint pairs, with a dustbin
    row/column (dual log-softmax)."""
    losses = []
    for i, j in pairs:
        ms, mo = gt.members_s[i], gt.members_o[j]
        vs, vo = ms >= 0, mo >= 0
        if vs.sum() < 3 or vo.sum() < 3:
            continue
        ims, imo = ms[vs], mo[vo]
        s = desc_s[ims] @ desc_o[imo].T / temp  # [a,b]
        a, b = s.shape
        full = torch.cat([torch.cat([s, dustbin.expand(a, 1)], 1), dustbin.expand(1, b + 1)], 0)
        # GT: scene point -> column in patch j (or dustbin b)
        corr = gt.corr[ims]
        match = (corr[:, None] == imo[None, :])
        has = match.any(1)
        col = torch.where(has, match.float().argmax(1), torch.full_like(corr, b))
        row_lp = torch.log_softmax(full[:a], dim=1)
        l_rows = -row_lp[torch.arange(a), col].mean()
        # model point -> row (or dustbin a)
        has_c = match.any(0)
        row = torch.where(has_c, match.float().argmax(0), torch.full((b,), a, dtype=torch.long))
        col_lp = torch.log_softmax(full[:, :b], dim=0)
        l_cols = -col_lp[row, torch.arange(b)].mean()
        if has.sum() == 0:
            continue
        losses.append(0.5 * (l_rows + l_cols))
    if not losses:
        return None
    return torch.stack(losses).mean()


def forward_pair(net, scene: Side, model: Side, R, t, diameter, cfg, gen, train=True, verts=None):
    """One scene/model pair: returns (loss or None, stats dict)."""
    gt = PairGT(scene, model, R, t, diameter, cfg)
    dev = next(net.parameters()).device
    ts = side_tensors(scene, diameter, dev)
    to = side_tensors(model, diameter, dev)
    fc_s, dc_s, ff_s = net.backbone(**ts)
    fc_o, dc_o, ff_o = net.backbone(**to)
    ms, mo = fc_s.shape[0], fc_o.shape[0]
    valid_s, valid_o = torch.ones(ms, device=dev), torch.ones(mo, device=dev)
    ov_dev = gt.overlap.to(dev)
    losses, stats = [], {}
    w_inter = cfg["intermediate_weight"]

    def coarse(desc_a, desc_b, weight):
        l = circle_loss(desc_a, desc_b, ov_dev, cfg)
        if l is not None:
            losses.append(weight * l)

    sim = dc_s @ dc_o.T
    coarse(dc_s, dc_o, w_inter)
    (Rp, tp), _ = top_k_pose(sim, gt.p2, gt.q2, cfg["top_k"])
    poses = [(Rp, tp)]
    fs, fo = fc_s, fc_o
    n_layers = len(net.layers)
    for li, layer in enumerate(net.layers):
        Ru, tu = poses[-1]
        if train and torch.rand(1, generator=gen).item() < cfg["gt_pose_prob"]:
            Ru = random_rotation(math.radians(cfg["gt_pose_rot_deg"]), gen) @ gt.R
            tu = gt.t + torch.randn(3, generator=gen, dtype=torch.float64) * cfg["gt_pose_trans_frac"] * diameter
        vs, vo = encodings(gt.p2, gt.q2, Ru, tu, net.pe, diameter)
        fs, fo, sim = layer(fs, fo, vs.to(dev), vo.to(dev), valid_s, valid_o)
        ns, no = F.normalize(fs, dim=1), F.normalize(fo, dim=1)
        coarse(ns, no, 1.0 if li == n_layers - 1 else w_inter)
        poses.append(top_k_pose(sim, gt.p2, gt.q2, cfg["top_k"])[0])
    # fine level: directions of the final coarse pose (or a perturbed GT pose)
    Rf, tf = poses[-1]
    if train and torch.rand(1, generator=gen).item() < cfg["gt_pose_prob"]:
        Rf = random_rotation(math.radians(cfg["fine_pose_rot_deg"]), gen) @ gt.R
        tf = gt.t + torch.randn(3, generator=gen, dtype=torch.float64) * cfg["fine_pose_trans_frac"] * diameter
    vfs, vfo = encodings(gt.p0, gt.q0, Rf, tf, net.pe, diameter)
    df_s = net.fine(ff_s, vfs.to(dev)).cpu()
    df_o = net.fine(ff_o, vfo.to(dev)).cpu()
    ov = gt.overlap
    cand = torch.nonzero(ov > cfg["pos_overlap"])
    if len(cand) > 0:
        order = torch.argsort(ov[cand[:, 0], cand[:, 1]], descending=True)[: cfg["fine_pairs"]]
        pairs = [(int(a), int(b)) for a, b in cand[order]]
        lf = fine_nll(df_s, df_o, gt, pairs, cfg["fine_temp"], net.dustbin.cpu())
        if lf is not None:
            losses.append(cfg["fine_weight"] * lf.to(dev))
    # metrics on the final coarse similarity
    with torch.no_grad():
        (Rk, tk), (ii, jj) = top_k_pose(sim, gt.p2, gt.q2, cfg["top_k"])
        stats["inlier_ratio"] = (ov[ii, jj] > 0).float().mean().item()
        (R0, t0), (i0, j0) = top_k_pose(dc_s @ dc_o.T, gt.p2, gt.q2, cfg["top_k"])
        ii, jj, i0, j0 = ii.cpu(), jj.cpu(), i0.cpu(), j0.cpu()
        stats["inlier_ratio_l0"] = (ov[i0, j0] > 0).float().mean().item()
        if verts is not None:
            vc = torch.from_numpy(verts - model.centre)
            add_ok, adds_ok, err = gt.pose_error_ok(Rk, tk, vc)
            stats.update(rr_add=float(add_ok), rr_adds=float(adds_ok), add_frac=err)
            a0, s0, _ = gt.pose_error_ok(R0, t0, vc)
            stats.update(rr_add_l0=float(a0), rr_adds_l0=float(s0))
        stats["n_pos"] = int((ov > cfg["pos_overlap"]).sum())
        stats["sizes"] = (len(gt.p0), ms, len(gt.q0), mo)
    loss = torch.stack(losses).sum() if losses else None
    return loss, stats
