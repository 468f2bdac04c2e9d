//! Matmul timing:
//! `cargo bench --bench kernels [-- [MxKxN ...] [--naive] [--only=VARIANT,...] [--storage=f32|f16|rows|texture|f16-texture]]`.
//!
//! For each shape (default: the ViT-L linear layers at batch 2, and one image; then the
//! decoder's M = 10 and M = 12 products, where weight traffic dominates), each variant and each
//! weight storage (f32 and f16 panels as uploaded; `rows`: f32 `[K, N]` rows, the layout of
//! weights other kernels write; `texture`, `f16-texture`: the panels as texels too, which the CPU
//! kernels read), records a plan with that one matmul (bias, no activation), runs
//! it until the pipeline is compiled and caches are warm, then times submit + wait of each run.
//! Prints median and p90 and one greppable line per result: `matmul MxKxN variant median_ms
//! gflops`, the variant suffixed `-f16` for f16 weights (`cpugemv-f16`) and `-rows` for rows.
//! Variants: cpu (the CPU family's choice), cputiles, cputilesxtexture (x read from a texture), cpugemv, gpu, naive.
//! The naive kernel runs only for small shapes (under 0.5 GFLOP) unless `--naive` is given.
use std::time::{Duration, Instant};

use robouniview::internals::gpu::{GpuContext, GpuOptions, PlanBuilder};
use robouniview::internals::ops::matmul::{matmul_with, MatmulVariant};
use robouniview::internals::ops::{Activation, Linear, Placement, WeightStorage};

const DEFAULT_SHAPES: [(usize, usize, usize); 8] = [
    (257, 1024, 4096),
    (514, 1024, 3072),
    (514, 4096, 1024),
    (514, 1024, 4096),
    (10, 2048, 8192),
    (10, 2048, 6144),
    (12, 2048, 8192),
    (12, 8192, 2048),
];
/// Timed runs per result, fewer when a run is slow (the GPU-style kernel on a CPU adapter).
const RUNS: usize = 15;
const MIN_RUNS: usize = 3;
const TIME_BUDGET: Duration = Duration::from_secs(4);
const NAIVE_MAX_FLOP: f64 = 0.5e9;

fn parse_shape(s: &str) -> Option<(usize, usize, usize)> {
    let v: Vec<usize> = s.split('x').map(|p| p.parse().ok()).collect::<Option<_>>()?;
    (v.len() == 3 && v.iter().all(|&d| d > 0)).then(|| (v[0], v[1], v[2]))
}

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

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// Jiffies the whole machine spent busy and jiffies this process used (Linux), to tell when
/// another process competed for the CPUs during a measurement.
fn cpu_jiffies() -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let f: Vec<u64> = stat.lines().next()?.split_whitespace().skip(1).filter_map(|v| v.parse().ok()).collect();
    let busy = f.get(..8)?.iter().sum::<u64>() - f[3] - f[4];
    let me = std::fs::read_to_string("/proc/self/stat").ok()?;
    let me: Vec<u64> = me.rsplit(')').next()?.split_whitespace().skip(11).take(2).filter_map(|v| v.parse().ok()).collect();
    Some((busy, me.iter().sum()))
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let force_naive = args.iter().any(|a| a == "--naive");
    let only: Option<Vec<String>> =
        args.iter().find_map(|a| a.strip_prefix("--only=")).map(|o| o.split(',').map(str::to_lowercase).collect());
    // (name suffix, precision and placement; `None`: f32 `[K, N]` rows).
    type Form = (&'static str, Option<(WeightStorage, Placement)>);
    const F32: Form = ("", Some((WeightStorage::F32, Placement::Buffer)));
    const F16: Form = ("-f16", Some((WeightStorage::F16, Placement::Buffer)));
    let storages: Vec<Form> = match args.iter().find_map(|a| a.strip_prefix("--storage=")) {
        Some("f32") => vec![F32],
        Some("f16") => vec![F16],
        Some("rows") => vec![("-rows", None)],
        // Texels for the CPU kernels, with the buffer beside them for the others.
        Some("texture") => vec![("-texture", Some((WeightStorage::F32, Placement::BufferAndTexture)))],
        Some("f16-texture") => vec![("-f16-texture", Some((WeightStorage::F16, Placement::BufferAndTexture)))],
        Some(other) => panic!("--storage={other}: use f32, f16, rows, texture or f16-texture"),
        None => vec![F32, F16],
    };
    let mut shapes: Vec<_> = args.iter().filter_map(|a| parse_shape(a)).collect();
    if shapes.is_empty() {
        shapes = DEFAULT_SHAPES.to_vec();
    }
    let ctx = GpuContext::new(&GpuOptions::default()).expect("a wgpu adapter");
    println!("adapter: {}", ctx.describe());
    for &(m, k, n) in &shapes {
        let flop = 2.0 * (m * k * n) as f64;
        let x = ctx.upload("x", &[m, k], &fill(m * k, 1, 1.0)).unwrap();
        let w = fill(k * n, 2, 1.0 / (k as f32).sqrt());
        let lins: Vec<(&str, Linear)> = storages
            .iter()
            .map(|&(suffix, form)| {
                let b = Some(ctx.upload("b", &[n], &fill(n, 3, 0.1)).unwrap());
                let lin = match form {
                    None => Linear::rows(ctx.upload("w", &[k, n], &w).unwrap(), b).unwrap(),
                    Some((s, p)) => Linear::upload(&ctx, "w", k, n, &w, b, s, p).unwrap(),
                };
                (suffix, lin)
            })
            .collect();
        drop(w);
        let y = ctx.tensor("y", &[m, n]).unwrap();
        let mut variants =
            vec![MatmulVariant::Cpu, MatmulVariant::CpuTiles, MatmulVariant::CpuTilesXTexture, MatmulVariant::CpuGemv, MatmulVariant::Gpu];
        if force_naive || flop <= NAIVE_MAX_FLOP || only.as_ref().is_some_and(|o| o.iter().any(|v| v == "naive")) {
            variants.push(MatmulVariant::Naive);
        }
        variants.retain(|v| only.as_ref().is_none_or(|o| o.contains(&format!("{v:?}").to_lowercase())));
        for (variant, (suffix, lin)) in variants.iter().flat_map(|&v| lins.iter().map(move |l| (v, l))) {
            let mut plan = PlanBuilder::new(&ctx);
            matmul_with(&mut plan, variant, x.mat(), m, lin, y.mat(), Activation::None, false).unwrap();
            let plan = plan.finish().unwrap();
            // Warm-up: the first run compiles the pipeline (lavapipe compiles at first dispatch);
            // a second one warms caches unless runs are slow anyway.
            let t0 = Instant::now();
            plan.run(&ctx).unwrap();
            let first = t0.elapsed();
            if first < Duration::from_secs(1) {
                plan.run(&ctx).unwrap();
            }
            let mut times = Vec::new();
            let jiffies0 = cpu_jiffies();
            let start = Instant::now();
            while times.len() < RUNS && (times.len() < MIN_RUNS || start.elapsed() < TIME_BUDGET) {
                let t = Instant::now();
                plan.run(&ctx).unwrap();
                times.push(t.elapsed().as_secs_f64());
            }
            let wall = start.elapsed().as_secs_f64();
            // Share of the machine's CPU time other processes took while we measured.
            let foreign = match (jiffies0, cpu_jiffies()) {
                (Some((b0, m0)), Some((b1, m1))) => (b1 - b0).saturating_sub(m1 - m0) as f64 / 100.0 / wall,
                _ => 0.0,
            };
            times.sort_by(|a, b| a.total_cmp(b));
            let (med, p90) = (percentile(&times, 0.5), percentile(&times, 0.9));
            let name = format!("{variant:?}{suffix}").to_lowercase();
            println!(
                "{m}x{k}x{n} {name:>13}: median {:8.2} ms  p90 {:8.2} ms  {:6.1} GFLOP/s  ({} runs, first run {:.2} s){}",
                med * 1e3,
                p90 * 1e3,
                flop / med / 1e9,
                times.len(),
                first.as_secs_f64(),
                if foreign > 0.05 { format!("  [other processes used {:.0}% of a core: noisy]", foreign * 100.0) } else { String::new() }
            );
            println!("matmul {m}x{k}x{n} {name} {:.3} {:.2}", med * 1e3, flop / med / 1e9);
        }
    }
}
