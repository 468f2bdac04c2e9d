//! What `verify` reports per stage, and how a fixture's expected tensors are read and compared.
//!
//! Error measure per stage: max |got - expected| and that divided by max |expected| (the
//! "relative error"). Tolerances: u8 stages exact; float stages relative error <= 1e-4 (the
//! fp32 reference and the fp32 kernels differ only in summation order; 1e-4 leaves room for the
//! growth of that rounding through 24 layers and still fails any real bug by orders of magnitude).

use robouniview::error::{Error, Result};
use robouniview::internals::gpu::GpuContext;
use robouniview::internals::model::probe::{Probe, Stepwise};
use robouniview::internals::weights::SafetensorsFile;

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
    /// Why a stage failed without a comparison (an expected tensor of the wrong shape or dtype).
    pub note: Option<String>,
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
            note: None,
        }
    }

    /// f64 stages (camera projections): relative error at most `tol`; values equal bit for bit
    /// (infinities of a point in the camera plane included) count as no error.
    pub fn float64(stage: &str, got: &[f64], want: &[f64], tol: f64) -> Self {
        let mut max_abs = 0f64;
        let mut max_ref = 0f64;
        for (g, w) in got.iter().zip(want) {
            let d = if g.to_bits() == w.to_bits() { 0.0 } else { (g - w).abs() };
            max_abs = if d.is_nan() { f64::INFINITY } else { max_abs.max(d) };
            if w.is_finite() {
                max_ref = max_ref.max(w.abs());
            }
        }
        let rel = max_abs / max_ref.max(1e-300);
        Self { stage: stage.into(), max_abs, rel, mismatches: None, tol, pass: rel <= tol && got.len() == want.len(), note: None }
    }

    /// A stage that could not be compared: `note` says why.
    pub fn failed(stage: &str, note: impl Into<String>) -> Self {
        Self { stage: stage.into(), max_abs: 0.0, rel: 0.0, mismatches: None, tol: 0.0, pass: false, note: Some(note.into()) }
    }

    /// A check of exact values: `mismatches` of them differ.
    pub fn exact(stage: &str, mismatches: usize, max_abs: f64) -> Self {
        Self { stage: stage.into(), max_abs, rel: max_abs, mismatches: Some(mismatches), tol: 0.0, pass: mismatches == 0, note: None }
    }
    pub fn bytes(stage: &str, got: &[u8], want: &[u8]) -> Self {
        let n = got.iter().zip(want).filter(|(a, b)| a != b).count() + got.len().abs_diff(want.len());
        let max_abs = got.iter().zip(want).map(|(a, b)| a.abs_diff(*b) as f64).fold(0.0, f64::max);
        Self { stage: stage.into(), max_abs, rel: max_abs / 255.0, mismatches: Some(n), tol: 0.0, pass: n == 0, note: None }
    }
    /// Re-judge a float stage against another relative tolerance (f16 weights).
    pub fn with_tolerance(mut self, tol: f64) -> Self {
        if self.mismatches.is_none() && self.note.is_none() && self.tol == FLOAT_REL_TOL {
            self.tol = tol;
            self.pass = self.rel <= tol;
        }
        self
    }

    pub fn line(&self) -> String {
        let status = if self.pass { "ok  " } else { "FAIL" };
        if let Some(note) = &self.note {
            return format!("{status} {:<22} {note}", self.stage);
        }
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

/// Where reports go: a file's list, or the worst-per-stage summary of an episode.
pub trait Sink {
    fn add(&mut self, r: StageReport);
}

impl Sink for Vec<StageReport> {
    fn add(&mut self, r: StageReport) {
        self.push(r);
    }
}

/// An expected tensor of the wrong shape or dtype: a failed report for `stage`, so the rest of
/// the file still runs.
fn bad_expected<T>(sink: &mut dyn Sink, stage: &str, e: Error) -> Option<T> {
    sink.add(StageReport::failed(stage, e.to_string()));
    None
}

/// The fixture's f32 (or f16, bf16) tensor `key` of `shape` when present; absent: `None`; of
/// another shape or dtype: `None` and a failed report for `stage` in `sink`.
pub fn expect_f32(f: &SafetensorsFile, key: &str, shape: &[usize], stage: &str, sink: &mut dyn Sink) -> Option<Vec<f32>> {
    if !f.contains(key) {
        return None;
    }
    match f.f32_any(key) {
        Ok((s, v)) if s == shape => Some(v),
        Ok((s, _)) => bad_expected(sink, stage, Error::TensorShape { name: key.into(), expected: shape.to_vec(), found: s }),
        Err(e) => bad_expected(sink, stage, e),
    }
}

/// [`expect_f32`] for an f64 tensor.
pub fn expect_f64(f: &SafetensorsFile, key: &str, shape: &[usize], stage: &str, sink: &mut dyn Sink) -> Option<Vec<f64>> {
    if !f.contains(key) {
        return None;
    }
    match f.f64_any(key) {
        Ok((s, v)) if s == shape => Some(v),
        Ok((s, _)) => bad_expected(sink, stage, Error::TensorShape { name: key.into(), expected: shape.to_vec(), found: s }),
        Err(e) => bad_expected(sink, stage, e),
    }
}

/// [`expect_f32`] for a u8 tensor (`shape` None: any shape).
pub fn expect_u8(f: &SafetensorsFile, key: &str, shape: Option<&[usize]>, stage: &str, sink: &mut dyn Sink) -> Option<Vec<u8>> {
    if !f.contains(key) {
        return None;
    }
    match f.u8_any(key) {
        Ok((s, v)) if shape.is_none_or(|want| s == want) => Some(v.to_vec()),
        Ok((s, _)) => {
            let expected = shape.map(<[usize]>::to_vec).unwrap_or_default();
            bad_expected(sink, stage, Error::TensorShape { name: key.into(), expected, found: s })
        }
        Err(e) => bad_expected(sink, stage, e),
    }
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
    if let Some(want) = expect_f32(f, key, shape, name, reports) {
        reports.push(StageReport::float(name, &stage.probe(ctx, probe)?, &want));
    }
    Ok(())
}
