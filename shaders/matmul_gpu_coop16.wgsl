enable f16;
enable wgpu_cooperative_matrix;
// y[m, n] = act(sum_k x[m, k] * w[k, n] + bias[n]) (+ y[m, n] when accumulating) with 16x16x16
// cooperative matrices, f16 operands (A, B) and f32 sums (C, R): the shape NVIDIA's Vulkan
// drivers list (tensor cores), and the `gpu-coop` tier's kernel wherever the adapter lists it
// (`matmul_gpu_coop.wgsl`, 8x8 f32, otherwise). For weights in 64-column panels. flags: bits 0-7
// activation code, bit 8 has bias, bit 9 accumulate into y.
//
// UNPROVEN: no adapter this was developed on has cooperative matrices, so this kernel has only
// been parsed and validated by naga (tests/it/kernel_sources.rs), never run, until
// scripts/gpu-check.sh runs it on a GPU that lists the shape (its `verify-gpu-coop` and
// `kernels-gpu-coop` steps). It is used only when the tier is forced (`--kernels gpu-coop`) and
// the adapter reports 16x16x16 f16/f16/f32/f32 subgroup matrices.
//
// Precision: x and w are rounded to f16 when staged (`f16()`, f32 weights too; values beyond
// 65504 become infinities, as in `matmul_gpu_tiles`' shader_f16 variant); the product of two
// halves is exact in f32 and the sums are f32. So the result is the f32 product of the
// f16-rounded operands up to the summation order and the tensor cores' own f32 adds (see
// `matmul_gpu_coop_kernels_match_reference` in tests/it/kernels.rs for the tolerance).
//
// A workgroup of WG invocations (the host sets the adapter's largest subgroup size, so that it is
// one subgroup) computes a 64x64 output tile, one weight panel wide, as 4 x 4 matrices of 16x16.
// Cooperative operations must be in uniform control flow, so a subgroup cannot be given some of
// the matrices by its `subgroup_id`: should the workgroup hold several subgroups, each computes
// all 16 (the same values; correct, only redundant). K advances 16 at a time: the workgroup
// stages x (64 rows x 16 k) and w (16 k x 64 columns, a contiguous run of the panel) in
// workgroup memory as f16, zero outside the matrices, loads the 16x16 operands from there
// (row-major, coopLoadT) and multiplies-adds into the f32 accumulators, which go through
// workgroup memory once at the end, where the invocations apply bias, activation and the
// residual add with bounds checks: any M, N, K, x/y offset and stride.
//
// Every cooperative load and store starts on a multiple of 16 bytes with a stride that is one
// (Vulkan asks for the smaller of 16 bytes and a row's size).
//
// Weight layouts (W): 1 f32 panels, rounded to f16 when staged; 2 f16 panels, staged as they are.
#variant matmul_gpu_coop16 FAMILY=gpu_coop16 W=1
#variant matmul_gpu_coop16_f16 FAMILY=gpu_coop16 W=2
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

var<workgroup> xs: array<f16, 1024>;   // 64 rows x 16 k, row-major
var<workgroup> ws: array<f16, 1024>;   // 16 k x 64 columns, row-major
var<workgroup> ys: array<f32, 4096>;   // 64 x 64 results, row-major

// Invocations per workgroup: the adapter's largest subgroup size.
override WG: u32 = 32u;

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let row0 = wg.y * 64u;
    let col0 = wg.x * 64u;
    // The tile's panel: K rows of 64 columns from element (col0 / 64) * K * 64.
    let panel = wg.x * p.k * 64u;
#for i in 0..16
    var c{{i}} = coop_mat16x16<f32, C>();
#endfor
    for (var k0 = 0u; k0 < p.k; k0 += 16u) {
        for (var e = t; e < 1024u; e += WG) {
            let r = row0 + e / 16u;
            let k = k0 + e % 16u;
            xs[e] = f16(select(0.0, x[p.x_offset + min(r, p.m - 1u) * p.ldx + min(k, p.k - 1u)], r < p.m && k < p.k));
        }
#if W == 2
        // 16 k rows of the panel are 512 consecutive u32, two columns each (the lower column
        // in the low half).
        for (var e = t; e < 512u; e += WG) {
            let k = k0 + e / 32u;
            let n = col0 + (e % 32u) * 2u;
            let v = unpack2x16float(w[(panel + min(k, p.k - 1u) * 64u) / 2u + e % 32u]);
            ws[e * 2u] = f16(select(0.0, v.x, k < p.k && n < p.n));
            ws[e * 2u + 1u] = f16(select(0.0, v.y, k < p.k && n + 1u < p.n));
        }
#else
        for (var e = t; e < 1024u; e += WG) {
            let k = k0 + e / 64u;
            let n = col0 + e % 64u;
            ws[e] = f16(select(0.0, w[panel + min(k, p.k - 1u) * 64u + e % 64u], k < p.k && n < p.n));
        }
#endif
        workgroupBarrier();
#for i in 0..4
        let a{{i}} = coopLoadT<coop_mat16x16<f16, A>>(&xs[{{i * 256}}], 16u);
        let b{{i}} = coopLoadT<coop_mat16x16<f16, B>>(&ws[{{i * 16}}], 64u);
#endfor
#for i in 0..16
        c{{i}} = coopMultiplyAdd(a{{i / 4}}, b{{i % 4}}, c{{i}});
#endfor
        workgroupBarrier();
    }
#for i in 0..16
    coopStoreT(c{{i}}, &ys[{{(i / 4) * 1024 + (i % 4) * 16}}], 64u);
#endfor
    workgroupBarrier();

    let act = p.flags & {{MATMUL_ACT_MASK}}u;
    for (var e = t; e < 4096u; e += WG) {
        let row = row0 + e / 64u;
        let col = col0 + e % 64u;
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
