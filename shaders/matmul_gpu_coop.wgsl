enable wgpu_cooperative_matrix;
// y[m, n] = act(sum_k x[m, k] * w[k, n] + bias[n]) (+ y[m, n] when accumulating) with cooperative
// matrices (tensor cores, Apple SIMD-group matrices): the `gpu-coop` tier, for weights in
// 64-column panels. flags: bits 0-7 activation code, bit 8 has bias, bit 9 accumulate into y.
//
// UNPROVEN: no adapter this was developed on has cooperative matrices, so this kernel has only
// been parsed and validated by naga (tests/kernel_sources.rs), never run. It is used only when
// the tier is forced (`--kernels gpu-coop`) and the adapter reports 8x8x8 f32 matrices, the one
// configuration wgpu 30 implements (Metal; Vulkan where VK_KHR_cooperative_matrix offers it).
//
// A workgroup of WG invocations (the host sets the adapter's largest subgroup size, so that it is
// one subgroup) computes a 32x32 output tile as 4 x 4 matrices of 8x8. Cooperative operations
// must be in uniform control flow, so a subgroup cannot be given some of the matrices by its
// `subgroup_id`: should the workgroup hold several subgroups, each computes all 16 (the same
// values; correct, only redundant). K advances 8 at a time: the workgroup stages x (32 rows x 8 k)
// and w (8 k x 32 columns) in workgroup memory, zero outside the matrices, loads the 8x8
// operands from there (row-major, coopLoadT) and multiplies-adds into the accumulators, which go
// through workgroup memory once at the end, where the invocations apply bias, activation and the
// residual add with bounds checks: any M, N, K, x/y offset and stride.
//
// Weight layouts (W): 1 f32 panels; 2 f16 panels, widened to f32 when staged (the matrices are
// f32 either way).
#variant matmul_gpu_coop FAMILY=gpu_coop W=1
#variant matmul_gpu_coop_f16 FAMILY=gpu_coop W=2
#include "common/activation.wgsl"
#params MatmulParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
#if W == 2
@group(0) @binding(2) var<storage, read> w: array<u32>;   // 2 halves per element, 64-column panels
#else
@group(0) @binding(2) var<storage, read> w: array<f32>;   // 64-column panels
#endif
@group(0) @binding(3) var<storage, read> bias: array<f32>;  // [N], or a dummy
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

var<workgroup> xs: array<f32, 256>;    // 32 rows x 8 k, row-major
var<workgroup> ws: array<f32, 256>;    // 8 k x 32 columns, row-major
var<workgroup> ys: array<f32, 1024>;   // 32 x 32 results, row-major

// w[k, n] from the panels, 0 past K or N.
fn w_at(k: u32, n: u32) -> f32 {
    if (k >= p.k || n >= p.n) { return 0.0; }
    let i = ((n / 64u) * p.k + k) * 64u + n % 64u;
#if W == 2
    let v = unpack2x16float(w[i / 2u]);
    return select(v.x, v.y, i % 2u == 1u);
#else
    return w[i];
#endif
}

// Invocations per workgroup: the adapter's largest subgroup size.
override WG: u32 = 32u;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let row0 = wg.y * 32u;
    let col0 = wg.x * 32u;
#for i in 0..16
    var c{{i}} = coop_mat8x8<f32, C>();
#endfor
    for (var k0 = 0u; k0 < p.k; k0 += 8u) {
        for (var e = t; e < 256u; e += WG) {
            let r = row0 + e / 8u;
            let k = k0 + e % 8u;
            xs[e] = select(0.0, x[p.x_offset + min(r, p.m - 1u) * p.ldx + min(k, p.k - 1u)], r < p.m && k < p.k);
            ws[e] = w_at(k0 + e / 32u, col0 + e % 32u);
        }
        workgroupBarrier();
#for i in 0..4
        let a{{i}} = coopLoadT<coop_mat8x8<f32, A>>(&xs[{{i * 64}}], 8u);
        let b{{i}} = coopLoadT<coop_mat8x8<f32, B>>(&ws[{{i * 8}}], 32u);
#endfor
#for i in 0..16
        c{{i}} = coopMultiplyAdd(a{{i / 4}}, b{{i % 4}}, c{{i}});
#endfor
        workgroupBarrier();
    }
#for i in 0..16
    coopStoreT(c{{i}}, &ys[{{(i / 4) * 256 + (i % 4) * 8}}], 32u);
#endfor
    workgroupBarrier();

    let act = p.flags & {{MATMUL_ACT_MASK}}u;
    for (var e = t; e < 1024u; e += WG) {
        let row = row0 + e / 32u;
        let col = col0 + e % 32u;
        if (row < p.m && col < p.n) {
            var v = ys[e];
            if ((p.flags & {{MATMUL_HAS_BIAS}}u) != 0u) { v += bias[col]; }
            v = activate(v, act);
            let yi = p.y_offset + row * p.ldy + col;
            if ((p.flags & {{MATMUL_ACCUMULATE}}u) != 0u) { v += y[yi]; }
            y[yi] = v;
        }
    }
}
