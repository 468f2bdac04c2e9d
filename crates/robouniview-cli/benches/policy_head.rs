//! The policy head at paper size without the rest of the paper model:
//! `cargo bench -p robouniview-cli --bench policy_head [-- STEPS]`.
//!
//! `head` and `lstm` of the paper model (feature width 2048, LSTM 4 x 1024 over a full 12-step
//! history, MLP heads 1024-512-256) run behind the tiny vision half and a 1-layer decoder of
//! width 2048, so the two stages can be timed in seconds instead of the paper model's minutes.
//! Prints the median and p90 GPU ms of each stage over STEPS (default 30) steady-state steps and
//! the machine's 1-minute load average before and after (the numbers are only comparable
//! between runs at a similar load).
use robouniview::internals::model::config::ModelConfig;
use robouniview::internals::model::decoder::{DecoderConfig, HiddenLayers};
use robouniview::internals::model::policy_head::PolicyConfig;
use robouniview::internals::tokenizer::PromptTokenizer;
use robouniview::internals::weights::Synthetic;
use robouniview::policy::{Policy, PolicyOptions};
use robouniview_cli::synthetic::{SyntheticStep, TINY_TOKENIZER};

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg").map(|s| s.split_whitespace().next().unwrap_or("?").to_string()).unwrap_or_else(|_| "?".into())
}

fn main() {
    let steps: usize = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(30);
    let mut cfg = ModelConfig::tiny();
    cfg.decoder = Some(DecoderConfig {
        d_model: 2048,
        heads: 16,
        layers: 1,
        vocab: 483,
        cross_heads: 2,
        cross_dim_head: 16,
        hidden_layers: HiddenLayers::FinalNorm,
        ..Default::default()
    });
    cfg.policy = Some(PolicyConfig::default());
    let tok = PromptTokenizer::from_json(TINY_TOKENIZER).expect("tiny tokenizer");
    let options = PolicyOptions { timestamps: true, ..Default::default() };
    let mut policy = Policy::from_source(&Synthetic { seed: 0 }, cfg, tok, &options).expect("policy");
    let inputs = SyntheticStep::default();
    let obs = inputs.observation().expect("observation");
    println!("adapter: {}; load average {}", policy.gpu().describe(), load_average());
    policy.step(&obs).expect("warm-up step");
    robouniview::internals::bench::assume_full_history(&mut policy);
    let mut per_stage: Vec<(String, Vec<f64>)> = Vec::new();
    for _ in 0..steps {
        policy.step(&obs).expect("step");
        for (name, ms) in policy.stage_gpu_ms().expect("timestamps") {
            match per_stage.iter_mut().find(|(n, _)| *n == name) {
                Some(e) => e.1.push(ms),
                None => per_stage.push((name, vec![ms])),
            }
        }
    }
    for (name, mut v) in per_stage.into_iter().filter(|(n, _)| n == "head" || n == "lstm") {
        v.sort_by(f64::total_cmp);
        let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
        println!("{name:>5}: median {:7.2} ms  p90 {:7.2} ms  ({} steps)", at(0.5), at(0.9), v.len());
    }
    println!("load average after: {}", load_average());
}
