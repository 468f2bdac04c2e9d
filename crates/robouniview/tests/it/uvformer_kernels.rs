//! cosFormer and deformable-attention kernels against plain-Rust f64 references on random
//! inputs, including sampling points outside the maps and the -99 "invalid" reference points.
//! Tolerance: relative error <= 1e-5, as in tests/it/kernels.rs.
use crate::common;

use common::*;
use robouniview::internals::gpu::PlanBuilder;
use robouniview::internals::ops::cosformer::Cosformer;
use robouniview::internals::ops::deform::{ms_deform_attn, DeformShape};

fn cosformer_ref(q: &[f32], k: &[f32], v: &[f32], seq: usize, heads: usize, hd: usize) -> Vec<f32> {
    let w = heads * hd;
    let m = seq as f64;
    let ang = |i: usize| std::f64::consts::FRAC_PI_2 * (i + 1) as f64 / m;
    let mut out = vec![0f32; seq * w];
    for h in 0..heads {
        let feat = |x: &[f32], i: usize| -> Vec<f64> {
            let (s, c) = (ang(i).sin(), ang(i).cos());
            let mut f: Vec<f64> = (0..hd).map(|t| x[i * w + h * hd + t] as f64 * s).collect();
            f.extend((0..hd).map(|t| x[i * w + h * hd + t] as f64 * c));
            f
        };
        let mut kv = vec![0f64; 2 * hd * hd];
        let mut ks = vec![0f64; 2 * hd];
        for j in 0..seq {
            let kf = feat(k, j);
            for a in 0..2 * hd {
                ks[a] += kf[a];
                for d in 0..hd {
                    kv[a * hd + d] += kf[a] * v[j * w + h * hd + d] as f64;
                }
            }
        }
        for i in 0..seq {
            let qf = feat(q, i);
            let den: f64 = (0..2 * hd).map(|a| qf[a] * ks[a]).sum();
            for d in 0..hd {
                let num: f64 = (0..2 * hd).map(|a| qf[a] * kv[a * hd + d]).sum();
                out[i * w + h * hd + d] = (num / den.max(1e-6)) as f32;
            }
        }
    }
    out
}

#[test]
fn cosformer_matches_reference() {
    let ctx = context();
    let mut rng = Rng::new(11);
    for &(seq, heads, hd) in &[(400, 4, 16), (7, 2, 8), (33, 1, 12), (400, 2, 128)] {
        let w = heads * hd;
        let relu = |v: Vec<f32>| v.into_iter().map(|x| x.max(0.0)).collect::<Vec<f32>>();
        let q = relu(rng.vec(seq * w, 1.0));
        let k = relu(rng.vec(seq * w, 1.0));
        let v = rng.vec(seq * w, 1.0);
        let qt = ctx.upload("q", &[seq, w], &q).unwrap();
        let kt = ctx.upload("k", &[seq, w], &k).unwrap();
        let vt = ctx.upload("v", &[seq, w], &v).unwrap();
        let ot = ctx.tensor("o", &[seq, w]).unwrap();
        let cf = Cosformer::new(&ctx, seq, heads, hd).unwrap();
        let mut plan = PlanBuilder::new(&ctx);
        cf.record(&mut plan, &qt, &kt, &vt, &ot).unwrap();
        plan.finish().unwrap().run(&ctx).unwrap();
        let (rel, _) = rel_err(&ctx.read(&ot).unwrap(), &cosformer_ref(&q, &k, &v, seq, heads, hd));
        assert!(rel <= 1e-5, "cosformer seq {seq} heads {heads} hd {hd}: rel {rel:e}");
    }
}

/// grid_sample(align_corners=False, zeros) of one channel-slice, f64.
fn deform_ref(s: &DeformShape, value: &[f32], off: &[f32], logit: &[f32], refp: &[f32], width: usize) -> Vec<f32> {
    let hd = width / s.heads;
    let g = s.grid as f64;
    let lp = s.levels * s.points;
    let mut out = vec![0f32; s.queries * width];
    for q in 0..s.queries {
        for h in 0..s.heads {
            let base = (q * s.heads + h) * lp;
            let mx = (0..lp).map(|t| logit[base + t] as f64).fold(f64::NEG_INFINITY, f64::max);
            let z: f64 = (0..lp).map(|t| (logit[base + t] as f64 - mx).exp()).sum();
            for d in 0..hd {
                let mut acc = 0f64;
                for l in 0..s.levels {
                    let cam = l % s.cams;
                    for p in 0..s.points {
                        let t = l * s.points + p;
                        let w = (logit[base + t] as f64 - mx).exp() / z;
                        let lx = refp[(q * s.levels + l) * 2] as f64 + off[(base + t) * 2] as f64 / g;
                        let ly = refp[(q * s.levels + l) * 2 + 1] as f64 + off[(base + t) * 2 + 1] as f64 / g;
                        let (px, py) = (lx * g - 0.5, ly * g - 0.5);
                        let (x0, y0) = (px.floor(), py.floor());
                        let (fx, fy) = (px - x0, py - y0);
                        let mut sample = 0f64;
                        for (dy, wy) in [(0.0, 1.0 - fy), (1.0, fy)] {
                            for (dx, wx) in [(0.0, 1.0 - fx), (1.0, fx)] {
                                let (xx, yy) = (x0 + dx, y0 + dy);
                                if xx >= 0.0 && yy >= 0.0 && xx < g && yy < g {
                                    let row = cam * s.grid * s.grid + yy as usize * s.grid + xx as usize;
                                    sample += wy * wx * value[row * width + h * hd + d] as f64;
                                }
                            }
                        }
                        acc += w * sample;
                    }
                }
                out[q * width + h * hd + d] = acc as f32;
            }
        }
    }
    out
}

#[test]
fn deformable_attention_matches_reference() {
    let ctx = context();
    let mut rng = Rng::new(12);
    for s in [
        DeformShape { queries: 400, heads: 4, levels: 10, points: 4, cams: 2, grid: 4 },
        DeformShape { queries: 9, heads: 2, levels: 3, points: 2, cams: 3, grid: 16 },
    ] {
        let width = s.heads * 8;
        let lp = s.levels * s.points;
        let value = rng.vec(s.cams * s.grid * s.grid * width, 1.0);
        // Offsets of a few cells, so samples land inside, on the border and outside the maps.
        let off = rng.vec(s.queries * s.heads * lp * 2, 3.0);
        let logit = rng.vec(s.queries * s.heads * lp, 2.0);
        let mut refp: Vec<f32> = (0..s.queries * s.levels * 2).map(|_| (rng.f32() + 1.0) / 2.0).collect();
        for i in (0..refp.len()).step_by(14) {
            refp[i] = -99.0;
            refp[i + 1] = -99.0;
        }
        let t = |n: &str, v: &[f32]| ctx.upload(n, &[v.len()], v).unwrap();
        let vt = ctx.upload("value", &[s.cams * s.grid * s.grid, width], &value).unwrap();
        let (ot, lt, rt) = (t("off", &off), t("logit", &logit), t("ref", &refp));
        let out = ctx.tensor("out", &[s.queries, width]).unwrap();
        let mut plan = PlanBuilder::new(&ctx);
        ms_deform_attn(&mut plan, &s, &vt, &ot, &lt, &rt, &out).unwrap();
        plan.finish().unwrap().run(&ctx).unwrap();
        let (rel, _) = rel_err(&ctx.read(&out).unwrap(), &deform_ref(&s, &value, &off, &logit, &refp, width));
        assert!(rel <= 1e-5, "deformable attention {s:?}: rel {rel:e}");
    }
}
