// y = x^T: x [rows, cols] -> y [cols, rows] (the unified view's [queries, channels] tokens to
// the channel-major [channels, X, Y] map the occupancy decoder convolves).
#params TransposeParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.y * nwg.x * 64u + gid.x;
    if (i >= p.rows * p.cols) { return; }
    let c = i / p.rows;
    let r = i % p.rows;
    y[i] = x[r * p.cols + c];
}
