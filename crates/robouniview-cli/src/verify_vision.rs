//! `verify` for the images and the ViT (docs/model.md §1–§2): the runtime's preprocessing of the
//! fixture's camera images, then every ViT stage, part by part.

use crate::report::{check_probe, expect_f32, expect_u8, StageReport};
use robouniview::error::Result;
use robouniview::internals::gpu::GpuContext;
use robouniview::internals::model::config::VisionConfig;
use robouniview::internals::model::probe::{Part, Probe, Stepwise};
use robouniview::internals::weights::SafetensorsFile;
use robouniview::preprocess::RgbImage;

pub fn image<'a>(f: &'a SafetensorsFile, key: &str) -> Result<RgbImage<'a>> {
    let (w, h, data) = f.rgb(key)?;
    Ok(RgbImage::new(key, w, h, data)?)
}

/// The fixture's two camera images through the runtime's preprocessing, checked where the
/// fixture has the expected resized and normalized images; returns the normalized batch.
pub fn verify_preprocess(f: &SafetensorsFile, vc: &VisionConfig, reports: &mut Vec<StageReport>) -> Result<Vec<f32>> {
    let cams = [image(f, "input.rgb_static")?, image(f, "input.rgb_gripper")?];
    let s = vc.image_size;
    let mut pre = vc.preprocessor(2);
    let normalized = pre.prepare(&[("static camera", &cams[0]), ("gripper camera", &cams[1])])?.to_vec();
    if let Some(want) = expect_u8(f, "expected.resized", Some(&[2, s, s, 3]), "resized", reports) {
        let resized = [pre.resized(0), pre.resized(1)].concat();
        reports.push(StageReport::bytes("resized", &resized, &want));
    }
    if let Some(want) = expect_f32(f, "expected.normalized", &[2, 3, s, s], "normalized", reports) {
        reports.push(StageReport::float("normalized", &normalized, &want));
    }
    Ok(normalized)
}

/// Every ViT stage present in the fixture, running the encoder (alone or as part of the vision
/// half) one part at a time, images already written.
pub fn verify_vit(ctx: &GpuContext, f: &SafetensorsFile, stage: &dyn Stepwise, vc: &VisionConfig) -> Result<Vec<StageReport>> {
    let (d, t) = (vc.width, vc.tokens());
    let mut reports = Vec::new();
    let mut check =
        |key: &str, shape: &[usize], probe: Probe, name: &str| check_probe(ctx, f, stage, &mut reports, key, shape, probe, name);
    for part in stage.parts().into_iter().filter(|p| p.stage() == "vit") {
        stage.run_part(ctx, part)?;
        match part {
            Part::VitEmbed => {
                check("expected.patch_embed", &[2, t, d], Probe::PatchEmbed, "patch_embed")?;
                check("expected.ln_pre", &[2, t + 1, d], Probe::VitStream, "ln_pre")?;
            }
            Part::VitBlock(i) => check(&format!("expected.block.{i}"), &[2, t + 1, d], Probe::VitStream, &format!("block.{i}"))?,
            _ => {}
        }
    }
    check("expected.vit_tokens", &[2, t, d], Probe::VitTokens, "vit_tokens")?;
    Ok(reports)
}
