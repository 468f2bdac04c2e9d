// cosFormer, second half: out_i[h, d] = (q~_i . kv[h, :, d]) / max(q~_i . ksum[h], 1e-6),
// q~_i = [q_i sin(pi (i+1) / 2m), q_i cos(pi (i+1) / 2m)]. One invocation per (i, h, d).
struct Params { seq: u32, heads: u32, head_dim: u32, m: f32 }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;    // [seq, heads*hd], after ReLU
@group(0) @binding(2) var<storage, read> kv: array<f32>;   // [heads, 2hd, hd+1]
@group(0) @binding(3) var<storage, read> trig: array<f32>; // [2, seq]: sines, then cosines
@group(0) @binding(4) var<storage, read_write> o: array<f32>;  // [seq, heads*hd]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.y * nwg.x * 64u + gid.x;
    let hd = p.head_dim;
    let width = p.heads * hd;
    if (idx >= p.seq * width) { return; }
    let i = idx / width;
    let h = (idx % width) / hd;
    let d = idx % hd;
    let s = trig[i];
    let c = trig[p.seq + i];
    let cols = hd + 1u;
    let base = h * 2u * hd * cols;
    var num = 0.0;
    var den = 0.0;
    for (var t = 0u; t < hd; t++) {
        let qv = q[i * width + h * hd + t];
        let qs = qv * s;
        let qc = qv * c;
        num += qs * kv[base + t * cols + d] + qc * kv[base + (hd + t) * cols + d];
        den += qs * kv[base + t * cols + hd] + qc * kv[base + (hd + t) * cols + hd];
    }
    o[idx] = num / max(den, 1e-6);
}
