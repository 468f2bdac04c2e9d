// y[m, n] = act(sum_k x[m, k] * w[k, n] + bias[n]) (+ y[m, n] when accumulating), for CPU
// adapters and products of at most 32 rows (the decoder's tokens, the LSTM, the heads): each
// weight is read once and multiplied into every row. flags: bits 0-7 activation code, bit 8 has
// bias, bit 9 accumulate into y (fused residual).
//
// The same scheme as `matmul_cpu.wgsl` (read that first: why vec4<u64> loads, why x goes through
// subgroupBroadcast, why everything is unrolled), reshaped for few rows:
// - Each lane owns 16 columns, a workgroup (one subgroup of 8) 128 columns, and all ROWS rows.
//   With few rows the cost per weight is its load, not its multiply-adds, so a lane loads as many
//   weights per load instruction as it can: 16 halves (f16) or 8 floats per vec4<u64>. On
//   lavapipe every load instruction is a loop over the lanes (about 30 instructions per lane),
//   whatever its width.
// - ROWS is exact (1, 2, 4, then multiples of 4; the host rounds M up), not a multiple of 8: a
//   padded row costs its full share of multiply-adds (lavapipe has no fused multiply-add: each is
//   a multiply and an add). Rows past ROWS are compiled out; in a partial block of 8 rows only
//   the lanes whose rows exist load x.
// - The K loop has no masks: a last partial block of k (K % 8 != 0) is a second copy of the body
//   after the loop (K_TAIL), which zeroes the missing x and w values.
//
// Measured on lavapipe (Mesa 22.3, LLVM 15, 2 threads), CPU time of 10x2048x8192 with the same
// f16 weights: 25.6 ms with `matmul_cpu_f16` (ROWS 16, 8 columns per lane), 14.4 ms with this
// kernel; f32 weights: 51 ms with `matmul_cpu` ([K, N] rows), 18.8 ms with this kernel on f32
// panels. 256 columns per workgroup (32 per lane) ran no faster, 512 slower (spills).
//
// Weight layouts (W):
//   0  f32 [K, N] rows (weights written by other kernels); needs N % 8 == 0;
//   1  f32 in 64-column panels: element (k, n) at ((n / 64) * K + k) * 64 + n % 64, N padded
//      with zero columns to a multiple of 64 (what `Linear::upload` makes of f32 weights);
//   2  f16 in the same panels, two halves per u32 (low 16 bits = the lower column).
// With panels, lanes 0-3 read panel 2 wg.x and lanes 4-7 panel 2 wg.x + 1, each row of a panel
// one sequential 128- or 256-byte run; columns past N read the zero padding, or (a missing last
// panel) the panel before it, and are never stored.
#variant matmul_cpu_gemv W=0
#variant matmul_cpu_gemv_panels W=1
#variant matmul_cpu_gemv_f16 W=2
#include "common/activation.wgsl"
#params MatmulParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x8: array<vec4<u64>>;   // x, 8 floats per element
#if W == 2
@group(0) @binding(2) var<storage, read> w8: array<vec4<u64>>;   // w in 64-column panels, 16 halves per element
#elif W == 1
@group(0) @binding(2) var<storage, read> w8: array<vec4<u64>>;   // w in 64-column panels, 8 floats per element
#else
@group(0) @binding(2) var<storage, read> w8: array<vec4<u64>>;   // w [K, N], 8 floats per element
#endif
@group(0) @binding(3) var<storage, read> bias: array<f32>;       // [N], or a dummy
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

// Rows per workgroup: 1 to 32.
override ROWS: u32 = 32u;
// Every x row starts on an 8-float boundary (x_offset % 8 == 0 and ldx % 8 == 0); otherwise each
// row's 8 values are shifted out of two loaded elements.
override X_ALIGNED: bool = true;
// K % 8 != 0: one more, masked, block of k after the loop.
override K_TAIL: bool = false;

fn lo(v: u64) -> f32 { return bitcast<f32>(u32(v & 0xfffffffflu)); }
fn hi(v: u64) -> f32 { return bitcast<f32>(u32(v >> 32u)); }

// The 8 floats of one element (memory order), as two vec4.
fn unpack8(v: vec4<u64>) -> mat2x4<f32> {
    return mat2x4<f32>(vec4(lo(v.x), hi(v.x), lo(v.y), hi(v.y)), vec4(lo(v.z), hi(v.z), lo(v.w), hi(v.w)));
}
#if W == 2

// The 4 halves of a u64 (memory order), widened.
fn unpack4h(v: u64) -> vec4<f32> {
    return vec4(unpack2x16float(u32(v & 0xfffffffflu)), unpack2x16float(u32(v >> 32u)));
}
#endif

// Floats s..s+8 of the 16 in a, b (s < 8), by a binary shifter of selects.
fn shift8(a: mat2x4<f32>, b: mat2x4<f32>, s: u32) -> mat2x4<f32> {
    let s4 = (s & 4u) != 0u;
    let q0 = select(a[0], a[1], s4);
    let q1 = select(a[1], b[0], s4);
    let q2 = select(b[0], b[1], s4);
    let s2 = (s & 2u) != 0u;
    let r0 = select(q0, vec4(q0.zw, q1.xy), s2);
    let r1 = select(q1, vec4(q1.zw, q2.xy), s2);
    let r2 = select(q2.x, q2.z, s2);
    let s1 = (s & 1u) != 0u;
    return mat2x4<f32>(select(r0, vec4(r0.yzw, r1.x), s1), select(r1, vec4(r1.yzw, r2), s1));
}

// 8 values of the row whose first float is x[xi], at k = 8 kb ..
fn load_x(xi: u32, kb: u32) -> mat2x4<f32> {
    let e = xi / 8u + kb;
    var v = unpack8(x8[e]);
    if (!X_ALIGNED) {
        v = shift8(v, unpack8(x8[e + 1u]), xi % 8u);
    }
    return v;
}

// Keep the first `valid` of the 8 values, zero the rest (past the end of K).
fn mask8(v: mat2x4<f32>, valid: u32) -> mat2x4<f32> {
    let z = vec4<f32>();
    return mat2x4<f32>(select(z, v[0], vec4(0u, 1u, 2u, 3u) < vec4(valid)),
                       select(z, v[1], vec4(4u, 5u, 6u, 7u) < vec4(valid)));
}

// This lane's 16 weights of one k row: element e (and e + 1 for f32 panels, e2 for rows).
#if W == 2
fn load_w(e: u32) -> array<vec4<f32>, 4> {
    let v = w8[e];
    return array<vec4<f32>, 4>(unpack4h(v.x), unpack4h(v.y), unpack4h(v.z), unpack4h(v.w));
}
#elif W == 1
fn load_w(e: u32) -> array<vec4<f32>, 4> {
    let a = unpack8(w8[e]);
    let b = unpack8(w8[e + 1u]);
    return array<vec4<f32>, 4>(a[0], a[1], b[0], b[1]);
}
#else
fn load_w(e: u32, e2: u32) -> array<vec4<f32>, 4> {
    let a = unpack8(w8[e]);
    let b = unpack8(w8[e2]);
    return array<vec4<f32>, 4>(a[0], a[1], b[0], b[1]);
}
#endif

// Zero a k row past the end of K (panel rows past K are the next panel's).
fn live_w(w: array<vec4<f32>, 4>, live: bool) -> array<vec4<f32>, 4> {
    let z = vec4<f32>();
    return array<vec4<f32>, 4>(select(z, w[0], live), select(z, w[1], live), select(z, w[2], live), select(z, w[3], live));
}

// a + s * w for one row's 16 accumulators.
fn fma16(a: array<vec4<f32>, 4>, s: f32, w: array<vec4<f32>, 4>) -> array<vec4<f32>, 4> {
    let v = vec4(s);
    return array<vec4<f32>, 4>(fma(v, w[0], a[0]), fma(v, w[1], a[1]), fma(v, w[2], a[2]), fma(v, w[3], a[3]));
}

@compute @workgroup_size(8)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let col0 = wg.x * 128u + lane * 16u;   // this lane's columns: col0 .. col0 + 15
#if W == 0
    let n8 = p.n / 8u;
    let c8a = min(col0 / 8u, n8 - 1u);
    let c8b = min(col0 / 8u + 1u, n8 - 1u);
#else
    let panel = min(col0 / 64u, (p.n + 63u) / 64u - 1u);
#if W == 2
    let wbase = panel * p.k * 4u + lane % 4u;        // 4 elements per panel row
#else
    let wbase = panel * p.k * 8u + 2u * (lane % 4u); // 8 elements per panel row
#endif
#endif
    let row0 = wg.y * ROWS;
    let last = p.m - 1u;
    // Lane j loads x row j of each block of 8 rows (clamped: rows past M are never stored).
#for b in 0..4
    let xi{{b}} = p.x_offset + min(row0 + {{8 * b}}u + lane, last) * p.ldx;
#endfor

#for r in 0..32
    var a{{r}}: array<vec4<f32>, 4>;
#endfor

    let full = p.k / 8u;
#for t in 0..2
#if t == 0
    for (var kb = 0u; kb < full; kb++) {
#else

    // The last k % 8 values.
    if (K_TAIL) {
        let kb = full;
        let valid = p.k % 8u;
#endif
        let k0 = 8u * kb;
#for j in 0..8
#if W == 2
        var w{{j}} = load_w(wbase + (k0 + {{j}}u) * 4u);
#elif W == 1
        var w{{j}} = load_w(wbase + (k0 + {{j}}u) * 8u);
#else
        var w{{j}} = load_w((k0 + {{j}}u) * n8 + c8a, (k0 + {{j}}u) * n8 + c8b);
#endif
#if t == 1 && j > 0
        w{{j}} = live_w(w{{j}}, {{j}}u < valid);
#endif
#endfor
#for b in 0..4
        if (ROWS > {{8 * b}}u) {
            // Lane j holds row 8b + j's 8 x values; only lanes whose row exists load them.
            var xv = mat2x4<f32>();
            if (ROWS >= {{8 * b + 8}}u || lane < ROWS - {{8 * b}}u) {
                xv = load_x(xi{{b}}, kb);
            }
#if t == 1
            xv = mask8(xv, valid);
#endif
#for j in 0..8
            if (ROWS > {{8 * b + j}}u) {
                let l = subgroupBroadcast(xv[0], {{j}}u);
                let h = subgroupBroadcast(xv[1], {{j}}u);
                var r = fma16(a{{8 * b + j}}, l.x, w0);
                r = fma16(r, l.y, w1);
                r = fma16(r, l.z, w2);
                r = fma16(r, l.w, w3);
                r = fma16(r, h.x, w4);
                r = fma16(r, h.y, w5);
                r = fma16(r, h.z, w6);
                a{{8 * b + j}} = fma16(r, h.w, w7);
            }
#endfor
        }
#endfor
    }
#endfor

    var bv = array<vec4<f32>, 4>();
    if ((p.flags & {{MATMUL_HAS_BIAS}}u) != 0u) {
#for i in 0..4
        bv[{{i}}] = vec4(bias_at(col0 + {{4 * i}}u), bias_at(col0 + {{4 * i + 1}}u), bias_at(col0 + {{4 * i + 2}}u), bias_at(col0 + {{4 * i + 3}}u));
#endfor
    }
#for r in 0..32
    if (ROWS > {{r}}u) {
        store(row0 + {{r}}u, col0, a{{r}}, bv);
    }
#endfor
}

// bias[c], 0 past N.
fn bias_at(c: u32) -> f32 {
    return select(0.0, bias[min(c, p.n - 1u)], c < p.n);
}

// Bias, activation, optional residual add and the stores of one row's 16 outputs (y may have any
// offset and stride, and N need not be a multiple of 16: scalar stores, each checked).
fn store(row: u32, col0: u32, acc: array<vec4<f32>, 4>, bv: array<vec4<f32>, 4>) {
    if (row >= p.m) { return; }
    let act = p.flags & {{MATMUL_ACT_MASK}}u;
    let add = (p.flags & {{MATMUL_ACCUMULATE}}u) != 0u;
    let o = p.y_offset + row * p.ldy + col0;
#for i in 0..4
    let v{{i}} = activate4(acc[{{i}}] + bv[{{i}}], act);
#for e in 0..4
    if (col0 + {{4 * i + e}}u < p.n) {
        var s = v{{i}}[{{e}}];
        if (add) { s += y[o + {{4 * i + e}}u]; }
        y[o + {{4 * i + e}}u] = s;
    }
#endfor
#endfor
}
