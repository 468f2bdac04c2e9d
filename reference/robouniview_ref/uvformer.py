"""UVFormer (docs/model.md §4): the authors' modules, CPU / float32.

Ported from liufanfanlff/RoboUniview:
* ``CosformerAttention``       robouniview/models/transformers/cosformer.py (bidirectional path)
* ``MSDeformAttn``             robouniview/models/transformers/ops/uvformer/modules/ms_deform_attn.py;
                               the CUDA op is replaced by ``ms_deform_attn_core_pytorch``
                               (functions/ms_deform_attn_func.py, also in Deformable-DETR), which
                               computes the same bilinear sampling with F.grid_sample
* ``DeformableTransformer*``   robouniview/models/transformers/uvformer.py
* ``PositionEmbeddingSine``    robouniview/models/transformers/position_encoding.py

Attribute names are the authors', so ``state_dict()`` keys match a checkpoint. Training-only
branches (dropout, MHA / FFN variants, fp16, ypr jitter, LSS queries) are left out; the
modules are meant for ``eval()``.
"""

import copy
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


# --------------------------------------------------------------------------------------------
# cosFormer (cosformer.py, CosformerAttention.forward with causal = False)
# --------------------------------------------------------------------------------------------
class CosformerAttention(nn.Module):
    def __init__(self, embed_dim, num_heads, dropout_rate=0.0):
        super().__init__()
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.act_fun = F.relu
        # Same creation order as upstream (k, v, q, out), so the state dict lists them alike.
        self.k_proj = nn.Linear(embed_dim, embed_dim)
        self.v_proj = nn.Linear(embed_dim, embed_dim)
        self.q_proj = nn.Linear(embed_dim, embed_dim)
        self.out_proj = nn.Linear(embed_dim, embed_dim)
        self.dropout_rate = dropout_rate
        assert embed_dim % num_heads == 0

    @staticmethod
    def get_index(seq_len):
        # upstream: np.pi / 2 * torch.arange(1, seq_len + 1) (float32), as a non-trainable
        # Parameter that is created per call and never registered (not in the state dict).
        return np.pi / 2 * torch.arange(1, seq_len + 1).reshape(1, -1, 1)

    def forward(self, query, key, value, eps=1e-6):
        """query, key, value: (L, N, E), sequence first as upstream."""
        num_heads = self.num_heads
        tgt_len, bsz, embed_dim = query.size()
        src_len = key.size(0)
        head_dim = embed_dim // num_heads
        q = self.act_fun(self.q_proj(query))
        k = self.act_fun(self.k_proj(key))
        v = self.v_proj(value)
        q = q.contiguous().view(-1, bsz * num_heads, head_dim).transpose(0, 1)
        k = k.contiguous().view(-1, bsz * num_heads, head_dim).transpose(0, 1)
        v = v.contiguous().view(-1, bsz * num_heads, head_dim).transpose(0, 1)
        m = max(src_len, tgt_len)
        weight_index = self.get_index(m).to(q)
        q_ = torch.cat([q * torch.sin(weight_index[:, :tgt_len, :] / m),
                        q * torch.cos(weight_index[:, :tgt_len, :] / m)], dim=-1)
        k_ = torch.cat([k * torch.sin(weight_index[:, :src_len, :] / m),
                        k * torch.cos(weight_index[:, :src_len, :] / m)], dim=-1)
        kv_ = torch.matmul(k_.transpose(1, 2), v)
        z_ = 1 / torch.clamp_min(torch.matmul(q_, torch.sum(k_, axis=1).unsqueeze(2)).squeeze(2), eps)
        attn_output = torch.mul(torch.matmul(q_, kv_), z_.unsqueeze(2))
        attn_output = attn_output.transpose(0, 1).contiguous().view(tgt_len, bsz, -1)
        return self.out_proj(attn_output)


# --------------------------------------------------------------------------------------------
# Multi-scale deformable attention
# --------------------------------------------------------------------------------------------
def ms_deform_attn_core_pytorch(value, value_spatial_shapes, sampling_locations, attention_weights):
    """functions/ms_deform_attn_func.py (identical in fundamentalvision/Deformable-DETR
    models/ops/functions/ms_deform_attn_func.py): bilinear sampling, zero padding,
    align_corners=False, i.e. the CUDA kernel's h = loc_y * H - 0.5, w = loc_x * W - 0.5."""
    N_, S_, M_, D_ = value.shape
    _, Lq_, M_, L_, P_, _ = sampling_locations.shape
    value_list = value.split([H_ * W_ for H_, W_ in value_spatial_shapes], dim=1)
    sampling_grids = 2 * sampling_locations - 1
    sampling_value_list = []
    for lid_, (H_, W_) in enumerate(value_spatial_shapes):
        value_l_ = value_list[lid_].flatten(2).transpose(1, 2).reshape(N_ * M_, D_, H_, W_)
        sampling_grid_l_ = sampling_grids[:, :, :, lid_].transpose(1, 2).flatten(0, 1)
        sampling_value_l_ = F.grid_sample(value_l_, sampling_grid_l_,
                                          mode='bilinear', padding_mode='zeros', align_corners=False)
        sampling_value_list.append(sampling_value_l_)
    attention_weights = attention_weights.transpose(1, 2).reshape(N_ * M_, 1, Lq_, L_ * P_)
    stacked = torch.stack(sampling_value_list, dim=-2).flatten(-2) * attention_weights
    output = stacked.sum(-1).view(N_, M_ * D_, Lq_)
    return output.transpose(1, 2).contiguous()


class MSDeformAttn(nn.Module):
    def __init__(self, d_model=256, n_levels=4, n_heads=8, n_points=4):
        super().__init__()
        assert d_model % n_heads == 0
        self.d_model = d_model
        self.n_levels = n_levels
        self.n_heads = n_heads
        self.n_points = n_points
        self.sampling_offsets = nn.Linear(d_model, n_heads * n_levels * n_points * 2)
        self.attention_weights = nn.Linear(d_model, n_heads * n_levels * n_points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.output_proj = nn.Linear(d_model, d_model)
        self.last = {}  # sampling_locations / attention_weights of the last call, for fixtures

    def forward(self, query, reference_points, input_flatten, input_spatial_shapes,
                input_level_start_index):
        N, Len_q, _ = query.shape
        N, Len_in, _ = input_flatten.shape
        assert (input_spatial_shapes[:, 0] * input_spatial_shapes[:, 1]).sum() == Len_in
        value = self.value_proj(input_flatten)
        value = value.view(N, Len_in, self.n_heads, self.d_model // self.n_heads)
        sampling_offsets = self.sampling_offsets(query).view(
            N, Len_q, self.n_heads, self.n_levels, self.n_points, 2)
        attention_weights = self.attention_weights(query).view(
            N, Len_q, self.n_heads, self.n_levels * self.n_points)
        attention_weights = F.softmax(attention_weights, -1).view(
            N, Len_q, self.n_heads, self.n_levels, self.n_points)
        # The shapes stay a host tensor (the sampling loop reads them as ints); the divisor goes
        # where the offsets are (a no-op on the CPU).
        offset_normalizer = torch.stack([input_spatial_shapes[..., 1], input_spatial_shapes[..., 0]], -1)
        offset_normalizer = offset_normalizer.to(sampling_offsets.device)
        sampling_locations = reference_points[:, :, None, :, None, :] \
            + sampling_offsets / offset_normalizer[None, None, None, :, None, :]
        self.last = {"sampling_locations": sampling_locations, "attention_weights": attention_weights}
        output = ms_deform_attn_core_pytorch(value, input_spatial_shapes, sampling_locations,
                                             attention_weights)
        return self.output_proj(output)


# --------------------------------------------------------------------------------------------
# Decoder (uvformer.py)
# --------------------------------------------------------------------------------------------
class DeformableTransformerDecoderLayer(nn.Module):
    """Post-LN layer. With ``use_ffn: false`` (robouniview_finetune.yaml) norm1, linear1/2 and
    norm3 exist (and are in checkpoints) but are not used."""

    def __init__(self, d_model=256, d_ffn=1024, n_levels=4, n_heads=8, n_points=4):
        super().__init__()
        self.use_ffn = False
        self.cross_attn = MSDeformAttn(d_model, n_levels, n_heads, n_points)
        self.norm1 = nn.LayerNorm(d_model)
        self.self_attn = CosformerAttention(d_model, n_heads)
        self.norm2 = nn.LayerNorm(d_model)
        self.linear1 = nn.Linear(d_model, d_ffn)
        self.linear2 = nn.Linear(d_ffn, d_model)
        self.norm3 = nn.LayerNorm(d_model)

    @staticmethod
    def with_pos_embed(tensor, pos):
        return tensor if pos is None else tensor + pos

    def forward(self, tgt, query_pos, reference_points, src, src_spatial_shapes, level_start_index):
        q = k = self.with_pos_embed(tgt, query_pos)
        tgt2 = self.self_attn(q.transpose(0, 1), k.transpose(0, 1), tgt.transpose(0, 1)).transpose(0, 1)
        tgt = tgt + tgt2
        tgt = self.norm2(tgt)
        tgt2 = self.cross_attn(self.with_pos_embed(tgt, query_pos), reference_points,
                               src, src_spatial_shapes, level_start_index)
        tgt = tgt + tgt2
        assert not self.use_ffn
        return tgt


class DeformableTransformerDecoder(nn.Module):
    def __init__(self, decoder_layer, num_layers):
        super().__init__()
        self.layers = nn.ModuleList([copy.deepcopy(decoder_layer) for _ in range(num_layers)])
        self.num_layers = num_layers

    def forward(self, tgt, reference_points, src, src_spatial_shapes, src_level_start_index, query_pos=None):
        output = tgt
        for layer in self.layers:
            output = layer(output, query_pos, reference_points, src, src_spatial_shapes, src_level_start_index)
        return output


class DeformableTransformer(nn.Module):
    """The ``uvformer`` module. Inputs: one [B, C, G, G] value map per camera (the raw ViT tokens;
    ``norm: None`` makes the authors' input_proj an empty nn.Sequential, without parameters),
    the reference points [B, Q, L, 2] (float32, -99 where invalid) and valid_weight [B, Q, 1]."""

    def __init__(self, d_model, nhead, num_decoder_layers, dim_feedforward, num_cams, uv_z,
                 num_queries, n_points=4, num_input_feat=1):
        super().__init__()
        self.d_model = d_model
        self.num_cams = num_cams
        self.num_input_feat = num_input_feat
        self.uv_z = uv_z
        self.num_queries = num_queries
        num_feature_levels = num_cams * num_input_feat * uv_z
        layer = DeformableTransformerDecoderLayer(d_model, dim_feedforward, num_feature_levels,
                                                  nhead, n_points)
        self.decoder = DeformableTransformerDecoder(layer, num_decoder_layers)
        self.cam_level_embed = nn.Parameter(torch.Tensor(num_cams, d_model))
        self.feat_level_embed = nn.Parameter(torch.Tensor(num_input_feat, d_model))
        self.query_embed = nn.Embedding(num_queries, d_model * 2)

    def forward(self, value_maps, reference_points, valid_weight):
        # preprocess_input: [cam0, cam1] levels, each flattened row-major.
        src_flatten, spatial_shapes = [], []
        for src in value_maps:
            bs, c, h, w = src.shape
            spatial_shapes.append((h, w))
            src_flatten.append(src.flatten(2).transpose(1, 2))
        input_feat_size = sum(h * w for h, w in spatial_shapes)
        src_flatten = torch.cat(src_flatten, 1)
        spatial_shapes = torch.as_tensor(spatial_shapes, dtype=torch.long)
        level_start_index = torch.cat((spatial_shapes.new_zeros((1,)), spatial_shapes.prod(1).cumsum(0)[:-1]))
        # forward: query_embed = [query_pos | tgt].
        query_embeds = self.query_embed.weight
        query_embed, tgt = torch.split(query_embeds, c, dim=1)
        query_embed = query_embed.unsqueeze(0).expand(bs, -1, -1)
        tgt = tgt.unsqueeze(0).expand(bs, -1, -1)
        # The value sequence repeats [cam0, cam1] once per z anchor.
        n_ref = self.uv_z
        spatial_shapes = spatial_shapes.repeat(n_ref, 1)
        src_flatten = src_flatten.repeat(1, n_ref, 1)
        level_start_index = torch.cat([level_start_index + i * input_feat_size for i in range(n_ref)])
        hs = self.decoder(tgt, reference_points, src_flatten, spatial_shapes, level_start_index, query_embed)
        hs = hs / valid_weight
        return hs  # [B, Q, C]; the authors then reshape to [B, C, X, Y]


# --------------------------------------------------------------------------------------------
# DETR sine position embedding (position_encoding.py)
# --------------------------------------------------------------------------------------------
class PositionEmbeddingSine(nn.Module):
    """Upstream is built as PositionEmbeddingSine(hidden_dim / 2, normalize=True): a float
    num_pos_feats, which torch.arange accepts."""

    def __init__(self, num_pos_feats=64, temperature=10000, normalize=False, scale=None):
        super().__init__()
        self.num_pos_feats = num_pos_feats
        self.temperature = temperature
        self.normalize = normalize
        self.scale = 2 * math.pi if scale is None else scale

    def forward(self, tensor_list):
        mask = torch.zeros_like(tensor_list[:, 0, :, :]).type(torch.bool)
        not_mask = ~mask
        y_embed = not_mask.cumsum(1, dtype=torch.float32)
        x_embed = not_mask.cumsum(2, dtype=torch.float32)
        if self.normalize:
            eps = 1e-6
            y_embed = y_embed / (y_embed[:, -1:, :] + eps) * self.scale
            x_embed = x_embed / (x_embed[:, :, -1:] + eps) * self.scale
        dim_t = torch.arange(self.num_pos_feats, dtype=torch.float32, device=tensor_list.device)
        dim_t = self.temperature ** (2 * (dim_t // 2) / self.num_pos_feats)
        pos_x = x_embed[:, :, :, None] / dim_t
        pos_y = y_embed[:, :, :, None] / dim_t
        pos_x = torch.stack((pos_x[:, :, :, 0::2].sin(), pos_x[:, :, :, 1::2].cos()), dim=4).flatten(3)
        pos_y = torch.stack((pos_y[:, :, :, 0::2].sin(), pos_y[:, :, :, 1::2].cos()), dim=4).flatten(3)
        return torch.cat((pos_y, pos_x), dim=3).permute(0, 3, 1, 2)
