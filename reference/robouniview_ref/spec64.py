"""Independent float64 implementations of docs/model.md §3-§5, written from the formulas and
reading only a state dict. make_fixtures.py checks the float32 modules against them.

Nothing here calls the modules of this package (or OpenCV, grid_sample, einops): every
formula is written out again.
"""

import math

import numpy as np
import torch


# --------------------------------------------------------------------------------------------
# Section 3: reference points, one point at a time with Python floats
# --------------------------------------------------------------------------------------------
def reference_points_scalar(cams, pc_range, voxel):
    """Q x L loop. Returns ref [Q, L, 2] float64 (-99 invalid), valid [Q, L] bool,
    behind [Q, L] bool (p2 <= 0) and the smallest distance of a tested quantity to its
    decision boundary (how robust the fixture is to the order of the float64 sums)."""
    x0, y0, z0, x1, y1, z1 = pc_range
    nx = int(round((x1 - x0) / voxel[0]))
    ny = int(round((y1 - y0) / voxel[1]))
    nz = int(round((z1 - z0) / voxel[2]))

    def linspace(a, b, n):  # numpy's: a + i * step, last = b
        step = (b - a) / (n - 1)
        return [a + i * step for i in range(n - 1)] + [b]

    xs = linspace(x0 - voxel[0] / 2, x1 + voxel[0] / 2, nx)
    ys = linspace(y0 - voxel[1] / 2, y1 + voxel[1] / 2, ny)
    zs = linspace(z0 - voxel[2] / 2, z1 + voxel[2] / 2, nz)
    ncam = len(cams)
    Q, L = nx * ny, nz * ncam
    ref = np.full((Q, L, 2), -99.0)
    valid = np.zeros((Q, L), bool)
    behind = np.zeros((Q, L), bool)
    margin = math.inf
    for c, cam in enumerate(cams):
        E = [[float(v) for v in row] for row in cam["E"]]
        K = [[float(v) for v in row] for row in cam["K"]]
        W, H = cam["width"], cam["height"]
        fx, fy, cx, cy = K[0][0], K[1][1], K[0][2], K[1][2]
        umin = fx * ((0.0 - cx) * (1.0 / fx)) + cx
        umax = fx * ((W - cx) * (1.0 / fx)) + cx
        for i, x in enumerate(xs):
            for j, y in enumerate(ys):
                for k, z in enumerate(zs):
                    X = (x, y, z, 1.0)
                    cam_pt = [sum(E[r][t] * X[t] for t in range(4)) for r in range(3)]
                    p = [sum(K[r][t] * cam_pt[t] for t in range(3)) for r in range(3)]
                    q, l = i * ny + j, k * ncam + c
                    if p[2] <= 0:
                        behind[q, l] = True
                        continue
                    u, v = p[0] / p[2], p[1] / p[2]
                    ur = ((u - cx) / fx) * fx + cx
                    vr = ((v - cy) / fy) * fy + cy
                    ok = umin < u < umax and 0 < ur < W and 0 < vr < H
                    if ok:
                        valid[q, l] = True
                        ref[q, l] = (int(ur) / W, int(vr) / H)
                        margin = min(margin, abs(ur - round(ur)), abs(vr - round(vr)))
                    elif -1 < ur < W + 1 and -1 < vr < H + 1:
                        margin = min(margin, abs(ur), abs(ur - W), abs(vr), abs(vr - H))
    return ref, valid, behind, margin


# --------------------------------------------------------------------------------------------
# Sections 4-5 in float64
# --------------------------------------------------------------------------------------------
def _lin(sd, pre, x):
    y = x @ sd[pre + ".weight"].T
    b = sd.get(pre + ".bias")
    return y if b is None else y + b


def _conv1x1(sd, pre, x):  # x [N, Cin] -> [N, Cout]
    w = sd[pre + ".weight"]
    return x @ w.reshape(w.shape[0], -1).T + sd[pre + ".bias"]


def _ln(sd, pre, x, eps=1e-5):
    mu = x.mean(-1, keepdim=True)
    var = ((x - mu) ** 2).mean(-1, keepdim=True)
    return (x - mu) / torch.sqrt(var + eps) * sd[pre + ".weight"] + sd[pre + ".bias"]


def sine_pos(rows, cols, C, temperature=10000.0):
    """DETR PositionEmbeddingSine(C/2, normalize=True) on a rows x cols map: [rows*cols, C],
    channels [pos over rows (C/2) | pos over cols (C/2)], sin at even, cos at odd channels."""
    npf = C // 2
    scale = 2 * math.pi
    out = torch.empty(rows, cols, C, dtype=torch.float64)
    for ch in range(npf):
        dim_t = temperature ** (2 * (ch // 2) / npf)
        f = math.sin if ch % 2 == 0 else math.cos
        for r in range(rows):
            ay = (r + 1) / (rows + 1e-6) * scale / dim_t
            out[r, :, ch] = f(ay)
        for c in range(cols):
            ax = (c + 1) / (cols + 1e-6) * scale / dim_t
            out[:, c, npf + ch] = f(ax)
    return out.reshape(rows * cols, C)


def cosformer(sd, pre, x_q, x_k, x_v, heads, eps=1e-6, angle=0.5):
    """Bidirectional cosFormer on [L, C] sequences (one batch item)."""
    q = torch.relu(_lin(sd, pre + ".q_proj", x_q))
    k = torch.relu(_lin(sd, pre + ".k_proj", x_k))
    v = _lin(sd, pre + ".v_proj", x_v)
    L, C = q.shape
    d = C // heads
    m = L
    idx = torch.arange(1, L + 1, dtype=torch.float64)[:, None] * (angle * math.pi / m)
    out = torch.empty(L, C, dtype=torch.float64)
    for h in range(heads):
        sl = slice(h * d, (h + 1) * d)
        qh = torch.cat([q[:, sl] * torch.sin(idx), q[:, sl] * torch.cos(idx)], 1)  # [L, 2d]
        kh = torch.cat([k[:, sl] * torch.sin(idx), k[:, sl] * torch.cos(idx)], 1)
        kv = kh.T @ v[:, sl]                       # [2d, d]
        den = torch.clamp_min(qh @ kh.sum(0), eps)  # [L]
        out[:, sl] = (qh @ kv) / den[:, None]
    return _lin(sd, pre + ".out_proj", out)


def msdeform(sd, pre, query, ref, value_seq, shapes, heads, points, half=0.5):
    """MSDeformAttn written from docs/model.md §4 (the CUDA kernel's sampling rule), float64.
    query [Q, C], ref [Q, L, 2], value_seq [S, C], shapes: list of (H, W) per level."""
    Q, C = query.shape
    L = len(shapes)
    d = C // heads
    value = _lin(sd, pre + ".value_proj", value_seq).reshape(-1, heads, d)
    off = _lin(sd, pre + ".sampling_offsets", query).reshape(Q, heads, L, points, 2)
    aw = _lin(sd, pre + ".attention_weights", query).reshape(Q, heads, L * points)
    aw = torch.softmax(aw, -1).reshape(Q, heads, L, points)
    out = torch.zeros(Q, heads, d, dtype=torch.float64)
    start = 0
    hidx = torch.arange(heads)[None, :, None]
    for l, (Hl, Wl) in enumerate(shapes):
        loc_x = ref[:, None, l, None, 0] + off[:, :, l, :, 0] / Wl   # [Q, heads, points]
        loc_y = ref[:, None, l, None, 1] + off[:, :, l, :, 1] / Hl
        h_im = loc_y * Hl - half
        w_im = loc_x * Wl - half
        inside = (h_im > -1) & (w_im > -1) & (h_im < Hl) & (w_im < Wl)
        h_lo, w_lo = torch.floor(h_im), torch.floor(w_im)
        lh, lw = h_im - h_lo, w_im - w_lo
        acc = torch.zeros(Q, heads, points, d, dtype=torch.float64)
        for dh, dw, wt in ((0, 0, (1 - lh) * (1 - lw)), (0, 1, (1 - lh) * lw),
                           (1, 0, lh * (1 - lw)), (1, 1, lh * lw)):
            hh, ww = h_lo + dh, w_lo + dw
            ok = inside & (hh >= 0) & (hh <= Hl - 1) & (ww >= 0) & (ww <= Wl - 1)
            flat = (hh.clamp(0, Hl - 1) * Wl + ww.clamp(0, Wl - 1)).long() + start
            vals = value[flat, hidx.expand_as(flat)]                   # [Q, heads, points, d]
            acc += torch.where(ok[..., None], wt[..., None] * vals, torch.zeros((), dtype=torch.float64))
        out += (acc * aw[:, :, l, :, None]).sum(2)
        start += Hl * Wl
    return _lin(sd, pre + ".output_proj", out.reshape(Q, C))


def uvformer(sd, cfg_uv, tok_static, tok_gripper, ref, valid_weight, C, G, mutate=None):
    """docs/model.md §4 in float64. Returns the per-layer outputs, the output after / valid_weight,
    sine_pos and uv_tokens (alignment_layer output). ``mutate`` (for showing that a fixture
    catches a mistake): "swap_cams" (value levels [gripper, static]), "no_half_pixel" (sampling
    at loc * G instead of loc * G - 0.5), "cos_pi_over_m" (cosFormer angle pi i / m instead of
    pi i / 2m), "no_cos" (plain ReLU linear attention). Shifting all positions (0..m-1 instead of 1..m) is not a mistake in
    the bidirectional case: q~_i . k~_j = (q_i . k_j) cos(pi (i - j) / 2m) does not change."""
    heads, points, nz = cfg_uv["heads"], cfg_uv["points"], cfg_uv["z_anchors"]
    X, Y = cfg_uv["grid"]
    qe = sd["uvformer.query_embed.weight"]
    pos, tgt = qe[:, :C], qe[:, C:]
    first, second = (tok_gripper, tok_static) if mutate == "swap_cams" else (tok_static, tok_gripper)
    seq = torch.cat([first, second], 0).repeat(nz, 1)                    # [2*G*G*nz, C]
    half = 0.0 if mutate == "no_half_pixel" else 0.5
    angle = {"cos_pi_over_m": 1.0, "no_cos": 0.0}.get(mutate, 0.5)
    shapes = [(G, G)] * (2 * nz)
    out = {}
    for n in range(cfg_uv["layers"]):
        pre = f"uvformer.decoder.layers.{n}"
        qk = tgt + pos
        tgt = _ln(sd, pre + ".norm2", tgt + cosformer(sd, pre + ".self_attn", qk, qk, tgt, heads, angle=angle))
        out[f"layer.{n}.self"] = tgt
        tgt = tgt + msdeform(sd, pre + ".cross_attn", tgt + pos, ref, seq, shapes, heads, points, half)
        out[f"layer.{n}"] = tgt
    hs = tgt / valid_weight[:, None]
    out["out"] = hs
    sp = sine_pos(X, Y, C)
    out["sine_pos"] = sp
    out["uv_tokens"] = _lin(sd, "alignment_layer", hs + sp)
    return out


def bilinear_resize(img, oh, ow):
    """[Cc, H, W] -> [Cc, oh, ow], bilinear, align_corners=False (half-pixel centres, source
    coordinate clamped at 0, upper neighbour clamped to the last row / column), no antialias."""
    Cc, H, W = img.shape

    def axis(n_in, n_out):
        s = n_in / n_out
        src = [max((i + 0.5) * s - 0.5, 0.0) for i in range(n_out)]
        lo = [min(int(math.floor(t)), n_in - 1) for t in src]
        hi = [min(a + 1, n_in - 1) for a in lo]
        lam = [t - a for t, a in zip(src, lo)]
        return lo, hi, lam

    ylo, yhi, ly = axis(H, oh)
    xlo, xhi, lx = axis(W, ow)
    out = torch.empty(Cc, oh, ow, dtype=torch.float64)
    for i in range(oh):
        for j in range(ow):
            out[:, i, j] = ((1 - ly[i]) * ((1 - lx[j]) * img[:, ylo[i], xlo[j]] + lx[j] * img[:, ylo[i], xhi[j]])
                            + ly[i] * ((1 - lx[j]) * img[:, yhi[i], xlo[j]] + lx[j] * img[:, yhi[i], xhi[j]]))
    return out


def petr(sd, cfg_petr, K, width, height, G, C, eps=1e-5):
    """docs/model.md §5, PETR in float64, in the gripper camera's OpenCV frame (the pose PETR sees
    at evaluation is the identity): X = (u - W//2) d / f, Y = (v - H//2) d / f, Z = d for the
    integer pixels u, v. Returns (coords after inverse_sigmoid [G*G, 12], pe [G*G, C])."""
    f = float(K[0][0])
    r = cfg_petr["range"]
    u = torch.arange(width, dtype=torch.float64)[None, :].expand(height, width)
    v = torch.arange(height, dtype=torch.float64)[:, None].expand(height, width)
    chans = []
    for d in cfg_petr["depths"]:
        X = (u - width // 2) * d / f
        Y = (v - height // 2) * d / f
        Z = torch.full_like(u, d)
        for a, t in enumerate((X, Y, Z)):
            chans.append((t - r[a]) / (r[a + 3] - r[a]))
    coords = bilinear_resize(torch.stack(chans), G, G)          # [12, G, G]
    c = coords.clamp(0, 1)
    c = torch.log(c.clamp(min=eps) / (1 - c).clamp(min=eps))
    c = c.reshape(c.shape[0], G * G).T                          # [G*G, 12]
    h = torch.relu(_conv1x1(sd, "petr.position_encoder.0", c))
    pe = _conv1x1(sd, "petr.position_encoder.2", h)
    sp = sine_pos(G, G, C)
    pe = pe + _conv1x1(sd, "petr.adapt_pos3d.2", torch.relu(_conv1x1(sd, "petr.adapt_pos3d.0", sp)))
    return c, pe


def perceiver(sd, cfg_p, media):
    """OpenFlamingo PerceiverResampler in float64: media [n, C] -> [latents, C]."""
    heads, dh = cfg_p["heads"], cfg_p["dim_head"]
    lat = sd["perceiver.latents"]
    for i in range(cfg_p["layers"]):
        pre = f"perceiver.layers.{i}"
        x = _ln(sd, pre + ".0.norm_media", media)
        ln = _ln(sd, pre + ".0.norm_latents", lat)
        q = _lin(sd, pre + ".0.to_q", ln)
        kv = _lin(sd, pre + ".0.to_kv", torch.cat([x, ln], 0))
        k, v = kv[:, : heads * dh], kv[:, heads * dh:]
        o = torch.empty(lat.shape[0], heads * dh, dtype=torch.float64)
        for h in range(heads):
            sl = slice(h * dh, (h + 1) * dh)
            a = torch.softmax((q[:, sl] @ k[:, sl].T) / math.sqrt(dh), -1)
            o[:, sl] = a @ v[:, sl]
        lat = lat + _lin(sd, pre + ".0.to_out", o)
        hdn = _lin(sd, pre + ".1.1", _ln(sd, pre + ".1.0", lat))
        hdn = 0.5 * hdn * (1 + torch.erf(hdn / math.sqrt(2)))     # exact GELU
        lat = lat + _lin(sd, pre + ".1.3", hdn)
    return _ln(sd, "perceiver.norm", lat)
