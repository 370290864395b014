"""The PAC network: KPConv-FPN backbone, position-aware cross-attention
layers, fine positional embedding. Written for fixed-shape ONNX export:
no boolean indexing, padding via shadow rows (models/IO.md)."""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

SHADOW = 1e6


class Linear(nn.Linear):
    """nn.Linear written as MatMul + Add, so ONNX gets MatMul nodes (not
    Gemm) that both onnxruntime quantizers handle (same parameter names)."""

    def forward(self, x):
        y = torch.matmul(x, self.weight.t())
        return y + self.bias if self.bias is not None else y


def kernel_points(extent: float = 0.6) -> torch.Tensor:
    """15 rigid kernel points in the unit ball: the centre, the 6 axis
    directions and the 8 cube diagonals, all outer points at `extent`."""
    pts = [[0.0, 0.0, 0.0]]
    for a in range(3):
        for s in (-1.0, 1.0):
            v = [0.0, 0.0, 0.0]
            v[a] = s
            pts.append(v)
    for x in (-1.0, 1.0):
        for y in (-1.0, 1.0):
            for z in (-1.0, 1.0):
                pts.append([x / math.sqrt(3), y / math.sqrt(3), z / math.sqrt(3)])
    return torch.tensor(pts) * extent


def pad_rows(x: torch.Tensor, value: float) -> torch.Tensor:
    return torch.cat([x, torch.full_like(x[:1], value)], 0)


class MaskedGroupNorm(nn.Module):
    """GroupNorm over the points (rows) and the channels of a group, real
    rows only (`mask` [N] 1/0): padding never changes the statistics."""

    def __init__(self, groups: int, channels: int, eps: float = 1e-5):
        super().__init__()
        self.g, self.c, self.eps = groups, channels, eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x, mask):
        n = x.shape[0]
        xg = x.reshape(n, self.g, self.c // self.g)
        m = mask.reshape(n, 1, 1)
        cnt = mask.sum().clamp(min=1.0) * (self.c // self.g)
        mean = (xg * m).sum(dim=(0, 2), keepdim=True) / cnt
        d = (xg - mean) * m
        var = (d * d).sum(dim=(0, 2), keepdim=True) / cnt
        y = (xg - mean) / torch.sqrt(var + self.eps)
        return y.reshape(n, self.c) * self.weight + self.bias


class KPConv(nn.Module):
    """Rigid KPConv: influence max(0, 1 - d/sigma) of each kernel point on
    each neighbour, summed features per kernel point, one weight matrix per
    kernel point, divided by the number of real neighbours."""

    def __init__(self, cin, cout, radius, sigma):
        super().__init__()
        self.register_buffer("kp", kernel_points() * radius)
        self.sigma = sigma
        self.weight = nn.Parameter(torch.randn(15 * cin, cout) * math.sqrt(2.0 / (15 * cin)) * 2.0)
        self.cin, self.cout = cin, cout

    def influence(self, q_pts, s_pts, idx):
        """[M,K,15] kernel-point influences of each neighbour (shadow rows: 0).
        |nb - kp|^2 expanded as |nb|^2 - 2 nb.kp + |kp|^2 (one matmul, no
        [M,K,15,3] tensor)."""
        sp = pad_rows(s_pts, SHADOW)
        nb = sp[idx] - q_pts.unsqueeze(1)  # [M,K,3]
        kp = self.kp
        d2 = (nb * nb).sum(-1, keepdim=True) - 2.0 * torch.matmul(nb, kp.t()) + (kp * kp).sum(-1)
        dist = torch.sqrt(torch.relu(d2) + 1e-12)
        return torch.relu(1.0 - dist / self.sigma)

    def forward(self, q_pts, s_pts, s_feats, idx, w=None):
        n_s = s_pts.shape[0]
        if w is None:
            w = self.influence(q_pts, s_pts, idx)
        sf = pad_rows(s_feats, 0.0)
        nf = sf[idx]  # [M,K,C]
        wf = torch.matmul(w.transpose(1, 2), nf)  # [M,15,C]
        out = torch.matmul(wf.reshape(wf.shape[0], 15 * self.cin), self.weight)
        cnt = (idx < n_s).to(out.dtype).sum(1, keepdim=True).clamp(min=1.0)
        return out / cnt


def lrelu(x):
    return F.leaky_relu(x, 0.1)


class Unary(nn.Module):
    def __init__(self, cin, cout, groups, act=True):
        super().__init__()
        self.lin = Linear(cin, cout, bias=False)
        self.norm = MaskedGroupNorm(groups, cout)
        self.act = act

    def forward(self, x, mask):
        y = self.norm(self.lin(x), mask)
        return lrelu(y) if self.act else y


class ConvBlock(nn.Module):
    def __init__(self, cin, cout, radius, sigma, groups):
        super().__init__()
        self.conv = KPConv(cin, cout, radius, sigma)
        self.norm = MaskedGroupNorm(groups, cout)

    def forward(self, q, s, f, idx, mask, w=None):
        return lrelu(self.norm(self.conv(q, s, f, idx, w), mask))


class ResBlock(nn.Module):
    """KPConv bottleneck residual block; strided = from a finer stage via the
    pooling lists (max-pooled shortcut), as in KPConv-FPN."""

    def __init__(self, cin, cout, radius, sigma, groups, strided=False):
        super().__init__()
        mid = cout // 4
        self.u1 = Unary(cin, mid, min(groups, mid)) if cin != mid else None
        self.conv = KPConv(mid, mid, radius, sigma)
        self.norm = MaskedGroupNorm(min(groups, mid), mid)
        self.u2 = Unary(mid, cout, groups, act=False)
        self.short = Unary(cin, cout, groups, act=False) if cin != cout else None
        self.strided = strided

    def forward(self, q, s, f, idx, mask_q, mask_s, w=None):
        x = self.u1(f, mask_s) if self.u1 is not None else f
        x = lrelu(self.norm(self.conv(q, s, x, idx, w), mask_q))
        x = self.u2(x, mask_q)
        sc = pad_rows(f, 0.0)[idx].max(1).values if self.strided else f
        if self.short is not None:
            sc = self.short(sc, mask_q)
        return lrelu(x + sc)


class Backbone(nn.Module):
    """3-stage KPConv-FPN. Coordinates in units of the part diameter."""

    def __init__(self, cfg):
        super().__init__()
        c0, c1, c2 = cfg["channels"]
        g = cfg["groups"]
        v0 = cfg["first_voxel_frac"]
        rf, sf = cfg["radius_factor"], cfg["sigma_factor"]
        r = [rf * v0 * 2 ** s for s in range(3)]
        sg = [sf * v0 * 2 ** s for s in range(3)]
        self.enc0a = ConvBlock(4, c0, r[0], sg[0], g)
        self.enc0b = ResBlock(c0, c0, r[0], sg[0], g)
        self.enc1a = ResBlock(c0, c1, r[0], sg[0], g, strided=True)
        self.enc1b = ResBlock(c1, c1, r[1], sg[1], g)
        self.enc2a = ResBlock(c1, c2, r[1], sg[1], g, strided=True)
        self.enc2b = ResBlock(c2, c2, r[2], sg[2], g)
        self.coarse_out = Linear(c2, cfg["d_coarse"])
        self.dec1 = Unary(c2 + c1, cfg["d_fine"], g)
        self.dec0 = Unary(cfg["d_fine"] + c0, cfg["d_fine"], g)
        self.fine_out = Linear(cfg["d_fine"], cfg["d_fine"])

    def forward(self, points0, points1, points2, normals0, neigh0, neigh1, neigh2, pool1, pool2, up0, up1):
        n0, n1, n2 = points0.shape[0], points1.shape[0], points2.shape[0]
        m0 = (neigh0[:, 0] < n0).to(points0.dtype)
        m1 = (neigh1[:, 0] < n1).to(points0.dtype)
        m2 = (neigh2[:, 0] < n2).to(points0.dtype)
        x = torch.cat([torch.ones_like(normals0[:, :1]), normals0], 1) * m0.unsqueeze(1)
        w0 = self.enc0a.conv.influence(points0, points0, neigh0)  # same kernel for both stage-0 convs
        f0 = self.enc0a(points0, points0, x, neigh0, m0, w0)
        f0 = self.enc0b(points0, points0, f0, neigh0, m0, m0, w0)
        f1 = self.enc1a(points1, points0, f0, pool1, m1, m0)
        f1 = self.enc1b(points1, points1, f1, neigh1, m1, m1)
        f2 = self.enc2a(points2, points1, f1, pool2, m2, m1)
        f2 = self.enc2b(points2, points2, f2, neigh2, m2, m2)
        feats_c = self.coarse_out(f2)
        desc_c = F.normalize(feats_c, dim=1, eps=1e-8)
        u1 = pad_rows(f2, 0.0)[up1[:, 0]]
        d1 = self.dec1(torch.cat([u1, f1], 1), m1)
        u0 = pad_rows(d1, 0.0)[up0[:, 0]]
        d0 = self.dec0(torch.cat([u0, f0], 1), m0)
        feats_f = self.fine_out(d0)
        return feats_c, desc_c, feats_f


class DirEmbed(nn.Module):
    def __init__(self, d, hidden=64):
        super().__init__()
        self.l1 = Linear(3, hidden)
        self.l2 = Linear(hidden, d)

    def forward(self, v):
        return self.l2(torch.relu(self.l1(v)))


PE_MODES = ("direction", "coord", "none")


class PALayer(nn.Module):
    """Bidirectional position-aware cross-attention (shared weights for the
    two directions, both from the layer's input features).

    `pe` is the positional encoding (the paper's ablation, Table 4):
    "direction" (the method: unit vectors from the object centre, embedded
    and added to the features, their cosine reweighting the attention),
    "coord" (centred 3D coordinates per radius, embedded and added, plain
    attention) or "none" (plain cross-attention on the features). `factor`
    switches the reweighting (v_s·v_o + 1)/2 off at inference on the same
    weights (direction only)."""

    def __init__(self, d=128, heads=4, ffn=256, pe="direction"):
        super().__init__()
        if pe not in PE_MODES:
            raise ValueError(f"net.pe = {pe!r}: one of {', '.join(PE_MODES)}")
        self.d, self.h = d, heads
        self.factor = pe == "direction"
        self.embed = DirEmbed(d) if pe != "none" else None
        self.wq = Linear(d, d)
        self.wk = Linear(d, d)
        self.wv = Linear(d, d)
        self.ffn = nn.Sequential(Linear(d, ffn), nn.ReLU(), Linear(ffn, d))
        self.norm = nn.LayerNorm(d)

    def attend(self, fa, va, fb, vb, valid_b):
        ma, mb = fa.shape[0], fb.shape[0]
        dh = self.d // self.h
        if self.embed is not None:
            q = self.wq(fa + self.embed(va))
            k = self.wk(fb + self.embed(vb))
        else:
            q, k = self.wq(fa), self.wk(fb)
        v = self.wv(fb)
        qh = q.reshape(ma, self.h, dh).transpose(0, 1)  # [h,ma,dh]
        kh = k.reshape(mb, self.h, dh).transpose(0, 1)
        vh = v.reshape(mb, self.h, dh).transpose(0, 1)
        logits = torch.matmul(qh, kh.transpose(1, 2)) * (1.0 / math.sqrt(dh))
        if self.factor:
            a_cos = (torch.matmul(va, vb.transpose(0, 1)) + 1.0) * 0.5  # [ma,mb]
            logits = logits * a_cos.unsqueeze(0)
        logits = logits + (valid_b - 1.0).reshape(1, 1, mb) * 1e4
        att = torch.softmax(logits, dim=-1)
        av = torch.matmul(att, vh).transpose(0, 1).reshape(ma, self.d)
        return self.norm(fa + self.ffn(q + av))

    def forward(self, feats_s, feats_o, dir_s, dir_o, valid_s, valid_o):
        fs = self.attend(feats_s, dir_s, feats_o, dir_o, valid_o)
        fo = self.attend(feats_o, dir_o, feats_s, dir_s, valid_s)
        ns = F.normalize(fs, dim=1, eps=1e-8)
        no = F.normalize(fo, dim=1, eps=1e-8)
        vm = valid_s.unsqueeze(1) * valid_o.unsqueeze(0)
        sim = torch.matmul(ns, no.transpose(0, 1)) * vm + (vm - 1.0)
        return fs, fo, sim


class FineEmbed(nn.Module):
    """Fine level: features + embedding of the direction vectors, a residual
    MLP, L2-normalised (no cross-attention, as in the paper)."""

    def __init__(self, d=64, hidden=128, pe="direction"):
        super().__init__()
        self.embed = DirEmbed(d) if pe != "none" else None
        self.mlp = nn.Sequential(Linear(d, hidden), nn.ReLU(), Linear(hidden, d))

    def forward(self, feats_f, dir_f):
        x = feats_f + self.embed(dir_f) if self.embed is not None else feats_f
        return F.normalize(x + self.mlp(x), dim=1, eps=1e-8)


class PACNet(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.backbone = Backbone(cfg)
        self.pe = cfg.get("pe", "direction")
        self.layers = nn.ModuleList(
            [PALayer(cfg["d_coarse"], cfg["heads"], cfg["ffn"], self.pe) for _ in range(cfg["pa_layers"])])
        self.fine = FineEmbed(cfg["d_fine"], cfg["fine_hidden"], self.pe)
        self.dustbin = nn.Parameter(torch.tensor(1.0))
