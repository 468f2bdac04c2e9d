// Trilinear upsampling x2 with align_corners=True of one volume: x [c, D, H, W] ->
// y [c, 2D, 2H, 2W], plus skip (flags bit 0, same shape as y). Source index per axis as
// PyTorch computes it: s = o * ((in - 1) / (out - 1)) in f32, i0 = floor(s) (at most in - 1),
// i1 = i0 + 1 below the last index, lambda = s - i0.
#params UpsampleTrilinearParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> skip: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

struct Tap { i0: u32, i1: u32, l1: f32 }

fn tap(o: u32, n_in: u32, n_out: u32) -> Tap {
    var scale = 0.0;
    if (n_out > 1u) { scale = f32(n_in - 1u) / f32(n_out - 1u); }
    let s = scale * f32(o);
    let i0 = min(u32(floor(s)), n_in - 1u);
    let l1 = clamp(s - f32(i0), 0.0, 1.0);
    return Tap(i0, select(i0, i0 + 1u, i0 < n_in - 1u), l1);
}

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
    let td = tap(od, p.d, p.od);
    let th = tap(oh, p.h, p.oh);
    let tw = tap(ow, p.w, p.ow);
    let base = c * p.d * p.h * p.w;
    let d0 = base + td.i0 * p.h * p.w;
    let d1 = base + td.i1 * p.h * p.w;
    let h0 = th.i0 * p.w;
    let h1 = th.i1 * p.w;
    let lw0 = 1.0 - tw.l1;
    let v00 = x[d0 + h0 + tw.i0] * lw0 + x[d0 + h0 + tw.i1] * tw.l1;
    let v01 = x[d0 + h1 + tw.i0] * lw0 + x[d0 + h1 + tw.i1] * tw.l1;
    let v10 = x[d1 + h0 + tw.i0] * lw0 + x[d1 + h0 + tw.i1] * tw.l1;
    let v11 = x[d1 + h1 + tw.i0] * lw0 + x[d1 + h1 + tw.i1] * tw.l1;
    let lh0 = 1.0 - th.l1;
    let v0 = v00 * lh0 + v01 * th.l1;
    let v1 = v10 * lh0 + v11 * th.l1;
    var v = v0 * (1.0 - td.l1) + v1 * td.l1;
    if ((p.flags & 1u) != 0u) { v = v + skip[i]; }
    y[i] = v;
}
