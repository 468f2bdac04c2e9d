// Multi-head softmax attention for CPU adapters (lavapipe), o = softmax(q k^T * scale + bias) v,
// same semantics and layout as attention.wgsl: rows addressed by offsets and strides (here in
// units of 8 floats), causal (key j visible to query i iff j <= i + seq_k - seq_q), ALiBi
// (slope_h = 2^(-alibi_max (h+1) / heads), bias = slope_h * (j - (seq_k - 1))), optional key
// mask (0 hides a key), online softmax, no score matrix in memory. head_dim 64 or 128 (HD128).
//
// Why it looks like this (lavapipe, Mesa 22.3 + LLVM 15, 8 lanes; see matmul_cpu.wgsl):
// - A storage load whose offset is not a constant is a loop over the lanes with a bounds check
//   per component (about 50 instructions per lane for 4 components), so what counts is the
//   number of load instructions. K and V are read as vec4<u64> (8 floats per lane): one load
//   instruction brings a whole 64-float row into the workgroup, lane l holding floats 8l..8l+7,
//   and subgroupBroadcast (constant lane: one shuffle) hands each vec4 to every lane.
// - One workgroup is one subgroup of 8 lanes and owns 8 * QPL queries of one (batch, head): lane
//   l owns queries first + l + 8g (g < QPL), keeps their scaled q rows and output accumulators
//   in registers and runs its own online softmax, so no cross-lane reduction is needed. Every
//   K/V row loaded serves 8 * QPL queries, and the host makes the tiles as large as QPL allows
//   (257 queries: 3 tiles of 88), since each tile loads every K/V row once.
// - Keys go in blocks of 8: 8 scores per query, one max / rescale per block. Keys past the end
//   of the block's range read the last row and get probability 0.
// - Scores are kept in base 2 (q pre-multiplied by scale * log2 e, exp2).
// - Everything is unrolled: every array index must be a constant (lavapipe puts dynamically
//   indexed arrays in memory) and NIR does not unroll these loops, so the loops over queries g,
//   keys t and the 32 vec4 of a head (c) are #for loops, expanded at build time. Queries
//   g >= QPL and the second half of a 128-wide head are compiled out through the override
//   constants; their guards nest (`if (QPL > 1u) { .. if (QPL > 2u) { .. } }`) so that each
//   line of work is one basic block. No workgroup memory, no barriers.
// Measured (ViT-L 2 x 16 x 257 x 64, one lavapipe thread on a shared 2-core Xeon): ~30 ms CPU.
// A sampling profile of the compiled code puts ~40% of the time in the arithmetic (the
// disassembly shows fma lowered to vmulps + vaddps), ~33% in the per-lane load loops of the K/V
// rows and ~20% in moves of the spilled per-lane state. Tried and within this machine's noise
// (+-10%): 4 to 16 queries per lane, 16-key blocks, dot products in other orders, keys read
// with lane-uniform addresses (no faster path in lavapipe: 16 loads per row instead of one,
// 1.5x slower); splitting phase 2 with one-pass loops (new basic blocks) is 40% slower.
#params AttentionParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qbuf: array<vec4<u64>>;
@group(0) @binding(2) var<storage, read> kbuf: array<vec4<u64>>;
@group(0) @binding(3) var<storage, read> vbuf: array<vec4<u64>>;  // may be the same buffer as kbuf
@group(0) @binding(4) var<storage, read> key_mask: array<f32>;  // [batch, seq_k] or a dummy
@group(0) @binding(5) var<storage, read_write> obuf: array<vec4<u64>>;

// Queries per lane, 1..QPL_MAX (a workgroup owns 8 * QPL queries). The text is unrolled for
// QPL_MAX queries (`_q4`, `_q12`; the host takes the smaller that holds QPL): creating a pipeline
// costs lavapipe (NIR) about as much for QPL 1 as for 12 with the 12-query text, 1.3-2.2 s each.
#variant attention_cpu_q{QPL_MAX} QPL_MAX=4|12
override QPL: u32 = {{QPL_MAX}}u;
// head_dim 128 (two 64-float halves per row); else 64.
override HD128: bool = false;
// A key mask is bound (flags bit 0).
override MASKED: bool = false;

const NEG: f32 = -3.0e38;
const LOG2E: f32 = 1.4426950408889634;

fn lo(v: u64) -> f32 { return bitcast<f32>(u32(v & 0xfffffffflu)); }
fn hi(v: u64) -> f32 { return bitcast<f32>(u32(v >> 32u)); }

// The 8 floats of one element (memory order), as two vec4.
fn unpack8(v: vec4<u64>) -> mat2x4<f32> {
    return mat2x4<f32>(vec4(lo(v.x), hi(v.x), lo(v.y), hi(v.y)), vec4(lo(v.z), hi(v.z), lo(v.w), hi(v.w)));
}

fn pk(a: f32, b: f32) -> u64 { return u64(bitcast<u32>(a)) | (u64(bitcast<u32>(b)) << 32u); }
fn pack8(a: vec4<f32>, b: vec4<f32>) -> vec4<u64> {
    return vec4<u64>(pk(a.x, a.y), pk(a.z, a.w), pk(b.x, b.y), pk(b.z, b.w));
}

fn hsum(v: vec4<f32>) -> f32 { return (v.x + v.y) + (v.z + v.w); }
fn hmax(v: vec4<f32>) -> f32 { return max(max(v.x, v.y), max(v.z, v.w)); }

@compute @workgroup_size(8)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let h = wg.y % p.heads;
    let b = wg.y / p.heads;
    let sq = p.seq_q;
    let sk = p.seq_k;
    let last = sk - 1u;
    let d8 = p.head_dim4 / 2u;
    let first = p.q_first + wg.x * 8u * QPL;
    let causal = p.causal != 0u;
    let sc = p.scale * LOG2E;
    var slope = 0.0;
    if (p.alibi_max != 0.0) {
        slope = exp2(-p.alibi_max * f32(h + 1u) / f32(p.heads)) * LOG2E;
    }
    // Keys this workgroup needs: up to the causal limit of its last query.
    let il = min(first + 8u * QPL - 1u, sq - 1u);
    var nk = sk;
    if (causal) { nk = u32(clamp(i32(il) + 1 + i32(sk) - i32(sq), 0, i32(sk))); }
    let qst = p.q_stride4 / 2u;
    let kst = p.k_stride4 / 2u;
    let vst = p.v_stride4 / 2u;
    let kb = p.k_offset4 / 2u + b * sk * kst + h * d8 + lane;
    let vb = p.v_offset4 / 2u + b * sk * vst + h * d8 + lane;
    let mb = b * sk;

    // Per query g: its row, its causal key limit, its scaled q row (32 vec4), accumulators,
    // running max and sum.
#for g in 0..QPL_MAX
    let i{{g}} = min(first + lane + {{8 * g}}u, sq - 1u);
#endfor
#for g in 0..QPL_MAX
    var lim{{g}} = sk;
#endfor
    if (causal) {
#for g in 0..QPL_MAX
        lim{{g}} = u32(clamp(i32(i{{g}}) + 1 + i32(sk) - i32(sq), 0, i32(sk)));
#endfor
    }
#for g in 0..QPL_MAX
    var q{{g}}: array<vec4<f32>, 32>;
#endfor
#for g in 0..QPL_MAX
#if g == 0
    {
#else
    if (QPL > {{g}}u) {
#endif
        let e = p.q_offset4 / 2u + (b * sq + i{{g}}) * qst + h * d8;
#for c8 in 0..16
#if c8 == 8
        if (HD128) {
#endif
        let r{{c8}} = unpack8(qbuf[e + {{c8}}u]); q{{g}}[{{2 * c8}}] = r{{c8}}[0] * sc; q{{g}}[{{2 * c8 + 1}}] = r{{c8}}[1] * sc;
#endfor
        }
    }
#endfor
#for g in 0..QPL_MAX
    var a{{g}}: array<vec4<f32>, 32>;
#endfor
#for g in 0..QPL_MAX
    var m{{g}} = NEG;
#endfor
#for g in 0..QPL_MAX
    var l{{g}} = 0.0;
#endfor

    for (var j0 = 0u; j0 < nk; j0 += 8u) {
        // Phase 1: the scores of keys j0 + t (t < 8) for every query, sl (t < 4) and sh.
#for g in 0..QPL_MAX
        var sl{{g}} = vec4<f32>(); var sh{{g}} = vec4<f32>();
#endfor
#for t in 0..8
        {  // key j0 + {{t}}
            let e = kb + min(j0 + {{t}}u, last) * kst;
            let k0 = unpack8(kbuf[e]);
            var k1 = mat2x4<f32>();
            if (HD128) { k1 = unpack8(kbuf[e + 8u]); }
#for g in 0..QPL_MAX
            var d{{g}} = vec4<f32>();
#endfor
            // vec4 c of the key row: lane c % 16 / 2 holds it, in half c % 2 of its 8 floats.
#for c in 0..32
#if c == 16
            if (HD128) {
#endif
            { let kv = subgroupBroadcast(k{{c / 16}}[{{c % 2}}], {{c % 16 / 2}}u);
#for g in 0..QPL_MAX
#if g > 0
              if (QPL > {{g}}u) {
#endif
                d{{g}} = fma(q{{g}}[{{c}}], kv, d{{g}});
#endfor
#for g in 1..QPL_MAX
              }
#endfor
            }
#endfor
            }
#for g in 0..QPL_MAX
#if g > 0
            if (QPL > {{g}}u) {
#endif
            s{{"lh"[t / 4]}}{{g}}.{{"xyzw"[t % 4]}} = hsum(d{{g}});
#endfor
#for g in 1..QPL_MAX
            }
#endfor
        }
#endfor
        // Softmax update: bias, causal limit and mask, then the new running max, the rescale c
        // of the old sums and the block's probabilities pl, ph.
        let jf = f32(j0) - f32(last);
        let bl = slope * (vec4(jf) + vec4(0.0, 1.0, 2.0, 3.0));
        let bh = slope * (vec4(jf) + vec4(4.0, 5.0, 6.0, 7.0));
        let jl = vec4(j0) + vec4(0u, 1u, 2u, 3u);
        let jh = vec4(j0) + vec4(4u, 5u, 6u, 7u);
        var okl = vec4<bool>(true); var okh = vec4<bool>(true);
        if (MASKED) {
            let mv = key_mask[mb + min(j0 + lane, last)];
            okl = vec4(subgroupBroadcast(mv, 0u), subgroupBroadcast(mv, 1u), subgroupBroadcast(mv, 2u), subgroupBroadcast(mv, 3u)) != vec4(0.0);
            okh = vec4(subgroupBroadcast(mv, 4u), subgroupBroadcast(mv, 5u), subgroupBroadcast(mv, 6u), subgroupBroadcast(mv, 7u)) != vec4(0.0);
        }
#for g in 0..QPL_MAX
        var pl{{g}} = vec4<f32>(); var ph{{g}} = vec4<f32>(); var c{{g}} = 1.0;
#endfor
#for g in 0..QPL_MAX
#if g == 0
        {
#else
        if (QPL > {{g}}u) {
#endif
            let vl = okl & (jl < vec4(lim{{g}})); let vh = okh & (jh < vec4(lim{{g}}));
            let s_l = select(vec4(NEG), sl{{g}} + bl, vl); let s_h = select(vec4(NEG), sh{{g}} + bh, vh);
            let mx = max(m{{g}}, max(hmax(s_l), hmax(s_h)));
            c{{g}} = exp2(m{{g}} - mx);
            pl{{g}} = select(vec4(0.0), exp2(s_l - vec4(mx)), vl); ph{{g}} = select(vec4(0.0), exp2(s_h - vec4(mx)), vh);
            l{{g}} = l{{g}} * c{{g}} + (hsum(pl{{g}}) + hsum(ph{{g}})); m{{g}} = mx;
        }
#endfor
        // Phase 2: a = a * c + sum_t p_t v_t, value rows v (first 64 floats) and x (HD128: the rest).
#for t in 0..8
        let v{{t}} = unpack8(vbuf[vb + min(j0 + {{t}}u, last) * vst]);
#endfor
#for t in 0..8
        var x{{t}} = mat2x4<f32>();
#endfor
        if (HD128) {
#for t in 0..8
            x{{t}} = unpack8(vbuf[vb + min(j0 + {{t}}u, last) * vst + 8u]);
#endfor
        }
#for c in 0..32
#if c == 16
        if (HD128) {
#endif
        {
#for t in 0..8
            let w{{t}} = subgroupBroadcast({{"vx"[c / 16]}}{{t}}[{{c % 2}}], {{c % 16 / 2}}u);
#endfor
#for g in 0..QPL_MAX
#if g > 0
            if (QPL > {{g}}u) {
#endif
            a{{g}}[{{c}}] = fma(vec4(ph{{g}}.w), w7, fma(vec4(ph{{g}}.z), w6, fma(vec4(ph{{g}}.y), w5, fma(vec4(ph{{g}}.x), w4,
                fma(vec4(pl{{g}}.w), w3, fma(vec4(pl{{g}}.z), w2, fma(vec4(pl{{g}}.y), w1, fma(vec4(pl{{g}}.x), w0, a{{g}}[{{c}}] * c{{g}}))))))));
#endfor
#for g in 1..QPL_MAX
            }
#endfor
        }
#endfor
        }
    }

    // Output: each lane's queries, normalised, 8 floats per store.
#for g in 0..QPL_MAX
#if g > 0
    if (QPL > {{g}}u) {
#endif
    if (first + lane + {{8 * g}}u < sq) {
        let inv = select(0.0, 1.0 / l{{g}}, l{{g}} > 0.0);
        let e = ((b * sq + i{{g}}) * p.o_stride4 + h * p.head_dim4) / 2u;
#for c8 in 0..16
#if c8 == 8
        if (HD128) {
#endif
        obuf[e + {{c8}}u] = pack8(a{{g}}[{{2 * c8}}] * inv, a{{g}}[{{2 * c8 + 1}}] * inv);
#endfor
        }
    }
#if g > 0
    }
#endif
#endfor
}
