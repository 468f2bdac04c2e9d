//! `verify` for the language half and whole episodes (docs/model.md §6–§7): per step the token ids
//! (exact), the decoder hidden state, pooled feature, LSTM input and output, the action
//! (relative error <= 1e-4) and the gripper decision (identical at every step).

use crate::verify::{expect_f32, StageReport};
use robouniview::error::{Error, Result};
use robouniview::gpu::GpuContext;
use robouniview::model::decoder::HiddenLayers;
use robouniview::model::{Loader, WeightStorage};
use robouniview::policy::{core_specs, PolicyCore};
use robouniview::tokenizer::PromptTokenizer;
use robouniview::weights::{SafetensorsFile, WeightSource};

/// Called after each replayed step with the core, the step index, its token ids and action.
type StepCheck<'a> = dyn FnMut(&PolicyCore, usize, &[u32], &robouniview::policy::Action) -> Result<()> + 'a;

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
            }
            None => self.0.push(r),
        }
    }
}

pub fn steps(f: &SafetensorsFile) -> Result<usize> {
    let (d, _, b) = f.raw("input.steps")?;
    if d != safetensors::Dtype::U32 || b.len() != 4 {
        return Err(Error::TensorDtype { name: "input.steps".into(), expected: "U32 [1]".into(), found: format!("{d:?}") });
    }
    Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
}

pub fn u32s(f: &SafetensorsFile, key: &str) -> Result<Vec<u32>> {
    let (d, _, b) = f.raw(key)?;
    if d != safetensors::Dtype::U32 {
        return Err(Error::TensorDtype { name: key.into(), expected: "U32".into(), found: format!("{d:?}") });
    }
    Ok(b.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

pub fn instruction(f: &SafetensorsFile, s: usize) -> Result<String> {
    let key = format!("input.step.{s}.instruction");
    let (_, bytes) = f.u8_any(&key)?;
    String::from_utf8(bytes.to_vec()).map_err(|_| Error::Format { path: f.path().into(), message: format!("{key} is not UTF-8") })
}

pub fn reset_flag(f: &SafetensorsFile, s: usize) -> Result<bool> {
    let key = format!("input.step.{s}.reset");
    Ok(f.contains(&key) && f.u8_any(&key)?.1.first() == Some(&1))
}

pub fn tokenizer_of(f: &SafetensorsFile) -> Result<PromptTokenizer> {
    match f.metadata().get("robouniview.tokenizer") {
        Some(j) => PromptTokenizer::from_json(j),
        None => Err(Error::Format { path: f.path().into(), message: "metadata has no robouniview.tokenizer".into() }),
    }
}

/// Compare what a step computed with the fixture's expected values for step `s`.
pub fn check_step(
    ctx: &GpuContext,
    f: &SafetensorsFile,
    core: &PolicyCore,
    s: usize,
    ids: &[u32],
    action: &robouniview::policy::Action,
    worst: &mut Worst,
) -> Result<()> {
    let d = core.decoder.cfg.d_model;
    let h = core.head.cfg.lstm_hidden;
    let t = ids.len();
    let e = |k: &str| format!("expected.step.{s}.{k}");
    if f.contains(&e("token_ids")) {
        let want = u32s(f, &e("token_ids"))?;
        let got: Vec<u8> = ids.iter().flat_map(|v| v.to_le_bytes()).collect();
        let w: Vec<u8> = want.iter().flat_map(|v| v.to_le_bytes()).collect();
        let mut r = StageReport::bytes("token_ids", &got, &w);
        r.mismatches = Some(if want == ids { 0 } else { 1 });
        r.pass = want == ids;
        worst.add(r);
    }
    if let Some(want) = expect_f32(f, &e("hidden"), &[t, d])? {
        worst.add(StageReport::float("hidden", &ctx.read(core.decoder.hidden())?[..t * d], &want));
    }
    for (key, tensor, n) in [("pooled", &core.head.pooled, d), ("feature", &core.head.feature, d), ("lstm_out", &core.head.lstm_out, h)] {
        if let Some(want) = expect_f32(f, &e(key), &[n])? {
            worst.add(StageReport::float(key, &ctx.read(tensor)?, &want));
        }
    }
    if let Some(want) = expect_f32(f, &e("action"), &[7])? {
        let got = action.as_array();
        worst.add(StageReport::float("action.arm", &got[..6], &want[..6]));
        let same = got[6] == want[6];
        worst.add(StageReport {
            stage: "action.gripper".into(),
            max_abs: (got[6] - want[6]).abs() as f64,
            rel: 0.0,
            mismatches: Some(!same as usize),
            tol: 0.0,
            pass: same,
        });
    }
    if let Some(want) = expect_f32(f, &e("gripper_prob"), &[1])? {
        worst.add(StageReport::float("gripper_prob", &[action.gripper_prob], &want));
    }
    Ok(())
}

/// The decoder fixture: media are inputs (`input.step.{s}.media`, carried over when absent).
pub fn verify_decoder(ctx: &GpuContext, f: &SafetensorsFile, storage: WeightStorage) -> Result<Vec<StageReport>> {
    let mut cfg = f.config()?;
    let media_rows = {
        let (shape, _) = f.f32_any("input.step.0.media")?;
        shape[0]
    };
    f.validate(&core_specs(&cfg)?)?;
    let mut worst = Worst::default();
    let n = steps(f)?;
    let mut tok = tokenizer_of(f)?;
    let loader = Loader::new(ctx, f).with_weight_storage(storage);
    let media = ctx.tensor("media", &[media_rows, cfg.vision.width])?;
    // Both hidden-state variants replay the same inputs; `check` sees each step's result.
    let mut replay = |core: &mut PolicyCore, check: &mut StepCheck| -> Result<()> {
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
            let action = core.step_with_media(ctx, &ids, &obs)?;
            check(core, s, &ids, &action)?;
        }
        Ok(())
    };
    let mut core = PolicyCore::load(ctx, &loader, &cfg, &media)?;
    replay(&mut core, &mut |core, s, ids, action| check_step(ctx, f, core, s, ids, action, &mut worst))?;
    // The llm-foundry variant of the hidden state, where the fixture has it.
    if f.contains("expected.step.0.hidden_final_norm") {
        if let Some(d) = cfg.decoder.as_mut() {
            d.hidden_layers = HiddenLayers::FinalNorm;
        }
        f.validate(&core_specs(&cfg)?)?;
        let mut core = PolicyCore::load(ctx, &loader, &cfg, &media)?;
        let d = cfg.decoder.as_ref().map(|d| d.d_model).unwrap_or(0);
        replay(&mut core, &mut |core, s, ids, _| {
            if let Some(want) = expect_f32(f, &format!("expected.step.{s}.hidden_final_norm"), &[ids.len(), d])? {
                worst.add(StageReport::float("hidden_final_norm", &ctx.read(core.decoder.hidden())?[..ids.len() * d], &want));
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
pub fn verify_policy_episode(
    weights: &str,
    tokenizer: Option<&str>,
    episode: &str,
    options: &robouniview::policy::PolicyOptions,
) -> Result<Vec<StageReport>> {
    use robouniview::policy::Policy;
    let ep = crate::episode::Episode::open(episode)?;
    let mut policy = Policy::load(weights, tokenizer, options)?;
    let mut worst = Worst::default();
    for s in 0..ep.steps {
        let st = ep.step(s)?;
        if st.reset {
            policy.reset();
        }
        let action = policy.step(&st.observation()?)?;
        let ids = policy.tokenize(&st.instruction)?;
        let d = policy.cfg.vision.width;
        if let Some(want) = expect_f32(&ep.file, &format!("expected.step.{s}.media"), &[policy.media.media_rows(), d])? {
            worst.add(StageReport::float("media", &policy.ctx.read(&policy.media.media)?, &want));
        }
        check_step(&policy.ctx, &ep.file, &policy.core, s, &ids, &action, &mut worst)?;
    }
    let n = ep.steps;
    let mut out = worst.0;
    for r in &mut out {
        r.stage = format!("{} ({n} steps)", r.stage);
    }
    Ok(out)
}
