// One LSTM unit's step (PyTorch's gate order i, f, g, o), included by `lstm_cell.wgsl` and the
// matmul variants that fuse the cell into the recurrent product (`LSTM=1`), so both compute the
// same bits: c = sigmoid(f) * c_prev + sigmoid(i) * tanh(g), h = sigmoid(o) * tanh(c).
// `gates` are one unit's four pre-activations side by side (the host interleaves the gate rows
// of W_ih, W_hh and the biases at load: output 4 u + q is gate q of unit u).
// The including kernel declares `cell` (c, [hidden], updated in place), `hout` (h, written from
// `p.h_offset`) and a `p` with that field.
fn lstm_sigmoid(x: f32) -> f32 { return 1.0 / (1.0 + exp(-x)); }

// Unit u's step from its gates and previous c: c into `cell`, h into `hout`.
fn lstm_step(u: u32, gates: vec4<f32>, c_prev: f32) {
    let c = lstm_sigmoid(gates.y) * c_prev + lstm_sigmoid(gates.x) * tanh(gates.z);
    cell[u] = c;
    hout[p.h_offset + u] = lstm_sigmoid(gates.w) * tanh(c);
}
