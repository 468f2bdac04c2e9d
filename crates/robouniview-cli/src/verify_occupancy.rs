//! `verify` for the occupancy decoder fixture (`docs/fixtures.md`, "Occupancy decoder
//! fixture"): the decoder loaded from the authors' tensor names, BatchNorm folded, run on the
//! stored unified view; every stored stage compared (relative error <= 1e-4).

use crate::verify::StageReport;
use robouniview::error::{Error, Result};
use robouniview::internals::gpu::{GpuContext, PlanBuilder};
use robouniview::internals::model::config::ModelConfig;
use robouniview::internals::model::occupancy::{OccupancyConfig, OccupancyHead};
use robouniview::internals::weights::SafetensorsFile;

/// The fixture's input key: the unified view [C, X, Y] before the alignment layer.
pub const INPUT: &str = "input.occupancy.uv_feat";

pub fn verify_occupancy(ctx: &GpuContext, f: &SafetensorsFile) -> Result<Vec<StageReport>> {
    let cfg = ModelConfig::from_file(f)?;
    let grid = cfg.uvformer.as_ref().map(|u| u.grid_config()).ok_or_else(|| Error::Format {
        path: f.path().into(),
        message: "the occupancy fixture's configuration has no uvformer section (the grid)".into(),
    })?;
    let occ = OccupancyConfig::from_file(f, &grid)?
        .ok_or_else(|| Error::Format { path: f.path().into(), message: "holds no occupancy decoder tensors".into() })?;
    let [x, y] = occ.grid;
    let (shape, uv) = f.f32_any(INPUT)?;
    if shape != [occ.in_channels, x, y] {
        return Err(Error::TensorShape { name: INPUT.into(), expected: vec![occ.in_channels, x, y], found: shape });
    }
    // The head takes [X*Y, C] tokens (the UVFormer's layout): transpose the stored [C, X*Y].
    let q = x * y;
    let tokens: Vec<f32> = (0..q).flat_map(|i| (0..occ.in_channels).map(move |c| (i, c))).map(|(i, c)| uv[c * q + i]).collect();
    let tokens = ctx.upload("occupancy.input", &[q, occ.in_channels], &tokens)?;
    let head = OccupancyHead::load(ctx, f, &occ)?;
    let mut plan = PlanBuilder::new(ctx);
    head.record(&mut plan, &tokens)?;
    plan.finish()?.run(ctx)?;
    let mut reports = Vec::new();
    for (key, t) in head.checked_outputs() {
        if !f.contains(&key) {
            continue;
        }
        // Stored in PyTorch's shape; the head may view the same values differently
        // (up2d_3d is [C*z, 1, X, Y] here, [C, z, X, Y] there), so compare element counts.
        let (found, want) = f.f32_any(&key)?;
        if want.len() != t.numel() {
            return Err(Error::TensorShape { name: key, expected: t.shape.clone(), found });
        }
        let stage = key.strip_prefix("expected.").unwrap_or(&key);
        reports.push(StageReport::float(stage, &ctx.read(t)?, &want));
    }
    if !reports.iter().any(|r| r.stage == "occupancy") {
        return Err(Error::MissingTensor { name: "expected.occupancy".into() });
    }
    Ok(reports)
}
