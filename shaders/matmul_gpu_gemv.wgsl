// y[m, n] = act(sum_k x[m, k] * w[k, n] + bias[n]) (+ y[m, n] when accumulating), for GPUs and
// products of at most 32 rows (the decoder's tokens, the LSTM, the heads), where the weights'
// bytes are the cost: every weight is read once and multiplied into all ROWS rows.
// flags: bits 0-7 activation code, bit 8 has bias, bit 9 accumulate into y (fused residual).
//
// One subgroup computes 4 columns: its lanes split K (lane l takes k = l, l + S, l + 2 S, ...,
// S the subgroup size), each keeps ROWS vec4 partial sums, and subgroupAdd reduces them; lane 0
// stores. A workgroup of 64 invocations holds 64 / S subgroups, each on its own 4 columns
// (`subgroup_id`), so the host dispatches enough workgroups for the largest subgroup size the
// adapter reports and subgroups past N only skip their stores. Neighbouring subgroups read
// neighbouring 16 bytes of the same weight rows. Any M (blocks of ROWS rows, workgroup y), N, K,
// x/y offset and stride. ROWS is 1 to 32 (the host uses the exact count up to 16, a multiple of 4 above).
//
// Weight layouts (W): 0 f32 [K, N] rows (scalar loads, each column checked); 1 f32 in 64-column
// panels; 2 f16 in the same panels, widened to f32 (panels: element (k, n) at
// ((n / 64) * K + k) * 64 + n % 64, N padded with zero columns to a multiple of 64).
// LSTM 1 (`matmul_gpu_gemv_lstm*`, one row): an LSTM's recurrent product with the cell step in
// its epilogue (`ops::matmul::matmul_lstm`): a subgroup's 4 columns are one unit's gates (the
// host interleaves them at load), so after storing them lane 0 steps that unit: c[u] in place,
// h[h_offset + u].
#variant matmul_gpu_gemv FAMILY=gpu_gemv W=0 LSTM=0
#variant matmul_gpu_gemv_panels FAMILY=gpu_gemv W=1 LSTM=0
#variant matmul_gpu_gemv_f16 FAMILY=gpu_gemv W=2 LSTM=0
#variant matmul_gpu_gemv_lstm_panels FAMILY=gpu_gemv W=1 LSTM=1
#variant matmul_gpu_gemv_lstm_f16 FAMILY=gpu_gemv W=2 LSTM=1
#include "common/activation.wgsl"
#params MatmulParams
@group(0) @binding(0) var<uniform> p: Params;
#if LSTM
// read_write: x is the previous position's h, in the buffer this kernel writes h into (another row).
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
#else
@group(0) @binding(1) var<storage, read> x: array<f32>;
#endif
#if W == 2
@group(0) @binding(2) var<storage, read> w: array<vec2<u32>>;   // 4 halves per element, 64-column panels
#elif W == 1
@group(0) @binding(2) var<storage, read> w: array<vec4<f32>>;   // 4 floats per element, 64-column panels
#else
@group(0) @binding(2) var<storage, read> w: array<f32>;         // [K, N]
#endif
@group(0) @binding(3) var<storage, read> bias: array<f32>;      // [N], or a dummy
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
#if LSTM
@group(0) @binding(5) var<storage, read_write> cell: array<f32>;   // [N / 4]: c, updated in place
@group(0) @binding(6) var<storage, read_write> hout: array<f32>;   // h, written at p.h_offset
#include "common/lstm.wgsl"
#endif

// Rows per workgroup: 1 to 32.
override ROWS: u32 = 32u;

// Columns 4 c .. 4 c + 3 of weight row k (c < ceil(N / 4); zero past N).
fn load_w(k: u32, c: u32) -> vec4<f32> {
#if W == 0
    var v = vec4<f32>();
    let o = k * p.n + 4u * c;
    for (var j = 0u; j < 4u; j++) {
        if (4u * c + j < p.n) { v[j] = w[o + j]; }
    }
    return v;
#else
    let e = ((c / 16u) * p.k + k) * 16u + c % 16u;
#if W == 2
    let h = w[e];
    return vec4(unpack2x16float(h.x), unpack2x16float(h.y));
#else
    return w[e];
#endif
#endif
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(subgroup_invocation_id) lane: u32,
        @builtin(subgroup_size) lanes: u32,
        @builtin(subgroup_id) sg: u32,
        @builtin(num_subgroups) subgroups: u32) {
    let chunks = (p.n + 3u) / 4u;
    let c = wg.x * subgroups + sg;          // this subgroup's 4 columns: 4 c ..
    let cl = min(c, chunks - 1u);           // subgroups past N read the last columns, store nothing
    let row0 = wg.y * ROWS;
    let last = p.m - 1u;
#for r in 0..32
    var a{{r}} = vec4<f32>();
    let x{{r}} = p.x_offset + min(row0 + {{r}}u, last) * p.ldx;
#endfor
    for (var k = lane; k < p.k; k += lanes) {
        let wv = load_w(k, cl);
#for r in 0..32
        if (ROWS > {{r}}u) { a{{r}} = fma(vec4(x[x{{r}} + k]), wv, a{{r}}); }
#endfor
    }

    let act = p.flags & {{MATMUL_ACT_MASK}}u;
    var b = vec4<f32>();
    if ((p.flags & {{MATMUL_HAS_BIAS}}u) != 0u) {
        for (var j = 0u; j < 4u; j++) { b[j] = bias[min(4u * cl + j, p.n - 1u)]; }
    }
#for r in 0..32
    var s{{r}} = vec4<f32>();
    if (ROWS > {{r}}u) { s{{r}} = subgroupAdd(a{{r}}); }
#endfor
    // The activation and the stores in a loop whose count comes from the uniform: their code is
    // inlined once instead of once per row (the activation's switch is most of a pipeline's
    // compile otherwise; see docs/kernels.md, "What a CPU pipeline costs to compile"). Row r is
    // picked by selects, not from an indexed array (lavapipe indexes one lane by lane).
    if (lane == 0u && c < chunks) {
        let rows = min(ROWS, p.m - min(row0, p.m));
        for (var r = 0u; r < rows; r++) {
            var s = s0;
#for r in 1..32
            if (ROWS > {{r}}u) { s = select(s, s{{r}}, r == {{r}}u); }
#endfor
            store(row0 + r, 4u * c, activate4(s + b, act));
        }
    }
}

// One row's 4 outputs from column c0 (each checked against N), with the residual add.
fn store(row: u32, c0: u32, v: vec4<f32>) {
    if (row >= p.m) { return; }
    let o = p.y_offset + row * p.ldy + c0;
#if LSTM
    var g = v;
#endif
    for (var j = 0u; j < 4u; j++) {
        if (c0 + j < p.n) {
            var s = v[j];
            if ((p.flags & {{MATMUL_ACCUMULATE}}u) != 0u) { s += y[o + j]; }
            y[o + j] = s;
#if LSTM
            g[j] = s;
#endif
        }
    }
#if LSTM
    // Unit c0 / 4: its four gates are these columns (N = 4 hidden).
    if (c0 + 3u < p.n) {
        lstm_step(c0 / 4u, g, cell[c0 / 4u]);
    }
#endif
}
