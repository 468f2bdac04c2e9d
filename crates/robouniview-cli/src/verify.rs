//! `robouniview verify`: run every stage present in a fixture and compare with PyTorch's output
//! (measures and tolerances: `report.rs`). Which checks run depends on what the file holds:
//! resize cases, the images and ViT (`verify_vision.rs`), the vision half (`verify_media.rs`),
//! the language half or a whole episode (`verify_episode.rs`), or a weight file's tensors.

use crate::verify_vision::{image, verify_preprocess, verify_vit};
use robouniview::error::{Error, Result};
use robouniview::gpu::GpuContext;
use robouniview::model::config::ModelConfig;
use robouniview::model::vit::Vit;
use robouniview::model::WeightStorage;
use robouniview::weights::{SafetensorsFile, WeightSource};

pub use crate::report::{rel_err, StageReport, F16_REL_TOL, FLOAT_REL_TOL};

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
        let cfg = ModelConfig::from_file(&f)?;
        let normalized = verify_preprocess(&f, &cfg.vision, &mut reports)?;
        match cfg.media() {
            // The UVFormer fixtures: the whole vision half, the ViT stages included.
            Ok(mc) => reports.extend(crate::verify_media::verify_media(ctx, &f, &cfg, &mc, &normalized, storage)?),
            Err(_) => {
                let vit = Vit::load(ctx, &f, storage, &cfg.vision, 2)?;
                vit.write_images(ctx, &normalized)?;
                reports.extend(verify_vit(ctx, &f, &vit, &cfg.vision)?);
            }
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

/// A weight file: every tensor its configuration's stages read present, of the right shape and
/// dtype, and finite.
pub fn verify_weights(f: &SafetensorsFile) -> Result<StageReport> {
    let cfg = ModelConfig::from_file(f)?;
    let specs = robouniview::model::tensor_specs(&cfg)?;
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
