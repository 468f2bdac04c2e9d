// LayerNorm over the last dimension: y = (x - mean) / sqrt(var + eps) * gamma (+ beta).
// One invocation per row, two passes (mean, then centred variance) as PyTorch's result is
// the exact biased variance. No workgroup memory: cheap on CPU adapters and the rows are few.
// flags: bit 0 has beta (bias). x and y may be the same rows of different buffers. A row holds
// p.groups LayerNorms of p.dim side by side (group g: values and gamma/beta g * dim ..), each its
// own invocation.
#params LayerNormParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> gamma: array<f32>;
@group(0) @binding(3) var<storage, read> beta: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let item = gid.y * nwg.x * 64u + gid.x;
    if (item >= p.rows * p.groups) { return; }
    let row = item / p.groups;
    let g0 = (item % p.groups) * p.dim;   // this group's first value in its row and in gamma/beta
    let xb = p.x_offset + row * p.ldx + g0;
    var s = 0.0;
    for (var i = 0u; i < p.dim; i++) { s += x[xb + i]; }
    let mean = s / f32(p.dim);
    var v = 0.0;
    for (var i = 0u; i < p.dim; i++) { let d = x[xb + i] - mean; v += d * d; }
    let inv = inverseSqrt(v / f32(p.dim) + p.eps);
    let yb = p.y_offset + row * p.ldy + g0;
    let has_beta = (p.flags & 1u) != 0u;
    for (var i = 0u; i < p.dim; i++) {
        var o = (x[xb + i] - mean) * inv * gamma[g0 + i];
        if (has_beta) { o += beta[g0 + i]; }
        y[yb + i] = o;
    }
}
