//! `verify` for the UVFormer / gripper-branch stages (docs/model.md §3–§5): calibration helpers,
//! reference points (exact), every UVFormer layer, the PETR embedding, the perceiver, the media.

use crate::report::{check_probe, expect_f32, StageReport};
use crate::verify_vision::verify_vit;
use robouniview::camera::Camera;
use robouniview::error::{Error, Result};
use robouniview::gpu::GpuContext;
use robouniview::model::config::{MediaConfig, ModelConfig};
use robouniview::model::media::MediaEncoder;
use robouniview::model::petr;
use robouniview::model::probe::{Part, Probe, Stepwise};
use robouniview::model::reference_points::{reference_points, roundtrip, undistort_bounds};
use robouniview::model::uvformer::CAMERAS;
use robouniview::model::WeightStorage;
use robouniview::weights::SafetensorsFile;

/// The camera `role` (static, gripper) of a fixture, and the report on its CALVIN helper.
fn camera(f: &SafetensorsFile, role: &str, width: usize, height: usize, reports: &mut Vec<StageReport>) -> Result<Camera> {
    let key = |s: &str| format!("input.calib.{role}.{s}");
    let cam =
        Camera { extrinsic: f.f64_matrix::<4, 4>(&key("extrinsic"))?, intrinsic: f.f64_matrix::<3, 3>(&key("intrinsic"))?, width, height };
    cam.validate(role)?;
    if f.contains(&key("view_matrix")) {
        let (_, vm) = f.f64_any(&key("view_matrix"))?;
        let (_, fov) = f.f64_any(&key("fov"))?;
        let vm: [f64; 16] =
            vm.try_into().map_err(|_| Error::TensorShape { name: key("view_matrix"), expected: vec![16], found: vec![] })?;
        let fov = *fov.first().ok_or_else(|| Error::MissingTensor { name: key("fov") })?;
        let built = Camera::from_calvin(&vm, fov, width, height);
        let flat =
            |c: &Camera| -> Vec<f32> { c.extrinsic.iter().flatten().chain(c.intrinsic.iter().flatten()).map(|v| *v as f32).collect() };
        reports.push(StageReport::float(&format!("calib.{role}"), &flat(&built), &flat(&cam)));
    }
    Ok(cam)
}

/// The vision half of a UVFormer fixture, part by part: the ViT stages, the calibration helpers,
/// reference points, every UVFormer layer, PETR, the perceiver and the media. `normalized`: the
/// fixture's images after preprocessing.
pub fn verify_media(
    ctx: &GpuContext,
    f: &SafetensorsFile,
    cfg: &ModelConfig,
    mc: &MediaConfig,
    normalized: &[f32],
    storage: WeightStorage,
) -> Result<Vec<StageReport>> {
    let (uc, pc) = (&mc.uvformer, &mc.petr);
    let cams_cfg = cfg.cameras.clone().unwrap_or_default();
    let mut media = MediaEncoder::load(ctx, f, storage, mc)?;
    media.write_images(ctx, normalized)?;
    let mut reports = verify_vit(ctx, f, &media, &mc.vision)?;
    let stat = camera(f, "static", cams_cfg.r#static.width, cams_cfg.r#static.height, &mut reports)?;
    let grip = camera(f, "gripper", cams_cfg.gripper.width, cams_cfg.gripper.height, &mut reports)?;

    // OpenCV round-trip cases (values the reference computed with cv2): exact.
    for (role, cam) in [("static", &stat), ("gripper", &grip)] {
        let key = format!("input.roundtrip.{role}.uv");
        if !f.contains(&key) {
            continue;
        }
        let (_, pts) = f.f64_any(&key)?;
        let (_, want) = f.f64_any(&format!("expected.roundtrip.{role}.uv"))?;
        let k = &cam.intrinsic;
        let got: Vec<f64> =
            pts.chunks_exact(2).flat_map(|p| [roundtrip(p[0], k[0][2], k[0][0]), roundtrip(p[1], k[1][2], k[1][1])]).collect();
        let mut diff = got.iter().zip(&want).filter(|(a, b)| a.to_bits() != b.to_bits()).count() + got.len().abs_diff(want.len());
        let bkey = format!("expected.roundtrip.{role}.bounds");
        if f.contains(&bkey) {
            let (_, b) = f.f64_any(&bkey)?;
            let (lo, hi) = undistort_bounds(cam);
            diff += (b.first() != Some(&lo)) as usize + (b.get(1) != Some(&hi)) as usize;
        }
        reports.push(StageReport {
            stage: format!("roundtrip.{role}"),
            max_abs: 0.0,
            rel: 0.0,
            mismatches: Some(diff),
            tol: 0.0,
            pass: diff == 0,
        });
    }

    // Reference points: exact.
    let rp = reference_points(&uc.grid_config(), &[&stat, &grip]);
    let q = uc.queries();
    let levels = uc.z_anchors * CAMERAS;
    if f.contains("expected.ref_points") {
        let (shape, want) = f.f64_any("expected.ref_points")?;
        if shape != [q, levels, 2] {
            return Err(Error::TensorShape { name: "expected.ref_points".into(), expected: vec![q, levels, 2], found: shape });
        }
        let diff = rp.points.iter().zip(&want).filter(|(a, b)| a != b).count();
        let max = rp.points.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        reports.push(StageReport { stage: "ref_points".into(), max_abs: max, rel: max, mismatches: Some(diff), tol: 0.0, pass: diff == 0 });
    }
    if f.contains("expected.valid") {
        let (_, want) = f.u8_any("expected.valid")?;
        reports.push(StageReport::bytes("ref_valid", &rp.valid, want));
    }
    if let Some(want) = expect_f32(f, "expected.valid_weight", &[q])? {
        let exact = rp.valid_weight == want;
        let mut r = StageReport::float("valid_weight", &rp.valid_weight, &want);
        r.mismatches = Some(rp.valid_weight.iter().zip(&want).filter(|(a, b)| a != b).count());
        r.tol = 0.0;
        r.pass = exact;
        reports.push(r);
    }

    // UVFormer, layer by layer, then its output.
    media.set_cameras(ctx, [&stat, &grip])?;
    let (d, g) = (mc.vision.width, mc.vision.grid());
    let latents = mc.perceiver.latents;
    let check = |reports: &mut Vec<StageReport>, key: &str, shape: &[usize], probe: Probe, name: &str| {
        check_probe(ctx, f, &media, reports, key, shape, probe, name)
    };
    for i in 0..uc.layers {
        media.run_part(ctx, Part::UvLayer(i))?;
        check(&mut reports, &format!("expected.uvformer.layer.{i}"), &[q, d], Probe::UvLayer(i), &format!("uvformer.layer.{i}"))?;
    }
    media.run_part(ctx, Part::UvOutput)?;
    check(&mut reports, "expected.uvformer.out", &[q, d], Probe::UvDivided, "uvformer.out")?;
    check(&mut reports, "expected.sine_pos", &[q, d], Probe::SinePos, "sine_pos")?;
    check(&mut reports, "expected.uv_tokens", &[q, d], Probe::UvTokens, "uv_tokens")?;

    // Gripper branch: PETR embedding (constant, host coordinates), tokens + pe, perceiver.
    if let Some(want) = expect_f32(f, "expected.petr_coords", &[g * g, 3 * pc.depths.len()])? {
        reports.push(StageReport::float("petr_coords", &petr::petr_coords(pc, g), &want));
    }
    check(&mut reports, "expected.petr_pe", &[g * g, d], Probe::PetrPe, "petr_pe")?;
    media.run_part(ctx, Part::Gripper)?;
    check(&mut reports, "expected.gripper_tokens", &[g * g, d], Probe::GripperTokens, "gripper_tokens")?;
    check(&mut reports, "expected.perceiver", &[latents, d], Probe::Perceiver, "perceiver")?;
    check(&mut reports, "expected.media", &[q + latents, d], Probe::Media, "media")?;
    Ok(reports)
}
