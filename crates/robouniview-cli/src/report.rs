//! What `verify` reports per stage, and how a fixture's expected tensors are read and compared.
//!
//! Error measure per stage: max |got - expected| and that divided by max |expected| (the
//! "relative error"). Tolerances: u8 stages exact; float stages relative error <= 1e-4 (the
//! fp32 reference and the fp32 kernels differ only in summation order; 1e-4 leaves room for the
//! growth of that rounding through 24 layers and still fails any real bug by orders of magnitude).

use robouniview::error::{Error, Result};
use robouniview::gpu::GpuContext;
use robouniview::model::probe::{Probe, Stepwise};
use robouniview::weights::SafetensorsFile;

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

pub fn expect_f32(f: &SafetensorsFile, key: &str, shape: &[usize]) -> Result<Option<Vec<f32>>> {
    if !f.contains(key) {
        return Ok(None);
    }
    let (s, v) = f.f32_any(key)?;
    if s != shape {
        return Err(Error::TensorShape { name: key.into(), expected: shape.to_vec(), found: s });
    }
    Ok(Some(v))
}

/// Compare `probe` of `stage` with the fixture's `key` (of `shape`) where the fixture has it.
#[allow(clippy::too_many_arguments)]
pub fn check_probe(
    ctx: &GpuContext,
    f: &SafetensorsFile,
    stage: &dyn Stepwise,
    reports: &mut Vec<StageReport>,
    key: &str,
    shape: &[usize],
    probe: Probe,
    name: &str,
) -> Result<()> {
    if let Some(want) = expect_f32(f, key, shape)? {
        reports.push(StageReport::float(name, &stage.probe(ctx, probe)?, &want));
    }
    Ok(())
}
