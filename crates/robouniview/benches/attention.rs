//! Attention timing: `cargo bench --bench attention [-- [--only=VARIANT] [--shape=NAME] [--runs=N] [--budget=SECONDS]]`,
//! VARIANT one of generic, flash, flashsubgroup, flashsubgroupf16, cpu (case-insensitive).
//!
//! The shapes the model runs: the ViT-L self-attention (2 images x 16 heads x 257 tokens x 64,
//! fused QKV), the MPT decoder's causal ALiBi self-attention (16 heads x 12 tokens x 128, q and
//! k in buffers of their own, v inside fused QKV) and the gated cross-attention (12 query rows x
//! 8 heads x 64 over 464 media keys, K and V packed) and the perceiver's (64 latents x 8 heads x
//! 64 over 320 keys, K and V packed). Each shape and every kernel the adapter runs gets a plan
//! with that one dispatch, warmed up (the first run compiles the pipeline), then timed as
//! submit + wait. Prints median and best wall time, CPU time per run of all the process's threads
//! (on a CPU adapter: the kernel's cost, less sensitive than wall time to other processes on the
//! machine), and one greppable line per result:
//! `attention BxHxSxD[-kSK] variant median_ms`.
use std::time::{Duration, Instant};

use robouniview::internals::gpu::{GpuContext, GpuOptions, GpuTensor, PlanBuilder};
use robouniview::internals::ops::{attention_with, AttentionShape, AttentionVariant};

const RUNS: usize = 21;
const MIN_RUNS: usize = 5;
const TIME_BUDGET: Duration = Duration::from_secs(5);

/// Deterministic values in [-1, 1).
fn fill(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0) * scale
        })
        .collect()
}

struct Case {
    name: String,
    shape: AttentionShape,
    q: GpuTensor,
    k: GpuTensor,
    v: GpuTensor,
    o: GpuTensor,
}

fn cases(ctx: &GpuContext) -> Vec<Case> {
    let mut out = Vec::new();
    // ViT-L: fused QKV [2*257, 3*1024].
    let (b, s, h, d) = (2, 257, 16, 64);
    let w = h * d;
    let qkv = ctx.upload("qkv", &[b * s, 3 * w], &fill(b * s * 3 * w, 1, 1.0)).unwrap();
    out.push(Case {
        name: format!("{b}x{h}x{s}x{d}"),
        shape: AttentionShape::fused_qkv(b, s, h, d),
        q: qkv.clone(),
        k: qkv.clone(),
        v: qkv,
        o: ctx.tensor("o", &[b * s, w]).unwrap(),
    });
    // MPT: causal ALiBi, q and k normalised into their own buffers, v in fused QKV.
    let (s, h, d) = (12, 16, 128);
    let w = h * d;
    let shape = AttentionShape {
        batch: 1,
        heads: h,
        head_dim: d,
        seq_q: s,
        seq_k: s,
        q_offset: 0,
        q_stride: w,
        k_offset: 0,
        v_offset: 2 * w,
        k_stride: w,
        v_stride: 3 * w,
        o_stride: w,
        scale: 1.0 / (d as f32).sqrt(),
        causal: true,
        alibi_max: 8.0,
    };
    out.push(Case {
        name: format!("1x{h}x{s}x{d}"),
        shape,
        q: ctx.upload("q", &[s, w], &fill(s * w, 2, 1.0)).unwrap(),
        k: ctx.upload("k", &[s, w], &fill(s * w, 3, 1.0)).unwrap(),
        v: ctx.upload("qkv", &[s, 3 * w], &fill(s * 3 * w, 4, 1.0)).unwrap(),
        o: ctx.tensor("o", &[s, w]).unwrap(),
    });
    // Gated cross-attention: 12 query rows over 464 media keys, K | V packed.
    let (sq, sk, h, d) = (12, 464, 8, 64);
    let w = h * d;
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
        scale: 1.0 / (d as f32).sqrt(),
        causal: false,
        alibi_max: 0.0,
    };
    let kv = ctx.upload("kv", &[sk, 2 * w], &fill(sk * 2 * w, 5, 1.0)).unwrap();
    out.push(Case {
        name: format!("1x{h}x{sq}x{d}-k{sk}"),
        shape,
        q: ctx.upload("q", &[sq, w], &fill(sq * w, 6, 1.0)).unwrap(),
        k: kv.clone(),
        v: kv,
        o: ctx.tensor("o", &[sq, w]).unwrap(),
    });
    // Perceiver: 64 latents over the 256 gripper tokens and themselves, K | V packed.
    let (sq, sk, h, d) = (64, 320, 8, 64);
    let w = h * d;
    let shape = AttentionShape { seq_q: sq, seq_k: sk, ..out[2].shape.clone() };
    let kv = ctx.upload("kv", &[sk, 2 * w], &fill(sk * 2 * w, 7, 1.0)).unwrap();
    out.push(Case {
        name: format!("1x{h}x{sq}x{d}-k{sk}"),
        shape,
        q: ctx.upload("q", &[sq, w], &fill(sq * w, 8, 1.0)).unwrap(),
        k: kv.clone(),
        v: kv,
        o: ctx.tensor("o", &[sq, w]).unwrap(),
    });
    out
}

/// Nanoseconds of CPU time all threads of this process have run (Linux schedstat; lavapipe
/// runs the kernels on threads of its own), to tell cost from contention when another process
/// competes for the cores.
fn cpu_ns() -> Option<u64> {
    let mut total = 0;
    for t in std::fs::read_dir("/proc/self/task").ok()? {
        let stat = std::fs::read_to_string(t.ok()?.path().join("schedstat")).ok()?;
        total += stat.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(total)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let only = args.iter().find_map(|a| a.strip_prefix("--only="));
    let filter = args.iter().find_map(|a| a.strip_prefix("--shape="));
    let runs = args.iter().find_map(|a| a.strip_prefix("--runs=")).and_then(|r| r.parse().ok()).unwrap_or(RUNS);
    let budget = args
        .iter()
        .find_map(|a| a.strip_prefix("--budget="))
        .and_then(|r| r.parse().ok())
        .map(Duration::from_secs_f64)
        .unwrap_or(TIME_BUDGET);
    let ctx = GpuContext::new(&GpuOptions::default()).expect("a wgpu adapter");
    println!("adapter: {}", ctx.describe());
    for case in cases(&ctx) {
        if filter.is_some_and(|f| !case.name.contains(f)) {
            continue;
        }
        let mut variants = vec![
            AttentionVariant::Generic,
            AttentionVariant::Flash,
            AttentionVariant::FlashSubgroup,
            AttentionVariant::FlashSubgroupF16,
            AttentionVariant::Cpu,
        ];
        variants.retain(|v| only.is_none_or(|o| format!("{v:?}").eq_ignore_ascii_case(o)));
        for variant in variants {
            let mut plan = PlanBuilder::new(&ctx).without_timestamps();
            // A kernel this adapter cannot run (no subgroups, no SHADER_F16) is an error: skip it.
            if let Err(e) = attention_with(&mut plan, variant, &case.shape, &case.q, &case.k, &case.v, None, &case.o) {
                println!("{:>16} {variant:?}: skipped ({e})", case.name);
                continue;
            }
            let plan = plan.finish().unwrap();
            let t0 = Instant::now();
            plan.run(&ctx).unwrap();
            let first = t0.elapsed();
            plan.run(&ctx).unwrap();
            let mut times = Vec::new();
            let cpu0 = cpu_ns();
            let start = Instant::now();
            while times.len() < runs && (times.len() < MIN_RUNS || start.elapsed() < budget) {
                let t = Instant::now();
                plan.run(&ctx).unwrap();
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
            let cpu = match (cpu0, cpu_ns()) {
                (Some(a), Some(b)) => format!("  cpu {:.3} ms/run", (b - a) as f64 / 1e6 / times.len() as f64),
                _ => String::new(),
            };
            times.sort_by(|a, b| a.total_cmp(b));
            let med = times[times.len() / 2];
            let name = format!("{variant:?}").to_lowercase();
            println!(
                "{:>16} {name:>16}: median {med:8.3} ms  best {:8.3} ms{cpu}  ({} runs, first run {:.2} s)",
                case.name,
                times[0],
                times.len(),
                first.as_secs_f64()
            );
            println!("attention {} {name} {med:.3}", case.name);
        }
    }
}
