// y[m, n] = act(sum_k x[m, k] * w[k, n] + bias[n]) (+ y[m, n] when accumulating), for CPU adapters.
// flags: bits 0-7 activation code, bit 8 has bias, bit 9 accumulate into y (fused residual).
//
// Why it looks like this (measured on lavapipe, Mesa 22.3 + LLVM 15, 8 lanes per SIMD vector):
// - A storage-buffer load whose offset is not a constant becomes a loop over the 8 lanes with a
//   bounds check per component, 40-50 instructions per lane for a 4-component load. Loads cost
//   far more than arithmetic, so the kernel is built to need as few load *instructions* as
//   possible, not as few bytes.
// - A load of vec4<u64> moves 8 floats per lane for the price of 4 components: x and w are read
//   through array<vec4<u64>> views and unpacked with bitcasts (needs SHADER_INT64).
// - Every x value is needed by all lanes (they own different columns of the same rows), so lane j
//   loads row j of each block of 8 rows and subgroupBroadcast hands it to the others; with a
//   constant lane index that is one register shuffle. One workgroup is one subgroup of 8.
// - No workgroup memory and no barriers: a barrier switches coroutines in lavapipe.
// - Each lane keeps ROWS x 8 accumulators (8 columns, as mat2x4 = two vec4) and the K loop takes 8
//   k per iteration. Everything is unrolled (by #for at build time): NIR does not unroll loops
//   over the accumulator arrays, and indexing them dynamically puts them in memory (15x slower).
//
// Tile: ROWS rows x 64 columns per workgroup (8 per lane). The host picks ROWS (8, 16, 24 or 32;
// the unused row blocks are compiled out), X_ALIGNED and K_TAIL, and only uses this kernel when
// N % 8 == 0 (w rows then start on 8-float boundaries, and stores are whole 8-column groups) and
// the adapter has 8-lane subgroups.
//
// Weight layouts (W): 0 f32 [K, N] rows; 1 f32 in 64-column panels; 2 f16 in the same panels.
// Only load_w and the w indexing differ between them. Panels (see `ops::matmul::f32_panels` and
// `f16_panels`): panel p = columns 64p .. 64p + 63, stored K rows x 64 values, panel after
// panel: element (k, n) is value ((n / 64) * K + k) * 64 + n % 64, N padded with zero columns
// to a multiple of 64; f16 holds two halves per u32 (low 16 bits = the lower column). A
// workgroup's 64 columns are its panel, so its w reads are one sequential stream; a lane's 8
// columns of one w row are one vec4<u64> (f32) or vec4<u32> (f16) load, the halves widened by
// unpack2x16float (core WGSL, no shader-f16 feature) and every sum f32. Why panels and not
// [K, N] rows: with rows, each k row of a workgroup's strip is 2 N (f16) or 4 N (f32) bytes
// after the previous one; on lavapipe (Zen 4, 1 thread) f16 rows ran at 0.55-0.7x the f32
// kernel's speed for weights of 4 MB and more, though they move half the bytes; f16 panels run at
// 1.15-1.6x on the ViT shapes and 1.9-4.5x at M = 12 (alternating runs, one thread; the kernel
// otherwise the same), and f32 panels about as fast as f16 ones: the gain is the access pattern
// more than the halving.
#variant matmul_cpu W=0
#variant matmul_cpu_panels W=1
#variant matmul_cpu_f16 W=2
#include "common/activation.wgsl"
#params MatmulParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x8: array<vec4<u64>>;   // x, 8 floats per element
#if W == 2
@group(0) @binding(2) var<storage, read> w8: array<vec4<u32>>;   // w in 64-column panels, 8 halves per element
#elif W == 1
@group(0) @binding(2) var<storage, read> w8: array<vec4<u64>>;   // w in 64-column panels, 8 floats per element
#else
@group(0) @binding(2) var<storage, read> w8: array<vec4<u64>>;   // w [K, N], 8 floats per element
#endif
@group(0) @binding(3) var<storage, read> bias: array<f32>;       // [N], or a dummy
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

// Rows per workgroup: 8, 16, 24 or 32.
override ROWS: u32 = 32u;
// Every x row starts on an 8-float boundary (x_offset % 8 == 0 and ldx % 8 == 0). When false,
// each row's 8 values are shifted out of two loaded elements (one more load per 8 rows and 29
// selects: a few percent, within this machine's timing noise).
override X_ALIGNED: bool = true;
// K % 8 != 0: the last k block is partial and its missing x and w values are zeroed. The selects
// run in every block; they cost about 5% in single-threaded runs, so K % 8 == 0 gets a pipeline
// without them.
override K_TAIL: bool = false;

fn lo(v: u64) -> f32 { return bitcast<f32>(u32(v & 0xfffffffflu)); }
fn hi(v: u64) -> f32 { return bitcast<f32>(u32(v >> 32u)); }

// The 8 floats of one element (memory order), as two vec4.
fn unpack8(v: vec4<u64>) -> mat2x4<f32> {
    return mat2x4<f32>(vec4(lo(v.x), hi(v.x), lo(v.y), hi(v.y)), vec4(lo(v.z), hi(v.z), lo(v.w), hi(v.w)));
}
#if W == 2

// The 8 halves of one w element (memory order), widened, as two vec4.
fn unpack8h(v: vec4<u32>) -> mat2x4<f32> {
    return mat2x4<f32>(vec4(unpack2x16float(v.x), unpack2x16float(v.y)), vec4(unpack2x16float(v.z), unpack2x16float(v.w)));
}
#endif

// Floats s..s+8 of the 16 in a, b (s < 8), by a binary shifter of selects (swizzles are free:
// each vec4 component is its own SIMD register).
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

// Keep the first `valid` of the 8 values, zero the rest (past the end of K).
fn mask8(v: mat2x4<f32>, valid: u32) -> mat2x4<f32> {
    let z = vec4<f32>();
    return mat2x4<f32>(select(z, v[0], vec4(0u, 1u, 2u, 3u) < vec4(valid)),
                       select(z, v[1], vec4(4u, 5u, 6u, 7u) < vec4(valid)));
}

// 8 values of row `xi` (index of its first float in x) at k = 8 * kb..
fn load_x(xi: u32, kb: u32, valid: u32) -> mat2x4<f32> {
    let e = xi / 8u + kb;
    var v = unpack8(x8[e]);
    if (!X_ALIGNED) {
        v = shift8(v, unpack8(x8[e + 1u]), xi % 8u);
    }
    if (K_TAIL) {
        v = mask8(v, valid);
    }
    return v;
}

// One w row (this lane's 8 columns), zero past the end of K (rows past K are the next panel's
// or lie outside w: the robust-access rules make such reads return zero or some in-bounds
// value, never a fault).
fn load_w(e: u32, live: bool) -> mat2x4<f32> {
#if W == 2
    let v = unpack8h(w8[e]);
#else
    let v = unpack8(w8[e]);
#endif
    if (!K_TAIL) {
        return v;
    }
    let z = vec4<f32>();
    return mat2x4<f32>(select(z, v[0], live), select(z, v[1], live));
}

fn fma8(a: mat2x4<f32>, s: f32, w: mat2x4<f32>) -> mat2x4<f32> {
    return mat2x4<f32>(fma(vec4(s), w[0], a[0]), fma(vec4(s), w[1], a[1]));
}

// One row's 8 accumulators += its 8 x values (xl, xh: k 0-3 and 4-7) times the 8 w rows.
fn row8(a: mat2x4<f32>, xl: vec4<f32>, xh: vec4<f32>, w: array<mat2x4<f32>, 8>) -> mat2x4<f32> {
    var r = fma8(a, xl.x, w[0]);
    r = fma8(r, xl.y, w[1]);
    r = fma8(r, xl.z, w[2]);
    r = fma8(r, xl.w, w[3]);
    r = fma8(r, xh.x, w[4]);
    r = fma8(r, xh.y, w[5]);
    r = fma8(r, xh.z, w[6]);
    return fma8(r, xh.w, w[7]);
}

@compute @workgroup_size(8)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let n8 = p.n / 8u;
    let col8 = wg.x * 8u + lane;        // this lane's columns: 8 * col8 ..
    let row0 = wg.y * ROWS;
#if W != 0
    // Lanes past N read the panel's zero padding (stores are skipped), rows past M the last row:
    // every lane must stay active for the broadcasts.
#else
    // Lanes past N read the last real columns (stores are skipped), rows past M the last row:
    // every lane must stay active for the broadcasts.
    let wcol = min(col8, n8 - 1u);
#endif
    let last = p.m - 1u;
    // Lane j loads row j of each block of 8 rows.
    let xi0 = p.x_offset + min(row0 + lane, last) * p.ldx;
#for r in 1..4
    let xi{{r}} = p.x_offset + min(row0 + {{8 * r}}u + lane, last) * p.ldx;
#endfor

#for i in 0..32
    var a{{i}}: mat2x4<f32>;
#endfor

    let blocks = (p.k + 7u) / 8u;
    for (var kb = 0u; kb < blocks; kb++) {
        let valid = p.k - 8u * kb;      // k values left; only the last block has fewer than 8
#if W != 0
        // Row 8 kb of panel wg.x, this lane's 8 columns; panel rows are 8 elements apart.
        let wi = (wg.x * p.k + 8u * kb) * 8u + lane;
        let w = array<mat2x4<f32>, 8>(
            load_w(wi, true), load_w(wi + 8u, valid > 1u),
            load_w(wi + 16u, valid > 2u), load_w(wi + 24u, valid > 3u),
            load_w(wi + 32u, valid > 4u), load_w(wi + 40u, valid > 5u),
            load_w(wi + 48u, valid > 6u), load_w(wi + 56u, valid > 7u));
#else
        let wi = (8u * kb) * n8 + wcol;
        let w = array<mat2x4<f32>, 8>(
            load_w(wi, true), load_w(wi + n8, valid > 1u),
            load_w(wi + 2u * n8, valid > 2u), load_w(wi + 3u * n8, valid > 3u),
            load_w(wi + 4u * n8, valid > 4u), load_w(wi + 5u * n8, valid > 5u),
            load_w(wi + 6u * n8, valid > 6u), load_w(wi + 7u * n8, valid > 7u));
#endif
        // Rows 8r .. 8r + 7: lane j holds row 8r + j's 8 x values; broadcast them one row at a time.
#for r in 0..4
#if r == 0
        {
#else
        if (ROWS > {{8 * r}}u) {
#endif
            let xv = load_x(xi{{r}}, kb, valid);
            let l = xv[0]; let h = xv[1];
#for j in 0..8
            a{{8 * r + j}} = row8(a{{8 * r + j}}, subgroupBroadcast(l, {{j}}u), subgroupBroadcast(h, {{j}}u), w);
#endfor
        }
#endfor
    }

    if (col8 >= n8) { return; }
    var b = mat2x4<f32>();
    if ((p.flags & {{MATMUL_HAS_BIAS}}u) != 0u) {
        let c = col8 * 8u;
        b = mat2x4<f32>(vec4(bias[c], bias[c + 1u], bias[c + 2u], bias[c + 3u]),
                        vec4(bias[c + 4u], bias[c + 5u], bias[c + 6u], bias[c + 7u]));
    }
    store(row0, col8, a0 + b);
#for i in 1..8
    store(row0 + {{i}}u, col8, a{{i}} + b);
#endfor
#for r in 1..4
    if (ROWS > {{8 * r}}u) {
#for j in 0..8
        store(row0 + {{8 * r + j}}u, col8, a{{8 * r + j}} + b);
#endfor
    }
#endfor
}

// Activation, optional residual add, and the store of one row's 8 outputs (y may have any
// offset and stride, so these are scalar stores; they are a few percent of the time).
fn store(row: u32, col8: u32, acc: mat2x4<f32>) {
    if (row >= p.m) { return; }
    let act = p.flags & {{MATMUL_ACT_MASK}}u;
    var v0 = activate4(acc[0], act);
    var v1 = activate4(acc[1], act);
    let o = p.y_offset + row * p.ldy + col8 * 8u;
    if ((p.flags & {{MATMUL_ACCUMULATE}}u) != 0u) {
        v0 += vec4(y[o], y[o + 1u], y[o + 2u], y[o + 3u]);
        v1 += vec4(y[o + 4u], y[o + 5u], y[o + 6u], y[o + 7u]);
    }
    y[o] = v0.x; y[o + 1u] = v0.y; y[o + 2u] = v0.z; y[o + 3u] = v0.w;
    y[o + 4u] = v1.x; y[o + 5u] = v1.y; y[o + 6u] = v1.z; y[o + 7u] = v1.w;
}
