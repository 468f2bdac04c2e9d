//! `verify` for the language half and whole episodes (docs/model.md §6–§7): per step the token ids
//! and, in an episode, which reference points are valid (exact), the media, the decoder hidden
//! state, pooled feature, LSTM input and output, the action (relative error <= 1e-4) and the
//! gripper decision (identical at every step). An expected tensor of the wrong shape fails its
//! stage and the rest still runs.

use crate::episode::{instruction, reset_flag, steps, tokenizer_of, u32s, Episode};
use crate::report::{expect_f32, expect_u8, Sink, StageReport};
use crate::verify::FileReport;
use robouniview::error::{Error, Result};
use robouniview::internals::gpu::GpuContext;
use robouniview::internals::model::config::{LanguageConfig, ModelConfig};
use robouniview::internals::model::decoder::HiddenLayers;
use robouniview::internals::model::language::PolicyCore;
use robouniview::internals::model::probe::Probe;
use robouniview::internals::model::reference_points::INVALID;
use robouniview::internals::model::uvformer::CAMERAS;
use robouniview::internals::model::WeightStorage;
use robouniview::internals::weights::SafetensorsFile;
use robouniview::policy::{Policy, PolicyOptions};

/// What one replayed step produced: its token ids, the action as 7 values and the gripper
/// probability; `probe` reads its intermediate tensors.
pub struct StepResult<'a> {
    pub ids: &'a [u32],
    pub action: [f32; 7],
    pub gripper_prob: f32,
    pub probe: &'a dyn Fn(Probe) -> Result<Vec<f32>>,
}

/// Worst report per stage over all steps.
#[derive(Default)]
pub struct Worst(pub Vec<StageReport>);

impl Worst {
    pub fn add(&mut self, r: StageReport) {
        match self.0.iter_mut().find(|w| w.stage == r.stage) {
            Some(w) => {
                w.pass &= r.pass;
                w.max_abs = w.max_abs.max(r.max_abs);
                w.rel = w.rel.max(r.rel);
                if let (Some(a), Some(b)) = (w.mismatches, r.mismatches) {
                    w.mismatches = Some(a + b);
                }
                if w.note.is_none() {
                    w.note = r.note;
                }
            }
            None => self.0.push(r),
        }
    }
}

impl Sink for Worst {
    fn add(&mut self, r: StageReport) {
        Worst::add(self, r);
    }
}

/// Compare what step `s` computed with the fixture's expected values for it.
pub fn check_step(f: &SafetensorsFile, lc: &LanguageConfig, s: usize, step: &StepResult, worst: &mut Worst) -> Result<()> {
    let d = lc.decoder.d_model;
    let h = lc.policy.lstm_hidden;
    let ids = step.ids;
    let t = ids.len();
    let e = |k: &str| format!("expected.step.{s}.{k}");
    if f.contains(&e("token_ids")) {
        match u32s(f, &e("token_ids")) {
            Ok(want) => worst.add(StageReport::exact("token_ids", usize::from(want != ids), 0.0)),
            Err(err) => worst.add(StageReport::failed("token_ids", err.to_string())),
        }
    }
    for (key, probe, shape) in [
        ("hidden", Probe::Hidden, vec![t, d]),
        ("pooled", Probe::Pooled, vec![d]),
        ("feature", Probe::Feature, vec![d]),
        ("lstm_out", Probe::LstmOut, vec![h]),
    ] {
        if let Some(want) = expect_f32(f, &e(key), &shape, key, worst) {
            worst.add(StageReport::float(key, &(step.probe)(probe)?, &want));
        }
    }
    if let Some(want) = expect_f32(f, &e("action"), &[7], "action.arm", worst) {
        let got = step.action;
        worst.add(StageReport::float("action.arm", &got[..6], &want[..6]));
        let same = got[6] == want[6];
        worst.add(StageReport::exact("action.gripper", usize::from(!same), (got[6] - want[6]).abs() as f64));
    }
    if let Some(want) = expect_f32(f, &e("gripper_prob"), &[1], "gripper_prob", worst) {
        worst.add(StageReport::float("gripper_prob", &[step.gripper_prob], &want));
    }
    Ok(())
}

/// The decoder fixture: media are inputs (`input.step.{s}.media`, carried over when absent).
pub fn verify_decoder(ctx: &GpuContext, f: &SafetensorsFile, storage: WeightStorage) -> Result<Vec<StageReport>> {
    let mut lc = ModelConfig::from_file(f)?.language()?;
    let media_rows = match f.f32_any("input.step.0.media")?.0.as_slice() {
        [rows, width] if *width == lc.media_width => *rows,
        other => {
            return Err(Error::TensorShape {
                name: "input.step.0.media".into(),
                expected: vec![464, lc.media_width],
                found: other.to_vec(),
            })
        }
    };
    let mut worst = Worst::default();
    let n = steps(f)?;
    let mut tok = tokenizer_of(f)?;
    let media = ctx.tensor("media", &[media_rows, lc.media_width])?;
    // Both hidden-state variants replay the same inputs; `check` sees each step's result.
    let mut replay = |core: &mut PolicyCore, check: &mut dyn FnMut(usize, &StepResult) -> Result<()>| -> Result<()> {
        for s in 0..n {
            let key = format!("input.step.{s}.media");
            if f.contains(&key) {
                ctx.write(&media, &f.f32_any(&key)?.1)?;
            }
            if reset_flag(f, s)? {
                core.reset();
            }
            let ids = tok.encode(&instruction(f, s)?)?.ids;
            let (_, obs) = f.f32_any(&format!("input.step.{s}.robot_obs"))?;
            let out = core.step_with_media(ctx, &ids, &obs)?;
            let core = &*core;
            let probe = |p: Probe| core.probe(ctx, p);
            check(s, &StepResult { ids: &ids, action: out.as_array(), gripper_prob: out.gripper_prob, probe: &probe })?;
        }
        Ok(())
    };
    let mut core = PolicyCore::load(ctx, f, storage, &lc, &media)?;
    replay(&mut core, &mut |s, step| check_step(f, &lc, s, step, &mut worst))?;
    // The llm-foundry variant of the hidden state, where the fixture has it.
    if f.contains("expected.step.0.hidden_final_norm") {
        lc.decoder.hidden_layers = HiddenLayers::FinalNorm;
        let mut core = PolicyCore::load(ctx, f, storage, &lc, &media)?;
        let d = lc.decoder.d_model;
        replay(&mut core, &mut |s, step| {
            let key = format!("expected.step.{s}.hidden_final_norm");
            if let Some(want) = expect_f32(f, &key, &[step.ids.len(), d], "hidden_final_norm", &mut worst) {
                worst.add(StageReport::float("hidden_final_norm", &(step.probe)(Probe::Hidden)?, &want));
            }
            Ok(())
        })?;
    }
    let mut out = worst.0;
    for r in &mut out {
        r.stage = format!("{} ({n} steps)", r.stage);
    }
    Ok(out)
}

/// A recorded episode with expected actions, replayed through the whole policy loaded from
/// `weights` (tokenizer from the weight file's metadata unless given).
pub fn verify_policy_episode(weights: &str, tokenizer: Option<&str>, episode: &str, options: &PolicyOptions) -> Result<Vec<StageReport>> {
    Ok(verify_policy_episode_report(weights, tokenizer, episode, options)?.reports)
}

/// [`verify_policy_episode`] with the load's warnings (unused tensors, tokenizer settings).
pub fn verify_policy_episode_report(weights: &str, tokenizer: Option<&str>, episode: &str, options: &PolicyOptions) -> Result<FileReport> {
    let ep = Episode::open(episode)?;
    let mut policy = Policy::load(weights, tokenizer, options)?;
    let full = policy.config().full()?;
    let mut worst = Worst::default();
    for s in 0..ep.steps {
        let st = ep.step(s)?;
        if st.reset {
            policy.reset();
        }
        let action = policy.step(&st.observation()?)?;
        let ids = policy.tokenize(&st.instruction)?;
        let rows = full.media.media_rows();
        let (q, levels) = (full.media.uvformer.queries(), full.media.uvformer.z_anchors * CAMERAS);
        if let Some(want) = expect_u8(&ep.file, &format!("expected.step.{s}.valid"), Some(&[q, levels]), "valid", &mut worst) {
            // The reference points the UVFormer sampled at: -99 marks an invalid (query, level).
            let points = policy.probe(Probe::RefPoints)?;
            let got: Vec<u8> = points.chunks_exact(2).map(|p| u8::from(p[0] != INVALID as f32)).collect();
            worst.add(StageReport::bytes("valid", &got, &want));
        }
        let key = format!("expected.step.{s}.media");
        if let Some(want) = expect_f32(&ep.file, &key, &[rows, full.media.vision.width], "media", &mut worst) {
            worst.add(StageReport::float("media", &policy.probe(Probe::Media)?, &want));
        }
        let probe = |p: Probe| policy.probe(p);
        let step = StepResult { ids: &ids, action: action.as_array(), gripper_prob: action.gripper_prob, probe: &probe };
        check_step(&ep.file, &full.language, s, &step, &mut worst)?;
    }
    let n = ep.steps;
    let mut out = worst.0;
    for r in &mut out {
        r.stage = format!("{} ({n} steps)", r.stage);
    }
    Ok(FileReport { reports: out, warnings: policy.load_warnings().to_vec() })
}
