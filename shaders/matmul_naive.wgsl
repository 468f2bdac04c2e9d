// y[m, n] = act(sum_k x[m, k] * w[k, n] + bias[n]) (+ y[m, n] when accumulating).
// One invocation per output element: the slow, obviously-correct baseline the tiled kernels
// are tested against, and the fallback for shapes nothing else takes. Any M, N, K, offset, stride.
// flags: bits 0-7 activation code, bit 8 has bias, bit 9 accumulate into y (fused residual).
//
// Weight layouts (W): 0 f32 [K, N] rows; 1 f32 in 64-column panels; 2 f16 in the same panels
// (the reference kernel of f16 weight storage; x, bias, y and the accumulation stay f32).
// Panels: panel p = columns 64p .. 64p + 63, stored K rows x 64 values, panel after panel:
// element (k, n) is value ((n / 64) * K + k) * 64 + n % 64, N padded with zero columns to a
// multiple of 64; f16 holds two halves per u32 (low 16 bits = the lower column), widened with
// unpack2x16float (core WGSL: no shader-f16 feature).
#variant matmul_naive FAMILY=naive W=0
#variant matmul_naive_panels FAMILY=naive W=1
#variant matmul_naive_f16 FAMILY=naive W=2
#include "common/activation.wgsl"
#params MatmulParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
#if W == 2
@group(0) @binding(2) var<storage, read> w: array<u32>;      // [K, N] halves in 64-column panels
#elif W == 1
@group(0) @binding(2) var<storage, read> w: array<f32>;      // [K, N] in 64-column panels
#else
@group(0) @binding(2) var<storage, read> w: array<f32>;      // [K, N] (transposed nn.Linear weight)
#endif
@group(0) @binding(3) var<storage, read> bias: array<f32>;   // [N], or a dummy
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

fn w_at(k: u32, n: u32) -> f32 {
#if W == 0
    return w[k * p.n + n];
#else
    let i = ((n / 64u) * p.k + k) * 64u + n % 64u;
#if W == 2
    let v = unpack2x16float(w[i >> 1u]);
    return select(v.x, v.y, (i & 1u) != 0u);
#else
    return w[i];
#endif
#endif
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.y * nwg.x * 64u + gid.x;
    if (idx >= p.m * p.n) { return; }
    let row = idx / p.n;
    let col = idx % p.n;
    var acc = 0.0;
    let xb = p.x_offset + row * p.ldx;
    for (var kk = 0u; kk < p.k; kk++) {
        acc += x[xb + kk] * w_at(kk, col);
    }
    if ((p.flags & {{MATMUL_HAS_BIAS}}u) != 0u) { acc += bias[col]; }
    var v = activate(acc, p.flags & {{MATMUL_ACT_MASK}}u);
    let yi = p.y_offset + row * p.ldy + col;
    if ((p.flags & {{MATMUL_ACCUMULATE}}u) != 0u) { v += y[yi]; }
    y[yi] = v;
}
