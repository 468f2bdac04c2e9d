#if H
enable f16;
#endif
// y[m, n] = act(sum_k x[m, k] * w[k, n] + bias[n]) (+ y[m, n] when accumulating), for GPUs, on
// weights in 64-column panels (what `Linear::upload` makes; [K, N] rows run `matmul_gpu.wgsl`).
// flags: bits 0-7 activation code, bit 8 has bias, bit 9 accumulate into y (fused residual).
//
// The `gpu` and `gpu-f16` tiers' kernel for products of more than 32 rows (see docs/kernels.md,
// "Kernel tiers"): a 16x16 workgroup computes a 128x128 output tile, each invocation 8 x 8 (rows
// 4 ty .. 4 ty + 3 and 64 + 4 ty .., columns 4 tx .. 4 tx + 3 and 64 + 4 tx ..: its workgroup
// memory reads are two vec4 of x (a broadcast within a row of the workgroup) and two vec4 of w
// (consecutive across tx) per k, for 64 multiply-adds). K advances 8 at a time through two
// workgroup-memory buffers: while the tile of one is multiplied, the next tile's global values
// are already loaded into registers, and go into the other buffer before the one barrier per
// step (16 KB of workgroup memory with f32 operands, 8 KB with f16: within WebGPU's default
// limit). Each invocation stages 4 x values (8 consecutive invocations read 32 consecutive bytes
// of a row of x) and one vec4 of w (16 consecutive invocations read a 256-byte panel row).
// Global loads are bounds-checked: any M, N, K, x/y offset and stride.
//
// Variants (W: weight layout, H: f16 operands):
//   matmul_gpu_tiles           f32 panels;
//   matmul_gpu_tiles_f16       f16 panels, widened to f32 when staged (any adapter);
//   matmul_gpu_tiles_shader_f16  f16 panels and x rounded to f16 when staged: f16 operands in
//     workgroup memory and registers (half the workgroup memory and its traffic), each product
//     formed in f32 (exact: f16 x f16 fits in f32's 24 bits) and summed in f32. Needs SHADER_F16.
//     x's rounding to f16 adds a relative error of at most 2^-11 per value, the same order as the
//     weights' own rounding, which the f16 weight tolerance (5e-2) already covers.
#variant matmul_gpu_tiles FAMILY=gpu_tiles W=1 H=0
#variant matmul_gpu_tiles_f16 FAMILY=gpu_tiles W=2 H=0
#variant matmul_gpu_tiles_shader_f16 FAMILY=gpu_tiles_f16 W=2 H=1
#include "common/activation.wgsl"
#params MatmulParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
#if W == 2
@group(0) @binding(2) var<storage, read> w: array<vec2<u32>>;   // 4 halves per element, 64-column panels
#else
@group(0) @binding(2) var<storage, read> w: array<vec4<f32>>;   // 4 floats per element, 64-column panels
#endif
@group(0) @binding(3) var<storage, read> bias: array<f32>;      // [N], or a dummy
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

#if H
alias T = f16;
#else
alias T = f32;
#endif

const TM = 128u;   // tile rows
const TN = 128u;   // tile columns
const TK = 8u;     // k per step

// Two buffers of TK rows each: x transposed ([k][row / 4], a vec4 is 4 consecutive rows) and w
// ([k][column / 4]).
var<workgroup> xs: array<array<vec4<T>, 32>, 16>;
var<workgroup> ws: array<array<vec4<T>, 32>, 16>;

// This invocation's share of one K step, in registers between its global loads and its
// workgroup-memory stores.
struct Staged {
    xv: vec4<f32>,    // x rows t / 8 + 32 i (i = 0..3), k = t % 8
    wv: vec4<f32>,    // w k row t / 32, columns 4 (t % 32) ..
}

fn load_step(t: u32, row0: u32, col0: u32, k0: u32) -> Staged {
    var s: Staged;
    let k = k0 + t % 8u;
#for i in 0..4
    {
        let r = row0 + t / 8u + {{32 * i}}u;
        if (r < p.m && k < p.k) { s.xv[{{i}}] = x[p.x_offset + r * p.ldx + k]; }
    }
#endfor
    let kw = k0 + t / 32u;
    let c = col0 + 4u * (t % 32u);       // first of this invocation's 4 columns
    let panel = c / 64u;
    if (kw < p.k && panel < (p.n + 63u) / 64u) {
        let e = (panel * p.k + kw) * 16u + (c % 64u) / 4u;
#if W == 2
        let h = w[e];
        s.wv = vec4(unpack2x16float(h.x), unpack2x16float(h.y));
#else
        s.wv = w[e];
#endif
    }
    return s;
}

fn store_step(t: u32, b: u32, s: Staged) {
#for i in 0..4
    xs[b * TK + t % 8u][t / 32u + {{8 * i}}u][(t / 8u) % 4u] = T(s.xv[{{i}}]);
#endfor
    ws[b * TK + t / 32u][t % 32u] = vec4<T>(s.wv);
}

@compute @workgroup_size(16, 16)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let tx = lid.x;
    let ty = lid.y;
    let t = ty * 16u + tx;
    let row0 = wg.y * TM;
    let col0 = wg.x * TN;

    // acc[2 i + j]: row (i < 4 ? 4 ty + i : 64 + 4 ty + i - 4), columns 64 j + 4 tx ..
    var acc: array<vec4<f32>, 16>;
    let steps = (p.k + TK - 1u) / TK;
    store_step(t, 0u, load_step(t, row0, col0, 0u));
    workgroupBarrier();
    for (var s = 0u; s < steps; s++) {
        let b = s % 2u;
        let more = s + 1u < steps;
        var next: Staged;
        if (more) { next = load_step(t, row0, col0, (s + 1u) * TK); }
        for (var kk = 0u; kk < TK; kk++) {
            let a0 = vec4<f32>(xs[b * TK + kk][ty]);
            let a1 = vec4<f32>(xs[b * TK + kk][16u + ty]);
            let b0 = vec4<f32>(ws[b * TK + kk][tx]);
            let b1 = vec4<f32>(ws[b * TK + kk][16u + tx]);
#for i in 0..4
            acc[{{2 * i}}] = fma(vec4(a0[{{i}}]), b0, acc[{{2 * i}}]);
            acc[{{2 * i + 1}}] = fma(vec4(a0[{{i}}]), b1, acc[{{2 * i + 1}}]);
            acc[{{2 * i + 8}}] = fma(vec4(a1[{{i}}]), b0, acc[{{2 * i + 8}}]);
            acc[{{2 * i + 9}}] = fma(vec4(a1[{{i}}]), b1, acc[{{2 * i + 9}}]);
#endfor
        }
        // The other buffer was last read before the previous barrier.
        if (more) { store_step(t, 1u - b, next); }
        workgroupBarrier();
    }

    let act = p.flags & {{MATMUL_ACT_MASK}}u;
    let has_bias = (p.flags & {{MATMUL_HAS_BIAS}}u) != 0u;
    let add = (p.flags & {{MATMUL_ACCUMULATE}}u) != 0u;
#for i in 0..8
#for j in 0..2
    {
        let row = row0 + {{4 * (i / 4) * 16 + i % 4}}u + 4u * ty;
        let a = acc[{{2 * i + j}}];
        if (row < p.m) {
#for e in 0..4
            {
                let col = col0 + {{64 * j + e}}u + 4u * tx;
                if (col < p.n) {
                    var v = a[{{e}}];
                    if (has_bias) { v += bias[col]; }
                    v = activate(v, act);
                    let yi = p.y_offset + row * p.ldy + col;
                    if (add) { v += y[yi]; }
                    y[yi] = v;
                }
            }
#endfor
        }
    }
#endfor
#endfor
}
