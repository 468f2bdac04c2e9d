// y[c] = max over rows r < rows of x[r, c]: the policy's max-pool over prompt tokens.
#params MaxRowsParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let c = gid.y * nwg.x * 64u + gid.x;
    if (c >= p.cols) { return; }
    var m = x[c];
    for (var r = 1u; r < p.rows; r++) { m = max(m, x[r * p.cols + c]); }
    y[c] = m;
}
