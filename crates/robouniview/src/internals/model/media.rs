//! The vision half of a control step: both cameras through the ViT, the UVFormer's unified view
//! (400 tokens) and the gripper branch (perceiver, 64 tokens), concatenated into the media the
//! decoder attends to. Owns the stages' buffers; per step only images and reference points
//! are uploaded.

use super::config::MediaConfig;
use super::loader::{Gpu, HasWeights, Kind, Loader, Scope};
use super::perceiver::{self, Perceiver};
use super::petr;
use super::probe::{Part, Probe, Stepwise};
use super::reference_points::reference_points;
use super::uvformer::{self, UvFormer, CAMERAS};
use super::vit::{self, Vit};
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::ops::WeightStorage;
use crate::ops::{self, matmul::MatView};
use crate::weights::WeightSource;

pub(crate) struct Weights<K: Kind> {
    vit: vit::Weights<K>,
    uvformer: uvformer::Weights<K>,
    perceiver: perceiver::Weights<K>,
    petr: petr::Weights<K>,
}

impl HasWeights for MediaConfig {
    type Weights<K: Kind> = Weights<K>;
    fn weights<K: Kind>(&self, vb: &Scope<K>) -> Result<Weights<K>> {
        let d = self.vision.width;
        Ok(Weights {
            vit: self.vision.weights(vb)?,
            uvformer: uvformer::weights(vb, &self.uvformer, d)?,
            perceiver: perceiver::weights(vb, &self.perceiver, d)?,
            petr: petr::weights(vb, &self.petr, d)?,
        })
    }
}

pub struct MediaEncoder {
    vit: Vit,
    uvformer: UvFormer,
    perceiver: Perceiver,
    /// The PETR embedding `[G*G, D]`, a constant of the model.
    petr_pe: GpuTensor,
    gripper_tokens: GpuTensor,
    /// concat(unified view 400, gripper latents 64) `[464, D]`.
    media: GpuTensor,
    points: Vec<f32>,
    /// Per robot of a batch: its images, reference points and valid weights, uploaded before
    /// the batch's submission and copied into the plans' inputs inside it: the images into the
    /// robot's place among the ViT's (robot b's cameras are images 2b, 2b+1), the reference
    /// points before the robot's UVFormer (empty when the policy was loaded for batches of 1).
    slots: Vec<[GpuTensor; 3]>,
}

impl MediaEncoder {
    /// The vision half alone, its tensors validated in `src` first (fixtures, benchmarks; a
    /// policy loads it together with the language half).
    pub fn load(ctx: &GpuContext, src: &dyn WeightSource, storage: WeightStorage, cfg: &MediaConfig) -> Result<Self> {
        let w = Loader::load_validated(ctx, src, storage, cfg)?;
        Self::new(ctx, w, cfg)
    }

    pub(crate) fn new(ctx: &GpuContext, w: Weights<Gpu>, cfg: &MediaConfig) -> Result<Self> {
        Self::with_slots(ctx, w, cfg, 1)
    }

    /// With input slots for batches of up to `batch` robots ([`MediaEncoder::write_slot`]) and
    /// the ViT's buffers sized for all their cameras.
    pub(crate) fn with_slots(ctx: &GpuContext, w: Weights<Gpu>, cfg: &MediaConfig, batch: usize) -> Result<Self> {
        let vc = &cfg.vision;
        let (d, g) = (vc.width, vc.grid());
        let vit = Vit::with_capacity(ctx, w.vit, vc, CAMERAS, CAMERAS * batch.max(1))?;
        let uvformer = UvFormer::new(ctx, w.uvformer, &cfg.uvformer, d, g)?;
        let perceiver = Perceiver::new(ctx, w.perceiver, &cfg.perceiver, d, g * g)?;
        let petr_pe = petr::position_embedding(ctx, w.petr, &cfg.petr, d, g)?;
        let slots = if batch > 1 {
            let like = |t: &GpuTensor, name: &str, b: usize| ctx.tensor(&format!("media.slot.{b}.{name}"), &t.shape);
            let [rp, vw] = uvformer.reference_buffers();
            (0..batch)
                .map(|b| Ok([like(&vit.images().leading(CAMERAS), "images", b)?, like(rp, "ref_points", b)?, like(vw, "valid_weight", b)?]))
                .collect::<Result<_>>()?
        } else {
            Vec::new()
        };
        Ok(Self {
            vit,
            uvformer,
            perceiver,
            petr_pe,
            gripper_tokens: ctx.tensor("gripper_tokens", &[g * g, d])?,
            media: ctx.tensor("media", &[cfg.media_rows(), d])?,
            points: Vec::new(),
            slots,
        })
    }

    pub fn media_rows(&self) -> usize {
        self.media.rows()
    }

    /// The media `[media_rows, D]` the language half reads.
    /// The unified view `[X*Y, D]` of the last run: the UVFormer's output divided by
    /// valid_weight, before the alignment layer (what the occupancy decoder reads).
    pub(crate) fn unified_view(&self) -> &GpuTensor {
        self.uvformer.unified_view()
    }

    pub(crate) fn media(&self) -> &GpuTensor {
        &self.media
    }

    /// This step's images, normalized `[2, 3, S, S]` (static camera first).
    pub fn write_images(&self, ctx: &GpuContext, normalized: &[f32]) -> Result<()> {
        self.vit.write_images(ctx, normalized)
    }

    /// Reference points for this step's calibrations (static, gripper); returns warnings the
    /// caller can read (a camera that sees none of the grid: its levels sample nothing, and
    /// valid_weight clamps to 1, so outputs stay finite).
    pub fn set_cameras(&mut self, ctx: &GpuContext, cams: [&Camera; CAMERAS]) -> Result<Vec<String>> {
        self.write_cameras(ctx, None, cams)
    }

    /// Batch slot `slot`'s images and reference points (what [`MediaEncoder::write_images`] and
    /// [`MediaEncoder::set_cameras`] write for a single step); [`MediaEncoder::load_slot`] moves
    /// them into the plan's inputs inside the batch's command encoder.
    pub(crate) fn write_slot(
        &mut self,
        ctx: &GpuContext,
        slot: usize,
        normalized: &[f32],
        cams: [&Camera; CAMERAS],
    ) -> Result<Vec<String>> {
        let Some([images, ..]) = self.slots.get(slot) else {
            return Err(Error::shape("media", format!("input slot {slot} of {}", self.slots.len())));
        };
        ctx.write(images, normalized)?;
        self.write_cameras(ctx, Some(slot), cams)
    }

    /// Copy slot `slot`'s images into its place among the ViT's inputs (images 2*slot, 2*slot+1);
    /// returns the number of copies recorded.
    pub(crate) fn load_slot_images(&self, enc: &mut wgpu::CommandEncoder, slot: usize) -> usize {
        let (Some([src, ..]), dst) = (self.slots.get(slot), self.vit.images()) else { return 0 };
        // The image's bytes, not its buffer's (which may be padded).
        let bytes = (src.numel() * 4) as u64;
        let at = slot as u64 * bytes;
        if at + bytes <= dst.buffer.size() {
            enc.copy_buffer_to_buffer(&src.buffer, 0, &dst.buffer, at, Some(bytes));
            return 1;
        }
        0
    }

    /// Copy slot `slot`'s reference points and valid weights into the UVFormer's inputs;
    /// returns the number of copies recorded.
    pub(crate) fn load_slot_cameras(&self, enc: &mut wgpu::CommandEncoder, slot: usize) -> usize {
        let Some([_, points, weights]) = self.slots.get(slot) else { return 0 };
        let [rp, vw] = self.uvformer.reference_buffers();
        for (src, dst) in [(points, rp), (weights, vw)] {
            enc.copy_buffer_to_buffer(&src.buffer, 0, &dst.buffer, 0, Some(dst.buffer.size().min(src.buffer.size())));
        }
        2
    }

    /// The ViT over the cameras of `robots` robots (2 images each) in one pass.
    pub(crate) fn record_vit_batch(&self, plan: &mut PlanBuilder, robots: usize) -> Result<()> {
        self.vit.record_images(plan, CAMERAS * robots)
    }

    /// The rest of the vision half (UVFormer, PETR, perceiver) of batch slot `slot`, reading
    /// its cameras' ViT tokens (images 2*slot, 2*slot+1) and writing [`MediaEncoder::media`].
    pub(crate) fn record_after_vit(&self, plan: &mut PlanBuilder, slot: usize) -> Result<()> {
        let mut stage = "";
        for part in self.parts().into_iter().filter(|p| !matches!(p, Part::VitEmbed | Part::VitBlock(_))) {
            if part.stage() != stage {
                stage = part.stage();
                plan.stage(stage);
            }
            self.record_part_at(plan, part, slot)?;
        }
        Ok(())
    }

    /// A part of the vision half; the parts after the ViT read batch slot `slot`'s ViT tokens.
    fn record_part_at(&self, plan: &mut PlanBuilder, part: Part, slot: usize) -> Result<()> {
        let vc = self.vit.config();
        let (d, t) = (vc.width, vc.tokens());
        let gg = vc.grid() * vc.grid();
        let x = self.vit.tokens();
        // Camera c's tokens start after its class token: rows 1.. (static), T+2.. (gripper) of
        // the slot's images.
        let base = slot * CAMERAS * (t + 1) * d;
        let cam_tokens = [MatView { t: x, offset: base + d, ld: d }, MatView { t: x, offset: base + (t + 2) * d, ld: d }];
        match part {
            Part::VitEmbed | Part::VitBlock(_) => self.vit.record_part(plan, part),
            Part::UvSelf(i) => self.uvformer.record_self_attention(plan, i),
            Part::UvCross(i) => self.uvformer.record_cross_attention(plan, i, cam_tokens),
            Part::UvOutput => self.uvformer.record_output(plan, self.media.mat()),
            Part::Gripper => {
                ops::add_slices(plan, x, base + (t + 2) * d, &self.petr_pe, 0, gg * d, &self.gripper_tokens, 0, gg * d)?;
                let q = self.uvformer.config().queries();
                self.perceiver.record(plan, &self.gripper_tokens, MatView { t: &self.media, offset: q * d, ld: d })
            }
        }
    }

    /// Reference points into the plan's inputs (`slot` None) or a batch slot.
    fn write_cameras(&mut self, ctx: &GpuContext, slot: Option<usize>, cams: [&Camera; CAMERAS]) -> Result<Vec<String>> {
        let rp = reference_points(&self.uvformer.config().grid_config(), &cams);
        self.points.clear();
        self.points.extend(rp.points.iter().map(|v| *v as f32));
        match slot.and_then(|s| self.slots.get(s)) {
            Some([_, points, weights]) => {
                ctx.write(points, &self.points)?;
                ctx.write(weights, &rp.valid_weight)?;
            }
            None => self.uvformer.write_reference_points(ctx, &self.points, &rp.valid_weight)?,
        }
        let mut warnings = Vec::new();
        for (i, name) in ["static", "gripper"].iter().enumerate() {
            if rp.seen_per_camera[i] == 0 {
                warnings.push(format!("the {name} camera sees none of the unified-view grid: its features do not contribute"));
            }
        }
        Ok(warnings)
    }

    /// Rows of the media and their width.
    fn rows_width(&self) -> (usize, usize) {
        (self.uvformer.config().queries(), self.vit.config().width)
    }
}

impl Stepwise for MediaEncoder {
    /// The ViT's parts, each UVFormer layer, its output, the gripper branch.
    fn parts(&self) -> Vec<Part> {
        let mut v = self.vit.parts();
        v.extend((0..self.uvformer.layer_count()).flat_map(|i| [Part::UvSelf(i), Part::UvCross(i)]));
        v.extend([Part::UvOutput, Part::Gripper]);
        v
    }

    fn record_part(&self, plan: &mut PlanBuilder, part: Part) -> Result<()> {
        self.record_part_at(plan, part, 0)
    }

    /// Every probe of the vision half (see [`Probe`]).
    fn probe(&self, ctx: &GpuContext, probe: Probe) -> Result<Vec<f32>> {
        let (q, d) = self.rows_width();
        match probe {
            Probe::PatchEmbed | Probe::VitStream | Probe::VitTokens => self.vit.probe(ctx, probe),
            Probe::RefPoints | Probe::UvLayer(_) | Probe::UvDivided | Probe::SinePos => self.uvformer.probe(ctx, probe),
            Probe::UvTokens => Ok(ctx.read(&self.media)?[..q * d].to_vec()),
            Probe::Perceiver => Ok(ctx.read(&self.media)?[q * d..].to_vec()),
            Probe::Media => ctx.read(&self.media),
            Probe::PetrPe => ctx.read(&self.petr_pe),
            Probe::GripperTokens => ctx.read(&self.gripper_tokens),
            Probe::Hidden | Probe::Pooled | Probe::Feature | Probe::LstmOut => Err(probe.absent("the vision half")),
        }
    }
}
