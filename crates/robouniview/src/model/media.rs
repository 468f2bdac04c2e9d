//! The vision half of a control step: both cameras through the ViT, the UVFormer's unified view
//! (400 tokens) and the gripper branch (perceiver, 64 tokens), concatenated into the media the
//! decoder attends to. Owns the stages' buffers; per step only images and reference points
//! are uploaded.

use super::config::ModelConfig;
use super::perceiver::Perceiver;
use super::reference_points::reference_points;
use super::uvformer::{UvFormer, CAMERAS};
use super::vit::Vit;
use super::{petr, Loader};
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::ops::{self, matmul::MatView};
use crate::weights::TensorSpec;

pub struct MediaEncoder {
    pub vit: Vit,
    pub uvformer: UvFormer,
    pub perceiver: Perceiver,
    /// The PETR embedding `[G*G, D]`, a constant of the model.
    pub petr_pe: GpuTensor,
    pub gripper_tokens: GpuTensor,
    /// concat(unified view 400, gripper latents 64) `[464, D]`.
    pub media: GpuTensor,
    points: Vec<f32>,
}

/// Every tensor the vision half reads.
pub fn tensor_specs(cfg: &ModelConfig) -> Result<Vec<TensorSpec>> {
    let (Some(u), Some(p), Some(r)) = (&cfg.uvformer, &cfg.petr, &cfg.perceiver) else {
        return Err(Error::Config("the configuration lacks the uvformer, petr or perceiver section".into()));
    };
    let d = cfg.vision.width;
    let mut v = super::vit::tensor_specs(&cfg.vision);
    v.extend(super::uvformer::tensor_specs(u, d));
    v.extend(petr::tensor_specs(p, d));
    v.extend(super::perceiver::tensor_specs(r, d));
    Ok(v)
}

impl MediaEncoder {
    pub fn load(ctx: &GpuContext, loader: &Loader, cfg: &ModelConfig) -> Result<Self> {
        let (Some(uc), Some(pc), Some(rc)) = (&cfg.uvformer, &cfg.petr, &cfg.perceiver) else {
            return Err(Error::Config("the configuration lacks the uvformer, petr or perceiver section".into()));
        };
        let vc = &cfg.vision;
        let (d, g) = (vc.width, vc.grid());
        let vit = Vit::load(ctx, loader, vc, CAMERAS)?;
        let uvformer = UvFormer::load(ctx, loader, uc, d, g)?;
        let perceiver = Perceiver::load(ctx, loader, rc, d, g * g)?;
        let petr_pe = petr::position_embedding(ctx, loader, pc, d, g)?;
        let rows = uc.queries() + rc.latents;
        Ok(Self {
            vit,
            uvformer,
            perceiver,
            petr_pe,
            gripper_tokens: ctx.tensor("gripper_tokens", &[g * g, d])?,
            media: ctx.tensor("media", &[rows, d])?,
            points: Vec::new(),
        })
    }

    pub fn media_rows(&self) -> usize {
        self.media.rows()
    }

    /// Reference points for this step's calibrations (static, gripper); returns warnings the
    /// caller can read (a camera that sees none of the grid: its levels sample nothing, and
    /// valid_weight clamps to 1, so outputs stay finite).
    pub fn set_cameras(&mut self, ctx: &GpuContext, cams: [&Camera; CAMERAS]) -> Result<Vec<String>> {
        let rp = reference_points(&self.uvformer.cfg.grid_config(), &cams);
        self.points.clear();
        self.points.extend(rp.points.iter().map(|v| *v as f32));
        ctx.write(&self.uvformer.ref_points, &self.points)?;
        ctx.write(&self.uvformer.valid_weight, &rp.valid_weight)?;
        let mut warnings = Vec::new();
        for (i, name) in ["static", "gripper"].iter().enumerate() {
            if rp.seen_per_camera[i] == 0 {
                warnings.push(format!("the {name} camera sees none of the unified-view grid: its features do not contribute"));
            }
        }
        Ok(warnings)
    }

    /// The three stages, each a named stage of the plan: vit, uvformer, gripper.
    pub fn record(&self, plan: &mut PlanBuilder) -> Result<()> {
        let vc = &self.vit.cfg;
        let (d, t) = (vc.width, vc.tokens());
        let gg = vc.grid() * vc.grid();
        plan.stage("vit");
        self.vit.record(plan)?;
        plan.stage("uvformer");
        let x = self.vit.tokens();
        let cam_tokens = [MatView { t: x, offset: d, ld: d }, MatView { t: x, offset: (t + 2) * d, ld: d }];
        self.uvformer.record(plan, cam_tokens, self.media.mat())?;
        plan.stage("gripper");
        ops::add_slices(plan, x, (t + 2) * d, &self.petr_pe, 0, gg * d, &self.gripper_tokens, 0, gg * d)?;
        let q = self.uvformer.cfg.queries();
        self.perceiver.record(plan, &self.gripper_tokens, MatView { t: &self.media, offset: q * d, ld: d })
    }
}
