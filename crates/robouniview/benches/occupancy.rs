//! Occupancy decoder timing on the paper configuration: `cargo bench --bench occupancy
//! [-- [--runs=N] [--tiny] [--channels=C] [--profile]]`.
//!
//! The decoder (1024 -> 128 x 10 heights over the 20 x 20 grid, out 4 x 40 x 80 x 80) with
//! seeded synthetic weights (`weights::Synthetic`, the shapes of the authors' tensors) on a
//! seeded unified view; one untimed run (pipeline compilation), then `--runs` timed runs
//! (default 2: on a 2-core CPU adapter one run takes tens of seconds). Prints load time, wall
//! time per run (record + submit + wait + read back, as `OccupancyHead::run` does), GPU time
//! when the adapter has timestamps, the multiply-add count and the GPU memory, and one
//! greppable line: `occupancy paper median_ms`.
use std::time::Instant;

use robouniview::internals::gpu::{GpuContext, GpuOptions, PlanBuilder};
use robouniview::internals::model::occupancy::{tensor_specs, OccupancyConfig, OccupancyHead};
use robouniview::internals::model::reference_points::GridConfig;
use robouniview::internals::weights::Synthetic;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let runs = args.iter().find_map(|a| a.strip_prefix("--runs=")).and_then(|v| v.parse().ok()).unwrap_or(2usize).max(1);
    let grid = GridConfig::default();
    let mut cfg = OccupancyConfig::paper(&grid);
    if args.iter().any(|a| a == "--tiny") {
        cfg = OccupancyConfig { in_channels: 64, channels: 8, z: 4, ..cfg };
    }
    // A narrower decoder for comparing kernel changes quickly (the cost grows as channels^2).
    if let Some(c) = args.iter().find_map(|a| a.strip_prefix("--channels=")).and_then(|v| v.parse().ok()) {
        cfg.channels = c;
    }
    let ctx = GpuContext::new(&GpuOptions::default()).expect("a wgpu adapter");
    println!("adapter: {}", ctx.describe());
    let src = Synthetic { seed: 0 };
    let t0 = Instant::now();
    let head = OccupancyHead::load(&ctx, &src, &cfg).expect("load");
    let q = cfg.grid[0] * cfg.grid[1];
    let mut s = 1u64;
    let uv: Vec<f32> = (0..q * cfg.in_channels)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    let tokens = ctx.upload("uv", &[q, cfg.in_channels], &uv).expect("upload");
    ctx.wait(None).expect("wait");
    println!("config {cfg:?}; load {:.0} ms", t0.elapsed().as_secs_f64() * 1e3);
    let macs = macs(&cfg);
    println!("{:.1} G multiply-adds per run; weights {} tensors", macs / 1e9, tensor_specs(&cfg).expect("specs").len());
    let t = Instant::now();
    head.run(&ctx, &tokens).expect("warm-up run");
    println!("warm-up (compiles the kernels): {:.0} ms", t.elapsed().as_secs_f64() * 1e3);
    let mut ms = Vec::new();
    for _ in 0..runs {
        let t = Instant::now();
        let occ = head.run(&ctx, &tokens).expect("run");
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        assert_eq!([occ.z, occ.x, occ.y], [4 * cfg.z, 4 * cfg.grid[0], 4 * cfg.grid[1]]);
    }
    // GPU time of the decoder alone, from a plan with timestamps (when the adapter has them);
    // `--profile`: per dispatch.
    let profile = args.iter().any(|a| a == "--profile");
    let mut plan = if profile { PlanBuilder::profiling(&ctx) } else { PlanBuilder::new(&ctx) };
    head.record(&mut plan, &tokens).expect("record");
    let plan = plan.finish().expect("plan");
    plan.run(&ctx).expect("run");
    let stages = plan.stage_gpu_ms(&ctx).expect("timestamps");
    if profile {
        for (name, ms) in stages.iter().flatten() {
            println!("  {name:<40} {ms:>9.1} ms");
        }
    }
    let gpu = stages.map(|v| v.iter().map(|(_, m)| m).sum::<f64>());
    ms.sort_by(f64::total_cmp);
    let median = ms[ms.len() / 2];
    println!(
        "runs {runs}: median {median:.0} ms, best {:.0} ms ({:.1} GFLOP/s); gpu {}; gpu memory {:.0} MB",
        ms[0],
        2.0 * macs / ms[0] / 1e6,
        gpu.map(|g| format!("{g:.0} ms")).unwrap_or_else(|| "no timestamps".into()),
        ctx.bytes_allocated() as f64 / 1e6
    );
    let name = if cfg == OccupancyConfig::paper(&grid) { "paper".to_string() } else { format!("channels{}", cfg.channels) };
    println!("occupancy {name} {median:.1}");
}

/// Multiply-adds of the convolutions (the pool, upsampling and transpose are memory-bound).
fn macs(c: &OccupancyConfig) -> f64 {
    let (ch, z, x, y) = (c.channels as f64, c.z as f64, c.grid[0] as f64, c.grid[1] as f64);
    let full = z * x * y;
    let k = 27.0;
    c.in_channels as f64 * ch * full
        + full * k * ch * ch * 2.0
        + full / 8.0 * k * (ch * 2.0 * ch + 4.0 * ch * ch + 2.0 * ch * ch)
        + full * k * ch * ch * 2.0
        + full * k * ch * ch * 2.0
        + full * 8.0 * k * (ch * ch / 2.0 + ch * ch / 4.0)
        + full * 64.0 * (k * ch * ch / 8.0 + ch / 4.0 * c.out_channels as f64)
}
