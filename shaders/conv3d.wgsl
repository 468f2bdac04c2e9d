// 3-D convolution of one volume, stride 1, a k x k x k kernel (k = 1 or 3) with zero padding
// k / 2: x [cin, D, H, W] -> y [cout, D, H, W]. BatchNorm is folded into the weights and the
// bias at load. y = conv(x) + bias, then ReLU (flags bit 0), then + res (flags bit 1, a skip
// of the same shape as y).
// Weights are stored [cin * k^3, cout_pad] (tap-major, cout_pad = cout rounded up to 8) so one
// tap is two vec4 of output channels. Each invocation computes 8 output channels at 4
// consecutive w: per (ci, kd, kh) it reads k + 3 input values and 2k weight vectors for 32k
// multiply-adds, with no workgroup memory (fast on CPU adapters, fine on GPUs). The kernel size
// is the pipeline constant K, so each size gets its own unrolled pipeline.
#params Conv3dParams
// The kernel size, a pipeline constant (1 or 3, equal to p.k) so the taps unroll.
override K: u32 = 3u;
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> wt: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> res: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;

fn ld(row: u32, ww: i32) -> f32 {
    return select(0.0, x[row + u32(clamp(ww, 0, i32(p.w) - 1))], ww >= 0 && ww < i32(p.w));
}

fn store(co: u32, base: u32, ow: u32, v: f32) {
    if (co >= p.cout || ow >= p.w) { return; }
    var r = v + bias[co];
    if ((p.flags & 1u) != 0u) { r = max(r, 0.0); }
    let i = co * p.d * p.h * p.w + base + ow;
    if ((p.flags & 2u) != 0u) { r = r + res[i]; }
    y[i] = r;
}

fn store8(cb: u32, base: u32, ow: u32, lo: vec4<f32>, hi: vec4<f32>) {
    let c0 = cb * 8u;
    store(c0, base, ow, lo.x);
    store(c0 + 1u, base, ow, lo.y);
    store(c0 + 2u, base, ow, lo.z);
    store(c0 + 3u, base, ow, lo.w);
    store(c0 + 4u, base, ow, hi.x);
    store(c0 + 5u, base, ow, hi.y);
    store(c0 + 6u, base, ow, hi.z);
    store(c0 + 7u, base, ow, hi.w);
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let wblocks = (p.w + 3u) / 4u;
    let idx = gid.y * nwg.x * 64u + gid.x;
    if (idx >= (p.cout_pad / 8u) * p.d * p.h * wblocks) { return; }
    // Voxels fastest, so a workgroup shares its weight loads.
    let wb = idx % wblocks;
    var r = idx / wblocks;
    let oh = r % p.h;
    r = r / p.h;
    let od = r % p.d;
    let cb = r / p.d;
    let w0 = wb * 4u;
    let pad = i32(K / 2u);
    let plane = p.h * p.w;
    let vol = p.d * plane;
    let row_vec = p.cout_pad / 4u;
    var a0l = vec4<f32>(0.0); var a0h = vec4<f32>(0.0);
    var a1l = vec4<f32>(0.0); var a1h = vec4<f32>(0.0);
    var a2l = vec4<f32>(0.0); var a2h = vec4<f32>(0.0);
    var a3l = vec4<f32>(0.0); var a3h = vec4<f32>(0.0);
    for (var ci = 0u; ci < p.cin; ci = ci + 1u) {
        for (var kd = 0u; kd < K; kd = kd + 1u) {
            let zd = i32(od + kd) - pad;
            if (zd < 0 || zd >= i32(p.d)) { continue; }
            for (var kh = 0u; kh < K; kh = kh + 1u) {
                let zh = i32(oh + kh) - pad;
                if (zh < 0 || zh >= i32(p.h)) { continue; }
                let row = ci * vol + u32(zd) * plane + u32(zh) * p.w;
                let wi = ((ci * K + kd) * K + kh) * K * row_vec + cb * 2u;
                if (K == 3u) {
                    // x at w0 - 1 .. w0 + 4, zero outside the row (the index stays in the row).
                    let x0 = ld(row, i32(w0) - 1);
                    let x1 = ld(row, i32(w0));
                    let x2 = ld(row, i32(w0) + 1);
                    let x3 = ld(row, i32(w0) + 2);
                    let x4 = ld(row, i32(w0) + 3);
                    let x5 = ld(row, i32(w0) + 4);
                    let u0l = wt[wi]; let u0h = wt[wi + 1u];
                    let u1l = wt[wi + row_vec]; let u1h = wt[wi + row_vec + 1u];
                    let u2l = wt[wi + 2u * row_vec]; let u2h = wt[wi + 2u * row_vec + 1u];
                    a0l = fma(vec4(x0), u0l, fma(vec4(x1), u1l, fma(vec4(x2), u2l, a0l)));
                    a0h = fma(vec4(x0), u0h, fma(vec4(x1), u1h, fma(vec4(x2), u2h, a0h)));
                    a1l = fma(vec4(x1), u0l, fma(vec4(x2), u1l, fma(vec4(x3), u2l, a1l)));
                    a1h = fma(vec4(x1), u0h, fma(vec4(x2), u1h, fma(vec4(x3), u2h, a1h)));
                    a2l = fma(vec4(x2), u0l, fma(vec4(x3), u1l, fma(vec4(x4), u2l, a2l)));
                    a2h = fma(vec4(x2), u0h, fma(vec4(x3), u1h, fma(vec4(x4), u2h, a2h)));
                    a3l = fma(vec4(x3), u0l, fma(vec4(x4), u1l, fma(vec4(x5), u2l, a3l)));
                    a3h = fma(vec4(x3), u0h, fma(vec4(x4), u1h, fma(vec4(x5), u2h, a3h)));
                } else {
                    let x0 = ld(row, i32(w0));
                    let x1 = ld(row, i32(w0) + 1);
                    let x2 = ld(row, i32(w0) + 2);
                    let x3 = ld(row, i32(w0) + 3);
                    let ul = wt[wi]; let uh = wt[wi + 1u];
                    a0l = fma(vec4(x0), ul, a0l); a0h = fma(vec4(x0), uh, a0h);
                    a1l = fma(vec4(x1), ul, a1l); a1h = fma(vec4(x1), uh, a1h);
                    a2l = fma(vec4(x2), ul, a2l); a2h = fma(vec4(x2), uh, a2h);
                    a3l = fma(vec4(x3), ul, a3l); a3h = fma(vec4(x3), uh, a3h);
                }
            }
        }
    }
    let base = od * plane + oh * p.w;
    store8(cb, base, w0, a0l, a0h);
    store8(cb, base, w0 + 1u, a1l, a1h);
    store8(cb, base, w0 + 2u, a2l, a2h);
    store8(cb, base, w0 + 3u, a3l, a3h);
}
