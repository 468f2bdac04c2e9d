//! `robouniview bench`: per-stage latency (median, p90) of the forward pass, and matmul GFLOP/s.
//! Wall-clock per stage is measured around submit + wait of that stage alone; GPU timestamps
//! are added where the adapter offers them.

use std::time::Instant;

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, PlanBuilder};
use crate::model::config::ModelConfig;
use crate::model::vit::Vit;
use crate::model::Loader;
use crate::ops::{self, Activation, Linear};
use crate::preprocess::{CameraPreprocessor, RgbImage};
use crate::weights::{SafetensorsFile, Synthetic, WeightSource};

/// Stages `bench` knows, in pipeline order.
pub const STAGES: &[&str] = &["preprocess", "vit"];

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
    pub steps: usize,
    pub stages: Vec<StageTiming>,
    pub matmul: Option<(String, f64, f64)>, // (shape, median ms, GFLOP/s)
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
        kernels: format!("{:?}", ctx.kind).to_lowercase(),
        model: model.into(),
        load_ms: 0.0,
        steps: 0,
        stages: Vec::new(),
        matmul: None,
    }
}

/// Time one matmul `[M,K] x [K,N]` with bias, as every Linear layer runs it.
pub fn bench_matmul(ctx: &GpuContext, (m, k, n): (usize, usize, usize), steps: usize, warmup: usize) -> Result<BenchReport> {
    let fill = |len: usize, seed: u32| -> Vec<f32> { (0..len).map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32 / (1u32 << 24) as f32 - 0.5).collect() };
    let x = ctx.upload("bench.x", &[m, k], &fill(m * k, 1))?;
    let lin = Linear { w_t: ctx.upload("bench.w", &[k, n], &fill(k * n, 2))?, bias: Some(ctx.upload("bench.b", &[n], &fill(n, 3))?) };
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
    r.steps = times.len();
    let shape = format!("{m}x{k}x{n}");
    r.stages.push(StageTiming {
        name: "matmul".into(),
        median_ms: median,
        p90_ms: p90,
        gpu_median_ms: if gpu.is_empty() { None } else { Some(percentiles(&gpu).0) },
    });
    r.matmul = Some((shape, median, 2.0 * (m * n * k) as f64 / (median * 1e-3) / 1e9));
    Ok(r)
}

/// Deterministic test images of the camera sizes (smooth colour ramps with a pattern).
pub fn synthetic_image(w: usize, h: usize, seed: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            v.push(((x * 255) / w.max(1)) as u8);
            v.push(((y * 255) / h.max(1)) as u8);
            v.push((((x / 7 + y / 5 + seed) % 2) * 200 + 20) as u8);
        }
    }
    v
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
}

pub fn bench_model(ctx: &GpuContext, model: &ModelChoice, stages: &[String], steps: usize, warmup: usize, seed: u64) -> Result<BenchReport> {
    for s in stages {
        if !STAGES.contains(&s.as_str()) {
            return Err(Error::BadInput { what: "--stage".into(), message: format!("unknown stage `{s}` (known: {}, all)", STAGES.join(", ")) });
        }
    }
    let t_load = Instant::now();
    let file;
    let synthetic = Synthetic { seed };
    let (cfg, src, name): (ModelConfig, &dyn WeightSource, String) = match model {
        ModelChoice::Paper => (ModelConfig::paper(), &synthetic, "paper (synthetic weights)".into()),
        ModelChoice::Tiny => (ModelConfig::tiny(), &synthetic, "tiny (synthetic weights)".into()),
        ModelChoice::File(p) => {
            file = SafetensorsFile::open(p)?;
            let cfg = file.config()?;
            file.validate(&crate::model::vit::tensor_specs(&cfg.vision))?;
            (cfg, &file, p.clone())
        }
    };
    let vc = &cfg.vision;
    let loader = Loader { ctx, src };
    let vit = Vit::load(ctx, &loader, vc, 2)?;
    let mut plan = PlanBuilder::new(ctx);
    plan.stage("vit");
    vit.record(&mut plan)?;
    let plan = plan.finish()?;
    ctx.wait(None)?;
    let mut report = report_base(ctx, &name);
    report.load_ms = t_load.elapsed().as_secs_f64() * 1e3;

    let static_img = synthetic_image(200, 200, 0);
    let gripper_img = synthetic_image(84, 84, 1);
    let mut pre = CameraPreprocessor::new(2, vc.image_size, vc.mean, vc.std);
    let plane = 3 * vc.image_size * vc.image_size;
    let mut normalized = vec![0f32; 2 * plane];
    let want = |s: &str| stages.iter().any(|x| x == s);
    let mut t_pre = Vec::new();
    let mut t_vit = Vec::new();
    let mut g_vit = Vec::new();
    for step in 0..warmup + steps.max(1) {
        let t = Instant::now();
        let (a, b) = normalized.split_at_mut(plane);
        pre.process(0, "static camera", &RgbImage::new("static camera", 200, 200, &static_img)?, a)?;
        pre.process(1, "gripper camera", &RgbImage::new("gripper camera", 84, 84, &gripper_img)?, b)?;
        let pre_ms = t.elapsed().as_secs_f64() * 1e3;
        let mut vit_ms = None;
        if want("vit") {
            ctx.write(&vit.images, &normalized)?;
            let t = Instant::now();
            plan.run(ctx)?;
            vit_ms = Some(t.elapsed().as_secs_f64() * 1e3);
        }
        if step >= warmup {
            t_pre.push(pre_ms);
            if let Some(v) = vit_ms {
                t_vit.push(v);
                if let Some(g) = plan.stage_gpu_ms(ctx)? {
                    g_vit.push(g[0].1);
                }
            }
        }
    }
    report.steps = steps.max(1);
    let timing = |name: &str, t: &[f64], g: &[f64]| {
        let (median, p90) = percentiles(t);
        StageTiming { name: name.into(), median_ms: median, p90_ms: p90, gpu_median_ms: if g.is_empty() { None } else { Some(percentiles(g).0) } }
    };
    if want("preprocess") {
        report.stages.push(timing("preprocess", &t_pre, &[]));
    }
    if want("vit") {
        report.stages.push(timing("vit", &t_vit, &g_vit));
    }
    Ok(report)
}

impl BenchReport {
    pub fn to_json(&self) -> String {
        let mut stages = serde_json::Map::new();
        for s in &self.stages {
            let mut o = serde_json::json!({"median_ms": s.median_ms, "p90_ms": s.p90_ms});
            if let Some(g) = s.gpu_median_ms {
                o["gpu_median_ms"] = serde_json::json!(g);
            }
            stages.insert(s.name.clone(), o);
        }
        let mut j = serde_json::json!({
            "adapter": self.adapter,
            "backend": self.backend,
            "device_type": self.device_type,
            "kernels": self.kernels,
            "model": self.model,
            "load_ms": self.load_ms,
            "steps": self.steps,
            "stages": stages,
            "gflops": self.matmul.as_ref().map(|m| m.2),
        });
        if let Some((shape, _, _)) = &self.matmul {
            j["matmul"] = serde_json::json!(shape);
        }
        j.to_string()
    }

    pub fn to_text(&self) -> String {
        let mut s = format!("adapter: {} ({}, {}), kernels: {}\nmodel: {}\n", self.adapter, self.backend, self.device_type, self.kernels, self.model);
        if self.load_ms > 0.0 {
            s.push_str(&format!("load: {:.0} ms\n", self.load_ms));
        }
        s.push_str(&format!("{} timed steps\n{:<12} {:>12} {:>12} {:>14}\n", self.steps, "stage", "median ms", "p90 ms", "gpu median ms"));
        for t in &self.stages {
            let g = t.gpu_median_ms.map(|g| format!("{g:.3}")).unwrap_or_else(|| "-".into());
            s.push_str(&format!("{:<12} {:>12.3} {:>12.3} {:>14}\n", t.name, t.median_ms, t.p90_ms, g));
        }
        if let Some((shape, ms, gf)) = &self.matmul {
            s.push_str(&format!("matmul {shape}: {ms:.3} ms, {gf:.2} GFLOP/s\n"));
        }
        s
    }
}
