// Multi-head softmax attention for GPUs in the flash-attention style, o = softmax(q k^T * scale
// + bias) v: same semantics and layout as attention.wgsl (rows addressed by offsets and strides
// in vec4 units; causal: key j visible to query i iff j <= i + seq_k - seq_q; ALiBi: slope_h =
// 2^(-alibi_max (h+1) / heads), bias = slope_h * (j - (seq_k - 1)); key mask: 0 hides a key).
// Any head_dim <= 128 that is a multiple of 4 (the override HD4 = head_dim / 4).
//
// - A workgroup of 64 invocations owns 64 / T queries of one (batch, head) (workgroup y):
//   T invocations per query, invocation r of a query owning the vec4 columns r, r + T, ... of
//   its q row and of its output accumulator (registers).
// - Keys and values go through workgroup memory in tiles of BK rows, loaded by all 64
//   invocations together (coalesced: neighbours read neighbouring vec4) between two barriers.
//   Every tile serves all the workgroup's queries.
// - Online softmax per tile: the BK scores of a query in registers, one running max and one
//   rescale of the accumulator per tile. Scores in base 2 (q pre-multiplied by scale * log2 e).
// - SUBGROUP (T = 4): a score is the sum of its T invocations' partial dot products, two
//   subgroupShuffleXor steps; the T invocations of a query are neighbours in one subgroup (the
//   host requires subgroups of at least T). Without it T = 1: one invocation per query, no
//   reduction, 4x the registers per invocation and a quarter of the queries per workgroup row.
// - F16: the tiles are stored as f16 (half the workgroup memory, twice the keys per tile);
//   every product and sum stays f32. Keys and values are rounded to f16, a relative error of
//   up to 2^-11 in each (see docs/kernels.md for what that does to the output).
// The key loop has workgroup-uniform bounds and no early exit, so barriers and subgroup
// operations always run in uniform control flow.
#variant attention_flash T=1 BK=16
#variant attention_flash_subgroup T=4 BK=16 SUBGROUP
#variant attention_flash_subgroup_f16 T=4 BK=32 SUBGROUP F16
#ifdef F16
enable f16;
#endif
#params AttentionParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> kbuf: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> vbuf: array<vec4<f32>>;  // may be the same buffer as kbuf
@group(0) @binding(4) var<storage, read> key_mask: array<f32>;   // [batch, seq_k] or a dummy
@group(0) @binding(5) var<storage, read_write> o: array<vec4<f32>>;

// head_dim / 4, 1..32.
override HD4: u32 = 16u;
// A key mask is bound (flags bit 0).
override MASKED: bool = false;

#define WG 64
#define QPW WG / T
// vec4 columns per invocation at most (head_dim 128).
#define CPI 32 / T
const NEG: f32 = -3.0e38;
const LOG2E: f32 = 1.4426950408889634;

#ifdef F16
var<workgroup> ks: array<vec4<f16>, {{BK * 32}}>;
var<workgroup> vs: array<vec4<f16>, {{BK * 32}}>;
#else
var<workgroup> ks: array<vec4<f32>, {{BK * 32}}>;
var<workgroup> vs: array<vec4<f32>, {{BK * 32}}>;
#endif

// The full score from this invocation's partial dot product.
fn query_sum(x: f32) -> f32 {
#if T == 1
    return x;
#elif T == 4
    let s = x + subgroupShuffleXor(x, 1u);
    return s + subgroupShuffleXor(s, 2u);
#endif
}

@compute @workgroup_size({{WG}})
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let h = wg.y % p.heads;
    let b = wg.y / p.heads;
    let sq = p.seq_q;
    let sk = p.seq_k;
    let part = lid % {{T}}u;
    let i_raw = wg.x * {{QPW}}u + lid / {{T}}u;
    let i = min(i_raw, sq - 1u);
    var slope = 0.0;
    if (p.alibi_max != 0.0) {
        slope = exp2(-p.alibi_max * f32(h + 1u) / f32(p.heads)) * LOG2E;
    }
    // Keys this query sees, and keys the workgroup needs (its last query's limit).
    var lim = sk;
    var nk = sk;
    if (p.causal != 0u) {
        lim = u32(clamp(i32(i) + 1 + i32(sk) - i32(sq), 0, i32(sk)));
        let il = min(wg.x * {{QPW}}u + {{QPW - 1}}u, sq - 1u);
        nk = u32(clamp(i32(il) + 1 + i32(sk) - i32(sq), 0, i32(sk)));
    }

    let sc = p.scale * LOG2E;
    let qb = p.q_offset4 + (b * sq + i) * p.q_stride4 + h * HD4;
    var qv: array<vec4<f32>, {{CPI}}>;
    var acc: array<vec4<f32>, {{CPI}}>;
    for (var u = 0u; u < {{CPI}}u; u++) {
        let c = u * {{T}}u + part;
        qv[u] = select(vec4(0.0), q[qb + min(c, HD4 - 1u)] * sc, c < HD4);
        acc[u] = vec4(0.0);
    }
    var m = NEG;
    var l = 0.0;
    let kb = p.k_offset4 + b * sk * p.k_stride4 + h * HD4;
    let vb = p.v_offset4 + b * sk * p.v_stride4 + h * HD4;

    for (var j0 = 0u; j0 < nk; j0 += {{BK}}u) {
        // Tile j0 .. j0 + BK: rows past the end repeat the last key (their scores are masked).
        workgroupBarrier();
        for (var e = lid; e < {{BK}}u * HD4; e += {{WG}}u) {
            let r = e / HD4;
            let c = e % HD4;
            let j = min(j0 + r, sk - 1u);
#ifdef F16
            ks[r * 32u + c] = vec4<f16>(kbuf[kb + j * p.k_stride4 + c]);
            vs[r * 32u + c] = vec4<f16>(vbuf[vb + j * p.v_stride4 + c]);
#else
            ks[r * 32u + c] = kbuf[kb + j * p.k_stride4 + c];
            vs[r * 32u + c] = vbuf[vb + j * p.v_stride4 + c];
#endif
        }
        workgroupBarrier();

        var s: array<f32, {{BK}}>;
        var mx = m;
        for (var t = 0u; t < {{BK}}u; t++) {
            var d = vec4(0.0);
            for (var u = 0u; u < {{CPI}}u; u++) {
                let c = u * {{T}}u + part;
                if (c < HD4) {
                    d = fma(qv[u], vec4<f32>(ks[t * 32u + c]), d);
                }
            }
            let j = j0 + t;
            var ok = j < lim;
            if (MASKED) {
                ok = ok && key_mask[b * sk + min(j, sk - 1u)] != 0.0;
            }
            let st = query_sum(d.x + d.y + d.z + d.w) + slope * (f32(j) - f32(sk - 1u));
            s[t] = select(NEG, st, ok);
            mx = max(mx, s[t]);
        }
        let corr = exp2(m - mx);
        l *= corr;
        for (var u = 0u; u < {{CPI}}u; u++) {
            acc[u] *= corr;
        }
        for (var t = 0u; t < {{BK}}u; t++) {
            // Hidden keys: probability 0 even while every key so far is hidden (mx = NEG).
            let pt = select(0.0, exp2(s[t] - mx), s[t] > NEG);
            l += pt;
            for (var u = 0u; u < {{CPI}}u; u++) {
                let c = u * {{T}}u + part;
                if (c < HD4) {
                    acc[u] = fma(vec4(pt), vec4<f32>(vs[t * 32u + c]), acc[u]);
                }
            }
        }
        m = mx;
    }

    if (i_raw < sq) {
        let inv = select(0.0, 1.0 / l, l > 0.0);
        let ob = (b * sq + i) * p.o_stride4 + h * HD4;
        for (var u = 0u; u < {{CPI}}u; u++) {
            let c = u * {{T}}u + part;
            if (c < HD4) {
                o[ob + c] = acc[u] * inv;
            }
        }
    }
}
