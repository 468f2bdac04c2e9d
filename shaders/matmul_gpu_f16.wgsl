// y[m, n] = act(sum_k x[m, k] * w[k, n] + bias[n]) (+ y[m, n] when accumulating), for GPUs, with w
// stored as f16: matmul_gpu.wgsl (same tiles, same semantics: any M, N, K, offset and stride)
// with w read as halves and widened to f32 when staged; x, bias, y and every sum stay f32.
// flags: bits 0-7 activation code, bit 8 has bias, bit 9 accumulate into y (fused residual).
//
// w layout: 64-column panels of halves, two per u32 (low 16 bits = the lower column). Panel
// p = columns 64p .. 64p + 63, stored K rows x 64 halves (128 bytes per row), panel after panel:
// element (k, n) is half ((n / 64) * K + k) * 64 + n % 64. N is padded with zero columns to a
// multiple of 64, the tile width, so a tile's 64 columns of a k row are 32 consecutive u32 (128
// bytes) and each invocation stages 2 u32 (4 values) per stage. unpack2x16float is core WGSL: no shader-f16 feature needed.
struct Params {
    m: u32, n: u32, k: u32, flags: u32,
    x_offset: u32, ldx: u32, y_offset: u32, ldy: u32,
}
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<u32>;      // [K, N] halves in 64-column panels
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

    let act = p.flags & 0xffu;
    for (var i = 0u; i < 4u; i++) {
        let row = row0 + ty + 16u * i;
        if (row >= p.m) { continue; }
        for (var j = 0u; j < 4u; j++) {
            let col = col0 + tx * 4u + j;
            if (col >= p.n) { continue; }
            var v = acc[i][j];
            if ((p.flags & 0x100u) != 0u) { v += bias[col]; }
            v = activate(v, act);
            let yi = p.y_offset + row * p.ldy + col;
            if ((p.flags & 0x200u) != 0u) { v += y[yi]; }
            y[yi] = v;
        }
    }
}
