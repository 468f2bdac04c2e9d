// Token sequence of the ViT: out[b, 0] = class_embedding + pos[0]; out[b, 1+t] = patch[b, t] + pos[1+t].
#params VitEmbedParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> patches: array<f32>;  // [B*T, D]
@group(0) @binding(2) var<storage, read> cls: array<f32>;      // [D]
@group(0) @binding(3) var<storage, read> pos: array<f32>;      // [T+1, D]
@group(0) @binding(4) var<storage, read_write> out: array<f32>; // [B*(T+1), D]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.y * nwg.x * 64u + gid.x;
    let seq = p.tokens + 1u;
    if (i >= p.batch * seq * p.width) { return; }
    let d = i % p.width;
    let s = (i / p.width) % seq;
    let b = i / (p.width * seq);
    var v = pos[s * p.width + d];
    if (s == 0u) {
        v += cls[d];
    } else {
        v += patches[(b * p.tokens + s - 1u) * p.width + d];
    }
    out[i] = v;
}
