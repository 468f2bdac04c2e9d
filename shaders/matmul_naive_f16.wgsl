// y[m, n] = act(sum_k x[m, k] * w[k, n] + bias[n]) (+ y[m, n] when accumulating), w stored as f16.
// The reference kernel of f16 weight storage: matmul_naive.wgsl with w read as halves; x, bias, y
// and the accumulation stay f32. One invocation per output element; any M, N, K, offset, stride.
// flags: bits 0-7 activation code, bit 8 has bias, bit 9 accumulate into y (fused residual).
//
// w layout: 64-column panels of halves, two per u32 (low 16 bits = the lower column). Panel
// p = columns 64p .. 64p + 63, stored K rows x 64 halves (128 bytes per row), panel after panel:
// element (k, n) is half ((n / 64) * K + k) * 64 + n % 64. N is padded with zero columns to a
// multiple of 64. unpack2x16float is core WGSL: no shader-f16 feature needed.
struct Params {
    m: u32, n: u32, k: u32, flags: u32,
    x_offset: u32, ldx: u32, y_offset: u32, ldy: u32,
}
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<u32>;      // [K, N] halves in 64-column panels
@group(0) @binding(3) var<storage, read> bias: array<f32>;   // [N], or a dummy
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

fn w_at(k: u32, n: u32) -> f32 {
    let i = ((n / 64u) * p.k + k) * 64u + n % 64u;
    let v = unpack2x16float(w[i >> 1u]);
    return select(v.x, v.y, (i & 1u) != 0u);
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
    if ((p.flags & 0x100u) != 0u) { acc += bias[col]; }
    var v = activate(acc, p.flags & 0xffu);
    let yi = p.y_offset + row * p.ldy + col;
    if ((p.flags & 0x200u) != 0u) { v += y[yi]; }
    y[yi] = v;
}
