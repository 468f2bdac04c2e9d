//! `robouniview verify`: run every stage present in a fixture and compare with PyTorch's output
//! (measures and tolerances: `report.rs`). Which checks run depends on what the file holds:
//! resize cases, the images and ViT (`verify_vision.rs`), the vision half (`verify_media.rs`),
//! the language half or a whole episode (`verify_episode.rs`), or a weight file (every check a
//! load makes before it opens a device).

use crate::report::expect_u8;
use crate::verify_vision::{image, verify_preprocess, verify_vit};
use robouniview::error::{Error, Result};
use robouniview::internals::gpu::{GpuContext, GpuOptions};
use robouniview::internals::model::config::ModelConfig;
use robouniview::internals::model::vit::Vit;
use robouniview::internals::model::WeightStorage;
use robouniview::internals::weights::SafetensorsFile;
use robouniview::policy::{check_weights, check_weights_file, PolicyOptions};

pub use crate::report::{rel_err, StageReport, F16_REL_TOL, FLOAT_REL_TOL};

/// What `verify` found in one file: a report per stage, and what the user should know (unused
/// tensors, tokenizer settings switched off).
#[derive(Debug, Clone, Default)]
pub struct FileReport {
    pub reports: Vec<StageReport>,
    pub warnings: Vec<String>,
}

/// How `verify` runs a file: the policy for episode files, the weight storage, the device.
#[derive(Debug, Clone, Default)]
pub struct VerifyOptions {
    /// The policy's weights, for episode files.
    pub weights: Option<String>,
    /// A `tokenizer.json` instead of the one the weight file embeds.
    pub tokenizer: Option<String>,
    pub storage: WeightStorage,
    pub gpu: GpuOptions,
}

/// Verify one file of any format (`robouniview verify`): a weight file gets every check a load
/// makes ([`check_weights`], so `verify` and `run` accept and reject the same files), an episode
/// is replayed through the policy of `options.weights`, a fixture runs every stage it holds.
pub fn verify_path(ctx: &GpuContext, path: &str, options: &VerifyOptions) -> Result<FileReport> {
    let f = SafetensorsFile::open(path)?;
    match file_format(&f).as_str() {
        "weights" => {
            let check = check_weights_file(&f, options.tokenizer.as_deref())?;
            Ok(FileReport { reports: vec![weights_report(check.tensors)], warnings: check.warnings })
        }
        "episode" => {
            let w = options.weights.as_deref().ok_or_else(|| Error::BadInput {
                what: path.into(),
                message: "is an episode: pass the policy's weights with --weights".into(),
            })?;
            let policy_options = PolicyOptions { gpu: options.gpu.clone(), weight_storage: options.storage, ..Default::default() };
            crate::verify_episode::verify_policy_episode_report(w, options.tokenizer.as_deref(), path, &policy_options)
        }
        _ => Ok(FileReport { reports: verify_file_with(ctx, path, options.storage)?, warnings: fixture_warnings(&f)? }),
    }
}

/// Tensors of a fixture that none of the stages it holds reads (inputs and expected outputs
/// aside): the media, language and occupancy stages, as far as the fixture holds their inputs.
pub fn fixture_warnings(f: &SafetensorsFile) -> Result<Vec<String>> {
    if !f.metadata().contains_key("robouniview.config") {
        return Ok(Vec::new());
    }
    let cfg = ModelConfig::from_file(f)?;
    let mut specs = Vec::new();
    if f.contains("input.rgb_static") {
        specs = match cfg.media() {
            Ok(mc) => robouniview::internals::model::expected_tensors(&mc)?,
            Err(_) => robouniview::internals::model::expected_tensors(&cfg.vision)?,
        };
    }
    if f.contains("input.step.0.media") {
        specs.extend(robouniview::internals::model::expected_tensors(&cfg.language()?)?);
    }
    if f.contains(crate::verify_occupancy::INPUT) {
        if let Some(grid) = cfg.uvformer.as_ref().map(|u| u.grid_config()) {
            if let Some(occ) = robouniview::internals::model::occupancy::OccupancyConfig::from_file(f, &grid)? {
                specs.extend(robouniview::internals::model::occupancy::tensor_specs(&occ)?);
            }
        }
    }
    let unused = robouniview::internals::model::unused_tensors(f, &specs, cfg.decoder.as_ref());
    Ok(unused.into_iter().map(|n| format!("fixture has an unused tensor `{n}`")).collect())
}

/// Resize cases (`resize.<name>.input/output`) in a fixture, byte-exact.
pub fn verify_resize(f: &SafetensorsFile) -> Result<Vec<StageReport>> {
    let mut out = Vec::new();
    for name in f.names() {
        let Some(case) = name.strip_prefix("resize.").and_then(|n| n.strip_suffix(".input")) else { continue };
        let stage = format!("resize.{case}");
        let img = image(f, &name)?;
        let Some(want) = expect_u8(f, &format!("resize.{case}.output"), None, &stage, &mut out) else { continue };
        let shape = f.u8_any(&format!("resize.{case}.output"))?.0;
        let [h, w, 3] = shape[..] else {
            out.push(StageReport::failed(&stage, format!("`resize.{case}.output` has shape {shape:?}, expected [H, W, 3]")));
            continue;
        };
        let got = robouniview::preprocess::resize_bicubic(&img, w, h);
        out.push(StageReport::bytes(&stage, &got, &want));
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

/// The report of a weight file that passed [`check_weights`]: how many tensors the policy reads.
fn weights_report(tensors: usize) -> StageReport {
    StageReport::exact(&format!("weights ({tensors} tensors)"), 0, 0.0)
}

/// A weight file: every check [`Policy::load`](robouniview::policy::Policy::load) makes before
/// it opens a device (configuration bounds, every tensor the policy reads present, of the right
/// shape and dtype, finite, the tokenizer); the report and the load's warnings.
pub fn verify_weights(path: &str, tokenizer: Option<&str>) -> Result<(StageReport, Vec<String>)> {
    let check = check_weights(path, tokenizer)?;
    Ok((weights_report(check.tensors), check.warnings))
}

/// What a file is, from its metadata: `fixture`, `weights` or `episode`.
pub fn file_format(f: &SafetensorsFile) -> String {
    f.metadata().get("robouniview.format").cloned().unwrap_or_else(|| "fixture".into())
}
