//! `robouniview verify`: run every stage present in a fixture and compare with PyTorch's output.
//!
//! Error measure per stage: max |got - expected| and that divided by max |expected| (the
//! "relative error"). Tolerances: u8 stages exact; float stages relative error <= 1e-4 (the
//! fp32 reference and the fp32 kernels differ only in summation order; 1e-4 leaves room for the
//! growth of that rounding through 24 layers and still fails any real bug by orders of magnitude).

use robouniview::error::{Error, Result};
use robouniview::gpu::{GpuContext, PlanBuilder};
use robouniview::model::vit::Vit;
use robouniview::model::{Loader, WeightStorage};
use robouniview::preprocess::{CameraPreprocessor, RgbImage};
use robouniview::weights::{SafetensorsFile, WeightSource};

pub const FLOAT_REL_TOL: f64 = 1e-4;

/// Relative tolerance of float stages with f16 weights (the reason is documented at its definition).
pub use robouniview::policy::F16_REL_TOL;

#[derive(Debug, Clone)]
pub struct StageReport {
    pub stage: String,
    pub max_abs: f64,
    pub rel: f64,
    /// For u8 stages: the number of differing bytes.
    pub mismatches: Option<usize>,
    pub tol: f64,
    pub pass: bool,
}

impl StageReport {
    pub fn float(stage: &str, got: &[f32], want: &[f32]) -> Self {
        let (rel, max_abs) = rel_err(got, want);
        Self {
            stage: stage.into(),
            max_abs,
            rel,
            mismatches: None,
            tol: FLOAT_REL_TOL,
            pass: rel <= FLOAT_REL_TOL && got.len() == want.len(),
        }
    }
    pub fn bytes(stage: &str, got: &[u8], want: &[u8]) -> Self {
        let n = got.iter().zip(want).filter(|(a, b)| a != b).count() + got.len().abs_diff(want.len());
        let max_abs = got.iter().zip(want).map(|(a, b)| a.abs_diff(*b) as f64).fold(0.0, f64::max);
        Self { stage: stage.into(), max_abs, rel: max_abs / 255.0, mismatches: Some(n), tol: 0.0, pass: n == 0 }
    }
    /// Re-judge a float stage against another relative tolerance (f16 weights).
    pub fn with_tolerance(mut self, tol: f64) -> Self {
        if self.mismatches.is_none() {
            self.tol = tol;
            self.pass = self.rel <= tol;
        }
        self
    }

    pub fn line(&self) -> String {
        let status = if self.pass { "ok  " } else { "FAIL" };
        match self.mismatches {
            Some(n) => format!("{status} {:<22} mismatches {n:>11}   max abs {:>10.3e}   tolerance: exact", self.stage, self.max_abs),
            None => format!(
                "{status} {:<22} max abs {:>10.3e}   rel {:>10.3e}   tolerance: rel <= {:.1e}",
                self.stage, self.max_abs, self.rel, self.tol
            ),
        }
    }
}

/// max |a - b| / max |b| and max |a - b|; infinite if anything is not finite.
pub fn rel_err(got: &[f32], want: &[f32]) -> (f64, f64) {
    let mut max_abs = 0f64;
    let mut max_ref = 0f64;
    for (g, w) in got.iter().zip(want) {
        let d = (*g as f64 - *w as f64).abs();
        if !d.is_finite() {
            return (f64::INFINITY, f64::INFINITY);
        }
        max_abs = max_abs.max(d);
        max_ref = max_ref.max((*w as f64).abs());
    }
    (max_abs / max_ref.max(1e-30), max_abs)
}

pub(crate) fn expect_f32(f: &SafetensorsFile, key: &str, shape: &[usize]) -> Result<Option<Vec<f32>>> {
    if !f.contains(key) {
        return Ok(None);
    }
    let (s, v) = f.f32_any(key)?;
    if s != shape {
        return Err(Error::TensorShape { name: key.into(), expected: shape.to_vec(), found: s });
    }
    Ok(Some(v))
}

fn image<'a>(f: &'a SafetensorsFile, key: &str) -> Result<RgbImage<'a>> {
    let (w, h, data) = f.rgb(key)?;
    Ok(RgbImage::new(key, w, h, data)?)
}

/// Resize cases (`resize.<name>.input/output`) in a fixture, byte-exact.
pub fn verify_resize(f: &SafetensorsFile) -> Result<Vec<StageReport>> {
    let mut out = Vec::new();
    for name in f.names() {
        let Some(case) = name.strip_prefix("resize.").and_then(|n| n.strip_suffix(".input")) else { continue };
        let img = image(f, &name)?;
        let okey = format!("resize.{case}.output");
        let (oshape, want) = f.u8_any(&okey)?;
        if oshape.len() != 3 {
            return Err(Error::TensorShape { name: okey, expected: vec![0, 0, 3], found: oshape });
        }
        let got = robouniview::preprocess::resize_bicubic(&img, oshape[1], oshape[0]);
        out.push(StageReport::bytes(&format!("resize.{case}"), &got, want));
    }
    Ok(out)
}

/// Every vision stage present in the fixture; returns the loaded encoder (after its full run).
pub fn verify_vision(ctx: &GpuContext, f: &SafetensorsFile, storage: WeightStorage) -> Result<(Vec<StageReport>, Vit)> {
    let cfg = f.config()?;
    let vc = &cfg.vision;
    let mut reports = Vec::new();
    let cams = [image(f, "input.rgb_static")?, image(f, "input.rgb_gripper")?];
    let (s, d, t) = (vc.image_size, vc.width, vc.tokens());
    let plane = 3 * s * s;
    let mut pre = CameraPreprocessor::new(2, s, vc.mean, vc.std);
    let mut normalized = vec![0f32; 2 * plane];
    let mut resized = Vec::new();
    for (i, (img, name)) in cams.iter().zip(["static camera", "gripper camera"]).enumerate() {
        resized.extend_from_slice(pre.process(i, name, img, &mut normalized[i * plane..(i + 1) * plane])?);
    }
    if f.contains("expected.resized") {
        let (_, want) = f.u8_any("expected.resized")?;
        reports.push(StageReport::bytes("resized", &resized, want));
    }
    if let Some(want) = expect_f32(f, "expected.normalized", &[2, 3, s, s])? {
        reports.push(StageReport::float("normalized", &normalized, &want));
    }

    let specs = robouniview::model::vit::tensor_specs(vc);
    f.validate(&specs)?;
    let loader = Loader::new(ctx, f).with_weight_storage(storage);
    let vit = Vit::load(ctx, &loader, vc, 2)?;
    ctx.write(&vit.images, &normalized)?;

    let mut plan = PlanBuilder::new(ctx);
    vit.record_embed(&mut plan)?;
    plan.finish()?.run(ctx)?;
    if let Some(want) = expect_f32(f, "expected.patch_embed", &[2, t, d])? {
        reports.push(StageReport::float("patch_embed", &ctx.read(&vit.patches)?, &want));
    }
    if let Some(want) = expect_f32(f, "expected.ln_pre", &[2, t + 1, d])? {
        reports.push(StageReport::float("ln_pre", &ctx.read(&vit.x)?, &want));
    }
    for i in 0..vc.layers {
        let mut plan = PlanBuilder::new(ctx);
        vit.record_block(&mut plan, i)?;
        plan.finish()?.run(ctx)?;
        let key = format!("expected.block.{i}");
        if let Some(want) = expect_f32(f, &key, &[2, t + 1, d])? {
            reports.push(StageReport::float(&format!("block.{i}"), &ctx.read(&vit.x)?, &want));
        }
    }
    if let Some(want) = expect_f32(f, "expected.vit_tokens", &[2, t, d])? {
        let x = ctx.read(&vit.x)?;
        let got: Vec<f32> = (0..2).flat_map(|b| x[(b * (t + 1) + 1) * d..(b + 1) * (t + 1) * d].to_vec()).collect();
        reports.push(StageReport::float("vit_tokens", &got, &want));
    }
    Ok((reports, vit))
}

/// All checks a fixture supports.
pub fn verify_file(ctx: &GpuContext, path: &str) -> Result<Vec<StageReport>> {
    verify_file_with(ctx, path, WeightStorage::F32)
}

/// [`verify_file`] with the matmul weights stored as `storage` on the GPU (judge f16 against
/// [`F16_REL_TOL`]).
pub fn verify_file_with(ctx: &GpuContext, path: &str, storage: WeightStorage) -> Result<Vec<StageReport>> {
    let f = SafetensorsFile::open(path)?;
    let mut reports = verify_resize(&f)?;
    if f.contains("input.rgb_static") {
        let (r, vit) = verify_vision(ctx, &f, storage)?;
        reports.extend(r);
        if f.config()?.has_media() {
            reports.extend(crate::verify_media::verify_media(ctx, &f, &vit, storage)?);
        }
    }
    if f.contains("input.step.0.media") {
        reports.extend(crate::verify_episode::verify_decoder(ctx, &f, storage)?);
    }
    if f.contains(crate::verify_occupancy::INPUT) {
        reports.extend(crate::verify_occupancy::verify_occupancy(ctx, &f)?);
    }
    if reports.is_empty() {
        return Err(Error::Format { path: path.into(), message: "no stage to verify (see docs/fixtures.md)".into() });
    }
    Ok(reports)
}

/// Every tensor the configuration needs, for whichever stages it describes.
pub fn all_specs(cfg: &robouniview::model::config::ModelConfig) -> Result<Vec<robouniview::weights::TensorSpec>> {
    let mut specs =
        if cfg.has_media() { robouniview::model::media::tensor_specs(cfg)? } else { robouniview::model::vit::tensor_specs(&cfg.vision) };
    if cfg.has_policy() {
        specs.extend(robouniview::policy::core_specs(cfg)?);
    }
    Ok(specs)
}

/// A weight file: every tensor its configuration needs present, of the right shape and dtype,
/// and finite.
pub fn verify_weights(f: &SafetensorsFile) -> Result<StageReport> {
    let cfg = f.config()?;
    let specs = all_specs(&cfg)?;
    f.validate(&specs)?;
    Ok(StageReport {
        stage: format!("weights ({} tensors)", specs.len()),
        max_abs: 0.0,
        rel: 0.0,
        mismatches: Some(0),
        tol: 0.0,
        pass: true,
    })
}

/// What a file is, from its metadata: `fixture`, `weights` or `episode`.
pub fn file_format(f: &SafetensorsFile) -> String {
    f.metadata().get("robouniview.format").cloned().unwrap_or_else(|| "fixture".into())
}
