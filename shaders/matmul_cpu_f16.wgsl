// y[m, n] = act(sum_k x[m, k] * w[k, n] + bias[n]) (+ y[m, n] when accumulating), for CPU adapters,
// with w stored as f16: matmul_cpu.wgsl with only the w loads changed. x, bias, y and every sum
// stay f32; each half is widened exactly to f32 before its fma.
// flags: bits 0-7 activation code, bit 8 has bias, bit 9 accumulate into y (fused residual).
//
// w layout: 64-column panels of halves, two per u32 (low 16 bits = the lower column). Panel
// p = columns 64p .. 64p + 63, stored K rows x 64 halves (128 bytes per row), panel after panel:
// element (k, n) is half ((n / 64) * K + k) * 64 + n % 64, N padded with zero columns to a
// multiple of 64. A workgroup's 64 columns are its panel, so its w reads are one sequential
// stream (1 KB per k block); a lane's 8 columns of one w row are one vec4<u32>, one load
// instruction exactly as the f32 kernel's vec4<u64>, widened by unpack2x16float (core WGSL, no
// shader-f16 feature). Why panels and not [K, N] rows: with rows, each k row of a workgroup's
// strip is 128 bytes 2 N bytes after the previous one, and on lavapipe (Zen 4, 1 thread) that
// ran at 0.55-0.7x the f32 kernel's speed for weights of 4 MB and more, though it moves half
// the bytes; panels run at 1.15-1.6x on the ViT shapes and 1.9-4.5x at M = 12 (alternating
// runs, one thread; the kernel otherwise the same). f32 weights in the same panels (tried, not
// committed) ran about as fast as these: the gain is the access pattern more than the halving.
// x is still read as vec4<u64> (SHADER_INT64). See matmul_cpu.wgsl for why the kernel looks like
// this; everything but load_w and unpack8h is the same code.
//
// Tile: ROWS rows x 64 columns per workgroup (8 per lane). The host picks ROWS (8, 16, 24 or 32),
// X_ALIGNED and K_TAIL as for matmul_cpu.wgsl, and uses this kernel only when N % 8 == 0 (w rows
// then stores whole 8-column groups) and the adapter has 8-lane subgroups.
struct Params {
    m: u32, n: u32, k: u32, flags: u32,
    x_offset: u32, ldx: u32, y_offset: u32, ldy: u32,
}
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x8: array<vec4<u64>>;   // x, 8 floats per element
@group(0) @binding(2) var<storage, read> w8: array<vec4<u32>>;   // w in 64-column panels, 8 halves per element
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

// The 8 halves of one w element (memory order), widened, as two vec4.
fn unpack8h(v: vec4<u32>) -> mat2x4<f32> {
    return mat2x4<f32>(vec4(unpack2x16float(v.x), unpack2x16float(v.y)), vec4(unpack2x16float(v.z), unpack2x16float(v.w)));
}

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
    let v = unpack8h(w8[e]);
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
    // Lanes past N read the panel's zero padding (stores are skipped), rows past M the last row:
    // every lane must stay active for the broadcasts.
    let last = p.m - 1u;
    // Lane j loads row j of each block of 8 rows.
    let xi0 = p.x_offset + min(row0 + lane, last) * p.ldx;
    let xi1 = p.x_offset + min(row0 + 8u + lane, last) * p.ldx;
    let xi2 = p.x_offset + min(row0 + 16u + lane, last) * p.ldx;
    let xi3 = p.x_offset + min(row0 + 24u + lane, last) * p.ldx;

    var a0: mat2x4<f32>; var a1: mat2x4<f32>; var a2: mat2x4<f32>; var a3: mat2x4<f32>;
    var a4: mat2x4<f32>; var a5: mat2x4<f32>; var a6: mat2x4<f32>; var a7: mat2x4<f32>;
    var a8: mat2x4<f32>; var a9: mat2x4<f32>; var a10: mat2x4<f32>; var a11: mat2x4<f32>;
    var a12: mat2x4<f32>; var a13: mat2x4<f32>; var a14: mat2x4<f32>; var a15: mat2x4<f32>;
    var a16: mat2x4<f32>; var a17: mat2x4<f32>; var a18: mat2x4<f32>; var a19: mat2x4<f32>;
    var a20: mat2x4<f32>; var a21: mat2x4<f32>; var a22: mat2x4<f32>; var a23: mat2x4<f32>;
    var a24: mat2x4<f32>; var a25: mat2x4<f32>; var a26: mat2x4<f32>; var a27: mat2x4<f32>;
    var a28: mat2x4<f32>; var a29: mat2x4<f32>; var a30: mat2x4<f32>; var a31: mat2x4<f32>;

    let blocks = (p.k + 7u) / 8u;
    for (var kb = 0u; kb < blocks; kb++) {
        let valid = p.k - 8u * kb;      // k values left; only the last block has fewer than 8
        // Row 8 kb of panel wg.x, this lane's 8 columns; panel rows are 8 elements apart.
        let wi = (wg.x * p.k + 8u * kb) * 8u + lane;
        let w = array<mat2x4<f32>, 8>(
            load_w(wi, true), load_w(wi + 8u, valid > 1u),
            load_w(wi + 16u, valid > 2u), load_w(wi + 24u, valid > 3u),
            load_w(wi + 32u, valid > 4u), load_w(wi + 40u, valid > 5u),
            load_w(wi + 48u, valid > 6u), load_w(wi + 56u, valid > 7u));
        // Rows 0-7: lane j holds row j's 8 x values; broadcast them one row at a time.
        {
            let xv = load_x(xi0, kb, valid);
            let l = xv[0]; let h = xv[1];
            a0 = row8(a0, subgroupBroadcast(l, 0u), subgroupBroadcast(h, 0u), w);
            a1 = row8(a1, subgroupBroadcast(l, 1u), subgroupBroadcast(h, 1u), w);
            a2 = row8(a2, subgroupBroadcast(l, 2u), subgroupBroadcast(h, 2u), w);
            a3 = row8(a3, subgroupBroadcast(l, 3u), subgroupBroadcast(h, 3u), w);
            a4 = row8(a4, subgroupBroadcast(l, 4u), subgroupBroadcast(h, 4u), w);
            a5 = row8(a5, subgroupBroadcast(l, 5u), subgroupBroadcast(h, 5u), w);
            a6 = row8(a6, subgroupBroadcast(l, 6u), subgroupBroadcast(h, 6u), w);
            a7 = row8(a7, subgroupBroadcast(l, 7u), subgroupBroadcast(h, 7u), w);
        }
        if (ROWS > 8u) {
            let xv = load_x(xi1, kb, valid);
            let l = xv[0]; let h = xv[1];
            a8 = row8(a8, subgroupBroadcast(l, 0u), subgroupBroadcast(h, 0u), w);
            a9 = row8(a9, subgroupBroadcast(l, 1u), subgroupBroadcast(h, 1u), w);
            a10 = row8(a10, subgroupBroadcast(l, 2u), subgroupBroadcast(h, 2u), w);
            a11 = row8(a11, subgroupBroadcast(l, 3u), subgroupBroadcast(h, 3u), w);
            a12 = row8(a12, subgroupBroadcast(l, 4u), subgroupBroadcast(h, 4u), w);
            a13 = row8(a13, subgroupBroadcast(l, 5u), subgroupBroadcast(h, 5u), w);
            a14 = row8(a14, subgroupBroadcast(l, 6u), subgroupBroadcast(h, 6u), w);
            a15 = row8(a15, subgroupBroadcast(l, 7u), subgroupBroadcast(h, 7u), w);
        }
        if (ROWS > 16u) {
            let xv = load_x(xi2, kb, valid);
            let l = xv[0]; let h = xv[1];
            a16 = row8(a16, subgroupBroadcast(l, 0u), subgroupBroadcast(h, 0u), w);
            a17 = row8(a17, subgroupBroadcast(l, 1u), subgroupBroadcast(h, 1u), w);
            a18 = row8(a18, subgroupBroadcast(l, 2u), subgroupBroadcast(h, 2u), w);
            a19 = row8(a19, subgroupBroadcast(l, 3u), subgroupBroadcast(h, 3u), w);
            a20 = row8(a20, subgroupBroadcast(l, 4u), subgroupBroadcast(h, 4u), w);
            a21 = row8(a21, subgroupBroadcast(l, 5u), subgroupBroadcast(h, 5u), w);
            a22 = row8(a22, subgroupBroadcast(l, 6u), subgroupBroadcast(h, 6u), w);
            a23 = row8(a23, subgroupBroadcast(l, 7u), subgroupBroadcast(h, 7u), w);
        }
        if (ROWS > 24u) {
            let xv = load_x(xi3, kb, valid);
            let l = xv[0]; let h = xv[1];
            a24 = row8(a24, subgroupBroadcast(l, 0u), subgroupBroadcast(h, 0u), w);
            a25 = row8(a25, subgroupBroadcast(l, 1u), subgroupBroadcast(h, 1u), w);
            a26 = row8(a26, subgroupBroadcast(l, 2u), subgroupBroadcast(h, 2u), w);
            a27 = row8(a27, subgroupBroadcast(l, 3u), subgroupBroadcast(h, 3u), w);
            a28 = row8(a28, subgroupBroadcast(l, 4u), subgroupBroadcast(h, 4u), w);
            a29 = row8(a29, subgroupBroadcast(l, 5u), subgroupBroadcast(h, 5u), w);
            a30 = row8(a30, subgroupBroadcast(l, 6u), subgroupBroadcast(h, 6u), w);
            a31 = row8(a31, subgroupBroadcast(l, 7u), subgroupBroadcast(h, 7u), w);
        }
    }

    if (col8 >= n8) { return; }
    var b = mat2x4<f32>();
    if ((p.flags & 0x100u) != 0u) {
        let c = col8 * 8u;
        b = mat2x4<f32>(vec4(bias[c], bias[c + 1u], bias[c + 2u], bias[c + 3u]),
                        vec4(bias[c + 4u], bias[c + 5u], bias[c + 6u], bias[c + 7u]));
    }
    store(row0, col8, a0 + b); store(row0 + 1u, col8, a1 + b);
    store(row0 + 2u, col8, a2 + b); store(row0 + 3u, col8, a3 + b);
    store(row0 + 4u, col8, a4 + b); store(row0 + 5u, col8, a5 + b);
    store(row0 + 6u, col8, a6 + b); store(row0 + 7u, col8, a7 + b);
    if (ROWS > 8u) {
        store(row0 + 8u, col8, a8 + b); store(row0 + 9u, col8, a9 + b);
        store(row0 + 10u, col8, a10 + b); store(row0 + 11u, col8, a11 + b);
        store(row0 + 12u, col8, a12 + b); store(row0 + 13u, col8, a13 + b);
        store(row0 + 14u, col8, a14 + b); store(row0 + 15u, col8, a15 + b);
    }
    if (ROWS > 16u) {
        store(row0 + 16u, col8, a16 + b); store(row0 + 17u, col8, a17 + b);
        store(row0 + 18u, col8, a18 + b); store(row0 + 19u, col8, a19 + b);
        store(row0 + 20u, col8, a20 + b); store(row0 + 21u, col8, a21 + b);
        store(row0 + 22u, col8, a22 + b); store(row0 + 23u, col8, a23 + b);
    }
    if (ROWS > 24u) {
        store(row0 + 24u, col8, a24 + b); store(row0 + 25u, col8, a25 + b);
        store(row0 + 26u, col8, a26 + b); store(row0 + 27u, col8, a27 + b);
        store(row0 + 28u, col8, a28 + b); store(row0 + 29u, col8, a29 + b);
        store(row0 + 30u, col8, a30 + b); store(row0 + 31u, col8, a31 + b);
    }
}

// Activation, optional residual add, and the store of one row's 8 outputs (y may have any
// offset and stride, so these are scalar stores; they are a few percent of the time).
fn store(row: u32, col8: u32, acc: mat2x4<f32>) {
    if (row >= p.m) { return; }
    let act = p.flags & 0xffu;
    var v0 = activate4(acc[0], act);
    var v1 = activate4(acc[1], act);
    let o = p.y_offset + row * p.ldy + col8 * 8u;
    if ((p.flags & 0x200u) != 0u) {
        v0 += vec4(y[o], y[o + 1u], y[o + 2u], y[o + 3u]);
        v1 += vec4(y[o + 4u], y[o + 5u], y[o + 6u], y[o + 7u]);
    }
    y[o] = v0.x; y[o + 1u] = v0.y; y[o + 2u] = v0.z; y[o + 3u] = v0.w;
    y[o + 4u] = v1.x; y[o + 5u] = v1.y; y[o + 6u] = v1.z; y[o + 7u] = v1.w;
}
