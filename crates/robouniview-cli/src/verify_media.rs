//! `verify` for the UVFormer / gripper-branch stages (docs/model.md §3–§5): calibration helpers,
//! reference points (exact), every UVFormer layer, the PETR embedding, the perceiver, the media.

use crate::verify::{expect_f32, StageReport};
use robouniview::camera::Camera;
use robouniview::error::{Error, Result};
use robouniview::gpu::{GpuContext, PlanBuilder};
use robouniview::model::perceiver::Perceiver;
use robouniview::model::reference_points::{reference_points, roundtrip, undistort_bounds};
use robouniview::model::uvformer::{UvFormer, CAMERAS};
use robouniview::model::vit::Vit;
use robouniview::model::{petr, Loader, WeightStorage};
use robouniview::ops::{self, matmul::MatView};
use robouniview::weights::{SafetensorsFile, WeightSource};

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

pub fn verify_media(ctx: &GpuContext, f: &SafetensorsFile, vit: &Vit, storage: WeightStorage) -> Result<Vec<StageReport>> {
    let cfg = f.config()?;
    let (Some(uc), Some(pc), Some(rc)) = (&cfg.uvformer, &cfg.petr, &cfg.perceiver) else { return Ok(Vec::new()) };
    let cams_cfg = cfg.cameras.clone().unwrap_or_default();
    let mut reports = Vec::new();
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

    // UVFormer, layer by layer.
    let mut specs = robouniview::model::uvformer::tensor_specs(uc, vit.cfg.width);
    specs.extend(petr::tensor_specs(pc, vit.cfg.width));
    specs.extend(robouniview::model::perceiver::tensor_specs(rc, vit.cfg.width));
    f.validate(&specs)?;
    let loader = Loader::new(ctx, f).with_weight_storage(storage);
    let (d, g) = (vit.cfg.width, vit.cfg.grid());
    let t = vit.cfg.tokens();
    let uv = UvFormer::load(ctx, &loader, uc, d, g)?;
    let points: Vec<f32> = rp.points.iter().map(|v| *v as f32).collect();
    ctx.write(&uv.ref_points, &points)?;
    ctx.write(&uv.valid_weight, &rp.valid_weight)?;
    let x = vit.tokens();
    let cam_tokens = [MatView { t: x, offset: d, ld: d }, MatView { t: x, offset: (t + 2) * d, ld: d }];
    for i in 0..uc.layers {
        let mut plan = PlanBuilder::new(ctx);
        uv.record_layer(&mut plan, i, cam_tokens)?;
        plan.finish()?.run(ctx)?;
        if let Some(want) = expect_f32(f, &format!("expected.uvformer.layer.{i}"), &[q, d])? {
            reports.push(StageReport::float(&format!("uvformer.layer.{i}"), &ctx.read(uv.layer_output(i))?, &want));
        }
    }
    let latents = rc.latents;
    let media = ctx.tensor("media", &[q + latents, d])?;
    let mut plan = PlanBuilder::new(ctx);
    uv.record_output(&mut plan, media.mat())?;
    plan.finish()?.run(ctx)?;
    if let Some(want) = expect_f32(f, "expected.uvformer.out", &[q, d])? {
        reports.push(StageReport::float("uvformer.out", &ctx.read(&uv.tgt_out)?, &want));
    }
    if let Some(want) = expect_f32(f, "expected.sine_pos", &[q, d])? {
        reports.push(StageReport::float("sine_pos", &ctx.read(uv.sine_pos())?, &want));
    }
    if let Some(want) = expect_f32(f, "expected.uv_tokens", &[q, d])? {
        reports.push(StageReport::float("uv_tokens", &ctx.read(&media)?[..q * d], &want));
    }

    // Gripper branch: PETR embedding (constant), tokens + pe, perceiver.
    if let Some(want) = expect_f32(f, "expected.petr_coords", &[g * g, 3 * pc.depths.len()])? {
        reports.push(StageReport::float("petr_coords", &petr::petr_coords(pc, g), &want));
    }
    let pe = petr::position_embedding(ctx, &loader, pc, d, g)?;
    if let Some(want) = expect_f32(f, "expected.petr_pe", &[g * g, d])? {
        reports.push(StageReport::float("petr_pe", &ctx.read(&pe)?, &want));
    }
    let gripper_tokens = ctx.tensor("gripper_tokens", &[g * g, d])?;
    let perceiver = Perceiver::load(ctx, &loader, rc, d, g * g)?;
    let mut plan = PlanBuilder::new(ctx);
    ops::add_slices(&mut plan, x, (t + 2) * d, &pe, 0, g * g * d, &gripper_tokens, 0, g * g * d)?;
    perceiver.record(&mut plan, &gripper_tokens, MatView { t: &media, offset: q * d, ld: d })?;
    plan.finish()?.run(ctx)?;
    if let Some(want) = expect_f32(f, "expected.gripper_tokens", &[g * g, d])? {
        reports.push(StageReport::float("gripper_tokens", &ctx.read(&gripper_tokens)?, &want));
    }
    let media_v = ctx.read(&media)?;
    if let Some(want) = expect_f32(f, "expected.perceiver", &[latents, d])? {
        reports.push(StageReport::float("perceiver", &media_v[q * d..], &want));
    }
    if let Some(want) = expect_f32(f, "expected.media", &[q + latents, d])? {
        reports.push(StageReport::float("media", &media_v, &want));
    }
    Ok(reports)
}
