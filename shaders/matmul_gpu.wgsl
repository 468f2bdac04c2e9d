// y[m, n] = act(sum_k x[m, k] * w[k, n] + bias[n]) (+ y[m, n] when accumulating), for GPUs.
// flags: bits 0-7 activation code, bit 8 has bias, bit 9 accumulate into y (fused residual).
//
// Classic shared-memory tiling: a 16x16 workgroup computes a 64x64 output tile, each invocation
// 4 rows x 4 columns (one vec4 per row) in registers. K advances 16 at a time: the workgroup
// stages a 64x16 block of x and a 16x64 block of w in workgroup memory (4 values per invocation
// each), then every invocation runs 16 rank-1 updates out of it. Each staged value is read 64
// times, so global memory traffic drops 64x against the naive kernel.
//
// Global loads are scalar, coalesced and bounds-checked (zero outside the matrix), so any M, N,
// K and any x/y offset and stride work. Invocation (tx, ty) owns rows ty + 16 i (i = 0..3) and
// columns 4 tx .. 4 tx + 3: its x reads from workgroup memory are broadcasts within a row of the
// workgroup and its w reads are consecutive vec4s.
//
// Weight layouts (W): 0 f32 [K, N] rows; 1 f32 in 64-column panels; 2 f16 in the same panels
// (same tiles, same semantics, widened to f32 when staged; x, bias, y and every sum stay f32).
// Panels: panel p = columns 64p .. 64p + 63, stored K rows x 64 values, panel after panel:
// element (k, n) is value ((n / 64) * K + k) * 64 + n % 64. N is padded with zero columns to a
// multiple of 64, the tile width, so a tile's 64 columns of a k row are 64 consecutive floats
// or 32 consecutive u32 (two halves each, low 16 bits = the lower column; unpack2x16float is
// core WGSL: no shader-f16 feature needed).
#variant matmul_gpu FAMILY=gpu_tiles64 W=0
#variant matmul_gpu_panels FAMILY=gpu_tiles64 W=1
#variant matmul_gpu_f16 FAMILY=gpu_tiles64 W=2
#include "common/activation.wgsl"
#params MatmulParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
#if W == 2
@group(0) @binding(2) var<storage, read> w: array<u32>;      // [K, N] halves in 64-column panels
#elif W == 1
@group(0) @binding(2) var<storage, read> w: array<f32>;      // [K, N] in 64-column panels
#else
@group(0) @binding(2) var<storage, read> w: array<f32>;      // [K, N]
#endif
@group(0) @binding(3) var<storage, read> bias: array<f32>;   // [N], or a dummy
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

const TM = 64u;   // tile rows
const TN = 64u;   // tile columns
const TK = 16u;   // k per stage

var<workgroup> xs: array<array<f32, TK>, TM>;          // x block [row][k]
var<workgroup> ws: array<array<vec4<f32>, 16>, TK>;    // w block [k][column / 4]

@compute @workgroup_size(16, 16)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let tx = lid.x;
    let ty = lid.y;
    let t = ty * 16u + tx;              // 0..255
    let row0 = wg.y * TM;
    let col0 = wg.x * TN;

    var acc: array<vec4<f32>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += TK) {
        // Stage x, 64 rows x 16 k: invocation t loads k t % 16 of rows t / 16 + 16 i, so each group
        // of 16 consecutive invocations reads 16 consecutive floats of one row.
        for (var i = 0u; i < 4u; i++) {
            let r = t / 16u + 16u * i;
            let gr = row0 + r;
            let gk = k0 + t % 16u;
            var v = 0.0;
            if (gr < p.m && gk < p.k) { v = x[p.x_offset + gr * p.ldx + gk]; }
            xs[r][t % 16u] = v;
        }
#if W == 2
        // Stage w, 16 k x 64 columns (panel wg.x): invocation t loads columns 2 (t % 32), + 1 of k
        // rows t / 32 + 8 i, one u32 each (32 consecutive invocations read 32 consecutive u32).
        // Columns past N are the panel's zero padding.
        for (var i = 0u; i < 2u; i++) {
            let kk = t / 32u + 8u * i;
            let c = 2u * (t % 32u);
            let gk = k0 + kk;
            var v = vec2<f32>();
            if (gk < p.k) { v = unpack2x16float(w[(wg.x * p.k + gk) * 32u + t % 32u]); }
            ws[kk][c / 4u][c % 4u] = v.x;
            ws[kk][c / 4u][c % 4u + 1u] = v.y;
        }
#else
        // Stage w, 16 k x 64 columns: invocation t loads column t % 64 of k rows t / 64 + 4 i
        // (64 consecutive invocations read 64 consecutive floats).
        for (var i = 0u; i < 4u; i++) {
            let kk = t / 64u + 4u * i;
            let c = t % 64u;
            let gk = k0 + kk;
            let gc = col0 + c;
            var v = 0.0;
#if W == 1
            if (gk < p.k) { v = w[(wg.x * p.k + gk) * 64u + c]; }   // columns past N: the zero padding
#else
            if (gk < p.k && gc < p.n) { v = w[gk * p.n + gc]; }
#endif
            ws[kk][c / 4u][c % 4u] = v;
        }
#endif
        workgroupBarrier();
        for (var kk = 0u; kk < TK; kk++) {
            let b = ws[kk][tx];
            acc[0] = fma(vec4(xs[ty][kk]), b, acc[0]);
            acc[1] = fma(vec4(xs[ty + 16u][kk]), b, acc[1]);
            acc[2] = fma(vec4(xs[ty + 32u][kk]), b, acc[2]);
            acc[3] = fma(vec4(xs[ty + 48u][kk]), b, acc[3]);
        }
        workgroupBarrier();
    }

    let act = p.flags & {{MATMUL_ACT_MASK}}u;
    for (var i = 0u; i < 4u; i++) {
        let row = row0 + ty + 16u * i;
        if (row >= p.m) { continue; }
        for (var j = 0u; j < 4u; j++) {
            let col = col0 + tx * 4u + j;
            if (col >= p.n) { continue; }
            var v = acc[i][j];
            if ((p.flags & {{MATMUL_HAS_BIAS}}u) != 0u) { v += bias[col]; }
            v = activate(v, act);
            let yi = p.y_offset + row * p.ldy + col;
            if ((p.flags & {{MATMUL_ACCUMULATE}}u) != 0u) { v += y[yi]; }
            y[yi] = v;
        }
    }
}
