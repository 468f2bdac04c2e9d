//! Every attention kernel forced in turn (generic, flash with and without subgroups, flash with
//! f16 tiles, CPU) against the plain-Rust f64 reference `attention_ref`, on ragged shapes: query
//! and key counts that are no multiple of any tile, head dims from 4 to 128, key masks (with a
//! batch whose keys are all hidden), causal with fewer, as many and more queries than keys,
//! ALiBi, large scores, and the three buffer layouts the model uses (fused QKV, K | V packed,
//! q and k in buffers of their own with v inside fused QKV).
//!
//! Tolerance: max |got - ref| / max |ref| <= 1e-5. Each output is a convex combination of at most
//! 464 value rows computed in f32 (scores as dot products of up to 128 terms), so the kernels'
//! rounding is ~1e-6 of the output's size; 1e-5 leaves room for summation order and exp2 and
//! fails on any indexing, masking or softmax error (those are O(1)). The f16-tile kernel rounds
//! keys and values to f16 before it uses them, so its reference is computed from the same
//! f16-rounded keys and values (everything else f64): what remains is again f32 rounding.
//! Variants the adapter cannot run (no subgroups, no SHADER_F16) are skipped with a message.
use crate::common;

use common::*;
use robouniview::internals::gpu::{AdapterKind, GpuContext, PlanBuilder};
use robouniview::internals::ops::{self, attention_with, AttentionShape, AttentionVariant};

const TOL: f64 = 1e-5;

const FORCED: [AttentionVariant; 5] = [
    AttentionVariant::Generic,
    AttentionVariant::Flash,
    AttentionVariant::FlashSubgroup,
    AttentionVariant::FlashSubgroupF16,
    AttentionVariant::Cpu,
];

/// Whether the adapter can run a forced variant (the others return errors, tested below).
fn runs(ctx: &GpuContext, v: AttentionVariant) -> bool {
    let subgroups = ctx.features.contains(wgpu::Features::SUBGROUP) && ctx.info.subgroup_min_size >= 4;
    match v {
        AttentionVariant::FlashSubgroup => subgroups,
        AttentionVariant::FlashSubgroupF16 => subgroups && ctx.features.contains(wgpu::Features::SHADER_F16),
        _ => true,
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Layout {
    /// Self-attention over one `[batch*seq, 3w]` buffer (q | k | v), the ViT's.
    FusedQkv,
    /// q `[batch*sq, w]`, K | V packed `[batch*sk, 2w]`: cross-attention and perceiver.
    PackedKv,
    /// q and k `[batch*s, w]` in buffers of their own, v inside fused QKV `[batch*s, 3w]`: MPT.
    SeparateQk,
}

#[derive(Clone, Copy, Debug)]
struct Case {
    batch: usize,
    heads: usize,
    d: usize,
    sq: usize,
    sk: usize,
    causal: bool,
    alibi: f32,
    masked: bool,
    layout: Layout,
    /// Magnitude of q and k (6: logits of about +-100).
    size: f32,
}

fn case(batch: usize, heads: usize, d: usize, sq: usize, sk: usize, layout: Layout) -> Case {
    Case { batch, heads, d, sq, sk, causal: false, alibi: 0.0, masked: false, layout, size: 1.0 }
}

fn f16_round(x: &[f32]) -> Vec<f32> {
    x.iter().map(|v| half::f16::from_f32(*v).to_f32()).collect()
}

/// Rows `rows` of columns `part*w .. (part+1)*w` of a `[rows, parts*w]` matrix.
fn columns(x: &[f32], rows: usize, parts: usize, part: usize, w: usize) -> Vec<f32> {
    (0..rows).flat_map(|r| x[(r * parts + part) * w..(r * parts + part + 1) * w].to_vec()).collect()
}

/// Runs one case with one variant; the relative error against the reference.
fn run(ctx: &GpuContext, variant: AttentionVariant, c: &Case, rng: &mut Rng) -> f64 {
    let (b, h, d, sq, sk) = (c.batch, c.heads, c.d, c.sq, c.sk);
    let w = h * d;
    // Every fifth key hidden; with more than one batch, all keys of the last one (its rows are 0).
    let mask: Vec<f32> = (0..b * sk).map(|i| if i % 5 == 3 || (b > 1 && i >= (b - 1) * sk) { 0.0 } else { 1.0 }).collect();
    let base = |q_offset, q_stride, k_offset, k_stride, v_offset, v_stride| AttentionShape {
        batch: b,
        heads: h,
        head_dim: d,
        seq_q: sq,
        seq_k: sk,
        q_offset,
        q_stride,
        k_offset,
        v_offset,
        k_stride,
        v_stride,
        o_stride: w,
        scale: 1.0 / (d as f32).sqrt(),
        causal: c.causal,
        alibi_max: c.alibi,
    };
    let (shape, qt, kt, vt, q, k, v) = match c.layout {
        Layout::FusedQkv => {
            assert_eq!(sq, sk);
            let mut qkv = rng.vec(b * sq * 3 * w, c.size);
            // v at magnitude 1 whatever the size of q and k
            for r in 0..b * sq {
                for x in &mut qkv[(r * 3 + 2) * w..(r * 3 + 3) * w] {
                    *x /= c.size;
                }
            }
            let t = ctx.upload("qkv", &[b * sq, 3 * w], &qkv).unwrap();
            let (q, k, v) = (columns(&qkv, b * sq, 3, 0, w), columns(&qkv, b * sq, 3, 1, w), columns(&qkv, b * sq, 3, 2, w));
            (base(0, 3 * w, w, 3 * w, 2 * w, 3 * w), t.clone(), t.clone(), t, q, k, v)
        }
        Layout::PackedKv => {
            let q = rng.vec(b * sq * w, c.size);
            let k = rng.vec(b * sk * w, c.size);
            let v = rng.vec(b * sk * w, 1.0);
            let kv: Vec<f32> =
                (0..b * sk).flat_map(|r| k[r * w..(r + 1) * w].iter().chain(&v[r * w..(r + 1) * w]).copied().collect::<Vec<_>>()).collect();
            let kvt = ctx.upload("kv", &[b * sk, 2 * w], &kv).unwrap();
            (base(0, w, 0, 2 * w, w, 2 * w), ctx.upload("q", &[b * sq, w], &q).unwrap(), kvt.clone(), kvt, q, k, v)
        }
        Layout::SeparateQk => {
            let q = rng.vec(b * sq * w, c.size);
            let k = rng.vec(b * sk * w, c.size);
            let qkv = rng.vec(b * sk * 3 * w, 1.0);
            let v = columns(&qkv, b * sk, 3, 2, w);
            let (qt, kt) = (ctx.upload("q", &[b * sq, w], &q).unwrap(), ctx.upload("k", &[b * sk, w], &k).unwrap());
            (base(0, w, 0, w, 2 * w, 3 * w), qt, kt, ctx.upload("qkv", &[b * sk, 3 * w], &qkv).unwrap(), q, k, v)
        }
    };
    let mt = ctx.upload("mask", &[b, sk], &mask).unwrap();
    let ot = ctx.tensor("o", &[b * sq, w]).unwrap();
    let mut plan = PlanBuilder::new(ctx);
    attention_with(&mut plan, variant, &shape, &qt, &kt, &vt, c.masked.then_some(&mt), &ot).unwrap();
    plan.finish().unwrap().run(ctx).unwrap();
    let got = ctx.read(&ot).unwrap();
    let (k, v) = if variant == AttentionVariant::FlashSubgroupF16 { (f16_round(&k), f16_round(&v)) } else { (k, v) };
    let scale = 1.0 / (d as f64).sqrt();
    let want = attention_ref(&q, &k, &v, b, h, d, sq, sk, scale, c.causal, c.alibi as f64, c.masked.then_some(&mask[..]));
    rel_err(&got, &want).0
}

fn cases() -> Vec<Case> {
    use Layout::*;
    let mut v = vec![
        // ViT-like self-attention, 37 tokens (no multiple of 4, 16 or 64), head dims 64 and 16.
        case(2, 3, 64, 37, 37, FusedQkv),
        case(1, 2, 16, 21, 21, FusedQkv),
        // One token.
        case(1, 3, 64, 1, 1, FusedQkv),
        // Cross-attention over the real 464 media keys; perceiver-like 64 latents over 320 keys.
        case(1, 2, 64, 12, 464, PackedKv),
        case(1, 2, 64, 64, 320, PackedKv),
        // More queries than keys, no causality; odd head dims (9 and 1 vec4 per row).
        case(1, 2, 36, 70, 3, PackedKv),
        case(3, 1, 4, 5, 9, PackedKv),
        // MPT-like: causal ALiBi, q and k in buffers of their own, head dim 128, up to 32 tokens.
        Case { causal: true, alibi: 8.0, ..case(1, 3, 128, 13, 13, SeparateQk) },
        Case { causal: true, alibi: 8.0, ..case(1, 2, 128, 32, 32, SeparateQk) },
        Case { causal: true, alibi: 8.0, ..case(1, 2, 32, 17, 17, SeparateQk) },
    ];
    // Key masks, with a batch whose keys are all hidden (rows of 0).
    v.push(Case { masked: true, ..case(2, 2, 64, 19, 19, FusedQkv) });
    v.push(Case { masked: true, ..case(2, 2, 128, 12, 45, PackedKv) });
    v.push(Case { masked: true, causal: true, alibi: 8.0, ..case(2, 2, 32, 11, 11, SeparateQk) });
    // Causal with fewer queries than keys (the last queries of a longer sequence) and with more
    // (the first queries see no key at all: rows of 0).
    v.push(Case { causal: true, ..case(2, 2, 64, 12, 45, PackedKv) });
    v.push(Case { causal: true, masked: true, ..case(1, 2, 64, 20, 9, PackedKv) });
    v.push(Case { causal: true, alibi: 8.0, ..case(1, 2, 16, 20, 9, PackedKv) });
    // ALiBi without causality.
    v.push(Case { alibi: 4.0, ..case(2, 3, 128, 5, 33, PackedKv) });
    // Large scores (q, k of size 6: logits ~ +-100): the running max must keep exp2 in range.
    v.push(Case { size: 6.0, ..case(2, 2, 64, 33, 41, PackedKv) });
    v.push(Case { size: 6.0, ..case(1, 2, 64, 40, 40, FusedQkv) });
    v
}

fn check_all(ctx: &GpuContext) {
    for variant in FORCED {
        if !runs(ctx, variant) {
            eprintln!("{variant:?} skipped: {} lacks its features", ctx.describe());
            continue;
        }
        let mut rng = Rng::new(11);
        let mut worst = 0f64;
        for c in cases() {
            let rel = run(ctx, variant, &c, &mut rng);
            assert!(rel <= TOL, "{variant:?} {c:?}: rel {rel:e}");
            worst = worst.max(rel);
        }
        eprintln!("{variant:?}: worst rel {worst:.2e} over {} cases", cases().len());
    }
}

#[test]
fn every_attention_kernel_matches_reference() {
    check_all(&context());
}

/// The f16 tiles do round: against the unrounded reference the f16 kernel is measurably off,
/// so the f16-rounded reference above is what makes its test exact (and the test could fail).
#[test]
fn f16_tiles_round_keys_and_values() {
    let ctx = context();
    if !runs(&ctx, AttentionVariant::FlashSubgroupF16) {
        eprintln!("skipped: {} has no subgroups or SHADER_F16", ctx.describe());
        return;
    }
    let c = case(1, 2, 64, 12, 464, Layout::PackedKv);
    let mut rng = Rng::new(12);
    let exact = run(&ctx, AttentionVariant::FlashSubgroupF16, &c, &mut rng);
    // Same data, compared with the f32 kernel's reference: rerun and compare by hand.
    let mut rng = Rng::new(12);
    let (b, h, d, sq, sk) = (c.batch, c.heads, c.d, c.sq, c.sk);
    let w = h * d;
    let q = rng.vec(b * sq * w, 1.0);
    let k = rng.vec(b * sk * w, 1.0);
    let v = rng.vec(b * sk * w, 1.0);
    let kv: Vec<f32> =
        (0..sk).flat_map(|r| k[r * w..(r + 1) * w].iter().chain(&v[r * w..(r + 1) * w]).copied().collect::<Vec<_>>()).collect();
    let qt = ctx.upload("q", &[sq, w], &q).unwrap();
    let kvt = ctx.upload("kv", &[sk, 2 * w], &kv).unwrap();
    let ot = ctx.tensor("o", &[sq, w]).unwrap();
    let shape = AttentionShape {
        batch: 1,
        heads: h,
        head_dim: d,
        seq_q: sq,
        seq_k: sk,
        q_offset: 0,
        q_stride: w,
        k_offset: 0,
        v_offset: w,
        k_stride: 2 * w,
        v_stride: 2 * w,
        o_stride: w,
        scale: 0.125,
        causal: false,
        alibi_max: 0.0,
    };
    let mut plan = PlanBuilder::new(&ctx);
    attention_with(&mut plan, AttentionVariant::FlashSubgroupF16, &shape, &qt, &kvt, &kvt, None, &ot).unwrap();
    plan.finish().unwrap().run(&ctx).unwrap();
    let want = attention_ref(&q, &k, &v, 1, h, d, sq, sk, 0.125, false, 0.0, None);
    let (rough, _) = rel_err(&ctx.read(&ot).unwrap(), &want);
    assert!(exact <= TOL, "f16 against the f16-rounded reference: {exact:e}");
    assert!(rough > 1e-5 && rough < 5e-3, "f16 against the f32 reference: {rough:e}");
}

/// The GPU family runs the flash kernels (with subgroups where offered), the CPU family its own.
#[test]
fn each_family_runs_its_kernel() {
    for (kind, want) in [(AdapterKind::Gpu, "attention_flash"), (AdapterKind::Cpu, "attention_cpu_q4")] {
        let ctx = context_kind(kind);
        let x = ctx.tensor("x", &[2 * 10, 3 * 4 * 64]).unwrap();
        let y = ctx.tensor("y", &[2 * 10, 4 * 64]).unwrap();
        let mut plan = PlanBuilder::profiling(&ctx);
        ops::attention(&mut plan, &AttentionShape::fused_qkv(2, 10, 4, 64), &x, &x, None, &y).unwrap();
        let plan = plan.finish().unwrap();
        let names = plan.stage_names();
        let subgroups = |n| ctx.features.contains(wgpu::Features::SUBGROUP) && ctx.info.subgroup_min_size >= n;
        let want = match kind {
            AdapterKind::Gpu if subgroups(4) => "attention_flash_subgroup".to_string(),
            AdapterKind::Cpu if !(subgroups(8) && ctx.features.contains(wgpu::Features::SHADER_INT64)) => "attention".to_string(),
            _ => want.to_string(),
        };
        assert!(names.iter().any(|n| n.ends_with(&format!("/{want}"))), "{kind:?}: {names:?}");
    }
}

/// The forced kernels reject what they cannot run with an error, not a panic.
#[test]
fn bad_layouts_are_errors() {
    let ctx = context();
    let x = ctx.tensor("x", &[4, 8]).unwrap();
    let y = ctx.tensor("y", &[4, 3]).unwrap();
    for variant in FORCED {
        let mut plan = PlanBuilder::new(&ctx);
        // head_dim 6 is no multiple of 4; then a layout past the end of its buffers.
        let shape = AttentionShape::fused_qkv(2, 10, 4, 6);
        assert!(attention_with(&mut plan, variant, &shape, &x, &x, &x, None, &y).is_err(), "{variant:?}");
        let shape = AttentionShape::fused_qkv(2, 10, 4, 8);
        assert!(attention_with(&mut plan, variant, &shape, &x, &x, &x, None, &y).is_err(), "{variant:?}");
    }
}
