//! What verification reads back: the one way to see a stage's intermediate tensors.
//!
//! A [`Probe`] names an intermediate tensor; `probe(…)` on [`Policy`](crate::policy::Policy),
//! [`PolicyCore`](super::language::PolicyCore), [`MediaEncoder`](super::media::MediaEncoder) and
//! [`Vit`](super::vit::Vit) reads it (f32, row-major, the shape given below). A probe shows the
//! tensor as the last run left it. Tensors overwritten within a step (the ViT's residual stream,
//! the UVFormer's layer outputs) are seen by running the vision half one [`Part`] at a time
//! ([`Stepwise`]) and probing in between; the others are valid after a whole step. A probe the
//! stage does not have is an error naming it.
//!
//! Notation: B cameras (2), T = G*G tokens per camera, D the ViT width (= C, the media width),
//! Q unified-view queries, L perceiver latents, t prompt tokens, d the decoder width, H the LSTM
//! width.

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, PlanBuilder};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Probe {
    /// ViT patch embeddings (conv1 output) `[B*T, D]`; after [`Part::VitEmbed`].
    PatchEmbed,
    /// The ViT residual stream `[B*(T+1), D]` (class token first per camera): `ln_pre`'s output
    /// after [`Part::VitEmbed`], block i's output after [`Part::VitBlock`]`(i)`.
    VitStream,
    /// Both cameras' ViT output tokens, class tokens dropped, `[B, T, D]`; after the last block.
    VitTokens,
    /// The reference points this step's calibrations give, as the UVFormer samples them
    /// `[Q, L, 2]` (x, y in [0, 1]; -99 where the (query, level) pair is invalid); after
    /// `set_cameras`.
    RefPoints,
    /// UVFormer layer i's output `[Q, C]`: after [`Part::UvSelf`]`(i)` the cosFormer step's
    /// (`norm2` output), after [`Part::UvCross`]`(i)` the whole layer's; until layer i + 2 runs.
    UvLayer(usize),
    /// The last UVFormer layer's output divided by valid_weight `[Q, C]`; after [`Part::UvOutput`].
    UvDivided,
    /// The unified view's sine position embedding `[Q, C]` (a constant of the model).
    SinePos,
    /// The unified-view tokens, the alignment layer's output `[Q, C]` (media rows 0..Q); after
    /// [`Part::UvOutput`].
    UvTokens,
    /// The gripper camera's PETR position embedding `[T, C]` (a constant of the model).
    PetrPe,
    /// Gripper camera tokens plus the PETR embedding `[T, C]`; after [`Part::Gripper`].
    GripperTokens,
    /// The perceiver's latents `[L, C]` (media rows Q..Q+L); after [`Part::Gripper`].
    Perceiver,
    /// The media the decoder attends to `[Q + L, C]`; after the vision half.
    Media,
    /// The decoder's hidden state for the last step's prompt `[t, d]`.
    Hidden,
    /// The max-pooled hidden state `[d]`.
    Pooled,
    /// Pooled plus the robot-state embedding: this step's LSTM input `[d]`.
    Feature,
    /// The LSTM output of the newest position `[H]`.
    LstmOut,
}

impl Probe {
    /// True for the language half's tensors (decoder and policy head).
    pub fn is_language(self) -> bool {
        matches!(self, Probe::Hidden | Probe::Pooled | Probe::Feature | Probe::LstmOut)
    }

    /// The error for a probe `stage` does not have.
    pub(crate) fn absent(self, stage: &str) -> Error {
        Error::BadInput { what: "probe".into(), message: format!("{self:?} is not a tensor of {stage}") }
    }
}

/// A piece of the vision half, in recording order. Production records them all into one plan;
/// verification records and runs them one at a time, probing in between.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    /// Patch embedding, class token, positions, `ln_pre`.
    VitEmbed,
    /// ViT block i.
    VitBlock(usize),
    /// UVFormer layer i's cosFormer self-attention step (up to `norm2`).
    UvSelf(usize),
    /// UVFormer layer i's deformable cross-attention into both cameras (after [`Part::UvSelf`]`(i)`).
    UvCross(usize),
    /// Division by valid_weight, sine position, alignment layer into the media.
    UvOutput,
    /// Gripper tokens plus PETR, the perceiver into the media.
    Gripper,
}

impl Part {
    /// The timed stage of a plan the part belongs to.
    pub fn stage(self) -> &'static str {
        match self {
            Part::VitEmbed | Part::VitBlock(_) => "vit",
            Part::UvSelf(_) | Part::UvCross(_) | Part::UvOutput => "uvformer",
            Part::Gripper => "gripper",
        }
    }
}

/// A stage verification runs part by part ([`Vit`](super::vit::Vit),
/// [`MediaEncoder`](super::media::MediaEncoder)).
pub trait Stepwise {
    /// Its parts, in order.
    fn parts(&self) -> Vec<Part>;
    /// Record one part.
    fn record_part(&self, plan: &mut PlanBuilder, part: Part) -> Result<()>;
    /// Read an intermediate tensor.
    fn probe(&self, ctx: &GpuContext, probe: Probe) -> Result<Vec<f32>>;

    /// Record every part into `plan`, each under its stage's name (vit, uvformer, gripper).
    fn record(&self, plan: &mut PlanBuilder) -> Result<()> {
        let mut stage = "";
        for part in self.parts() {
            if part.stage() != stage {
                stage = part.stage();
                plan.stage(stage);
            }
            self.record_part(plan, part)?;
        }
        Ok(())
    }

    /// Record and run one part on its own.
    fn run_part(&self, ctx: &GpuContext, part: Part) -> Result<()> {
        let mut plan = PlanBuilder::new(ctx);
        self.record_part(&mut plan, part)?;
        plan.finish()?.run(ctx)
    }
}
