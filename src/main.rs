//! The `robouniview` command: adapter info, fixture verification, benchmarks.

use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use robouniview::bench::{self, ModelChoice};
use robouniview::gpu::{list_adapters, AdapterKind, BackendChoice, GpuContext, GpuOptions};
use robouniview::Result;

#[derive(Parser)]
#[command(name = "robouniview", version, about = "RoboUniView policy runtime on wgpu (WGSL kernels)")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Args, Clone)]
struct DeviceArgs {
    /// wgpu backend: auto, vulkan, gl, metal or dx12. `auto` prefers a discrete GPU, then an
    /// integrated one, then the software adapter (lavapipe).
    #[arg(long, default_value = "auto")]
    backend: String,
    /// Use the first adapter whose name contains this (case-insensitive).
    #[arg(long)]
    adapter: Option<String>,
    /// Force a kernel family (cpu or gpu) instead of choosing by adapter type.
    #[arg(long)]
    kernels: Option<String>,
}

impl DeviceArgs {
    fn options(&self) -> Result<GpuOptions> {
        let kernel_kind = match self.kernels.as_deref() {
            None => None,
            Some("cpu") => Some(AdapterKind::Cpu),
            Some("gpu") => Some(AdapterKind::Gpu),
            Some(other) => {
                return Err(robouniview::Error::BadInput { what: "--kernels".into(), message: format!("`{other}` (use cpu or gpu)") })
            }
        };
        Ok(GpuOptions { backend: self.backend.parse::<BackendChoice>()?, adapter_filter: self.adapter.clone(), kernel_kind })
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// List adapters, the chosen one, its features and limits.
    Info {
        #[command(flatten)]
        device: DeviceArgs,
    },
    /// Run every stage present in each fixture and compare with the PyTorch outputs.
    Verify {
        /// Fixture files (.safetensors, format in docs/fixtures.md).
        #[arg(required = true)]
        fixtures: Vec<String>,
        #[command(flatten)]
        device: DeviceArgs,
    },
    /// Per-stage latency on synthetic paper-size weights (default), or matmul GFLOP/s.
    Bench {
        /// paper, tiny, or a weight file.
        #[arg(long, default_value = "paper")]
        model: String,
        /// Comma-separated stages (preprocess, vit) or `all`.
        #[arg(long, default_value = "all")]
        stage: String,
        /// Timed steps.
        #[arg(long, default_value_t = 10)]
        steps: usize,
        /// Untimed steps first (the software adapter compiles kernels on first use).
        #[arg(long, default_value_t = 1)]
        warmup: usize,
        /// Time one matmul MxKxN instead of the model.
        #[arg(long)]
        matmul: Option<String>,
        /// Seed of the synthetic weights.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// One JSON object instead of a table.
        #[arg(long)]
        json: bool,
        /// GPU time per kernel instead of per stage (needs timestamp queries).
        #[arg(long)]
        profile: bool,
        #[command(flatten)]
        device: DeviceArgs,
    },
}

fn info(device: &DeviceArgs) -> Result<()> {
    let opts = device.options()?;
    println!("adapters ({:?}):", opts.backend);
    for a in list_adapters(opts.backend) {
        println!("  {}", robouniview::gpu::describe_adapter(&a.get_info()));
    }
    let ctx = GpuContext::new(&opts)?;
    println!("chosen: {}", ctx.describe());
    println!("kernel family: {:?}", ctx.kind);
    println!("features: {:?}", ctx.features);
    let l = &ctx.limits;
    println!("limits:");
    println!("  max_buffer_size                      {}", l.max_buffer_size);
    println!("  max_storage_buffer_binding_size      {}", l.max_storage_buffer_binding_size);
    println!("  max_storage_buffers_per_shader_stage {}", l.max_storage_buffers_per_shader_stage);
    println!("  max_compute_workgroup_storage_size   {}", l.max_compute_workgroup_storage_size);
    println!("  max_compute_invocations_per_workgroup {}", l.max_compute_invocations_per_workgroup);
    println!("  max_compute_workgroups_per_dimension {}", l.max_compute_workgroups_per_dimension);
    println!("  min_uniform_buffer_offset_alignment  {}", l.min_uniform_buffer_offset_alignment);
    let ai = ctx.adapter.get_info();
    println!("subgroup size: {}..{}", ai.subgroup_min_size, ai.subgroup_max_size);
    Ok(())
}

fn verify(fixtures: &[String], device: &DeviceArgs) -> Result<bool> {
    let ctx = GpuContext::new(&device.options()?)?;
    println!("adapter: {}", ctx.describe());
    let mut all_pass = true;
    for f in fixtures {
        println!("{f}:");
        match robouniview::verify::verify_file(&ctx, f) {
            Ok(reports) => {
                for r in &reports {
                    println!("  {}", r.line());
                    all_pass &= r.pass;
                }
            }
            Err(e) => {
                println!("  FAIL {e}");
                all_pass = false;
            }
        }
    }
    println!("{}", if all_pass { "all stages within tolerance" } else { "SOME STAGES FAILED" });
    Ok(all_pass)
}

#[allow(clippy::too_many_arguments)]
fn run_bench(model: &str, stage: &str, steps: usize, warmup: usize, matmul: Option<&str>, seed: u64, json: bool, profile: bool, device: &DeviceArgs) -> Result<()> {
    let ctx = GpuContext::new(&device.options()?)?;
    let report = match matmul {
        Some(m) => bench::bench_matmul(&ctx, bench::parse_matmul(m)?, steps, warmup)?,
        None => {
            let stages: Vec<String> = if stage == "all" {
                bench::STAGES.iter().map(|s| s.to_string()).collect()
            } else {
                stage.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect()
            };
            bench::bench_model(&ctx, &ModelChoice::parse(model), &stages, steps, warmup, seed, profile)?
        }
    };
    if json {
        println!("{}", report.to_json());
    } else {
        print!("{}", report.to_text());
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.cmd {
        Cmd::Info { device } => info(device).map(|_| true),
        Cmd::Verify { fixtures, device } => verify(fixtures, device),
        Cmd::Bench { model, stage, steps, warmup, matmul, seed, json, profile, device } => {
            run_bench(model, stage, *steps, *warmup, matmul.as_deref(), *seed, *json, *profile, device).map(|_| true)
        }
    };
    match result {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}
