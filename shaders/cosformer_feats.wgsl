// cosFormer's re-weighted features, laid out so both of its products run on the tuned matmul:
//   mode 0: qf[i, h*2hd + a]   = q[i, h*hd + a%hd] * (a < hd ? sin_i : cos_i)      ([seq, heads*2hd])
//   mode 1: kt[h*2hd + a, j]   = k[j, h*hd + a%hd] * (a < hd ? sin_j : cos_j)      (k~ transposed)
//   mode 2: vaug_h[j, c]       = v[j, h*hd + c] for c < hd, 1 at c = hd, 0 after  ([seq, pad] per head)
// so that kv_h = kt_h vaug_h holds sum_j k~_j^T v_j and, in column hd, sum_j k~_j; and
// num_h = qf_h kv_h holds numerator and denominator of every output row.
// sin_i = sin(pi (i+1) / 2m) etc. come from a table computed once (`trig`: sines, then cosines).
#params CosformerFeatsParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;    // q, k or v: [seq, heads*hd]
@group(0) @binding(2) var<storage, read> trig: array<f32>;   // [2, seq]
@group(0) @binding(3) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.y * nwg.x * 64u + gid.x;
    let hd = p.head_dim;
    let width = p.heads * hd;
    let f = 2u * hd;
    if (p.mode == 0u) {
        if (idx >= p.seq * p.heads * f) { return; }
        let i = idx / (p.heads * f);
        let h = (idx % (p.heads * f)) / f;
        let a = idx % f;
        let t = select(p.seq + i, i, a < hd);
        dst[idx] = src[i * width + h * hd + a % hd] * trig[t];
    } else if (p.mode == 1u) {
        if (idx >= p.heads * f * p.seq) { return; }
        let row = idx / p.seq;           // h*2hd + a
        let j = idx % p.seq;
        let h = row / f;
        let a = row % f;
        let t = select(p.seq + j, j, a < hd);
        dst[idx] = src[j * width + h * hd + a % hd] * trig[t];
    } else {
        if (idx >= p.seq * p.pad) { return; }
        let j = idx / p.pad;
        let c = idx % p.pad;
        var v = 0.0;
        if (c < hd) { v = src[j * width + p.head * hd + c]; } else if (c == hd) { v = 1.0; }
        dst[idx] = v;
    }
}
