// im2col for the patch embedding: images [B, 3, S, S] (normalized, CHW) -> rows [B*G*G, 3*P*P]
// in (channel, ky, kx) order, so that a matmul with conv1.weight viewed as [D, 3*P*P] (and
// transposed) equals Conv2d(3, D, P, stride P, bias=False). Patch index g = gy*G + gx.
#params PatchifyParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> img: array<f32>;
@group(0) @binding(2) var<storage, read_write> cols: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.y * nwg.x * 64u + gid.x;
    let pp = p.psize * p.psize;
    let width = 3u * pp;
    let tokens = p.grid * p.grid;
    if (i >= p.batch * tokens * width) { return; }
    let col = i % width;
    let row = i / width;
    let b = row / tokens;
    let g = row % tokens;
    let c = col / pp;
    let ky = (col % pp) / p.psize;
    let kx = col % p.psize;
    let yy = (g / p.grid) * p.psize + ky;
    let xx = (g % p.grid) * p.psize + kx;
    cols[i] = img[((b * 3u + c) * p.size + yy) * p.size + xx];
}
