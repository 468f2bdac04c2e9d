//! `robouniview bench`: per-stage latency (median, p90) of the forward pass, and matmul GFLOP/s.
//! Wall-clock per stage is measured around submit + wait of that stage alone; GPU timestamps
//! are added where the adapter offers them.

use std::time::Instant;

use crate::synthetic::{synthetic_image, SyntheticStep, TINY_TOKENIZER};
use robouniview::camera::Camera;
use robouniview::error::{Error, Result};
use robouniview::internals::gpu::{GpuContext, Plan, PlanBuilder, PlanStats, StageCounts};
use robouniview::internals::model::config::ModelConfig;
use robouniview::internals::model::media::MediaEncoder;
use robouniview::internals::model::probe::Stepwise;
use robouniview::internals::model::vit::Vit;
use robouniview::internals::model::{expected_tensors, unused_tensors, WeightStorage};
use robouniview::internals::ops::{self, Activation, Linear};
use robouniview::internals::weights::{SafetensorsFile, Synthetic, WeightSource};
use robouniview::preprocess::RgbImage;

/// Stages `bench` knows, in pipeline order.
pub const STAGES: &[&str] = &["preprocess", "cameras", "vit", "uvformer", "gripper"];

/// The language half as a stage of its own (`--stage language`): the decoder over a prompt of
/// this many tokens (the bench policy's prompt), the head's feature and one LSTM step.
pub const LANGUAGE_TOKENS: usize = 10;

#[derive(Debug, Clone)]
pub struct StageTiming {
    pub name: String,
    pub median_ms: f64,
    pub p90_ms: f64,
    pub gpu_median_ms: Option<f64>,
}

#[derive(Debug, Clone)]
pub struct BenchReport {
    pub adapter: String,
    pub backend: String,
    pub device_type: String,
    pub kernels: String,
    pub model: String,
    pub load_ms: f64,
    /// Where the load's time went (policy benchmarks), and the first step's latency (no
    /// warm-up before it: what a robot's first action waits for after the load).
    pub load_stats: Option<robouniview::LoadStats>,
    pub first_step_ms: Option<f64>,
    pub steps: usize,
    pub stages: Vec<StageTiming>,
    pub matmul: Option<(String, f64, f64)>, // (shape, median ms, GFLOP/s)
    /// `--profile`: GPU ms per stage/kernel, one value per timed step.
    pub profile: Vec<(String, Vec<f64>)>,
    /// Bytes of the model's weights as f32, and the process's peak resident memory.
    pub weight_bytes: u64,
    pub peak_rss_bytes: u64,
    /// How the matmul weights were stored on the GPU.
    pub weight_storage: WeightStorage,
    /// Bytes of all GPU buffers (weights and activations) when the timing started.
    pub gpu_bytes: u64,
    /// Bytes of the weight textures (not buffers, so not in `gpu_bytes`) when the timing started.
    pub texture_bytes: u64,
    /// What the load of a weight file noticed (unused tensors, tokenizer settings switched off).
    pub warnings: Vec<String>,
    /// Dispatches, compute passes and buffer copies per GPU stage, as the benchmarked plans
    /// record them; `counts_total`: the whole step's submission (only where one step is one
    /// submission, `bench` of the whole policy).
    pub counts: PlanStats,
    pub counts_total: bool,
}

/// Median and 90th percentile (nearest rank).
pub fn percentiles(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let median = if s.len() % 2 == 1 { s[s.len() / 2] } else { (s[s.len() / 2 - 1] + s[s.len() / 2]) / 2.0 };
    let p90 = s[((s.len() as f64 * 0.9).ceil() as usize).clamp(1, s.len()) - 1];
    (median, p90)
}

pub fn parse_matmul(s: &str) -> Result<(usize, usize, usize)> {
    let parts: Vec<&str> = s.split(['x', 'X']).collect();
    let bad = || Error::BadInput { what: "--matmul".into(), message: format!("`{s}` is not MxKxN (e.g. 257x1024x4096)") };
    if parts.len() != 3 {
        return Err(bad());
    }
    let v: Vec<usize> = parts.iter().map(|p| p.trim().parse::<usize>().map_err(|_| bad())).collect::<Result<_>>()?;
    if v.contains(&0) {
        return Err(bad());
    }
    Ok((v[0], v[1], v[2]))
}

fn report_base(ctx: &GpuContext, model: &str) -> BenchReport {
    BenchReport {
        adapter: ctx.info.name.clone(),
        backend: format!("{:?}", ctx.info.backend),
        device_type: format!("{:?}", ctx.info.device_type),
        kernels: ctx.describe_kernels(),
        model: model.into(),
        load_ms: 0.0,
        load_stats: None,
        first_step_ms: None,
        steps: 0,
        stages: Vec::new(),
        matmul: None,
        profile: Vec::new(),
        weight_bytes: 0,
        peak_rss_bytes: 0,
        weight_storage: WeightStorage::F32,
        gpu_bytes: ctx.bytes_allocated(),
        texture_bytes: ctx.texture_bytes(),
        warnings: Vec::new(),
        counts: PlanStats::default(),
        counts_total: false,
    }
}

fn storage_name(s: WeightStorage) -> &'static str {
    match s {
        WeightStorage::F32 => "f32",
        WeightStorage::F16 => "f16",
    }
}

/// Time one matmul `[M,K] x [K,N]` with bias, as every Linear layer runs it, with its weight in
/// `storage`.
pub fn bench_matmul(
    ctx: &GpuContext,
    (m, k, n): (usize, usize, usize),
    steps: usize,
    warmup: usize,
    storage: WeightStorage,
) -> Result<BenchReport> {
    // Every size checked against the adapter before the host builds any data for it.
    ctx.check_tensor("bench.x", &[m, k])?;
    ctx.check_tensor("bench.w", &[k, n])?;
    ctx.check_tensor("bench.y", &[m, n])?;
    let fill = |len: usize, seed: u32| -> Vec<f32> {
        (0..len).map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32 / (1u32 << 24) as f32 - 0.5).collect()
    };
    let x = ctx.upload("bench.x", &[m, k], &fill(m * k, 1))?;
    // Stored as the model loader would store it, so the product runs the model's kernel.
    let bias = Some(ctx.upload("bench.b", &[n], &fill(n, 3))?);
    let lin = Linear::upload(ctx, "bench.w", k, n, &fill(k * n, 2), bias, storage, ops::placement_for(ctx))?;
    let y = ctx.tensor("bench.y", &[m, n])?;
    let mut plan = PlanBuilder::new(ctx);
    plan.stage("matmul");
    ops::matmul(&mut plan, x.mat(), m, &lin, y.mat(), Activation::None, false)?;
    let plan = plan.finish()?;
    for _ in 0..warmup {
        plan.run(ctx)?;
    }
    let mut times = Vec::new();
    let mut gpu = Vec::new();
    for _ in 0..steps.max(1) {
        let t = Instant::now();
        plan.run(ctx)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        if let Some(g) = plan.stage_gpu_ms(ctx)? {
            gpu.push(g[0].1);
        }
    }
    let (median, p90) = percentiles(&times);
    let mut r = report_base(ctx, "matmul");
    r.counts = plan.stats();
    r.weight_storage = storage;
    r.steps = times.len();
    let shape = format!("{m}x{k}x{n}");
    r.stages.push(StageTiming {
        name: "matmul".into(),
        median_ms: median,
        p90_ms: p90,
        gpu_median_ms: if gpu.is_empty() { None } else { Some(percentiles(&gpu).0) },
    });
    let flops = 2.0 * m as f64 * n as f64 * k as f64;
    r.matmul = Some((shape, median, flops / (median * 1e-3) / 1e9));
    Ok(r)
}

/// The benchmarked vision stages: the whole vision half, or the ViT alone (a file without the
/// UVFormer).
enum Vision {
    Half(Box<MediaEncoder>),
    Vit(Box<Vit>),
}

impl Vision {
    fn stepwise(&self) -> &dyn Stepwise {
        match self {
            Vision::Half(m) => m.as_ref(),
            Vision::Vit(v) => v.as_ref(),
        }
    }
}

pub enum ModelChoice {
    Paper,
    Tiny,
    File(String),
}

impl ModelChoice {
    pub fn parse(s: &str) -> Self {
        match s {
            "paper" => Self::Paper,
            "tiny" => Self::Tiny,
            f => Self::File(f.to_string()),
        }
    }

    /// The configuration and name of the synthetic models: the paper's for `Paper`, else the
    /// tiny one (callers take a file's configuration from the file).
    pub fn synthetic_config(&self) -> (ModelConfig, &'static str) {
        match self {
            Self::Paper => (ModelConfig::paper(), "paper"),
            _ => (ModelConfig::tiny(), "tiny"),
        }
    }
}

/// Per-stage latency of the model. `profile`: instead, GPU time per kernel (every dispatch timed
/// on its own, summed by stage/kernel), which needs timestamp queries.
#[allow(clippy::too_many_arguments)]
pub fn bench_model(
    ctx: &GpuContext,
    model: &ModelChoice,
    stages: &[String],
    steps: usize,
    warmup: usize,
    seed: u64,
    profile: bool,
    storage: WeightStorage,
) -> Result<BenchReport> {
    check_profile(ctx, profile)?;
    if stages.is_empty() {
        return Err(Error::BadInput { what: "--stage".into(), message: format!("names no stage (known: {}, all)", STAGES.join(", ")) });
    }
    for s in stages {
        if !STAGES.contains(&s.as_str()) {
            return Err(Error::BadInput {
                what: "--stage".into(),
                message: format!("unknown stage `{s}` (known: {}, all)", STAGES.join(", ")),
            });
        }
    }
    let t_load = Instant::now();
    let source = BenchSource::open(model, seed)?;
    let (cfg, src, name) = (&source.cfg, source.weights(), &source.name);
    let vc = cfg.vision.clone();
    // With the UVFormer and gripper branch configured, the vision half is benchmarked whole.
    let mut vision = match cfg.media() {
        Ok(mc) => Vision::Half(Box::new(MediaEncoder::load(ctx, src, storage, &mc)?)),
        Err(_) => Vision::Vit(Box::new(Vit::load(ctx, src, storage, &vc, 2)?)),
    };
    let mut plan = if profile { PlanBuilder::profiling(ctx) } else { PlanBuilder::new(ctx) };
    vision.stepwise().record(&mut plan)?;
    let plan = plan.finish()?;
    ctx.wait(None)?;
    let mut report = report_base(ctx, name);
    report.weight_storage = storage;
    report.load_ms = t_load.elapsed().as_secs_f64() * 1e3;
    // Each stage asked for runs as a submission of its own here (profile mode: single kernels).
    if !profile {
        report.counts = plan.stats();
        report.counts.stages.retain(|c| stages.contains(&c.name));
    }
    if let ModelChoice::File(_) = model {
        // Unused against everything the file describes, not only the stages benchmarked.
        let specs = match (cfg.full(), cfg.media()) {
            (Ok(full), _) => expected_tensors(&full)?,
            (_, Ok(mc)) => expected_tensors(&mc)?,
            _ => expected_tensors(&vc)?,
        };
        let unused = unused_tensors(src, &specs, cfg.decoder.as_ref());
        report.warnings = unused.into_iter().map(|n| format!("weight file has an unused tensor `{n}`")).collect();
    }

    let cams = (Camera::calvin_static(), Camera::example_gripper());
    let static_img = synthetic_image(cams.0.width, cams.0.height, 0);
    let gripper_img = synthetic_image(cams.1.width, cams.1.height, 1);
    let mut pre = vc.preprocessor(2);
    let names = plan.stage_names().iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let wanted: Vec<bool> = names.iter().map(|n| stages.iter().any(|s| s == n)).collect();
    let mut host: Vec<(&str, Vec<f64>)> = vec![("preprocess", Vec::new()), ("cameras", Vec::new())];
    let mut wall: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    let mut gpu: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    for step in 0..warmup.max(1) + steps.max(1) {
        let timed = step >= warmup.max(1);
        let t = Instant::now();
        let images = [
            ("static camera", &RgbImage::new("static camera", cams.0.width, cams.0.height, &static_img)?),
            ("gripper camera", &RgbImage::new("gripper camera", cams.1.width, cams.1.height, &gripper_img)?),
        ];
        let normalized = pre.prepare(&images)?;
        match &vision {
            Vision::Half(m) => m.write_images(ctx, normalized)?,
            Vision::Vit(v) => v.write_images(ctx, normalized)?,
        }
        let pre_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        if let Vision::Half(m) = &mut vision {
            m.set_cameras(ctx, [&cams.0, &cams.1])?;
        }
        let cam_ms = t.elapsed().as_secs_f64() * 1e3;
        if timed {
            host[0].1.push(pre_ms);
            host[1].1.push(cam_ms);
        }
        if profile {
            plan.run(ctx)?;
            if timed {
                add_profile(&mut report, plan.stage_gpu_ms(ctx)?);
            }
            continue;
        }
        // The first (warm-up) step runs every stage so later stages read real inputs.
        for (i, w) in wanted.iter().enumerate() {
            if !w && timed {
                continue;
            }
            run_stage_timed(ctx, &plan, i, timed.then_some((&mut wall[i], &mut gpu[i])))?;
        }
    }
    report.steps = steps.max(1);
    let timing = |name: &str, t: &[f64], g: &[f64]| {
        let (median, p90) = percentiles(t);
        StageTiming {
            name: name.into(),
            median_ms: median,
            p90_ms: p90,
            gpu_median_ms: if g.is_empty() { None } else { Some(percentiles(g).0) },
        }
    };
    for (name, t) in &host {
        // "cameras" (reference points) exists only with the UVFormer.
        let exists = *name != "cameras" || matches!(vision, Vision::Half(_));
        if exists && stages.iter().any(|s| s == name) {
            report.stages.push(timing(name, t, &[]));
        }
    }
    // A profile reports kernels, not GPU stages (their rows would have no samples).
    for (i, n) in names.iter().enumerate() {
        if wanted[i] && !profile {
            report.stages.push(timing(n, &wall[i], &gpu[i]));
        }
    }
    Ok(report)
}

/// The language half alone (`--stage language`): its weights loaded over a media tensor of the
/// model's size, then per step one decoder pass over [`LANGUAGE_TOKENS`] tokens, the head's
/// feature and one LSTM step over a full window, each stage timed by its own submission (GPU
/// timestamps where offered); `profile`: GPU time per kernel instead.
#[allow(clippy::too_many_arguments)]
pub fn bench_language(
    ctx: &GpuContext,
    model: &ModelChoice,
    steps: usize,
    warmup: usize,
    seed: u64,
    profile: bool,
    storage: WeightStorage,
) -> Result<BenchReport> {
    use robouniview::internals::model::language::PolicyCore;
    check_profile(ctx, profile)?;
    let t_load = Instant::now();
    let source = BenchSource::open(model, seed)?;
    let (cfg, src, name) = (&source.cfg, source.weights(), &source.name);
    let language = cfg.language()?;
    let rows = cfg.media().map(|m| m.media_rows())?;
    let media = ctx.tensor("bench.media", &[rows, language.media_width])?;
    let core = PolicyCore::load(ctx, src, storage, &language, &media)?;
    let plan = core.bench_plan(ctx, LANGUAGE_TOKENS, &media, profile)?;
    ctx.wait(None)?;
    let mut report = report_base(ctx, name);
    report.weight_storage = storage;
    report.load_ms = t_load.elapsed().as_secs_f64() * 1e3;
    if !profile {
        report.counts = plan.stats();
    }
    let names = plan.stage_names().iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let mut wall: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    let mut gpu: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    for step in 0..warmup.max(1) + steps.max(1) {
        let timed = step >= warmup.max(1);
        if profile {
            plan.run(ctx)?;
            if timed {
                add_profile(&mut report, plan.stage_gpu_ms(ctx)?);
            }
            continue;
        }
        for i in 0..names.len() {
            run_stage_timed(ctx, &plan, i, timed.then_some((&mut wall[i], &mut gpu[i])))?;
        }
    }
    report.steps = steps.max(1);
    // A profile reports kernels, not stages.
    for (i, n) in names.iter().enumerate().filter(|_| !profile) {
        let (median, p90) = percentiles(&wall[i]);
        let g = (!gpu[i].is_empty()).then(|| percentiles(&gpu[i]).0);
        report.stages.push(StageTiming { name: n.clone(), median_ms: median, p90_ms: p90, gpu_median_ms: g });
    }
    Ok(report)
}

/// `--profile` times every dispatch with timestamp queries: an error naming the adapter without them.
fn check_profile(ctx: &GpuContext, profile: bool) -> Result<()> {
    if profile && !ctx.has_timestamps() {
        return Err(Error::BadInput { what: "--profile".into(), message: format!("adapter {} has no timestamp queries", ctx.info.name) });
    }
    Ok(())
}

/// Stage `i` of `plan` as a submission of its own; `times`: where its wall and GPU ms go.
fn run_stage_timed(ctx: &GpuContext, plan: &Plan, i: usize, times: Option<(&mut Vec<f64>, &mut Vec<f64>)>) -> Result<()> {
    let t = Instant::now();
    plan.run_stages(ctx, i..i + 1)?;
    if let Some((wall, gpu)) = times {
        wall.push(t.elapsed().as_secs_f64() * 1e3);
        if let Some(g) = plan.stage_gpu_ms(ctx)? {
            gpu.push(g[i].1);
        }
    }
    Ok(())
}

/// The weights a model bench loads: synthetic (paper, tiny) or a file, with its configuration.
struct BenchSource {
    cfg: ModelConfig,
    name: String,
    synthetic: Synthetic,
    file: Option<SafetensorsFile>,
}

impl BenchSource {
    fn open(model: &ModelChoice, seed: u64) -> Result<Self> {
        let synthetic = Synthetic { seed };
        Ok(match model {
            ModelChoice::Paper => Self { cfg: ModelConfig::paper(), name: "paper (synthetic weights)".into(), synthetic, file: None },
            ModelChoice::Tiny => Self { cfg: ModelConfig::tiny(), name: "tiny (synthetic weights)".into(), synthetic, file: None },
            ModelChoice::File(p) => {
                let file = SafetensorsFile::open(p)?;
                Self { cfg: ModelConfig::from_file(&file)?, name: p.clone(), synthetic, file: Some(file) }
            }
        })
    }

    fn weights(&self) -> &dyn WeightSource {
        match &self.file {
            Some(f) => f,
            None => &self.synthetic,
        }
    }
}

/// One step's GPU ms per dispatch, summed by stage/kernel into the report's profile.
fn add_profile(report: &mut BenchReport, g: Option<Vec<(String, f64)>>) {
    let Some(g) = g else { return };
    let mut sums: Vec<(String, f64)> = Vec::new();
    for (n, ms) in g {
        match sums.iter_mut().find(|(k, _)| *k == n) {
            Some(e) => e.1 += ms,
            None => sums.push((n, ms)),
        }
    }
    for (n, ms) in sums {
        match report.profile.iter_mut().find(|(k, _)| *k == n) {
            Some(e) => e.1.push(ms),
            None => report.profile.push((n, vec![ms])),
        }
    }
}

impl BenchReport {
    /// The counts of GPU stage `name`; `step`: the whole submission, where one step is one.
    fn counts_of(&self, name: &str) -> Option<StageCounts> {
        match name {
            "step" if self.counts_total => Some(self.counts.total()),
            _ => self.counts.stage(name).cloned(),
        }
    }

    /// Counted stages without a timing row.
    fn untimed_counts(&self) -> impl Iterator<Item = &StageCounts> {
        self.counts.stages.iter().filter(|c| c.passes > 0 && !self.stages.iter().any(|t| t.name == c.name))
    }

    pub fn to_json(&self) -> String {
        let mut stages = serde_json::Map::new();
        for s in &self.stages {
            let mut o = serde_json::json!({"median_ms": s.median_ms, "p90_ms": s.p90_ms});
            if let Some(g) = s.gpu_median_ms {
                o["gpu_median_ms"] = serde_json::json!(g);
            }
            if let Some(c) = self.counts_of(&s.name) {
                o["dispatches"] = serde_json::json!(c.dispatches);
                o["passes"] = serde_json::json!(c.passes);
                o["copies"] = serde_json::json!(c.copies);
            }
            stages.insert(s.name.clone(), o);
        }
        // Stages counted but not timed (an adapter without timestamps): their counts alone.
        for c in self.untimed_counts() {
            stages.insert(c.name.clone(), serde_json::json!({"dispatches": c.dispatches, "passes": c.passes, "copies": c.copies}));
        }
        let mut j = serde_json::json!({
            "adapter": self.adapter,
            "backend": self.backend,
            "device_type": self.device_type,
            "kernels": self.kernels,
            "weight_storage": storage_name(self.weight_storage),
            "gpu_mb": self.gpu_bytes as f64 / 1e6,
            "texture_mb": self.texture_bytes as f64 / 1e6,
            "model": self.model,
            "load_ms": self.load_ms,
            "load": self.load_stats.as_ref().map(|l| serde_json::json!({
                "check_ms": l.check_ms, "device_ms": l.device_ms, "weights_ms": l.weights_ms, "record_ms": l.record_ms,
                "pipelines_compiled": l.pipelines_compiled, "compile_ms": l.compile_ms, "warm_up_ms": l.warm_up_ms,
                "warm_up_pipelines": l.warm_up_pipelines, "pipeline_cache_hit": l.pipeline_cache_hit,
                "slowest_pipelines": l.slowest_pipelines.iter().map(|(k, ms)| serde_json::json!({"kernel": k, "ms": ms})).collect::<Vec<_>>(),
            })),
            "first_step_ms": self.first_step_ms,
            "steps": self.steps,
            "stages": stages,
            "gflops": self.matmul.as_ref().map(|m| m.2),
        });
        if let Some((shape, _, _)) = &self.matmul {
            j["matmul"] = serde_json::json!(shape);
        }
        if self.weight_bytes > 0 {
            j["weight_mb"] = serde_json::json!(self.weight_bytes as f64 / 1e6);
            j["peak_rss_mb"] = serde_json::json!(self.peak_rss_bytes as f64 / 1e6);
        }
        if !self.profile.is_empty() {
            let mut p = serde_json::Map::new();
            for (n, v) in &self.profile {
                p.insert(n.clone(), serde_json::json!(percentiles(v).0));
            }
            j["profile_gpu_median_ms"] = serde_json::Value::Object(p);
        }
        j.to_string()
    }

    pub fn to_text(&self) -> String {
        let mut s = format!(
            "adapter: {} ({}, {}), kernels: {}, weights stored as {}\nmodel: {}\n",
            self.adapter,
            self.backend,
            self.device_type,
            self.kernels,
            storage_name(self.weight_storage),
            self.model
        );
        if self.gpu_bytes > 0 {
            s.push_str(&format!("GPU buffers: {:.1} MB", self.gpu_bytes as f64 / 1e6));
            if self.texture_bytes > 0 {
                let (t, all) = (self.texture_bytes as f64 / 1e6, (self.gpu_bytes + self.texture_bytes) as f64 / 1e6);
                s.push_str(&format!(", weight textures: {t:.1} MB (GPU memory {all:.1} MB)"));
            }
            s.push('\n');
        }
        if self.load_ms > 0.0 {
            s.push_str(&format!("load: {:.0} ms\n", self.load_ms));
            if let Some(l) = &self.load_stats {
                s.push_str(&format!("  {}\n", l.summary()));
                for (k, ms) in &l.slowest_pipelines {
                    s.push_str(&format!("  slow compile: {k} {ms:.0} ms\n"));
                }
            }
            if let Some(f) = self.first_step_ms {
                s.push_str(&format!("first step: {f:.1} ms (time to first action: {:.0} ms after the load began)\n", self.load_ms + f));
            }
        }
        if self.weight_bytes > 0 {
            s.push_str(&format!(
                "weights {:.1} MB as f32, peak resident memory {:.1} MB ({:.2}x that)\n",
                self.weight_bytes as f64 / 1e6,
                self.peak_rss_bytes as f64 / 1e6,
                self.peak_rss_bytes as f64 / self.weight_bytes.max(1) as f64
            ));
        }
        s.push_str(&format!(
            "{} timed steps\n{:<12} {:>12} {:>12} {:>14} {:>11}\n",
            self.steps, "stage", "median ms", "p90 ms", "gpu median ms", "dispatches"
        ));
        for t in &self.stages {
            let g = t.gpu_median_ms.map(|g| format!("{g:.3}")).unwrap_or_else(|| "-".into());
            let d = self.counts_of(&t.name).map(|c| c.dispatches.to_string()).unwrap_or_else(|| "-".into());
            s.push_str(&format!("{:<12} {:>12.3} {:>12.3} {:>14} {:>11}\n", t.name, t.median_ms, t.p90_ms, g, d));
        }
        for c in self.untimed_counts() {
            s.push_str(&format!("{:<12} {:>12} {:>12} {:>14} {:>11}\n", c.name, "-", "-", "-", c.dispatches));
        }
        if let Some(c) = self.counts_of("step") {
            s.push_str(&format!(
                "one step submits {} dispatches in {} compute passes, {} buffer copies\n",
                c.dispatches, c.passes, c.copies
            ));
        }
        if let Some((shape, ms, gf)) = &self.matmul {
            s.push_str(&format!("matmul {shape}: {ms:.3} ms, {gf:.2} GFLOP/s\n"));
        }
        if !self.profile.is_empty() {
            let mut rows: Vec<(String, f64)> = self.profile.iter().map(|(n, v)| (n.clone(), percentiles(v).0)).collect();
            let total: f64 = rows.iter().map(|r| r.1).sum();
            rows.sort_by(|a, b| b.1.total_cmp(&a.1));
            s.push_str(&format!("GPU time per stage/kernel (median of {} steps), total {total:.3} ms\n", self.steps));
            for (n, ms) in rows {
                s.push_str(&format!("  {n:<32} {ms:>12.3} ms {:>6.1}%\n", 100.0 * ms / total.max(1e-12)));
            }
        }
        s
    }
}

/// Full control steps through [`Policy`](robouniview::policy::Policy): every stage's GPU time (timestamps, when offered),
/// the host parts, and the whole step's wall-clock latency.
pub fn bench_policy(
    gpu: &robouniview::internals::gpu::GpuOptions,
    model: &ModelChoice,
    steps: usize,
    warmup: usize,
    seed: u64,
    storage: WeightStorage,
) -> Result<BenchReport> {
    use robouniview::policy::{Policy, PolicyOptions};
    let options = PolicyOptions { gpu: gpu.clone(), timestamps: true, weight_storage: storage, ..Default::default() };
    let synthetic = Synthetic { seed };
    // Progress on standard error, a line per phase and per step (logs too: no carriage returns).
    eprintln!("bench: loading the model (compiling its kernels: seconds to minutes on a CPU adapter)");
    let (mut policy, name) = match model {
        ModelChoice::Paper | ModelChoice::Tiny => {
            let (cfg, name) = model.synthetic_config();
            let tok = robouniview::internals::tokenizer::PromptTokenizer::from_json(TINY_TOKENIZER)?;
            (Policy::from_source(&synthetic, cfg, tok, &options)?, format!("{name} (synthetic weights)"))
        }
        ModelChoice::File(p) => (Policy::load(p, None, &options)?, p.clone()),
    };
    let mut report = report_base(policy.gpu(), &name);
    report.weight_storage = storage;
    report.load_ms = policy.load_ms();
    report.load_stats = Some(policy.load_stats().clone());
    eprintln!("bench: {}", policy.load_stats().summary());
    report.warnings = policy.load_warnings().to_vec();
    let inputs = SyntheticStep::default();
    let mut wall = Vec::new();
    let mut host: Vec<(&str, Vec<f64>)> = ["text", "preprocess", "cameras"].iter().map(|n| (*n, Vec::new())).collect();
    let mut gpu_stages: Vec<(String, Vec<f64>)> = Vec::new();
    for step in 0..warmup + steps.max(1) {
        let obs = inputs.observation()?;
        if step + 1 == warmup.max(1) {
            // Time the steady state: the LSTM re-run over a full 12-step history, as every step
            // past the 12th of a subtask does (the PyTorch benchmark does the same).
            robouniview::internals::bench::assume_full_history(&mut policy);
        }
        let action = policy.step(&obs)?;
        eprintln!(
            "bench: step {}/{}: {:.1} ms{}",
            step + 1,
            warmup + steps.max(1),
            action.latency_ms,
            if step < warmup { " (warm-up)" } else { "" }
        );
        if step == 0 {
            report.first_step_ms = Some(action.latency_ms);
        }
        if step < warmup {
            continue;
        }
        wall.push(action.latency_ms);
        let t = policy.timings();
        for (name, v) in host.iter_mut() {
            v.push(match *name {
                "text" => t.text_ms,
                "preprocess" => t.preprocess_ms,
                _ => t.cameras_ms,
            });
        }
        for (n, ms) in policy.stage_gpu_ms()? {
            match gpu_stages.iter_mut().find(|(k, _)| *k == n) {
                Some(e) => e.1.push(ms),
                None => gpu_stages.push((n, vec![ms])),
            }
        }
    }
    report.steps = steps.max(1);
    for (n, v) in &host {
        let (median, p90) = percentiles(v);
        report.stages.push(StageTiming { name: n.to_string(), median_ms: median, p90_ms: p90, gpu_median_ms: None });
    }
    for (n, v) in &gpu_stages {
        let (median, p90) = percentiles(v);
        report.stages.push(StageTiming { name: n.clone(), median_ms: median, p90_ms: p90, gpu_median_ms: Some(median) });
    }
    let (median, p90) = percentiles(&wall);
    report.stages.push(StageTiming { name: "step".into(), median_ms: median, p90_ms: p90, gpu_median_ms: None });
    report.weight_bytes = robouniview::internals::model::tensor_specs(policy.config())?.iter().map(|s| s.numel() as u64 * 4).sum();
    report.peak_rss_bytes = crate::soak::peak_rss_bytes().unwrap_or(0);
    report.gpu_bytes = policy.gpu().bytes_allocated();
    report.texture_bytes = policy.gpu().texture_bytes();
    report.counts = policy.step_stats();
    report.counts_total = true;
    Ok(report)
}
