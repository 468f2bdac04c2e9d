// Multi-head softmax attention, o = softmax(q k^T * scale + bias) v, without materialising the
// score matrix: one invocation per (batch, head, query) keeps its output row in registers and
// walks the keys in blocks of 8 with an online (running-max) softmax. Neighbouring invocations
// share (batch, head), so every key/value load is the same address across a SIMD group, which
// is what a CPU adapter wants.
// Rows are addressed with offsets and strides in vec4 units, so q, k, v can be column slices of
// one fused QKV buffer. bias: causal (key j visible to query i iff j <= i + seq_k - seq_q) and
// ALiBi (slope_h = 2^(-alibi_max (h+1) / heads), bias = slope_h * (j - (seq_k - 1))).
// key_mask (bit 0 of flags): keys with mask value 0 get -inf (padded prompts in a batch).
#params AttentionParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> kbuf: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> vbuf: array<vec4<f32>>;  // may be the same buffer as kbuf
@group(0) @binding(4) var<storage, read> key_mask: array<f32>;   // [batch, seq_k] or a dummy
@group(0) @binding(5) var<storage, read_write> o: array<vec4<f32>>;

const MAX_D4: u32 = 32u;   // head_dim up to 128
const BLOCK: u32 = 8u;
// head_dim / 4, fixed per pipeline (the host passes params.head_dim4 too): with a constant count
// the compiler unrolls the loops over d and keeps qv and acc in registers. Indexed by a runtime d,
// lavapipe addresses the arrays lane by lane: its first dispatch of this kernel took 1 s of LLVM.
override HD4: u32 = 1u;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.y * nwg.x * 64u + gid.x;
    if (idx >= p.batch * p.heads * p.seq_q) { return; }
    let i = idx % p.seq_q;
    let h = (idx / p.seq_q) % p.heads;
    let b = idx / (p.seq_q * p.heads);
    let d4 = min(HD4, MAX_D4);

    var qv: array<vec4<f32>, MAX_D4>;
    var acc: array<vec4<f32>, MAX_D4>;
    let qb = p.q_offset4 + (b * p.seq_q + i) * p.q_stride4 + h * d4;
    for (var d = 0u; d < d4; d++) {
        qv[d] = q[qb + d] * p.scale;
        acc[d] = vec4<f32>(0.0);
    }
    var slope = 0.0;
    if (p.alibi_max != 0.0) {
        slope = exp2(-p.alibi_max * f32(h + 1u) / f32(p.heads));
    }
    var n_keys = p.seq_k;
    if (p.causal != 0u) { n_keys = u32(clamp(i32(i) + 1 + i32(p.seq_k) - i32(p.seq_q), 0, i32(p.seq_k))); }
    let use_mask = (p.flags & 1u) != 0u;

    var m = -3.0e38;
    var l = 0.0;
    var s: array<f32, BLOCK>;
    for (var j0 = 0u; j0 < n_keys; j0 += BLOCK) {
        let nb = min(BLOCK, n_keys - j0);
        var bm = -3.0e38;
        for (var t = 0u; t < nb; t++) {
            let j = j0 + t;
            let kb = p.k_offset4 + (b * p.seq_k + j) * p.k_stride4 + h * d4;
            var dot4 = vec4<f32>(0.0);
            for (var d = 0u; d < d4; d++) { dot4 += qv[d] * kbuf[kb + d]; }
            var sc = dot4.x + dot4.y + dot4.z + dot4.w + slope * (f32(j) - f32(p.seq_k - 1u));
            if (use_mask && key_mask[b * p.seq_k + j] == 0.0) { sc = -3.0e38; }
            s[t] = sc;
            bm = max(bm, sc);
        }
        if (bm <= -3.0e38) { continue; }   // every key of the block masked
        let m_new = max(m, bm);
        let corr = exp(m - m_new);
        l *= corr;
        for (var d = 0u; d < d4; d++) { acc[d] *= corr; }
        for (var t = 0u; t < nb; t++) {
            let pj = exp(s[t] - m_new);
            l += pj;
            let vb = p.v_offset4 + (b * p.seq_k + j0 + t) * p.v_stride4 + h * d4;
            for (var d = 0u; d < d4; d++) { acc[d] += pj * vbuf[vb + d]; }
        }
        m = m_new;
    }
    let inv = select(0.0, 1.0 / l, l > 0.0);
    let ob = (b * p.seq_q + i) * p.o_stride4 + h * d4;
    for (var d = 0u; d < d4; d++) { o[ob + d] = acc[d] * inv; }
}
