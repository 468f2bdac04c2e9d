// MaxPool3d(2, stride 2) of one volume: x [c, D, H, W] -> y [c, D/2, H/2, W/2] (sizes
// floored, as PyTorch does; the last odd plane, row or column is dropped).
#params MaxPool3dParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.y * nwg.x * 64u + gid.x;
    if (i >= p.c * p.od * p.oh * p.ow) { return; }
    let ow = i % p.ow;
    var r = i / p.ow;
    let oh = r % p.oh;
    r = r / p.oh;
    let od = r % p.od;
    let c = r / p.od;
    var m = -3.4028235e38;
    for (var a = 0u; a < 2u; a = a + 1u) {
        for (var b = 0u; b < 2u; b = b + 1u) {
            let row = ((c * p.d + 2u * od + a) * p.h + 2u * oh + b) * p.w + 2u * ow;
            m = max(m, max(x[row], x[row + 1u]));
        }
    }
    y[i] = m;
}
