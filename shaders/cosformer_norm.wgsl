// cosFormer output: o[i, h*hd + d] = num[h, i, d] / max(num[h, i, hd], 1e-6), where num holds,
// per head, q~_i . kv[:, d] in columns < hd and q~_i . ksum in column hd (see cosformer_feats).
#params CosformerNormParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> num: array<f32>;      // [heads, seq, pad]
@group(0) @binding(2) var<storage, read_write> o: array<f32>;  // [seq, heads*hd]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.y * nwg.x * 64u + gid.x;
    let hd = p.head_dim;
    let width = p.heads * hd;
    if (idx >= p.seq * width) { return; }
    let i = idx / width;
    let h = (idx % width) / hd;
    let d = idx % hd;
    let row = (h * p.seq + i) * p.pad;
    o[idx] = num[row + d] / max(num[row + hd], 1e-6);
}
