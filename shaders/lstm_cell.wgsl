// One LSTM cell step for all hidden units: c = f * c_prev + i * g, h = o * tanh(c)
// (`common/lstm.wgsl`). The gates row already holds W_ih x_t + W_hh h_{t-1} + b_ih + b_hh, its
// four gates per unit side by side (unit u's i, f, g, o at 4 u .. 4 u + 3: the host interleaves
// them at load). flags bit 0: c_prev is zero (the first step of a run from a zero state). The
// matmul's `LSTM` variants run the same step in the recurrent product's epilogue; this kernel is
// for the first position (no recurrent product) and products those variants do not take.
#include "common/lstm.wgsl"
#params LstmCellParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> gates: array<f32>;
@group(0) @binding(2) var<storage, read_write> cell: array<f32>;  // c, [hidden], updated in place
@group(0) @binding(3) var<storage, read_write> hout: array<f32>;  // h, the row at h_offset

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let j = gid.x;
    if (j >= p.hidden) { return; }
    let g0 = p.gates_offset + 4u * j;
    let g = vec4(gates[g0], gates[g0 + 1u], gates[g0 + 2u], gates[g0 + 3u]);
    var c_prev = cell[j];
    if ((p.flags & 1u) != 0u) { c_prev = 0.0; }
    lstm_step(j, g, c_prev);
}
