"""The feature-fusion decoder (docs/model.md §6): MPT-1B with OpenFlamingo gated cross-attention.

What the authors run (robouniview/models/factory.py, robouniview_mpt.py): the HF model
``mpt-1b-redpajama-200b-dolly`` (its own ``mosaic_gpt.py``, ``attention.py``,
``gpt_blocks.py``, loaded with ``trust_remote_code``), turned into a Flamingo LM by
OpenFlamingo's ``FlamingoLMMixin.init_flamingo``: every decoder block is wrapped in a
``FlamingoLayer`` that runs ``GatedCrossAttentionBlock(text, media)`` and then the MPT block
(``cross_attn_every_n_layers`` = 1: ``mpt_dict["mpt_dolly_3b"]`` overrides the YAML's 4 in
robouniview/train/train.py). The model is called with ``output_hidden_states=True`` and the
policy reads ``hidden_states[-1]``.

Ported here (no ``transformers``, and the HF model code cannot be downloaded):

* ``MultiheadAttention`` / ``GPTMLP`` / ``GPTBlock``: the spring-2023 mosaicml/examples
  ``examples/llm/src/models/layers/{attention,gpt_blocks}.py`` that the HF mpt-1b files were
  copied from, ``attn_impl='torch'`` path: fused ``Wqkv`` split as [q | k | v]
  (``qkv.chunk(3, dim=2)``), ``q_ln``/``k_ln`` over the full width before the head split
  (``attn_qk_ln: true``), softmax scale ``1/sqrt(d_model/n_heads)``, additive ALiBi bias, causal
  mask with ``-inf``, exact GELU (``nn.GELU(approximate='none')``).
* ``MosaicGPT`` pieces: ``transformer.{wte, blocks, ln_f}``; ``no_bias: true`` removes the
  ``bias`` of every module that has one, LayerNorms included (so every MPT LayerNorm is
  weight-only); ALiBi bias built once for ``max_seq_len`` as ``alibi_bias(n_heads, max_seq_len,
  full=False)`` = ``arange(1-S, 1) * 2^-(m_h)``, ``m_h = (h+1) * alibi_bias_max / n_heads``,
  then sliced to the last ``s_k`` columns, so bias[h, i, j] = slope_h * (j - (s_k - 1)); with
  the attention mask ``masked_fill(~mask, finfo.min)`` on the keys. ``hidden_states`` are
  recorded *before* each block and never after ``ln_f`` (the original forward, kept as a
  commented block in yueyang130/DeeR-VLA ``mosaic_gpt.py``), so ``hidden_states[-1]`` is the
  input of the last block.

The gated cross-attention is OpenFlamingo's own ``GatedCrossAttentionBlock`` from the installed
``open-flamingo`` package (only ``open_flamingo/src/helpers.py`` is loaded: the package
``__init__`` needs transformers), with a port below as fallback and cross-check.

Parameter names equal the authors' ``lang_encoder.*`` names: ``transformer.wte.weight``,
``transformer.blocks.N.{ln_1, attn.Wqkv, attn.q_ln, attn.k_ln, attn.out_proj, ln_2,
mlp.mlp_up, mlp.mlp_down}.weight``, ``transformer.ln_f.weight``,
``gated_cross_attn_layers.N.{attn.norm, attn.to_q, attn.to_kv, attn.to_out, attn_gate, ff.0,
ff.1, ff.3, ff_gate}``. (In the authors' live module the same MPT blocks also appear as
``transformer.blocks.N.decoder_layer.*`` / ``old_decoder_blocks.N.*`` and the cross-attention
as ``transformer.blocks.N.gated_cross_attn_layer.*``, because ``FlamingoLayer`` registers them
twice; this module stores each tensor once, under the names above.)
"""

import importlib.util
import math

import torch
from torch import einsum, nn

# hidden_layers: which hidden state the policy reads.
BEFORE_LAST = "before_last"  # mosaic_gpt.py of mpt-1b-redpajama-200b-dolly: input of the last block
FINAL_NORM = "final_norm"    # llm-foundry MPT: the final norm of the last block's output
HIDDEN_LAYERS = (BEFORE_LAST, FINAL_NORM)


def load_upstream_gated():
    """OpenFlamingo's GatedCrossAttentionBlock class and the package version, or (None, None)."""
    try:
        import importlib.metadata as md
        dist = md.distribution("open-flamingo")
        path = dist.locate_file("open_flamingo/src/helpers.py")
        spec = importlib.util.spec_from_file_location("_open_flamingo_helpers_decoder", str(path))
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod.GatedCrossAttentionBlock, dist.version
    except Exception:  # not installed, or einops / einops_exts missing
        return None, None


# --------------------------------------------------------------------------------------------
# OpenFlamingo gated cross-attention, ported from open_flamingo/src/helpers.py (2.0.1) without
# einops. Used when open-flamingo is not installed, and as a cross-check when it is.
# --------------------------------------------------------------------------------------------
def FeedForward(dim, mult=4):
    inner_dim = int(dim * mult)
    return nn.Sequential(
        nn.LayerNorm(dim),
        nn.Linear(dim, inner_dim, bias=False),
        nn.GELU(),
        nn.Linear(inner_dim, dim, bias=False),
    )


class MaskedCrossAttention(nn.Module):
    def __init__(self, *, dim, dim_visual, dim_head=64, heads=8, only_attend_immediate_media=True):
        super().__init__()
        self.scale = dim_head ** -0.5
        self.heads = heads
        inner_dim = dim_head * heads
        self.norm = nn.LayerNorm(dim)
        self.to_q = nn.Linear(dim, inner_dim, bias=False)
        self.to_kv = nn.Linear(dim_visual, inner_dim * 2, bias=False)
        self.to_out = nn.Linear(inner_dim, dim, bias=False)
        self.only_attend_immediate_media = only_attend_immediate_media

    def forward(self, x, media, media_locations=None, use_cached_media=False):
        """x [B, T_txt, D]; media [B, T_img, n, D_img]; media_locations bool [B, T_txt]."""
        T_txt = x.shape[1]
        B, T_img, n = media.shape[:3]
        h = self.heads
        x = self.norm(x)
        q = self.to_q(x)
        media = media.reshape(B, T_img * n, media.shape[-1])
        k, v = self.to_kv(media).chunk(2, dim=-1)

        def split(t):  # "b n (h d) -> b h n d"
            return t.reshape(t.shape[0], t.shape[1], h, -1).permute(0, 2, 1, 3)

        q, k, v = split(q), split(k), split(v)
        q = q * self.scale
        sim = einsum("... i d, ... j d -> ... i j", q, k)
        if media_locations is not None:
            media_time = torch.arange(T_img, device=x.device) + 1
            if use_cached_media:
                text_time = torch.count_nonzero(media_locations, dim=1)[:, None].expand(-1, T_txt)
            else:
                # at each <image>, increment the time counter: with <image> as the first token,
                # every text token has text_time 1 and attends to all n tokens of the one image
                text_time = media_locations.cumsum(dim=-1)
            mask_op = torch.eq if self.only_attend_immediate_media else torch.ge
            text_to_media_mask = mask_op(
                text_time[:, None, :, None],
                media_time.repeat_interleave(n)[None, None, None, :],
            )
            sim = sim.masked_fill(~text_to_media_mask, -torch.finfo(sim.dtype).max)
        sim = sim - sim.amax(dim=-1, keepdim=True).detach()
        attn = sim.softmax(dim=-1)
        if media_locations is not None and self.only_attend_immediate_media:
            # text before the first <image> gets zero attention output
            attn = attn.masked_fill((text_time == 0)[:, None, :, None], 0.0)
        out = einsum("... i j, ... j d -> ... i d", attn, v)
        out = out.permute(0, 2, 1, 3).reshape(B, T_txt, -1)  # "b h n d -> b n (h d)"
        return self.to_out(out)


class GatedCrossAttentionBlock(nn.Module):
    def __init__(self, *, dim, dim_visual, dim_head=64, heads=8, ff_mult=4,
                 only_attend_immediate_media=True):
        super().__init__()
        self.attn = MaskedCrossAttention(dim=dim, dim_visual=dim_visual, dim_head=dim_head,
                                         heads=heads,
                                         only_attend_immediate_media=only_attend_immediate_media)
        self.attn_gate = nn.Parameter(torch.tensor([0.0]))  # zero-initialised upstream
        self.ff = FeedForward(dim, mult=ff_mult)
        self.ff_gate = nn.Parameter(torch.tensor([0.0]))

    def forward(self, x, media, media_locations=None, use_cached_media=False):
        x = self.attn(x, media, media_locations=media_locations,
                      use_cached_media=use_cached_media) * self.attn_gate.tanh() + x
        x = self.ff(x) * self.ff_gate.tanh() + x
        return x


# --------------------------------------------------------------------------------------------
# MPT-1B (mosaic_gpt.py / attention.py / gpt_blocks.py of mpt-1b-redpajama-200b-dolly)
# --------------------------------------------------------------------------------------------
def alibi_bias(n_heads, seq_len, full=False, alibi_bias_max=8, device=None, dtype=None):
    """attention.py ``alibi_bias``: [1, H, 1, S] (causal) with values arange(1-S, 1) * slope_h."""
    bias = torch.arange(1 - seq_len, 1, dtype=dtype, device=device).view(1, 1, 1, seq_len)
    if full:
        bias = bias - torch.arange(1 - seq_len, 1, dtype=dtype, device=device).view(1, 1, seq_len, 1)
        bias = bias.abs().mul(-1)
    m = torch.arange(1, n_heads + 1, dtype=dtype, device=device)
    m = m.mul(alibi_bias_max / n_heads)
    return bias * (1.0 / (2 ** m.view(1, n_heads, 1, 1)))


def alibi_slopes(n_heads, alibi_bias_max=8):
    """slope_h = 2^-((h+1) * alibi_bias_max / n_heads), h = 0..n_heads-1 (as floats)."""
    return [2.0 ** (-(h + 1) * alibi_bias_max / n_heads) for h in range(n_heads)]


def scaled_multihead_dot_product_attention(query, key, value, n_heads, softmax_scale=None,
                                           attn_bias=None, is_causal=False):
    """attention.py, attn_impl 'torch' (no dropout, no padding masks: MosaicGPT folds the
    attention mask into attn_bias and passes attention_mask=None to the blocks)."""
    b, s_q, _ = query.shape
    s_k = key.shape[1]
    q = query.reshape(b, s_q, n_heads, -1).permute(0, 2, 1, 3)  # 'b s (h d) -> b h s d'
    k = key.reshape(b, s_k, n_heads, -1).permute(0, 2, 3, 1)    # 'b s (h d) -> b h d s'
    v = value.reshape(b, s_k, n_heads, -1).permute(0, 2, 1, 3)
    d = q.shape[-1]
    if softmax_scale is None:
        softmax_scale = 1 / math.sqrt(d)
    attn_weight = q.matmul(k) * softmax_scale
    if attn_bias is not None:
        attn_weight = attn_weight + attn_bias
    if is_causal:
        s = max(s_q, s_k)
        causal_mask = attn_weight.new_ones(s, s, dtype=torch.bool).tril().logical_not()
        causal_mask = causal_mask[-s_q:, -s_k:]
        attn_weight = attn_weight.masked_fill(causal_mask.view(1, 1, s_q, s_k), -float("inf"))
    attn_weight = torch.softmax(attn_weight, dim=-1)
    out = attn_weight.matmul(v)
    return out.permute(0, 2, 1, 3).reshape(b, s_q, -1)  # 'b h s d -> b s (h d)'


class MultiheadAttention(nn.Module):
    def __init__(self, d_model, n_heads, attn_qk_ln=True, softmax_scale=None):
        super().__init__()
        self.d_model, self.n_heads = d_model, n_heads
        self.attn_qk_ln = attn_qk_ln
        self.softmax_scale = softmax_scale if softmax_scale is not None else 1 / math.sqrt(d_model / n_heads)
        self.Wqkv = nn.Linear(d_model, 3 * d_model)
        if attn_qk_ln:
            self.q_ln = nn.LayerNorm(d_model)
            self.k_ln = nn.LayerNorm(d_model)
        self.out_proj = nn.Linear(d_model, d_model)

    def forward(self, x, attn_bias=None, is_causal=True):
        qkv = self.Wqkv(x)
        query, key, value = qkv.chunk(3, dim=2)
        if self.attn_qk_ln:
            dtype = query.dtype
            query = self.q_ln(query).to(dtype)
            key = self.k_ln(key).to(dtype)
        if attn_bias is not None:
            attn_bias = attn_bias[:, :, -query.size(1):, -key.size(1):]
        context = scaled_multihead_dot_product_attention(
            query, key, value, self.n_heads, softmax_scale=self.softmax_scale,
            attn_bias=attn_bias, is_causal=is_causal)
        return self.out_proj(context)


class GPTMLP(nn.Module):
    def __init__(self, d_model, mlp_ratio):
        super().__init__()
        self.mlp_up = nn.Linear(d_model, mlp_ratio * d_model)
        self.mlp_act = nn.GELU(approximate="none")
        self.mlp_down = nn.Linear(mlp_ratio * d_model, d_model)

    def forward(self, x):
        return self.mlp_down(self.mlp_act(self.mlp_up(x)))


class GPTBlock(nn.Module):
    def __init__(self, d_model, n_heads, mlp_ratio, attn_qk_ln=True):
        super().__init__()
        # low_precision_layernorm: LPLayerNorm = nn.LayerNorm with autocast disabled; in fp32
        # it is nn.LayerNorm (eps 1e-5).
        self.ln_1 = nn.LayerNorm(d_model)
        self.attn = MultiheadAttention(d_model, n_heads, attn_qk_ln=attn_qk_ln)
        self.ln_2 = nn.LayerNorm(d_model)
        self.mlp = GPTMLP(d_model, mlp_ratio)

    def forward(self, x, attn_bias=None, is_causal=True):
        x = x + self.attn(self.ln_1(x), attn_bias=attn_bias, is_causal=is_causal)
        x = x + self.mlp(self.ln_2(x))
        return x


# --------------------------------------------------------------------------------------------
class FlamingoMPT(nn.Module):
    """``lang_encoder``: MosaicGPT whose blocks run as OpenFlamingo FlamingoLayers.

    cfg: the ``decoder`` section of the configuration (docs/weights.md); media_dim: the media
    width (= vision width). ``media_token_id``: the id of ``<image>``.
    """

    def __init__(self, cfg, media_dim, media_token_id, use_upstream=True, max_seq_len=2048):
        super().__init__()
        D, L = cfg["d_model"], cfg["layers"]
        self.cfg = dict(cfg)
        self.n_heads = cfg["heads"]
        self.alibi_bias_max = cfg.get("alibi_bias_max", 8)
        self.max_seq_len = max_seq_len
        self.media_token_id = media_token_id
        self.transformer = nn.ModuleDict({
            "wte": nn.Embedding(cfg["vocab"], D),
            "blocks": nn.ModuleList([GPTBlock(D, cfg["heads"], cfg["mlp_ratio"]) for _ in range(L)]),
            "ln_f": nn.LayerNorm(D),
        })
        # MosaicGPT.__init__ with no_bias: every module's bias goes, LayerNorms included.
        for module in self.transformer.modules():
            if hasattr(module, "bias") and isinstance(module.bias, nn.Parameter):
                module.register_parameter("bias", None)
        # init_flamingo: the cross-attention layers are created afterwards and keep their biases.
        up, self.open_flamingo_version = load_upstream_gated() if use_upstream else (None, None)
        cls = up if up is not None else GatedCrossAttentionBlock
        self.gated_cross_attn_layers = nn.ModuleList([
            cls(dim=D, dim_visual=media_dim, dim_head=cfg["cross_dim_head"],
                heads=cfg["cross_heads"], ff_mult=cfg["cross_ff_mult"])
            for _ in range(L)
        ])

    def attn_bias(self, attention_mask, dtype, device):
        """MosaicGPT._attn_bias for attn_impl 'torch', causal, alibi."""
        bias = torch.zeros((1, self.n_heads, 1, self.max_seq_len), dtype=dtype, device=device)
        bias = bias.add(alibi_bias(self.n_heads, self.max_seq_len, full=False,
                                   alibi_bias_max=self.alibi_bias_max, device=device, dtype=dtype))
        s_k = attention_mask.shape[-1]
        bias = bias[:, :, :, -s_k:]
        min_val = torch.finfo(bias.dtype).min
        return bias.masked_fill(~attention_mask.view(-1, 1, 1, s_k), min_val)

    def forward(self, input_ids, media, attention_mask=None):
        """input_ids [B, T] int64; media [B, 1, n, media_dim] (one image per prompt).

        Returns ``hidden_states`` (a tuple of L tensors [B, T, D], the input of each block,
        as the original mosaic_gpt.py records them) and ``final`` = ln_f(last block output)
        (what llm-foundry, whose MPT names that norm ``norm_f``, appends as the last hidden
        state: ``hidden_layers = "final_norm"``)."""
        if attention_mask is None:
            attention_mask = torch.ones_like(input_ids, dtype=torch.bool)
        attention_mask = attention_mask.bool()
        media_locations = input_ids == self.media_token_id
        x = self.transformer["wte"](input_ids)
        attn_bias = self.attn_bias(attention_mask, x.dtype, x.device)
        hidden_states = ()
        for xattn, block in zip(self.gated_cross_attn_layers, self.transformer["blocks"]):
            hidden_states = hidden_states + (x,)
            # FlamingoLayer.forward: gated cross-attention, then the decoder layer.
            x = xattn(x, media, media_locations=media_locations, use_cached_media=False)
            x = block(x, attn_bias=attn_bias, is_causal=True)
        final = self.transformer["ln_f"](x)
        return hidden_states, final

    def policy_hidden(self, input_ids, media, hidden_layers=BEFORE_LAST, attention_mask=None):
        hs, final = self(input_ids, media, attention_mask)
        if hidden_layers == BEFORE_LAST:
            return hs[-1]
        if hidden_layers == FINAL_NORM:
            return final
        raise ValueError(f"hidden_layers must be one of {HIDDEN_LAYERS}, got {hidden_layers!r}")


def prompt(instruction: str) -> str:
    """robouniview/data/data.py preprocess_text_calvin (tokenizer.eos_token = <|endoftext|>)."""
    return f"<image>{instruction.strip()}<|endofchunk|><|endoftext|>"


def tokenize(tokenizer, instruction: str, max_length: int = 32):
    """The evaluation's tokenisation of one prompt: HF ``tokenizer(..., max_length=32,
    padding="longest", truncation="only_first")`` on a batch of one: no padding, the first 32
    ids. ``tokenizer`` is a ``tokenizers.Tokenizer``. Returns (ids, untruncated length)."""
    ids = tokenizer.encode(prompt(instruction)).ids
    return ids[:max_length], len(ids)
