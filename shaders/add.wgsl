// y[y_offset + i] = a[a_offset + i] + b[b_offset + i % b_len] for i < n: residual adds,
// row-broadcast adds (b_len = cols), and adds into or out of a slice of a bigger buffer
// (e.g. the gripper camera's tokens inside the ViT's batch).
#params AddParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.y * nwg.x * 64u + gid.x;
    if (i >= p.n) { return; }
    y[p.y_offset + i] = a[p.a_offset + i] + b[p.b_offset + i % p.b_len];
}
