"""The vision-fusion part of the authors' MPTFlamingo (robouniview/models/robouniview_mpt.py,
``_encode_multi_vision_UVformer_fusion``), after the ViT: UVFormer + sine position +
alignment_layer for the unified view, PETR + perceiver for the gripper camera. The attribute
names (``uvformer``, ``alignment_layer``, ``petr``, ``perceiver``, ``position_embedding``) are
the authors', so ``state_dict()`` keys equal a checkpoint's (``module.`` stripped)."""

import torch
from torch import nn

from .perceiver import PerceiverResampler, load_upstream
from .petr import PETR
from .uvformer import DeformableTransformer, PositionEmbeddingSine


class VisionFusion(nn.Module):
    def __init__(self, C, uv, petr, perceiver, d_ffn=None, use_upstream_perceiver=True):
        super().__init__()
        X, Y = uv["grid"]
        self.grid = (X, Y)
        self.uvformer = DeformableTransformer(
            d_model=C, nhead=uv["heads"], num_decoder_layers=uv["layers"],
            dim_feedforward=C if d_ffn is None else d_ffn, num_cams=2, uv_z=uv["z_anchors"],
            num_queries=X * Y, n_points=uv["points"])
        self.alignment_layer = nn.Linear(C, C)
        d = petr["depths"]
        step = d[1] - d[0] if len(d) > 1 else 0.0
        self.petr = PETR(hidden_dim=C, depth_step=step, depth_num=len(d), depth_start=d[0],
                         position_range=petr["range"], pe_hidden=petr["hidden"])
        self.petr.depth_list = list(d)
        self.position_embedding = PositionEmbeddingSine(C / 2, normalize=True)
        kw = dict(dim=C, depth=perceiver["layers"], dim_head=perceiver["dim_head"],
                  heads=perceiver["heads"], num_latents=perceiver["latents"],
                  ff_mult=perceiver["ff_mult"])
        up, self.perceiver_version = load_upstream() if use_upstream_perceiver else (None, None)
        self.perceiver = up(**kw) if up is not None else PerceiverResampler(**kw)

    def forward(self, tok_static, tok_gripper, ref_points, valid_weight, petr_view_matrix,
                gripper_hw=(84, 84), gripper_fov=75.0):
        """tok_*: [P, C] ViT tokens (before ln_post) of one image, P = G*G row-major;
        ref_points [Q, L, 2] float32 (-99 where invalid); valid_weight [Q] (int);
        petr_view_matrix: the 4x4 view matrix PETR deprojects with."""
        C = tok_static.shape[-1]
        G = int(round(tok_static.shape[0] ** 0.5))
        X, Y = self.grid
        vs = tok_static.T.reshape(1, C, G, G)      # "B T F (H W) C -> (B T F) C H W"
        vg = tok_gripper.T.reshape(1, C, G, G)
        out = {}
        hs = self.uvformer([vs, vg], ref_points[None], valid_weight.reshape(1, -1, 1))
        out["uvformer.out"] = hs[0]
        uv_feat = hs.permute(0, 2, 1).reshape(1, C, X, Y)
        pos = self.position_embedding(uv_feat)
        pos_tok = pos.flatten(2).transpose(1, 2)   # "(B T) C BH BW -> B T (BH BW) C"
        out["sine_pos"] = pos_tok[0]
        uv_tokens = self.alignment_layer(uv_feat.flatten(2).transpose(1, 2) + pos_tok)
        out["uv_tokens"] = uv_tokens[0]
        gpos = self.position_embedding(vg)
        out["petr_coords"] = self.petr.coords(vg, [petr_view_matrix], gripper_hw[0], gripper_hw[1], gripper_fov)[0]
        pe = self.petr(vg, [petr_view_matrix], gpos, gripper_hw[0], gripper_hw[1], gripper_fov)
        out["petr_pe"] = pe.flatten(2).transpose(1, 2)[0]
        g = vg + pe
        g = g.flatten(2).transpose(1, 2)            # "(B T F) C BH BW -> B T F (BH BW) C"
        out["gripper_tokens"] = g[0]
        lat = self.perceiver(g.reshape(1, 1, 1, G * G, C))  # [b, T, n, C]
        out["perceiver"] = lat[0, 0]
        out["media"] = torch.cat([uv_tokens[0], lat[0, 0]], 0)
        return out
