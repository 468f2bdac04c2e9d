//! The `robouniview` command: adapter info, fixture verification, benchmarks.

use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use robouniview::internals::gpu::{list_adapters, BackendChoice, GpuContext, GpuOptions, KernelTier, PipelineCacheDir};
use robouniview::internals::ops::WeightStorage;
use robouniview::policy::PolicyOptions;
use robouniview::Result;
use robouniview_cli::bench::{self, ModelChoice};
use robouniview_cli::{errln, outln};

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
    /// Force a kernel tier instead of choosing by what the adapter reports: cpu, gpu (f32
    /// operands), gpu-f16 (f16 operands for f16 weights; needs SHADER_F16) or gpu-coop
    /// (cooperative matrices, experimental). A tier whose feature is missing falls back.
    #[arg(long)]
    kernels: Option<String>,
    /// Folder of the on-disk pipeline cache, or `off`. Default: $ROBOUNIVIEW_CACHE_DIR, else
    /// the per-user cache folder ($XDG_CACHE_HOME/robouniview or ~/.cache/robouniview).
    #[arg(long)]
    pipeline_cache: Option<String>,
}

impl DeviceArgs {
    fn options(&self) -> Result<GpuOptions> {
        let kernel_tier = match self.kernels.as_deref() {
            None => None,
            Some(t) => Some(t.parse::<KernelTier>().map_err(|_| robouniview::Error::BadInput {
                what: "--kernels".into(),
                message: format!("`{t}` (use cpu, gpu, gpu-f16 or gpu-coop)"),
            })?),
        };
        let pipeline_cache = match self.pipeline_cache.as_deref() {
            None => PipelineCacheDir::Default,
            Some("off") | Some("") => PipelineCacheDir::Off,
            Some(dir) => PipelineCacheDir::At(dir.into()),
        };
        Ok(GpuOptions {
            backend: self.backend.parse::<BackendChoice>()?,
            adapter_filter: self.adapter.clone(),
            kernel_tier,
            pipeline_cache,
            ..Default::default()
        })
    }
}

#[derive(Args, Clone, Copy)]
struct StorageArgs {
    /// Store the matmul weights on the GPU as f16 (half the weight memory and traffic; sums
    /// stay f32). Any adapter: no shader-f16 feature needed. Where they are held (buffers, or
    /// textures alone on CPU adapters) is the runtime's choice per adapter.
    #[arg(long)]
    weights_f16: bool,
}

impl StorageArgs {
    fn storage(self) -> WeightStorage {
        if self.weights_f16 {
            WeightStorage::F16
        } else {
            WeightStorage::F32
        }
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// List adapters, the chosen one, its features and limits.
    Info {
        #[command(flatten)]
        device: DeviceArgs,
    },
    /// The kernel variants compiled into the runtime (expanded from shaders/ by build.rs): one
    /// line each, or with --show NAME that variant's WGSL, for review.
    Kernels {
        /// Print this variant's expanded WGSL.
        #[arg(long)]
        show: Option<String>,
    },
    /// Run every stage present in each fixture and compare with the PyTorch outputs.
    /// Weight files are validated; episodes are replayed through the policy from `--weights`.
    Verify {
        /// Fixture, weight or episode files (.safetensors, formats in docs/fixtures.md).
        #[arg(required = true)]
        fixtures: Vec<String>,
        /// Weights for episode files.
        #[arg(long)]
        weights: Option<String>,
        /// tokenizer.json for episode files (default: the one in the weight file's metadata).
        #[arg(long)]
        tokenizer: Option<String>,
        /// Relative tolerance of float stages instead of 1e-4 (f16 weights: 5e-2, see README;
        /// the default with --weights-f16).
        #[arg(long)]
        rel_tol: Option<f64>,
        #[command(flatten)]
        storage: StorageArgs,
        #[command(flatten)]
        device: DeviceArgs,
    },
    /// Many control steps on the tiny model (or a weight file), reporting resident memory and
    /// GPU buffers every `--every` steps; fails if either grows after the first sample.
    Soak {
        #[arg(long, default_value_t = 10000)]
        steps: usize,
        #[arg(long, default_value_t = 1000)]
        every: usize,
        /// A weight file instead of the tiny synthetic model.
        #[arg(long)]
        weights: Option<String>,
        #[command(flatten)]
        device: DeviceArgs,
    },
    /// Replay a recorded episode through the policy: one JSON line per step.
    Run {
        #[arg(long)]
        weights: String,
        /// tokenizer.json (default: the one in the weight file's metadata).
        #[arg(long)]
        tokenizer: Option<String>,
        #[arg(long)]
        episode: String,
        #[command(flatten)]
        storage: StorageArgs,
        #[command(flatten)]
        device: DeviceArgs,
    },
    /// One PNG of what the policy sees at a recorded step: each camera image with the projected
    /// workspace grid, a top-down map of which camera sees which grid cell, the cameras over the
    /// workspace, and (weights with the occupancy decoder) the predicted occupancy.
    View {
        /// A recorded episode (`docs/fixtures.md`): images and calibrations per step.
        #[arg(long)]
        episode: String,
        #[arg(long, default_value_t = 0)]
        step: usize,
        /// Output PNG.
        #[arg(long, default_value = "view.png")]
        out: String,
        /// Weights: their configuration chooses the grid; with the occupancy decoder, the step
        /// runs through the policy and the prediction is drawn.
        #[arg(long)]
        weights: Option<String>,
        /// The occupancy decoder's tensors, when the weights do not hold them (for example a
        /// converted pre-training checkpoint).
        #[arg(long)]
        occupancy_weights: Option<String>,
        /// tokenizer.json (default: the one in the weight file's metadata).
        #[arg(long)]
        tokenizer: Option<String>,
        /// Calibrations and images only; no model is loaded (check a new camera first).
        #[arg(long)]
        calib_only: bool,
        #[command(flatten)]
        storage: StorageArgs,
        #[command(flatten)]
        device: DeviceArgs,
    },
    /// Serve the policy over WebSocket (docs/server.md): msgpack requests and replies as openpi's
    /// policy server, one robot with its own history per connection, concurrent requests
    /// stepped together. Stops on SIGINT or SIGTERM.
    Serve {
        #[arg(long)]
        weights: String,
        /// tokenizer.json (default: the one in the weight file's metadata).
        #[arg(long)]
        tokenizer: Option<String>,
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        /// 0 picks a free port (printed on the `listening on` line).
        #[arg(long, default_value_t = 8000)]
        port: u16,
        /// Most requests stepped in one batch.
        #[arg(long, default_value_t = 8)]
        max_batch: usize,
        /// How long a batch's first request waits for others, in milliseconds.
        #[arg(long, default_value_t = 2.0)]
        batch_wait_ms: f64,
        /// Robot slots: the most connections served at once (each keeps its own LSTM history).
        #[arg(long, default_value_t = 32)]
        max_robots: usize,
        /// Largest message accepted, in bytes; a larger one closes its connection (code 1009).
        #[arg(long, default_value_t = robouniview_cli::serve::DEFAULT_MAX_MESSAGE_BYTES)]
        max_message_bytes: usize,
        #[command(flatten)]
        lab: robouniview_cli::serve::LabArgs,
        #[command(flatten)]
        storage: StorageArgs,
        #[command(flatten)]
        device: DeviceArgs,
    },
    /// N WebSocket clients against a running `robouniview serve`, each stepping synthetic
    /// observations (CALVIN's cameras) as fast as replies come: steps/s, round-trip latency,
    /// the server's step times and batch sizes.
    LoadTest {
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        #[arg(long, default_value_t = 8000)]
        port: u16,
        #[arg(long, default_value_t = 4)]
        clients: usize,
        /// Requests per client.
        #[arg(long, default_value_t = 20)]
        steps: usize,
        /// Longest wait for one reply, in seconds.
        #[arg(long, default_value_t = 120)]
        timeout_s: u64,
        /// One JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Per-stage latency on synthetic paper-size weights (default), or matmul GFLOP/s.
    Bench {
        /// paper, tiny, or a weight file.
        #[arg(long, default_value = "paper")]
        model: String,
        /// `all` (default): full control steps through the policy, every stage and the whole
        /// step. Or a comma-separated subset of the vision half: preprocess, cameras, vit,
        /// uvformer, gripper. Or `language`: the decoder (10 tokens), head and LSTM alone, which
        /// `--profile` breaks down by kernel.
        #[arg(long, default_value = "all")]
        stage: String,
        /// Timed steps (the default keeps the paper model on a 2-core CPU adapter near 5 minutes,
        /// its load included).
        #[arg(long, default_value_t = 5)]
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
        /// Throughput of batched steps instead: comma-separated batch sizes (`1,2,4,8`), B robots
        /// with their own histories per batch; steps/s and per-robot latency per size
        /// (`--steps` timed batches per size).
        #[arg(long)]
        batch: Option<String>,
        /// Write the synthetic weights of `--model paper` or `tiny` (`--seed`) to this
        /// .safetensors file, with their configuration and tokenizer, instead of benchmarking: a
        /// file to time a load from disk with `--model FILE` (the paper model is about 7 GB).
        #[arg(long, value_name = "FILE")]
        save_weights: Option<String>,
        #[command(flatten)]
        storage: StorageArgs,
        #[command(flatten)]
        device: DeviceArgs,
    },
}

fn kernels(show: Option<&str>) -> Result<()> {
    use robouniview::internals::gpu::kernels::ALL;
    match show {
        Some(name) => {
            let k = ALL.iter().find(|k| k.name == name).ok_or_else(|| robouniview::Error::BadInput {
                what: "--show".into(),
                message: format!("no kernel variant `{name}` (`robouniview kernels` lists them)"),
            })?;
            outln!("// {} from shaders/{} with [{}]", k.name, k.template, k.defines.join(" "));
            outln!("{}", k.source.trim_end());
        }
        None => {
            for k in ALL {
                outln!("{:40} shaders/{:28} {:5} lines  {}", k.name, k.template, k.source.lines().count(), k.defines.join(" "));
            }
        }
    }
    Ok(())
}

fn info(device: &DeviceArgs) -> Result<()> {
    let opts = device.options()?;
    outln!("adapters ({:?}; auto tries Vulkan, Metal and DX12 first, OpenGL only when none has an adapter), best first:", opts.backend);
    let adapters = list_adapters(opts.backend);
    let mut taken = false;
    for a in &adapters {
        let info = a.get_info();
        let matches = opts.adapter_filter.as_ref().is_none_or(|f| info.name.to_lowercase().contains(&f.to_lowercase()));
        let why = if taken {
            "not chosen: a better one ranks first (discrete, integrated, virtual, other, CPU; Vulkan first among equals)".to_string()
        } else if !matches {
            format!("not chosen: its name does not contain `{}`", opts.adapter_filter.as_deref().unwrap_or_default())
        } else {
            taken = true;
            "chosen".to_string()
        };
        outln!("  {} -- {why}", robouniview::internals::gpu::describe_adapter(&info));
        if let Some(note) = robouniview::internals::gpu::adapter_note(&info) {
            outln!("    warning: {note}");
        }
    }
    let ctx = GpuContext::new(&opts)?;
    outln!("chosen: {}", ctx.describe());
    match ctx.pipeline_cache_path() {
        Some(p) => outln!("pipeline cache: {}", p.display()),
        None => outln!("pipeline cache: none (switched off, or the adapter has no PIPELINE_CACHE)"),
    }
    outln!("kernel family: {:?}, tier: {}", ctx.kind, ctx.describe_kernels());
    outln!("cooperative matrices: {:?}", ctx.cooperative_matrices);
    outln!("features: {:?}", ctx.features);
    let l = &ctx.limits;
    outln!("limits:");
    outln!("  max_buffer_size                      {}", l.max_buffer_size);
    outln!("  max_storage_buffer_binding_size      {}", l.max_storage_buffer_binding_size);
    outln!("  max_storage_buffers_per_shader_stage {}", l.max_storage_buffers_per_shader_stage);
    outln!("  max_compute_workgroup_storage_size   {}", l.max_compute_workgroup_storage_size);
    outln!("  max_compute_invocations_per_workgroup {}", l.max_compute_invocations_per_workgroup);
    outln!("  max_compute_workgroups_per_dimension {}", l.max_compute_workgroups_per_dimension);
    outln!("  min_uniform_buffer_offset_alignment  {}", l.min_uniform_buffer_offset_alignment);
    outln!("subgroup size: {}..{}", ctx.info.subgroup_min_size, ctx.info.subgroup_max_size);
    Ok(())
}

fn verify(
    fixtures: &[String],
    weights: Option<&str>,
    tokenizer: Option<&str>,
    rel_tol: Option<f64>,
    storage: WeightStorage,
    device: &DeviceArgs,
) -> Result<bool> {
    use robouniview_cli::verify::{verify_path, VerifyOptions};
    let ctx = GpuContext::shared(&device.options()?)?;
    outln!("adapter: {}", ctx.describe());
    // f16 precision, f16 tolerance: f16 weights, or f16 operands for f32 weights (gpu-coop's
    // 16x16x16 f16 cooperative matrices).
    let f16 = storage == WeightStorage::F16 || ctx.rounds_f32_weights_to_f16();
    let rel_tol = rel_tol.or(f16.then_some(robouniview_cli::verify::F16_REL_TOL));
    if storage == WeightStorage::F16 {
        outln!("matmul weights stored as f16");
    } else if ctx.rounds_f32_weights_to_f16() {
        outln!("kernels: {}; float stages judged with the f16 tolerance", ctx.describe_kernels());
    }
    let options =
        VerifyOptions { weights: weights.map(String::from), tokenizer: tokenizer.map(String::from), storage, gpu: device.options()? };
    let mut all_pass = true;
    for f in fixtures {
        outln!("{f}:");
        match verify_path(&ctx, f, &options) {
            Ok(file) => {
                for w in &file.warnings {
                    outln!("  warning: {w}");
                }
                for r in file.reports {
                    let r = match rel_tol {
                        Some(t) => r.with_tolerance(t),
                        None => r,
                    };
                    outln!("  {}", r.line());
                    all_pass &= r.pass;
                }
            }
            Err(e) => {
                outln!("  FAIL {e}");
                all_pass = false;
            }
        }
    }
    outln!("{}", if all_pass { "all stages within tolerance" } else { "SOME STAGES FAILED" });
    Ok(all_pass)
}

#[allow(clippy::too_many_arguments)]
/// `bench --save-weights FILE`: the synthetic weights of `--model paper|tiny` to a file.
fn save_weights(model: &str, seed: u64, path: &str) -> Result<()> {
    let choice = ModelChoice::parse(model);
    if let ModelChoice::File(other) = &choice {
        return Err(robouniview::Error::BadInput {
            what: "--model".into(),
            message: format!("`{other}`: --save-weights writes the synthetic `paper` or `tiny` weights"),
        });
    }
    let (cfg, _) = choice.synthetic_config();
    let bytes = robouniview_cli::save_weights::save_synthetic(&cfg, seed, robouniview_cli::synthetic::TINY_TOKENIZER, path)?;
    outln!("wrote {path}: {model} (synthetic weights, seed {seed}), {:.1} MB", bytes as f64 / 1e6);
    Ok(())
}

fn run_bench(
    model: &str,
    stage: &str,
    steps: usize,
    warmup: usize,
    matmul: Option<&str>,
    seed: u64,
    json: bool,
    profile: bool,
    storage: WeightStorage,
    device: &DeviceArgs,
) -> Result<()> {
    let gpu = device.options()?;
    let model_choice = ModelChoice::parse(model);
    // The whole policy when the model has every stage and every stage is asked for.
    let full = matmul.is_none()
        && !profile
        && stage == "all"
        && match &model_choice {
            ModelChoice::File(p) => {
                robouniview::internals::model::config::ModelConfig::from_file(&robouniview::internals::weights::SafetensorsFile::open(p)?)?
                    .has_policy()
            }
            _ => true,
        };
    if full {
        let report = bench::bench_policy(&gpu, &model_choice, steps, warmup, seed, storage)?;
        return print_bench(&report, json);
    }
    let ctx = GpuContext::new(&gpu)?;
    let report = match matmul {
        Some(m) => bench::bench_matmul(&ctx, bench::parse_matmul(m)?, steps, warmup, storage)?,
        None if stage == "language" => bench::bench_language(&ctx, &model_choice, steps, warmup, seed, profile, storage)?,
        None => {
            let stages: Vec<String> = if stage == "all" {
                bench::STAGES.iter().map(|s| s.to_string()).collect()
            } else {
                stage.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect()
            };
            bench::bench_model(&ctx, &model_choice, &stages, steps, warmup, seed, profile, storage)?
        }
    };
    print_bench(&report, json)
}

#[allow(clippy::too_many_arguments)]
fn bench_batch(
    model: &str,
    batch: &str,
    steps: usize,
    warmup: usize,
    seed: u64,
    json: bool,
    storage: WeightStorage,
    device: &DeviceArgs,
) -> Result<()> {
    use robouniview_cli::bench_batch::{bench_batches, parse_batches};
    let batches = parse_batches(batch)?;
    let report = bench_batches(&device.options()?, &ModelChoice::parse(model), &batches, steps, warmup, seed, storage)?;
    if json {
        outln!("{}", report.to_json());
        Ok(())
    } else {
        robouniview_cli::output::text(&report.to_text())
    }
}

/// The report on standard output, its warnings (unused tensors of a weight file) on standard error.
fn print_bench(report: &bench::BenchReport, json: bool) -> Result<()> {
    for w in &report.warnings {
        errln!("warning: {w}");
    }
    if json {
        outln!("{}", report.to_json());
        Ok(())
    } else {
        robouniview_cli::output::text(&report.to_text())
    }
}

fn run_episode(weights: &str, tokenizer: Option<&str>, episode: &str, storage: WeightStorage, device: &DeviceArgs) -> Result<()> {
    use robouniview::policy::Policy;
    let ep = robouniview_cli::episode::Episode::open(episode)?;
    let mut policy =
        Policy::load(weights, tokenizer, &PolicyOptions { gpu: device.options()?, weight_storage: storage, ..Default::default() })?;
    errln!("adapter: {}; loaded in {:.0} ms; {} steps", policy.adapter_info(), policy.load_ms(), ep.steps);
    for w in policy.load_warnings() {
        errln!("warning: {w}");
    }
    for s in 0..ep.steps {
        let st = ep.step(s)?;
        if st.reset {
            policy.reset();
        }
        let a = policy.step(&st.observation()?)?;
        let line = serde_json::json!({
            "step": s,
            "reset": st.reset,
            "action": a.as_array(),
            "gripper_prob": a.gripper_prob,
            "latency_ms": a.latency_ms,
            "warnings": a.warnings,
        });
        outln!("{line}");
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn serve(
    weights: &str,
    tokenizer: Option<&str>,
    host: &str,
    port: u16,
    max_batch: usize,
    batch_wait_ms: f64,
    max_robots: usize,
    max_message_bytes: usize,
    lab: &robouniview_cli::serve::LabArgs,
    storage: WeightStorage,
    device: &DeviceArgs,
) -> Result<()> {
    use robouniview_cli::serve::{print_listening, serve, ServeOptions};
    if !(0.0..=10_000.0).contains(&batch_wait_ms) {
        return Err(robouniview::Error::BadInput { what: "--batch-wait-ms".into(), message: format!("{batch_wait_ms} (use 0 to 10000)") });
    }
    let options = lab.apply(ServeOptions {
        host: host.to_string(),
        port,
        max_batch,
        batch_wait: std::time::Duration::from_secs_f64(batch_wait_ms / 1e3),
        max_robots,
        max_message_bytes,
        ..Default::default()
    })?;
    let policy_options = PolicyOptions { gpu: device.options()?, weight_storage: storage, ..Default::default() };
    serve(weights, tokenizer, policy_options, options, print_listening)?;
    outln!("server stopped");
    Ok(())
}

fn view(req: robouniview_cli::view::ViewRequest, out: &str) -> Result<()> {
    use robouniview_cli::view::{render, write_png};
    let report = render(&req)?;
    for (role, c) in &report.coverage {
        let cells = c.heights_per_cell.iter().filter(|&&n| n > 0).count();
        println!(
            "{role} camera: sees {} of {} grid points ({} outside the image, {} behind it), {cells} of {} cells",
            c.seen,
            c.points,
            c.outside,
            c.behind,
            c.heights_per_cell.len()
        );
    }
    match &report.occupancy {
        Some(o) => println!("occupancy: {} x {} x {} voxels; {}", o.x, o.y, o.z, report.note),
        None => println!("occupancy: not drawn ({})", report.note),
    }
    write_png(out, &report.canvas)?;
    println!("wrote {out} ({} x {})", report.canvas.width, report.canvas.height);
    Ok(())
}

fn soak(steps: usize, every: usize, weights: Option<&str>, device: &DeviceArgs) -> Result<bool> {
    use robouniview_cli::soak;
    let gpu = device.options()?;
    let mut policy = match weights {
        Some(w) => robouniview::policy::Policy::load(w, None, &PolicyOptions { gpu, ..Default::default() })?,
        None => soak::tiny_policy(&gpu)?,
    };
    outln!("adapter: {}; {steps} steps, a reset every 50", policy.adapter_info());
    let t = std::time::Instant::now();
    let samples = soak::soak(&mut policy, steps, every, 50, |s| {
        outln!("step {:>7}  rss {:>8.1} MB  gpu buffers {}", s.step, s.rss_bytes as f64 / 1e6, s.gpu_buffers);
        Ok(())
    })?;
    let (Some(first), Some(last)) = (samples.first(), samples.last()) else { return Ok(true) };
    let growth = last.rss_bytes as f64 - first.rss_bytes as f64;
    // Allocator noise of a few MB is not growth; a leak of even 1 KB per step over 10,000 steps is.
    let ok = last.gpu_buffers == first.gpu_buffers && growth < 8e6;
    outln!(
        "{:.1} ms per step; rss {:+.1} MB from step {} to {}, gpu buffers {} -> {}: {}",
        t.elapsed().as_secs_f64() * 1e3 / steps.max(1) as f64,
        growth / 1e6,
        first.step,
        last.step,
        first.gpu_buffers,
        last.gpu_buffers,
        if ok { "no growth" } else { "GROWTH" }
    );
    Ok(ok)
}

/// The Vulkan loader and Mesa print `error: XDG_RUNTIME_DIR ...` at instance creation when the
/// variable is unset (headless machines, CI). A private mode-700 folder of our own silences them.
fn ensure_runtime_dir() {
    let ok = std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| std::path::Path::new(&d).is_dir());
    if ok {
        return;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::DirBuilderExt;
        // SAFETY of the environment write: called first thing in main, before any thread exists.
        let uid = std::fs::metadata("/proc/self").map(|m| std::os::unix::fs::MetadataExt::uid(&m)).unwrap_or(0);
        let dir = std::env::temp_dir().join(format!("robouniview-xdg-{uid}"));
        if std::fs::DirBuilder::new().mode(0o700).recursive(true).create(&dir).is_ok() {
            std::env::set_var("XDG_RUNTIME_DIR", &dir);
        }
    }
}

/// Logs go to stderr through `env_logger`: `RUST_LOG` chooses (for example
/// `RUST_LOG=wgpu_hal=warn` shows the driver's messages); by default only this program's
/// warnings and every crate's errors.
fn init_logger() {
    let env = env_logger::Env::default().default_filter_or("error,robouniview=warn,robouniview_cli=warn");
    env_logger::Builder::from_env(env).format_timestamp(None).init();
}

fn main() -> ExitCode {
    ensure_runtime_dir();
    init_logger();
    let cli = Cli::parse();
    let result = match &cli.cmd {
        Cmd::Info { device } => info(device).map(|_| true),
        Cmd::Kernels { show } => kernels(show.as_deref()).map(|_| true),
        Cmd::Verify { fixtures, weights, tokenizer, rel_tol, storage, device } => {
            verify(fixtures, weights.as_deref(), tokenizer.as_deref(), *rel_tol, storage.storage(), device)
        }
        Cmd::Soak { steps, every, weights, device } => soak(*steps, *every, weights.as_deref(), device),
        Cmd::Run { weights, tokenizer, episode, storage, device } => {
            run_episode(weights, tokenizer.as_deref(), episode, storage.storage(), device).map(|_| true)
        }
        Cmd::View { episode, step, out, weights, occupancy_weights, tokenizer, calib_only, storage, device } => {
            device.options().and_then(|gpu| {
                let req = robouniview_cli::view::ViewRequest {
                    episode,
                    step: *step,
                    weights: weights.as_deref(),
                    occupancy_weights: occupancy_weights.as_deref(),
                    tokenizer: tokenizer.as_deref(),
                    calib_only: *calib_only,
                    options: PolicyOptions { gpu, weight_storage: storage.storage(), ..Default::default() },
                };
                view(req, out).map(|_| true)
            })
        }
        Cmd::Serve { weights, tokenizer, host, port, max_batch, batch_wait_ms, max_robots, max_message_bytes, lab, storage, device } => {
            serve(
                weights,
                tokenizer.as_deref(),
                host,
                *port,
                *max_batch,
                *batch_wait_ms,
                *max_robots,
                *max_message_bytes,
                lab,
                storage.storage(),
                device,
            )
            .map(|_| true)
        }
        Cmd::Bench { model, seed, save_weights: Some(path), .. } => save_weights(model, *seed, path).map(|_| true),
        Cmd::Bench { model, steps, warmup, seed, json, batch: Some(batch), storage, device, .. } => {
            bench_batch(model, batch, *steps, *warmup, *seed, *json, storage.storage(), device).map(|_| true)
        }
        Cmd::Bench { model, stage, steps, warmup, matmul, seed, json, profile, batch: None, save_weights: None, storage, device } => {
            run_bench(model, stage, *steps, *warmup, matmul.as_deref(), *seed, *json, *profile, storage.storage(), device).map(|_| true)
        }
        Cmd::LoadTest { host, port, clients, steps, timeout_s, json } => {
            robouniview_cli::load_test::load_test(host, *port, *clients, *steps, std::time::Duration::from_secs(*timeout_s)).and_then(|r| {
                if *json {
                    outln!("{}", r.to_json());
                    Ok(true)
                } else {
                    robouniview_cli::output::text(&r.to_text()).map(|_| true)
                }
            })
        }
    };
    match result {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => robouniview_cli::output::exit_for(&e),
    }
}
