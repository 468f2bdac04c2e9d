"""OpenFlamingo's PerceiverResampler (docs/model.md §5).

RoboUniView builds ``PerceiverResampler(dim=vis_dim)`` from ``open_flamingo.src.helpers``
(robouniview/models/robouniview_mpt.py); RoboFlamingo vendors open-flamingo 2.0.1. In that
version ``frame_embs`` and ``media_time_embs`` exist only when ``max_num_frames`` /
``max_num_media`` are passed, which RoboUniView does not: the resampler has no time or frame
embeddings.

``load_upstream()`` imports the class from the installed open-flamingo package. Its package
``__init__`` needs transformers, so only the file ``open_flamingo/src/helpers.py`` is loaded
(it needs torch, einops, einops_exts). ``PerceiverResampler`` below is the same computation
without einops, written from that file, used when open-flamingo is not installed and as a
cross-check when it is.
"""

import importlib.util

import torch
from torch import einsum, nn


def load_upstream():
    """The upstream PerceiverResampler class and open-flamingo's version, or (None, None)."""
    try:
        import importlib.metadata as md
        dist = md.distribution("open-flamingo")
        path = dist.locate_file("open_flamingo/src/helpers.py")
        spec = importlib.util.spec_from_file_location("_open_flamingo_helpers", str(path))
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod.PerceiverResampler, dist.version
    except Exception:  # not installed, or its dependencies (einops, einops_exts) are missing
        return None, None


def FeedForward(dim, mult=4):
    inner_dim = int(dim * mult)
    return nn.Sequential(
        nn.LayerNorm(dim),
        nn.Linear(dim, inner_dim, bias=False),
        nn.GELU(),
        nn.Linear(inner_dim, dim, bias=False),
    )


class PerceiverAttention(nn.Module):
    def __init__(self, *, dim, dim_head=64, heads=8):
        super().__init__()
        self.scale = dim_head ** -0.5
        self.heads = heads
        inner_dim = dim_head * heads
        self.norm_media = nn.LayerNorm(dim)
        self.norm_latents = nn.LayerNorm(dim)
        self.to_q = nn.Linear(dim, inner_dim, bias=False)
        self.to_kv = nn.Linear(dim, inner_dim * 2, bias=False)
        self.to_out = nn.Linear(inner_dim, dim, bias=False)

    def forward(self, x, latents):
        """x [b, T, n1, D] (media), latents [b, T, n2, D]."""
        x = self.norm_media(x)
        latents = self.norm_latents(latents)
        h = self.heads
        q = self.to_q(latents)
        kv_input = torch.cat((x, latents), dim=-2)
        k, v = self.to_kv(kv_input).chunk(2, dim=-1)

        def split(t):  # "b t n (h d) -> b h t n d"
            b, t_, n, hd = t.shape
            return t.reshape(b, t_, n, h, hd // h).permute(0, 3, 1, 2, 4)

        q, k, v = split(q), split(k), split(v)
        q = q * self.scale
        sim = einsum("... i d, ... j d  -> ... i j", q, k)
        sim = sim - sim.amax(dim=-1, keepdim=True).detach()
        attn = sim.softmax(dim=-1)
        out = einsum("... i j, ... j d -> ... i d", attn, v)
        b, _, t_, n, d = out.shape
        out = out.permute(0, 2, 3, 1, 4).reshape(b, t_, n, h * d)  # "b h t n d -> b t n (h d)"
        return self.to_out(out)


class PerceiverResampler(nn.Module):
    def __init__(self, *, dim, depth=6, dim_head=64, heads=8, num_latents=64, ff_mult=4):
        super().__init__()
        self.latents = nn.Parameter(torch.randn(num_latents, dim))
        self.frame_embs = None
        self.media_time_embs = None
        self.layers = nn.ModuleList([])
        for _ in range(depth):
            self.layers.append(nn.ModuleList([
                PerceiverAttention(dim=dim, dim_head=dim_head, heads=heads),
                FeedForward(dim=dim, mult=ff_mult),
            ]))
        self.norm = nn.LayerNorm(dim)

    def forward(self, x):
        """x [b, T, F, v, D] -> [b, T, num_latents, D]."""
        b, T, F_, v = x.shape[:4]
        x = x.reshape(b, T, F_ * v, x.shape[-1])
        latents = self.latents.reshape(1, 1, *self.latents.shape).expand(b, T, -1, -1)
        for attn, ff in self.layers:
            latents = attn(x, latents) + latents
            latents = ff(latents) + latents
        return self.norm(latents)
