//! `verify` for the UVFormer / gripper-branch stages (docs/model.md §3–§5): calibration helpers,
//! each camera's projection of the grid (f64), reference points, validity and points behind a
//! camera (exact), both halves of every UVFormer layer, the PETR embedding, the perceiver, the
//! media. An expected tensor of the wrong shape fails its stage; the rest still runs.

use crate::report::{check_probe, expect_f32, expect_f64, expect_u8, StageReport};
use crate::verify_vision::verify_vit;
use robouniview::camera::Camera;
use robouniview::error::{Error, Result};
use robouniview::internals::gpu::GpuContext;
use robouniview::internals::model::config::{MediaConfig, ModelConfig};
use robouniview::internals::model::media::MediaEncoder;
use robouniview::internals::model::petr;
use robouniview::internals::model::probe::{Part, Probe, Stepwise};
use robouniview::internals::model::reference_points::{homogeneous, projections, reference_points, roundtrip, undistort_bounds};
use robouniview::internals::model::uvformer::CAMERAS;
use robouniview::internals::model::WeightStorage;
use robouniview::internals::weights::SafetensorsFile;

/// Relative tolerance of the f64 camera projections (`cam.*`): the engine's and numpy's sums of
/// four products may differ in order by a few ulp (2.2e-16), which a grid point near a camera's
/// plane amplifies through the division by its small depth (observed: 1.3e-14 on the tiny
/// fixtures' gripper camera); a wrong intrinsic or a swapped axis moves them by 1e-3 or more.
pub const PROJECTION_REL_TOL: f64 = 1e-12;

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
        let stage = format!("roundtrip.{role}");
        let Some(want) = expect_f64(f, &format!("expected.roundtrip.{role}.uv"), &[pts.len() / 2, 2], &stage, &mut reports) else {
            continue;
        };
        let k = &cam.intrinsic;
        let got: Vec<f64> =
            pts.chunks_exact(2).flat_map(|p| [roundtrip(p[0], k[0][2], k[0][0]), roundtrip(p[1], k[1][2], k[1][1])]).collect();
        let mut diff = got.iter().zip(&want).filter(|(a, b)| a.to_bits() != b.to_bits()).count() + got.len().abs_diff(want.len());
        if let Some(b) = expect_f64(f, &format!("expected.roundtrip.{role}.bounds"), &[2], &stage, &mut reports) {
            let (lo, hi) = undistort_bounds(cam);
            diff += usize::from(b[0] != lo) + usize::from(b[1] != hi);
        }
        reports.push(StageReport::exact(&stage, diff, 0.0));
    }

    // Each camera's projection of the grid points (f64; the order of the sums may differ from
    // numpy's by a few ulp, far below any real error, which moves a pixel by 1e-3 or more).
    let grid = uc.grid_config();
    let (q, z) = (uc.queries(), uc.z_anchors);
    for (role, cam) in [("static", &stat), ("gripper", &grip)] {
        let p = projections(&grid, cam);
        for (what, got, shape) in
            [("depth", &p.depth, vec![q, z]), ("uv", &p.uv, vec![q, z, 2]), ("uv_roundtrip", &p.uv_roundtrip, vec![q, z, 2])]
        {
            let stage = format!("cam.{role}.{what}");
            if let Some(want) = expect_f64(f, &format!("expected.cam.{role}.{what}"), &shape, &stage, &mut reports) {
                reports.push(StageReport::float64(&stage, got, &want, PROJECTION_REL_TOL));
            }
        }
    }

    // Reference points, validity, points behind a camera: exact.
    let rp = reference_points(&grid, &[&stat, &grip]);
    let levels = uc.z_anchors * CAMERAS;
    if let Some(want) = expect_f64(f, "expected.ref_points", &[q, levels, 2], "ref_points", &mut reports) {
        let diff = rp.points.iter().zip(&want).filter(|(a, b)| a != b).count();
        let max = rp.points.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        reports.push(StageReport::exact("ref_points", diff, max));
    }
    if let Some(want) = expect_u8(f, "expected.valid", Some(&[q, levels]), "ref_valid", &mut reports) {
        reports.push(StageReport::bytes("ref_valid", &rp.valid, &want));
    }
    if let Some(want) = expect_u8(f, "expected.behind", Some(&[q, levels]), "behind", &mut reports) {
        // Level l = z * 2 + cam, as the reference points.
        let (xs, ys, zs) = grid.axes();
        let mut got = Vec::with_capacity(q * levels);
        for &x in &xs {
            for &y in &ys {
                for &zv in &zs {
                    got.extend([&stat, &grip].map(|cam| u8::from(homogeneous(cam, x, y, zv)[2] <= 0.0)));
                }
            }
        }
        reports.push(StageReport::bytes("behind", &got, &want));
    }
    if let Some(want) = expect_f32(f, "expected.valid_weight", &[q], "valid_weight", &mut reports) {
        let mut r = StageReport::exact("valid_weight", rp.valid_weight.iter().zip(&want).filter(|(a, b)| a != b).count(), 0.0);
        r.max_abs = crate::report::rel_err(&rp.valid_weight, &want).1;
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
        media.run_part(ctx, Part::UvSelf(i))?;
        let (key, name) = (format!("expected.uvformer.layer.{i}.self"), format!("uvformer.layer.{i}.self"));
        check(&mut reports, &key, &[q, d], Probe::UvLayer(i), &name)?;
        media.run_part(ctx, Part::UvCross(i))?;
        check(&mut reports, &format!("expected.uvformer.layer.{i}"), &[q, d], Probe::UvLayer(i), &format!("uvformer.layer.{i}"))?;
    }
    media.run_part(ctx, Part::UvOutput)?;
    check(&mut reports, "expected.uvformer.out", &[q, d], Probe::UvDivided, "uvformer.out")?;
    check(&mut reports, "expected.sine_pos", &[q, d], Probe::SinePos, "sine_pos")?;
    check(&mut reports, "expected.uv_tokens", &[q, d], Probe::UvTokens, "uv_tokens")?;

    // Gripper branch: PETR embedding (constant, host coordinates), tokens + pe, perceiver.
    if let Some(want) = expect_f32(f, "expected.petr_coords", &[g * g, 3 * pc.depths.len()], "petr_coords", &mut reports) {
        reports.push(StageReport::float("petr_coords", &petr::petr_coords(pc, g), &want));
    }
    check(&mut reports, "expected.petr_pe", &[g * g, d], Probe::PetrPe, "petr_pe")?;
    media.run_part(ctx, Part::Gripper)?;
    check(&mut reports, "expected.gripper_tokens", &[g * g, d], Probe::GripperTokens, "gripper_tokens")?;
    check(&mut reports, "expected.perceiver", &[latents, d], Probe::Perceiver, "perceiver")?;
    check(&mut reports, "expected.media", &[q + latents, d], Probe::Media, "media")?;
    Ok(reports)
}
