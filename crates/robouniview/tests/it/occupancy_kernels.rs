//! The occupancy decoder's volume kernels (3-D convolution with folded BatchNorm, max-pool,
//! trilinear x2 with align_corners=True, transpose) against plain-Rust f64 references written
//! from the PyTorch definitions, on random and ragged shapes: sizes that are not multiples of
//! the kernel's tiles (w not a multiple of 4, cout not a multiple of 8), odd sizes for the
//! pool, size-1 axes for the upsampling. Tolerance: relative error <= 1e-5, as in
//! tests/it/kernels.rs (f32 sums of at most a few thousand terms against f64).
use crate::common;

use common::*;
use robouniview::internals::gpu::{GpuContext, PlanBuilder};
use robouniview::internals::ops::volume::{self, fold_batchnorm, BatchNorm, Conv3d};

const TOL: f64 = 1e-5;

/// PyTorch's Conv3d (stride 1, zero padding k / 2, no bias) then + bias, ReLU, + residual.
#[allow(clippy::needless_range_loop)]
#[allow(clippy::too_many_arguments)]
fn conv3d_ref(
    x: &[f32],
    w: &[f32],
    b: &[f32],
    cin: usize,
    cout: usize,
    k: usize,
    dims: [usize; 3],
    relu: bool,
    res: Option<&[f32]>,
) -> Vec<f32> {
    let [d, h, wd] = dims;
    let pad = (k / 2) as i64;
    let mut y = vec![0f32; cout * d * h * wd];
    for co in 0..cout {
        for z in 0..d {
            for r in 0..h {
                for c in 0..wd {
                    let mut acc = b[co] as f64;
                    for ci in 0..cin {
                        for kd in 0..k {
                            for kh in 0..k {
                                for kw in 0..k {
                                    let (zz, rr, cc) = (z as i64 + kd as i64 - pad, r as i64 + kh as i64 - pad, c as i64 + kw as i64 - pad);
                                    if zz < 0 || rr < 0 || cc < 0 || zz >= d as i64 || rr >= h as i64 || cc >= wd as i64 {
                                        continue;
                                    }
                                    let xi = ((ci * d + zz as usize) * h + rr as usize) * wd + cc as usize;
                                    let wi = (((co * cin + ci) * k + kd) * k + kh) * k + kw;
                                    acc += x[xi] as f64 * w[wi] as f64;
                                }
                            }
                        }
                    }
                    if relu {
                        acc = acc.max(0.0);
                    }
                    let i = ((co * d + z) * h + r) * wd + c;
                    if let Some(res) = res {
                        acc += res[i] as f64;
                    }
                    y[i] = acc as f32;
                }
            }
        }
    }
    y
}

/// F.interpolate(scale_factor=2, mode="trilinear", align_corners=True), in f64.
fn upsample_ref(x: &[f32], [c, d, h, w]: [usize; 4]) -> Vec<f32> {
    let axis = |o: usize, n: usize| -> (usize, usize, f64) {
        let out = 2 * n;
        let s = if out > 1 { o as f64 * (n - 1) as f64 / (out - 1) as f64 } else { 0.0 };
        let i0 = (s.floor() as usize).min(n - 1);
        (i0, (i0 + 1).min(n - 1), s - i0 as f64)
    };
    let mut y = vec![0f32; c * 8 * d * h * w];
    for ch in 0..c {
        for oz in 0..2 * d {
            let (z0, z1, lz) = axis(oz, d);
            for oy in 0..2 * h {
                let (y0, y1, ly) = axis(oy, h);
                for ox in 0..2 * w {
                    let (x0, x1, lx) = axis(ox, w);
                    let at = |z: usize, yy: usize, xx: usize| x[((ch * d + z) * h + yy) * w + xx] as f64;
                    let mut v = 0.0;
                    for (z, wz) in [(z0, 1.0 - lz), (z1, lz)] {
                        for (yy, wy) in [(y0, 1.0 - ly), (y1, ly)] {
                            for (xx, wx) in [(x0, 1.0 - lx), (x1, lx)] {
                                v += wz * wy * wx * at(z, yy, xx);
                            }
                        }
                    }
                    y[((ch * 2 * d + oz) * 2 * h + oy) * 2 * w + ox] = v as f32;
                }
            }
        }
    }
    y
}

fn run(ctx: &GpuContext, record: impl FnOnce(&mut PlanBuilder) -> robouniview::Result<()>) {
    let mut plan = PlanBuilder::new(ctx);
    record(&mut plan).expect("record");
    plan.finish().expect("plan").run(ctx).expect("run");
}

#[test]
fn conv3d_matches_f64_on_ragged_shapes() {
    let ctx = context();
    let mut rng = Rng::new(41);
    // (cin, cout, k, [d, h, w], relu, residual)
    let cases = [
        (3, 5, 3, [4, 5, 7], false, false),
        (8, 16, 3, [2, 4, 8], true, false),
        (5, 2, 3, [3, 1, 9], false, true),
        (16, 9, 1, [1, 6, 6], false, false),
        (4, 4, 1, [5, 3, 2], true, true),
        (12, 24, 3, [4, 10, 10], true, false),
    ];
    for (cin, cout, k, dims, relu, residual) in cases {
        let [d, h, w] = dims;
        let x = rng.vec(cin * d * h * w, 1.0);
        let wt = rng.vec(cout * cin * k * k * k, 0.5);
        let b = rng.vec(cout, 0.3);
        let res = residual.then(|| rng.vec(cout * d * h * w, 1.0));
        // Bias enters through a folded BatchNorm with unit scale: b' = beta.
        let ones = vec![1f32; cout];
        let zeros = vec![0f32; cout];
        let var = vec![1.0 - 1e-5; cout];
        let bn = BatchNorm { weight: &ones, bias: &b, running_mean: &zeros, running_var: &var, eps: 1e-5 };
        let conv = Conv3d::upload(&ctx, "test.conv", cout, cin, k, &wt, Some(&bn)).expect("upload");
        let xt = ctx.upload("x", &[cin, d, h, w], &x).unwrap();
        let yt = ctx.tensor("y", &[cout, d, h, w]).unwrap();
        let rt = res.as_ref().map(|r| ctx.upload("res", &[cout, d, h, w], r).unwrap());
        run(&ctx, |p| volume::conv3d(p, &xt, &conv, relu, rt.as_ref(), &yt));
        let want = conv3d_ref(&x, &wt, &b, cin, cout, k, dims, relu, res.as_deref());
        let (rel, abs) = rel_err(&ctx.read(&yt).unwrap(), &want);
        assert!(rel <= TOL, "conv3d cin {cin} cout {cout} k {k} {dims:?}: rel {rel:e} (abs {abs:e})");
    }
}

#[test]
fn batchnorm_folding_equals_conv_then_batchnorm() {
    let mut rng = Rng::new(7);
    let (cout, per) = (6, 10);
    let w = rng.vec(cout * per, 1.0);
    let (g, beta, mean) = (rng.vec(cout, 1.0), rng.vec(cout, 1.0), rng.vec(cout, 1.0));
    let var: Vec<f32> = rng.vec(cout, 0.4).iter().map(|v| v + 0.6).collect();
    let bn = BatchNorm { weight: &g, bias: &beta, running_mean: &mean, running_var: &var, eps: 1e-5 };
    let (wf, bf) = fold_batchnorm(&w, cout, Some(&bn)).unwrap();
    let x = rng.vec(per, 1.0);
    for co in 0..cout {
        let conv: f64 = (0..per).map(|i| w[co * per + i] as f64 * x[i] as f64).sum();
        let want = (conv - mean[co] as f64) / (var[co] as f64 + 1e-5).sqrt() * g[co] as f64 + beta[co] as f64;
        let got: f64 = (0..per).map(|i| wf[co * per + i] as f64 * x[i] as f64).sum::<f64>() + bf[co] as f64;
        assert!((got - want).abs() <= 1e-5 * want.abs().max(1.0), "channel {co}: {got} vs {want}");
    }
    let bad = vec![-1.0f32; cout];
    let err = fold_batchnorm(&w, cout, Some(&BatchNorm { running_var: &bad, ..bn })).expect_err("negative variance").to_string();
    assert!(err.contains("running_var"), "{err}");
}

#[test]
fn trilinear_x2_align_corners_matches_f64() {
    let ctx = context();
    let mut rng = Rng::new(5);
    for dims in [[3, 2, 10, 10], [2, 5, 3, 7], [1, 1, 4, 1], [4, 10, 20, 20]] {
        let [c, d, h, w] = dims;
        let x = rng.vec(c * d * h * w, 1.0);
        let out = [c, 2 * d, 2 * h, 2 * w];
        let skip = rng.vec(out.iter().product(), 1.0);
        let xt = ctx.upload("x", &dims, &x).unwrap();
        let st = ctx.upload("skip", &out, &skip).unwrap();
        let (y1, y2) = (ctx.tensor("y1", &out).unwrap(), ctx.tensor("y2", &out).unwrap());
        run(&ctx, |p| {
            volume::upsample_trilinear2x(p, &xt, None, &y1)?;
            volume::upsample_trilinear2x(p, &xt, Some(&st), &y2)
        });
        let want = upsample_ref(&x, dims);
        let (rel, _) = rel_err(&ctx.read(&y1).unwrap(), &want);
        assert!(rel <= TOL, "upsample {dims:?}: rel {rel:e}");
        let want2: Vec<f32> = want.iter().zip(&skip).map(|(a, b)| (*a as f64 + *b as f64) as f32).collect();
        let (rel, _) = rel_err(&ctx.read(&y2).unwrap(), &want2);
        assert!(rel <= TOL, "upsample + skip {dims:?}: rel {rel:e}");
    }
    // align_corners=True keeps the corners: the first and last output equal the input's.
    let x = [1.0f32, 5.0, -2.0];
    let xt = ctx.upload("x", &[1, 1, 1, 3], &x).unwrap();
    let yt = ctx.tensor("y", &[1, 2, 2, 6]).unwrap();
    run(&ctx, |p| volume::upsample_trilinear2x(p, &xt, None, &yt));
    let y = ctx.read(&yt).unwrap();
    assert_eq!((y[0], y[5]), (1.0, -2.0));
    assert!((y[1] - (1.0 + 4.0 * 0.4)).abs() < 1e-6, "{y:?}");
}

#[test]
fn max_pool_and_transpose_are_exact() {
    let ctx = context();
    let mut rng = Rng::new(9);
    for dims in [[3, 4, 6, 8], [2, 5, 3, 7]] {
        let [c, d, h, w] = dims;
        let x = rng.vec(c * d * h * w, 1.0);
        let out = [c, d / 2, h / 2, w / 2];
        let xt = ctx.upload("x", &dims, &x).unwrap();
        let yt = ctx.tensor("y", &out).unwrap();
        run(&ctx, |p| volume::max_pool3d(p, &xt, &yt));
        let mut want = Vec::new();
        for ch in 0..c {
            for z in 0..d / 2 {
                for r in 0..h / 2 {
                    for q in 0..w / 2 {
                        let mut m = f32::NEG_INFINITY;
                        for (a, b, e) in (0..8).map(|i| (i >> 2, (i >> 1) & 1, i & 1)) {
                            m = m.max(x[((ch * d + 2 * z + a) * h + 2 * r + b) * w + 2 * q + e]);
                        }
                        want.push(m);
                    }
                }
            }
        }
        assert_eq!(ctx.read(&yt).unwrap(), want, "max_pool3d {dims:?}");
    }
    let (rows, cols) = (37, 11);
    let x = rng.vec(rows * cols, 1.0);
    let xt = ctx.upload("x", &[rows, cols], &x).unwrap();
    let yt = ctx.tensor("y", &[cols, rows]).unwrap();
    run(&ctx, |p| volume::transpose(p, &xt, rows, cols, &yt));
    let want: Vec<f32> = (0..cols).flat_map(|c| (0..rows).map(move |r| (r, c))).map(|(r, c)| x[r * cols + c]).collect();
    assert_eq!(ctx.read(&yt).unwrap(), want);
}

#[test]
fn shape_errors_name_the_op() {
    let ctx = context();
    let x = ctx.tensor("x", &[4, 2, 4, 4]).unwrap();
    let y = ctx.tensor("y", &[4, 2, 4, 5]).unwrap();
    let mut plan = PlanBuilder::new(&ctx);
    let e = volume::max_pool3d(&mut plan, &x, &y).expect_err("bad pool shape").to_string();
    assert!(e.contains("max_pool3d"), "{e}");
    let e = volume::upsample_trilinear2x(&mut plan, &x, None, &y).expect_err("bad upsample shape").to_string();
    assert!(e.contains("upsample_trilinear2x"), "{e}");
    let conv = Conv3d::upload(&ctx, "c", 3, 4, 3, &vec![0.0; 3 * 4 * 27], None).unwrap();
    let e = volume::conv3d(&mut plan, &x, &conv, false, None, &y).expect_err("bad conv shape").to_string();
    assert!(e.contains("conv3d") && e.contains('c'), "{e}");
    assert!(Conv3d::upload(&ctx, "c", 3, 4, 2, &[0.0; 3 * 4 * 8], None).is_err(), "k = 2 is not supported");
}
