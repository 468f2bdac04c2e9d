//! `robouniview bench --batch 1,2,4,8`: throughput of [`Policy::step_batch`] with B robots in one
//! submission (the policy loaded with `max_batch` = the largest B), each with its own history (steady state: the LSTM over a full window). Per robot, the latency is the
//! whole batch's wall-clock time, as a server replies to a batch's robots when it has run.

use std::time::Instant;

use crate::bench::{percentiles, ModelChoice};
use crate::synthetic::{SyntheticStep, TINY_TOKENIZER};
use robouniview::error::{Error, Result};
use robouniview::internals::gpu::PlanStats;
use robouniview::internals::model::WeightStorage;
use robouniview::internals::weights::Synthetic;
use robouniview::policy::{Policy, PolicyOptions};

#[derive(Debug, Clone)]
pub struct BatchTiming {
    pub batch: usize,
    /// Robot steps per second over the timed rounds.
    pub steps_per_s: f64,
    /// Per robot: its batch's wall-clock time.
    pub latency_median_ms: f64,
    pub latency_p90_ms: f64,
    /// What the batch's one submission recorded (its last round): dispatches, compute passes
    /// and buffer copies per stage name, every robot's per-robot stages summed.
    pub counts: PlanStats,
}

#[derive(Debug, Clone)]
pub struct BatchReport {
    pub adapter: String,
    pub model: String,
    pub load_ms: f64,
    pub rounds: usize,
    pub rows: Vec<BatchTiming>,
}

/// `1,2,4,8`: batch sizes, each at least 1.
pub fn parse_batches(s: &str) -> Result<Vec<usize>> {
    let bad = |m: String| Error::BadInput { what: "--batch".into(), message: m };
    let v: Vec<usize> = s
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .map(|p| p.parse::<usize>().map_err(|_| bad(format!("`{p}` is not a batch size"))))
        .collect::<Result<_>>()?;
    if v.is_empty() || v.iter().any(|&b| b == 0 || b > robouniview::policy::MAX_ROBOTS) {
        return Err(bad(format!("`{s}`: expected sizes 1..={}, comma-separated", robouniview::policy::MAX_ROBOTS)));
    }
    Ok(v)
}

/// `rounds` timed batches (after `warmup`) per batch size.
pub fn bench_batches(
    gpu: &robouniview::internals::gpu::GpuOptions,
    model: &ModelChoice,
    batches: &[usize],
    rounds: usize,
    warmup: usize,
    seed: u64,
    storage: WeightStorage,
) -> Result<BatchReport> {
    let max_robots = batches.iter().copied().max().unwrap_or(1);
    let options = PolicyOptions { gpu: gpu.clone(), weight_storage: storage, max_robots, max_batch: max_robots, ..Default::default() };
    let (mut policy, name) = match model {
        ModelChoice::Paper | ModelChoice::Tiny => {
            let (cfg, name) = model.synthetic_config();
            let tok = robouniview::internals::tokenizer::PromptTokenizer::from_json(TINY_TOKENIZER)?;
            (Policy::from_source(&Synthetic { seed }, cfg, tok, &options)?, format!("{name} (synthetic weights)"))
        }
        ModelChoice::File(p) => (Policy::load(p, None, &options)?, p.clone()),
    };
    let inputs = SyntheticStep::default();
    // The steady state: every robot's LSTM over a full window, as past the 12th step of a subtask.
    robouniview::internals::bench::assume_full_history(&mut policy);
    let mut rows = Vec::new();
    for &b in batches {
        let batch: Vec<_> = (0..b).map(|r| Ok((r, inputs.observation()?))).collect::<Result<_>>()?;
        let mut walls = Vec::with_capacity(rounds);
        let mut timed = 0.0;
        for round in 0..warmup + rounds.max(1) {
            let t = Instant::now();
            for r in policy.step_batch(&batch) {
                r?;
            }
            let ms = t.elapsed().as_secs_f64() * 1e3;
            if round >= warmup {
                walls.push(ms);
                timed += ms;
            }
        }
        let (median, p90) = percentiles(&walls);
        rows.push(BatchTiming {
            batch: b,
            steps_per_s: (b * walls.len()) as f64 / (timed / 1e3),
            latency_median_ms: median,
            latency_p90_ms: p90,
            counts: policy.step_stats(),
        });
    }
    Ok(BatchReport { adapter: policy.adapter_info(), model: name, load_ms: policy.load_ms(), rounds: rounds.max(1), rows })
}

impl BatchReport {
    pub fn to_text(&self) -> String {
        let mut s = format!(
            "adapter: {}\nmodel: {}, loaded in {:.0} ms\n{} timed batches per size; each batch one submission (ViT over all robots' images, the rest of the vision half per robot, decoder over all robots' rows, heads per robot)\n{:>6} {:>12} {:>18} {:>15} {:>11} {:>7} {:>7}\n",
            self.adapter,
            self.model,
            self.load_ms,
            self.rounds,
            "batch",
            "steps/s",
            "robot median ms",
            "robot p90 ms",
            "dispatches",
            "passes",
            "copies"
        );
        for r in &self.rows {
            let c = r.counts.total();
            s.push_str(&format!(
                "{:>6} {:>12.2} {:>18.2} {:>15.2} {:>11} {:>7} {:>7}\n",
                r.batch, r.steps_per_s, r.latency_median_ms, r.latency_p90_ms, c.dispatches, c.passes, c.copies
            ));
        }
        s.push_str("dispatches, passes, copies: what one batch's submission records, all its robots together\n");
        s
    }

    pub fn to_json(&self) -> String {
        let rows: Vec<_> = self
            .rows
            .iter()
            .map(|r| {
                let total = r.counts.total();
                let stages: serde_json::Map<_, _> = r
                    .counts
                    .stages
                    .iter()
                    .map(|c| (c.name.clone(), serde_json::json!({"dispatches": c.dispatches, "passes": c.passes, "copies": c.copies})))
                    .collect();
                serde_json::json!({
                    "batch": r.batch,
                    "steps_per_s": r.steps_per_s,
                    "robot_latency_median_ms": r.latency_median_ms,
                    "robot_latency_p90_ms": r.latency_p90_ms,
                    "dispatches": total.dispatches,
                    "passes": total.passes,
                    "copies": total.copies,
                    "stages": stages,
                })
            })
            .collect();
        serde_json::json!({ "adapter": self.adapter, "model": self.model, "load_ms": self.load_ms, "rounds": self.rounds, "batches": rows })
            .to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::parse_batches;

    #[test]
    fn batch_lists_parse_and_bad_ones_are_named() {
        assert_eq!(parse_batches("1,2, 4,8").unwrap(), vec![1, 2, 4, 8]);
        for bad in ["", "0", "1,x", "100000"] {
            assert!(parse_batches(bad).unwrap_err().to_string().contains("--batch"), "{bad}");
        }
    }
}
