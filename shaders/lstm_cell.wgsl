// One LSTM cell step for all hidden units (PyTorch gate order i, f, g, o):
//   c = f * c_prev + i * g,  h = o * tanh(c)
// `gates` row already holds W_ih x_t + W_hh h_{t-1} + b_ih + b_hh. flags bit 0: c_prev is zero
// (the first step of a run from a zero state).
#params LstmCellParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> gates: array<f32>;
@group(0) @binding(2) var<storage, read_write> c: array<f32>;  // [hidden], updated in place
@group(0) @binding(3) var<storage, read_write> h: array<f32>;  // output row at h_offset

fn sigm(x: f32) -> f32 { return 1.0 / (1.0 + exp(-x)); }

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let j = gid.x;
    let n = p.hidden;
    if (j >= n) { return; }
    let g0 = p.gates_offset;
    let i_g = sigm(gates[g0 + j]);
    let f_g = sigm(gates[g0 + n + j]);
    let g_g = tanh(gates[g0 + 2u * n + j]);
    let o_g = sigm(gates[g0 + 3u * n + j]);
    var c_prev = c[j];
    if ((p.flags & 1u) != 0u) { c_prev = 0.0; }
    let c_new = f_g * c_prev + i_g * g_g;
    c[j] = c_new;
    h[p.h_offset + j] = o_g * tanh(c_new);
}
