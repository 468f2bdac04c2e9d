// y[m, n] = act(sum_k x[m, k] * w[k, n] + bias[n]) (+ y[m, n] when accumulating), for CPU adapters.
// flags: bits 0-7 activation code, bit 8 has bias, bit 9 accumulate into y (fused residual).
//
// Why it looks like this (measured on lavapipe, Mesa 22.3 + LLVM 15, 8 lanes per SIMD vector):
// - A storage-buffer load whose offset is not a constant becomes a loop over the 8 lanes with a
//   bounds check and a branch per component, about 30 instructions per lane whatever the
//   component's width. Loads cost far more than arithmetic, so the kernel is built to need as few
//   load *instructions* as possible, not as few bytes.
// - A load of vec4<u64> moves 8 floats (or 16 halves) per lane for the price of 4 components: x
//   and w are read through array<vec4<u64>> views and unpacked with bitcasts (needs SHADER_INT64).
// - Every x value is needed by all lanes (they own different columns of the same rows), so lane j
//   loads row j of each block of 8 rows and subgroupBroadcast hands it to the others; with a
//   constant lane index that is one register shuffle. One workgroup is one subgroup of 8.
// - No workgroup memory and no barriers: a barrier switches coroutines in lavapipe.
// - lavapipe has no fused multiply-add (NIR splits every fma into a multiply and an add), so the
//   arithmetic ceiling is one multiply-add per lane per cycle; the loads, broadcasts and spills
//   around it are what a tile shape can save.
// - Each lane keeps ROWS x CPL accumulators and the K loop takes 8 k per iteration. Everything is
//   unrolled (by #for at build time): NIR does not unroll loops over the accumulator arrays, and
//   indexing them dynamically puts them in memory (15x slower).
//
// Two tile shapes, one text (CPL, columns per lane):
// - `matmul_cpu*` (CPL 8): up to 32 rows x 64 columns per workgroup, for tall products. Measured
//   alternatives at 256x1024x4096 (f32 panels, CPU time): 16 or 24 rows 8-14% slower, 64 rows
//   14% slower, 16 columns per lane (32 rows) 10% slower; loading the next block's w or x one
//   iteration early changed nothing (the loads are not waiting on memory, they are instructions).
// - `matmul_cpu_gemv*` (CPL 16): up to 32 rows x 128 columns, for products of at most 32 rows
//   (the decoder's tokens, the LSTM, the heads): with few rows a weight's cost is its load, not
//   its multiply-adds, so a lane loads as many weights per instruction as it can (16 halves or 8
//   floats per vec4<u64>). 10x2048x8192, CPU time: f16 panels 25.6 ms with CPL 8 and ROWS 16,
//   14.4 ms with this shape; f32 51 ms with CPL 8 on [K, N] rows, 18.8 ms on panels.
// ROWS is any count from 1 to 32; rows past it are compiled out and, in a partial block of 8
// rows, only the lanes whose rows exist load x. The host uses 32 for whole blocks and, for the
// rest and the row-vector shape, the exact count up to 16, a multiple of 4 above: every ROWS is
// a pipeline of its own, while a padded row costs as much arithmetic as a real one.
// MAX_ROWS (8, 16 or 32; the `_r8`, `_r16`, `_r32` variants, `RowClass` in `ops::matmul`) is how
// many rows the text is unrolled for: the host takes the smallest that holds ROWS. lavapipe's
// compile time follows the text, not ROWS, and its LLVM half grows about with the square of the
// accumulators (first dispatch on an empty shader cache: 13-24 s for a 32-row row-vector
// pipeline, 0.7-1 s for an 8-row one), so products of at most 2^16 weights run in 8-row blocks
// with one pipeline (`cpu_tiles::SMALL_WEIGHTS`; docs/kernels.md, "What a CPU pipeline costs to
// compile"). `RUST_LOG=robouniview=debug robouniview bench --model tiny` logs every pipeline's
// creation and first dispatch.
// The K loop has no masks: a last partial block of k (K % 8 != 0) is a second copy of the body
// after the loop (K_TAIL), which zeroes the missing x and w values.
//
// Weight layouts (W): 0 f32 [K, N] rows (weights other kernels write; needs N % 8 == 0); 1 f32 in
// 64-column panels; 2 f16 in the same panels (see `ops::matmul::f32_panels` and `f16_panels`):
// panel p = columns 64p .. 64p + 63, stored K rows x 64 values, panel after panel: element (k, n)
// is value ((n / 64) * K + k) * 64 + n % 64, N padded with zero columns to a multiple of 64; f16
// holds two halves per u32 (low 16 bits = the lower column), widened by unpack2x16float (core
// WGSL, no shader-f16 feature), every sum f32. A workgroup's 64 columns (CPL 8) are one panel and
// its 128 (CPL 16) two, lanes 0-3 in the first and 4-7 in the second: its w reads are sequential
// streams. Columns past N read the zero padding, or (a missing last panel) the panel before it,
// and are never stored. Why panels and not [K, N] rows: with rows each k row of a workgroup's
// strip is 2 N or 4 N bytes after the previous one; on lavapipe f16 rows ran at 0.55-0.7x the
// speed of f32 rows for weights of 4 MB and more though they move half the bytes, f16 panels at
// 1.15-1.6x on the ViT shapes and 1.9-4.5x at M = 12; f32 panels run 1.4x (256x1024x4096) to
// 2.7x (10x2048x8192) as fast as f32 rows: the gain is the access pattern more than the halving.
// W 3 (`matmul_cpu_texture`, `matmul_cpu_gemv_texture`; WeightStorage::F32Texture*): the f32
// panels' bytes in a read-only storage texture, rows of TEXTURE_WIDTH rgba32float texels, a
// lane's 8 floats two texels: a texel load costs about half a vec4<u64> storage load here
// (sampled textures cost as much as storage loads), 1.15-1.27x faster on the ViT shapes, 1.3-1.8x
// on the decoder's row-vector shapes. W 4 (`*_f16_texture`, WeightStorage::F16Texture*): the f16
// panels' bytes as rgba32uint texels, 8 halves a texel; within noise of W 2 on the decoder's
// shapes (a vec4<u64> already moves 16 halves per load), 1.1x on the tall ones.
// XT 1 (`*_xtex`, tiles only): x is read from a read-only rgba32float storage texture that holds a
// copy of the x buffer's floats from the product's first element on (rows of TEXTURE_WIDTH
// texels; the host copies them with copy_buffer_to_texture just before the dispatch), for the
// same reason as the weights: a row's 8 values are two texel loads instead of one vec4<u64>
// storage load, which costs about twice as much. x_offset counts from the start of the copy. The
// host picks it only for aligned x (X_ALIGNED), which it then ignores.
// LSTM 1 (`matmul_cpu_gemv_lstm*`, one row): an LSTM's recurrent product with the cell step in
// its epilogue (`ops::matmul::matmul_lstm`). The gates (y += h_prev W_hh, y holding W_ih x + b)
// are stored as always, for the non-finite guard, and each lane then steps the 4 units whose
// gates its 16 columns hold (the host interleaves the gates at load: column 4 u + q is gate q of
// unit u): c[u] in place, h[h_offset + u]. One dispatch per position instead of two.
#variant matmul_cpu_r{MAX_ROWS} FAMILY=cpu_tiles CPL=8 W=0 XT=0 LSTM=0 MAX_ROWS=8|16|32
#variant matmul_cpu_panels_r{MAX_ROWS} FAMILY=cpu_tiles CPL=8 W=1 XT=0 LSTM=0 MAX_ROWS=8|16|32
#variant matmul_cpu_f16_r{MAX_ROWS} FAMILY=cpu_tiles CPL=8 W=2 XT=0 LSTM=0 MAX_ROWS=8|16|32
#variant matmul_cpu_texture_r{MAX_ROWS} FAMILY=cpu_tiles CPL=8 W=3 XT=0 LSTM=0 MAX_ROWS=8|16|32
#variant matmul_cpu_gemv_r{MAX_ROWS} FAMILY=cpu_gemv CPL=16 W=0 XT=0 LSTM=0 MAX_ROWS=8|16|32
#variant matmul_cpu_gemv_panels_r{MAX_ROWS} FAMILY=cpu_gemv CPL=16 W=1 XT=0 LSTM=0 MAX_ROWS=8|16|32
#variant matmul_cpu_gemv_f16_r{MAX_ROWS} FAMILY=cpu_gemv CPL=16 W=2 XT=0 LSTM=0 MAX_ROWS=8|16|32
#variant matmul_cpu_f16_texture_r{MAX_ROWS} FAMILY=cpu_tiles CPL=8 W=4 XT=0 LSTM=0 MAX_ROWS=8|16|32
#variant matmul_cpu_gemv_texture_r{MAX_ROWS} FAMILY=cpu_gemv CPL=16 W=3 XT=0 LSTM=0 MAX_ROWS=8|16|32
#variant matmul_cpu_gemv_f16_texture_r{MAX_ROWS} FAMILY=cpu_gemv CPL=16 W=4 XT=0 LSTM=0 MAX_ROWS=8|16|32
#variant matmul_cpu_f16_xtex_r{MAX_ROWS} FAMILY=cpu_tiles CPL=8 W=2 XT=1 LSTM=0 MAX_ROWS=8|16|32
#variant matmul_cpu_texture_xtex_r{MAX_ROWS} FAMILY=cpu_tiles CPL=8 W=3 XT=1 LSTM=0 MAX_ROWS=8|16|32
#variant matmul_cpu_f16_texture_xtex_r{MAX_ROWS} FAMILY=cpu_tiles CPL=8 W=4 XT=1 LSTM=0 MAX_ROWS=8|16|32
#variant matmul_cpu_gemv_lstm_panels_r{MAX_ROWS} FAMILY=cpu_gemv CPL=16 W=1 XT=0 LSTM=1 MAX_ROWS=8|16|32
#variant matmul_cpu_gemv_lstm_f16_r{MAX_ROWS} FAMILY=cpu_gemv CPL=16 W=2 XT=0 LSTM=1 MAX_ROWS=8|16|32
#variant matmul_cpu_gemv_lstm_texture_r{MAX_ROWS} FAMILY=cpu_gemv CPL=16 W=3 XT=0 LSTM=1 MAX_ROWS=8|16|32
#variant matmul_cpu_gemv_lstm_f16_texture_r{MAX_ROWS} FAMILY=cpu_gemv CPL=16 W=4 XT=0 LSTM=1 MAX_ROWS=8|16|32
#define NV CPL / 4
// f16 panels, from a buffer (W 2) or a texture (W 4): the same element indexing.
#define HALVES W == 2 || W == 4
#include "common/activation.wgsl"
#params MatmulParams
@group(0) @binding(0) var<uniform> p: Params;
#if XT
@group(0) @binding(1) var xt: texture_storage_2d<rgba32float, read>;   // x, 4 floats per texel
#elif LSTM
// read_write: x is the previous position's h, in the buffer this kernel writes h into (another row).
@group(0) @binding(1) var<storage, read_write> x8: array<vec4<u64>>;   // x, 8 floats per element
#else
@group(0) @binding(1) var<storage, read> x8: array<vec4<u64>>;   // x, 8 floats per element
#endif
#if W == 2 && CPL == 8
@group(0) @binding(2) var<storage, read> w8: array<vec4<u32>>;   // w in 64-column panels, 8 halves per element
#elif W == 2
@group(0) @binding(2) var<storage, read> w8: array<vec4<u64>>;   // w in 64-column panels, 16 halves per element
#elif W == 3
@group(0) @binding(2) var wt: texture_storage_2d<rgba32float, read>;   // w in 64-column panels, 4 floats per texel
#elif W == 4
@group(0) @binding(2) var wt: texture_storage_2d<rgba32uint, read>;    // w in 64-column panels, 8 halves per texel
#elif W == 1
@group(0) @binding(2) var<storage, read> w8: array<vec4<u64>>;   // w in 64-column panels, 8 floats per element
#else
@group(0) @binding(2) var<storage, read> w8: array<vec4<u64>>;   // w [K, N], 8 floats per element
#endif
@group(0) @binding(3) var<storage, read> bias: array<f32>;       // [N], or a dummy
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
#if LSTM
@group(0) @binding(5) var<storage, read_write> cell: array<f32>;   // [N / 4]: c, updated in place
@group(0) @binding(6) var<storage, read_write> hout: array<f32>;   // h, written at p.h_offset
#include "common/lstm.wgsl"
#endif

// Rows per workgroup: 1 to MAX_ROWS.
override ROWS: u32 = {{MAX_ROWS}}u;
// Every x row starts on an 8-float boundary (x_offset % 8 == 0 and ldx % 8 == 0). When false,
// each row's 8 values are shifted out of two loaded elements (one more load per 8 rows and 29
// selects: a few percent).
override X_ALIGNED: bool = true;
// K % 8 != 0: one more, masked, block of k after the loop.
override K_TAIL: bool = false;

fn lo(v: u64) -> f32 { return bitcast<f32>(u32(v & 0xfffffffflu)); }
fn hi(v: u64) -> f32 { return bitcast<f32>(u32(v >> 32u)); }

// The 8 floats of one element (memory order), as two vec4.
fn unpack8(v: vec4<u64>) -> mat2x4<f32> {
    return mat2x4<f32>(vec4(lo(v.x), hi(v.x), lo(v.y), hi(v.y)), vec4(lo(v.z), hi(v.z), lo(v.w), hi(v.w)));
}
#if HALVES && CPL == 16

// The 4 halves of a u64 (memory order), widened.
fn unpack4h(v: u64) -> vec4<f32> {
    return vec4(unpack2x16float(u32(v & 0xfffffffflu)), unpack2x16float(u32(v >> 32u)));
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

// 8 values of the row whose first float is x[xi], at k = 8 kb ..
fn load_x(xi: u32, kb: u32) -> mat2x4<f32> {
    let e = xi / 8u + kb;
#if XT
    // Element e is texels 2e and 2e + 1, in one row (the width is even).
    let c = texel(2u * e);
    return mat2x4<f32>(textureLoad(xt, c), textureLoad(xt, c + vec2<i32>(1, 0)));
#else
    var v = unpack8(x8[e]);
    if (!X_ALIGNED) {
        v = shift8(v, unpack8(x8[e + 1u]), xi % 8u);
    }
    return v;
#endif
}

// Keep the first `valid` of the 8 values, zero the rest (past the end of K).
fn mask8(v: mat2x4<f32>, valid: u32) -> mat2x4<f32> {
    let z = vec4<f32>();
    return mat2x4<f32>(select(z, v[0], vec4(0u, 1u, 2u, 3u) < vec4(valid)),
                       select(z, v[1], vec4(4u, 5u, 6u, 7u) < vec4(valid)));
}

#if W >= 3 || XT

// Texel t of a weight or x texture (rows of TEXTURE_WIDTH texels).
fn texel(t: u32) -> vec2<i32> {
    return vec2<i32>(i32(t % {{TEXTURE_WIDTH}}u), i32(t / {{TEXTURE_WIDTH}}u));
}
#endif

// This lane's CPL weights of one k row, from element e (and e2: the second 8 of 16 f32).
#if W == 2 && CPL == 8
fn load_w(e: u32) -> array<vec4<f32>, 2> {
    let v = w8[e];
    return array<vec4<f32>, 2>(vec4(unpack2x16float(v.x), unpack2x16float(v.y)), vec4(unpack2x16float(v.z), unpack2x16float(v.w)));
}
#elif W == 2
fn load_w(e: u32) -> array<vec4<f32>, 4> {
    let v = w8[e];
    return array<vec4<f32>, 4>(unpack4h(v.x), unpack4h(v.y), unpack4h(v.z), unpack4h(v.w));
}
#elif W == 4 && CPL == 8
fn load_w(e: u32) -> array<vec4<f32>, 2> {
    // Element e (8 halves) is texel e.
    let v = textureLoad(wt, texel(e));
    return array<vec4<f32>, 2>(vec4(unpack2x16float(v.x), unpack2x16float(v.y)), vec4(unpack2x16float(v.z), unpack2x16float(v.w)));
}
#elif W == 4
fn load_w(e: u32) -> array<vec4<f32>, 4> {
    // Element e (16 halves) is texels 2e and 2e + 1, in one row (the width is even).
    let c = texel(2u * e);
    let a = textureLoad(wt, c);
    let b = textureLoad(wt, c + vec2<i32>(1, 0));
    return array<vec4<f32>, 4>(vec4(unpack2x16float(a.x), unpack2x16float(a.y)), vec4(unpack2x16float(a.z), unpack2x16float(a.w)),
                               vec4(unpack2x16float(b.x), unpack2x16float(b.y)), vec4(unpack2x16float(b.z), unpack2x16float(b.w)));
}
#elif W == 3 && CPL == 8
fn load_w(e: u32) -> array<vec4<f32>, 2> {
    // Element e is texels 2e and 2e + 1, in one row (the width is even).
    let c = texel(2u * e);
    return array<vec4<f32>, 2>(textureLoad(wt, c), textureLoad(wt, c + vec2<i32>(1, 0)));
}
#elif W == 3
fn load_w(e: u32, e2: u32) -> array<vec4<f32>, 4> {
    // Elements e and e2 = e + 1 (e even) are texels 2e .. 2e + 3, in one row (the width is a
    // multiple of 4).
    let c = texel(2u * e);
    return array<vec4<f32>, 4>(textureLoad(wt, c), textureLoad(wt, c + vec2<i32>(1, 0)),
                               textureLoad(wt, c + vec2<i32>(2, 0)), textureLoad(wt, c + vec2<i32>(3, 0)));
}
#elif CPL == 8
fn load_w(e: u32) -> array<vec4<f32>, 2> {
    let a = unpack8(w8[e]);
    return array<vec4<f32>, 2>(a[0], a[1]);
}
#else
fn load_w(e: u32, e2: u32) -> array<vec4<f32>, 4> {
    let a = unpack8(w8[e]);
    let b = unpack8(w8[e2]);
    return array<vec4<f32>, 4>(a[0], a[1], b[0], b[1]);
}
#endif

// Zero a k row past the end of K (panel rows past K are the next panel's; rows past the end of w
// read zero or some in-bounds value under the robust-access rules, never a fault).
fn live_w(w: array<vec4<f32>, {{NV}}>, live: bool) -> array<vec4<f32>, {{NV}}> {
    let z = vec4<f32>();
    return array<vec4<f32>, {{NV}}>(
#for v in 0..NV
        select(z, w[{{v}}], live),
#endfor
    );
}

// a + s * w for one row's CPL accumulators.
fn fma_row(a: array<vec4<f32>, {{NV}}>, s: f32, w: array<vec4<f32>, {{NV}}>) -> array<vec4<f32>, {{NV}}> {
    let v = vec4(s);
    return array<vec4<f32>, {{NV}}>(
#for v in 0..NV
        fma(v, w[{{v}}], a[{{v}}]),
#endfor
    );
}

@compute @workgroup_size(8)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let col0 = wg.x * {{8 * CPL}}u + lane * {{CPL}}u;   // this lane's columns: col0 .. col0 + CPL - 1
#if W == 0
    // Lanes past N read the last real columns (stores are skipped).
    let n8 = p.n / 8u;
    let c8a = min(col0 / 8u, n8 - 1u);
#if CPL == 16
    let c8b = min(col0 / 8u + 1u, n8 - 1u);
#endif
#else
    // Panel rows are 8 elements apart (64 floats, or 64 halves as vec4<u32>), or 4 (64 halves as
    // vec4<u64>).
    let panel = min(col0 / 64u, (p.n + 63u) / 64u - 1u);
#if HALVES && CPL == 16
    let wbase = panel * p.k * 4u + lane % 4u;
#elif CPL == 16
    let wbase = panel * p.k * 8u + 2u * (lane % 4u);
#else
    let wbase = panel * p.k * 8u + lane;
#endif
#endif
    let row0 = wg.y * ROWS;
    // Lane j loads x row j of each block of 8 rows (rows past M read the last row and are never
    // stored; every lane must stay active for the broadcasts).
    let last = p.m - 1u;
#for b in 0..MAX_ROWS / 8
    let xi{{b}} = p.x_offset + min(row0 + {{8 * b}}u + lane, last) * p.ldx;
#endfor

#for r in 0..MAX_ROWS
    var a{{r}}: array<vec4<f32>, {{NV}}>;
#endfor

    let full = p.k / 8u;
#for t in 0..2
#if t == 0
    for (var kb = 0u; kb < full; kb++) {
#else

    // The last k % 8 values (none where K_TAIL serves every K: small products, one pipeline).
    if (K_TAIL && p.k % 8u != 0u) {
        let kb = full;
        let valid = p.k % 8u;
#endif
        let k0 = 8u * kb;
#for j in 0..8
#if W == 0 && CPL == 16
        var w{{j}} = load_w((k0 + {{j}}u) * n8 + c8a, (k0 + {{j}}u) * n8 + c8b);
#elif W == 0
        var w{{j}} = load_w((k0 + {{j}}u) * n8 + c8a);
#elif HALVES && CPL == 16
        var w{{j}} = load_w(wbase + (k0 + {{j}}u) * 4u);
#elif CPL == 16
        var w{{j}} = load_w(wbase + (k0 + {{j}}u) * 8u, wbase + (k0 + {{j}}u) * 8u + 1u);
#else
        var w{{j}} = load_w(wbase + (k0 + {{j}}u) * 8u);
#endif
#if t == 1 && j > 0
        w{{j}} = live_w(w{{j}}, {{j}}u < valid);
#endif
#endfor
#for b in 0..MAX_ROWS / 8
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
                var r = fma_row(a{{8 * b + j}}, l.x, w0);
                r = fma_row(r, l.y, w1);
                r = fma_row(r, l.z, w2);
                r = fma_row(r, l.w, w3);
                r = fma_row(r, h.x, w4);
                r = fma_row(r, h.y, w5);
                r = fma_row(r, h.z, w6);
                a{{8 * b + j}} = fma_row(r, h.w, w7);
            }
#endfor
        }
#endfor
    }
#endfor

    var bv = array<vec4<f32>, {{NV}}>();
    if ((p.flags & {{MATMUL_HAS_BIAS}}u) != 0u) {
#for v in 0..NV
        bv[{{v}}] = vec4(bias_at(col0 + {{4 * v}}u), bias_at(col0 + {{4 * v + 1}}u), bias_at(col0 + {{4 * v + 2}}u), bias_at(col0 + {{4 * v + 3}}u));
#endfor
    }
    // The epilogue is a loop over the rows, with a count NIR cannot unroll: store's activation
    // code is then inlined once instead of once per row, which was 85 % of the compile time on
    // lavapipe (32-row text: 2.0 s -> 0.14 s to create the pipeline). Row r is picked by selects,
    // not an indexed array (lavapipe indexes one lane by lane, and LLVM took 5x longer on it).
    let rows = min(ROWS, p.m - min(row0, p.m));
    for (var r = 0u; r < rows; r++) {
        var v = a0;
#for r in 1..MAX_ROWS
        if (ROWS > {{r}}u) {
#for v in 0..NV
            v[{{v}}] = select(v[{{v}}], a{{r}}[{{v}}], r == {{r}}u);
#endfor
        }
#endfor
        store(row0 + r, col0, v, bv);
    }
}

// bias[c], 0 past N.
fn bias_at(c: u32) -> f32 {
    return select(0.0, bias[min(c, p.n - 1u)], c < p.n);
}

// Bias, activation, optional residual add and the stores of one row's CPL outputs (y may have any
// offset and stride, and N need not be a multiple of CPL: scalar stores, each checked; they are a
// few percent of the time).
fn store(row: u32, col0: u32, acc: array<vec4<f32>, {{NV}}>, bv: array<vec4<f32>, {{NV}}>) {
    if (row >= p.m) { return; }
    let act = p.flags & {{MATMUL_ACT_MASK}}u;
    let add = (p.flags & {{MATMUL_ACCUMULATE}}u) != 0u;
    let o = p.y_offset + row * p.ldy + col0;
#for v in 0..NV
    let v{{v}} = activate4(acc[{{v}}] + bv[{{v}}], act);
#if LSTM
    var g{{v}} = v{{v}};
#endif
#for e in 0..4
    if (col0 + {{4 * v + e}}u < p.n) {
        var s = v{{v}}[{{e}}];
        if (add) { s += y[o + {{4 * v + e}}u]; }
        y[o + {{4 * v + e}}u] = s;
#if LSTM
        g{{v}}[{{e}}] = s;
#endif
    }
#endfor
#if LSTM
    // Unit (col0 + 4v) / 4: its four gates are this vec4 (N = 4 hidden, col0 % 16 == 0).
    if (col0 + {{4 * v + 3}}u < p.n) {
        let u = (col0 + {{4 * v}}u) / 4u;
        lstm_step(u, g{{v}}, cell[u]);
    }
#endif
#endfor
}
