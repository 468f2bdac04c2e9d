//! The policy's thread: it owns the [`Policy`], takes jobs from the connections over a channel,
//! and steps the requests that arrive within the batching window together
//! ([`Policy::step_batch`]). Robot slots are handed out here too ([`Slots`]), and a slot comes
//! back only after its history was reset, so the next connection on it starts from nothing.

use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use robouniview::policy::{Action, Policy, RobotId};
use tokio::sync::oneshot;

use super::metrics::Metrics;
use super::protocol::{ServerTiming, StepRequest};

/// The free robot slots of the policy (one per open connection).
pub struct Slots {
    free: Mutex<Vec<RobotId>>,
}

impl Slots {
    pub fn new(count: usize) -> Self {
        // Popped from the end: the lowest id first.
        Self { free: Mutex::new((0..count).rev().collect()) }
    }

    pub fn acquire(&self) -> Option<RobotId> {
        self.free.lock().unwrap_or_else(|e| e.into_inner()).pop()
    }

    fn release(&self, robot: RobotId) {
        self.free.lock().unwrap_or_else(|e| e.into_inner()).push(robot);
    }
}

/// A step's result for its connection.
pub struct StepOutcome {
    pub result: robouniview::Result<Action>,
    /// The robot's steps since its reset, after this step.
    pub robot_steps: usize,
    pub timing: ServerTiming,
}

pub enum Job {
    Step {
        robot: RobotId,
        request: Box<StepRequest>,
        queued: Instant,
        reply: oneshot::Sender<StepOutcome>,
    },
    Reset {
        robot: RobotId,
        reply: oneshot::Sender<()>,
    },
    /// The connection closed: reset its robot's history and free the slot.
    Release {
        robot: RobotId,
    },
}

pub struct Batcher {
    pub policy: Policy,
    pub jobs: Receiver<Job>,
    pub slots: Arc<Slots>,
    /// Most steps in one batch.
    pub max_batch: usize,
    /// How long the first request of a batch waits for others.
    pub wait: Duration,
    /// `/metrics`: steps, batch sizes, queue and batch latencies.
    pub metrics: Arc<Metrics>,
}

impl Batcher {
    /// Serve jobs until every sender is gone.
    pub fn run(mut self) {
        while let Ok(first) = self.jobs.recv() {
            let mut batch = vec![first];
            // Only a step waits for company; resets and releases run at once.
            if matches!(batch[0], Job::Step { .. }) {
                let deadline = Instant::now() + self.wait;
                while batch.iter().filter(|j| matches!(j, Job::Step { .. })).count() < self.max_batch {
                    let left = deadline.saturating_duration_since(Instant::now());
                    match self.jobs.recv_timeout(left) {
                        Ok(job) => batch.push(job),
                        Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
                    }
                }
            }
            self.run_batch(batch);
        }
    }

    /// The jobs in arrival order, each run of consecutive steps as one `step_batch`.
    fn run_batch(&mut self, jobs: Vec<Job>) {
        let mut steps = Vec::new();
        for job in jobs {
            match job {
                Job::Step { robot, request, queued, reply } => steps.push((robot, request, queued, reply)),
                other => {
                    self.run_steps(std::mem::take(&mut steps));
                    self.run_control(other);
                }
            }
        }
        self.run_steps(steps);
    }

    fn run_control(&mut self, job: Job) {
        match job {
            Job::Reset { robot, reply } => {
                self.metrics.resets.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                // A slot id handed out by `Slots` is always valid.
                let _ = self.policy.reset_robot(robot);
                let _ = reply.send(());
            }
            Job::Release { robot } => {
                let _ = self.policy.reset_robot(robot);
                self.slots.release(robot);
            }
            Job::Step { .. } => {}
        }
    }

    #[allow(clippy::type_complexity)]
    fn run_steps(&mut self, steps: Vec<(RobotId, Box<StepRequest>, Instant, oneshot::Sender<StepOutcome>)>) {
        if steps.is_empty() {
            return;
        }
        let start = Instant::now();
        for (robot, request, _, _) in &steps {
            if request.reset {
                self.metrics.resets.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let _ = self.policy.reset_robot(*robot);
            }
        }
        // An observation whose images do not fit their sizes fails here, as that robot's error.
        let observations: Vec<robouniview::Result<_>> = steps.iter().map(|(_, r, _, _)| r.obs.observation()).collect();
        let mut batch = Vec::with_capacity(steps.len());
        let mut index = Vec::with_capacity(steps.len());
        let mut results: Vec<Option<robouniview::Result<Action>>> = Vec::with_capacity(steps.len());
        for (i, obs) in observations.into_iter().enumerate() {
            match obs {
                Ok(o) => {
                    batch.push((steps[i].0, o));
                    index.push(i);
                    results.push(None);
                }
                Err(e) => results.push(Some(Err(e))),
            }
        }
        for (i, r) in index.into_iter().zip(self.policy.step_batch(&batch)) {
            results[i] = Some(r);
        }
        drop(batch);
        let batch_ms = start.elapsed().as_secs_f64() * 1e3;
        let size = steps.len();
        self.metrics.steps.fetch_add(size as u64, std::sync::atomic::Ordering::Relaxed);
        self.metrics.batch_size.observe(size as f64);
        self.metrics.step_seconds.observe(batch_ms / 1e3);
        for ((robot, _, queued, reply), result) in steps.into_iter().zip(results) {
            let result = result.unwrap_or_else(|| Err(robouniview::Error::BadInput { what: "step".into(), message: "not run".into() }));
            let queue_ms = start.saturating_duration_since(queued).as_secs_f64() * 1e3;
            self.metrics.queue_seconds.observe(queue_ms / 1e3);
            let timing = ServerTiming {
                queue_ms,
                infer_ms: result.as_ref().map_or(0.0, |a| a.latency_ms),
                batch_ms,
                batch_size: size,
                prev_total_ms: None,
            };
            let robot_steps = self.policy.robot_steps(robot);
            let _ = reply.send(StepOutcome { result, robot_steps, timing });
        }
    }
}
