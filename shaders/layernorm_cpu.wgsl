// LayerNorm over the last dimension for CPU adapters: y = (x - mean) / sqrt(var + eps) * gamma (+ beta),
// the same two passes as layernorm.wgsl (mean, then the centred variance: PyTorch's exact biased
// variance), one row per workgroup of 8 lanes.
// Why (lavapipe): layernorm.wgsl gives each invocation a row, so 64 rows (the perceiver's
// latents) are one workgroup, one thread, and 256 are four. Here every row is a workgroup of
// its own, spread over all threads; its 8 lanes read it as vec4 (a storage load whose offset
// differs between lanes is still a loop over the lanes per component, but with a quarter of the
// address arithmetic and loop iterations) and sum with subgroupAdd (no workgroup memory, no
// barrier). Perceiver LayerNorms of the paper model: 24.8 ms -> 11.4 ms per step.
// Needs subgroups of at least 8 (a workgroup is then one subgroup), dim, offsets and strides
// multiples of 4; ops::layernorm runs layernorm.wgsl otherwise.
// flags: bit 0 has beta (bias). x and y may be the same rows of different buffers. A row holds
// p.groups LayerNorms of p.dim side by side (group g: values and gamma/beta g * dim ..), each its
// own workgroup.
#params LayerNormParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> gamma: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> beta: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> y: array<vec4<f32>>;

@compute @workgroup_size(8)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(subgroup_invocation_id) lane: u32) {
    let item = wg.y * nwg.x + wg.x;
    // Uniform per workgroup: the whole subgroup leaves together.
    if (item >= p.rows * p.groups) { return; }
    let row = item / p.groups;
    let d4 = p.dim / 4u;
    let g4 = (item % p.groups) * d4;   // this group's first vec4 in its row and in gamma/beta
    let xb = (p.x_offset + row * p.ldx) / 4u + g4;
    var s = vec4<f32>();
    for (var i = lane; i < d4; i += 8u) { s += x[xb + i]; }
    let mean = subgroupAdd(s.x + s.y + s.z + s.w) / f32(p.dim);
    var v = vec4<f32>();
    for (var i = lane; i < d4; i += 8u) { let d = x[xb + i] - mean; v += d * d; }
    let inv = inverseSqrt(subgroupAdd(v.x + v.y + v.z + v.w) / f32(p.dim) + p.eps);
    let yb = (p.y_offset + row * p.ldy) / 4u + g4;
    let has_beta = (p.flags & 1u) != 0u;
    for (var i = lane; i < d4; i += 8u) {
        var o = (x[xb + i] - mean) * inv * gamma[g4 + i];
        if (has_beta) { o += beta[g4 + i]; }
        y[yb + i] = o;
    }
}
