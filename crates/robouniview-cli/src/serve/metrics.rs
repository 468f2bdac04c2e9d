//! The server's counters for `GET /metrics`, in the Prometheus text exposition format (version
//! 0.0.4): steps, batches and their sizes, queue and batch latency histograms, connected robots,
//! and errors by kind. Updated by the policy's thread (steps, batches) and the connections
//! (errors, connections); read by the HTTP handler. Plain atomics and one short mutex per
//! histogram: nothing here blocks a step for long.

use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

/// Why a request or a connection failed (the `kind` label of `robouniview_errors_total`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// A request that could not be decoded or named a bad field (an error frame was sent).
    BadRequest,
    /// A step the runtime refused or that went non-finite (an error frame was sent).
    StepFailed,
    /// A message over `--max-message-bytes` (closed with 1009).
    MessageTooBig,
    /// A frame that is not valid WebSocket (closed).
    BrokenFrame,
    /// No pong (or any other frame) within `--ping-timeout-s` of a ping (closed, slot freed).
    PingTimeout,
    /// No request within `--idle-timeout-s` (closed, slot freed).
    IdleTimeout,
    /// A missing or wrong API key (HTTP 401, no upgrade).
    Unauthorized,
    /// Every robot slot taken (closed with 1013).
    ServerFull,
}

impl ErrorKind {
    pub const ALL: [ErrorKind; 8] = [
        ErrorKind::BadRequest,
        ErrorKind::StepFailed,
        ErrorKind::MessageTooBig,
        ErrorKind::BrokenFrame,
        ErrorKind::PingTimeout,
        ErrorKind::IdleTimeout,
        ErrorKind::Unauthorized,
        ErrorKind::ServerFull,
    ];

    pub fn label(self) -> &'static str {
        match self {
            ErrorKind::BadRequest => "bad_request",
            ErrorKind::StepFailed => "step_failed",
            ErrorKind::MessageTooBig => "message_too_big",
            ErrorKind::BrokenFrame => "broken_frame",
            ErrorKind::PingTimeout => "ping_timeout",
            ErrorKind::IdleTimeout => "idle_timeout",
            ErrorKind::Unauthorized => "unauthorized",
            ErrorKind::ServerFull => "server_full",
        }
    }
}

/// A cumulative histogram with fixed upper bounds.
pub struct Histogram {
    bounds: &'static [f64],
    inner: Mutex<HistogramData>,
}

#[derive(Default, Clone)]
struct HistogramData {
    /// Per bucket (not cumulative), plus the overflow bucket at the end.
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    pub fn new(bounds: &'static [f64]) -> Self {
        Self { bounds, inner: Mutex::new(HistogramData { counts: vec![0; bounds.len() + 1], sum: 0.0, count: 0 }) }
    }

    pub fn observe(&self, value: f64) {
        if !value.is_finite() {
            return;
        }
        let i = self.bounds.iter().position(|&b| value <= b).unwrap_or(self.bounds.len());
        let mut h = self.inner.lock().unwrap_or_else(|e| e.into_inner());
        h.counts[i] += 1;
        h.sum += value;
        h.count += 1;
    }

    pub fn count(&self) -> u64 {
        self.inner.lock().unwrap_or_else(|e| e.into_inner()).count
    }

    fn write(&self, out: &mut String, name: &str, help: &str) {
        let h = self.inner.lock().unwrap_or_else(|e| e.into_inner()).clone();
        let _ = writeln!(out, "# HELP {name} {help}");
        let _ = writeln!(out, "# TYPE {name} histogram");
        let mut cumulative = 0;
        for (b, c) in self.bounds.iter().zip(&h.counts) {
            cumulative += c;
            let _ = writeln!(out, "{name}_bucket{{le=\"{b}\"}} {cumulative}");
        }
        let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {}", h.count);
        let _ = writeln!(out, "{name}_sum {}", h.sum);
        let _ = writeln!(out, "{name}_count {}", h.count);
    }
}

/// Latency buckets in seconds: 1 ms to 2 minutes (a paper-size step on a CPU adapter is ~30 s).
const SECONDS: &[f64] = &[0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0, 120.0];
/// Robots per batch.
const BATCH: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0];

pub struct Metrics {
    /// Robot steps run (each robot of a batch counts once), successful or not.
    pub steps: AtomicU64,
    /// Resets (alone or inside a step request).
    pub resets: AtomicU64,
    /// Connections accepted since the start (each got a robot slot).
    pub connections: AtomicU64,
    pub batch_size: Histogram,
    /// Arrival of a request to the start of its batch.
    pub queue_seconds: Histogram,
    /// One batch: its start to the readback of its submission.
    pub step_seconds: Histogram,
    errors: [AtomicU64; ErrorKind::ALL.len()],
}

impl Default for Metrics {
    fn default() -> Self {
        Self {
            steps: AtomicU64::new(0),
            resets: AtomicU64::new(0),
            connections: AtomicU64::new(0),
            batch_size: Histogram::new(BATCH),
            queue_seconds: Histogram::new(SECONDS),
            step_seconds: Histogram::new(SECONDS),
            errors: Default::default(),
        }
    }
}

impl Metrics {
    pub fn error(&self, kind: ErrorKind) {
        let i = ErrorKind::ALL.iter().position(|k| *k == kind).unwrap_or(0);
        self.errors[i].fetch_add(1, Ordering::Relaxed);
    }

    pub fn errors(&self, kind: ErrorKind) -> u64 {
        let i = ErrorKind::ALL.iter().position(|k| *k == kind).unwrap_or(0);
        self.errors[i].load(Ordering::Relaxed)
    }

    /// The exposition text. `connected`: open connections holding a robot slot now.
    pub fn render(&self, connected: usize, max_robots: usize) -> String {
        let mut out = String::new();
        let counter = |out: &mut String, name: &str, help: &str, v: u64| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} counter");
            let _ = writeln!(out, "{name} {v}");
        };
        let gauge = |out: &mut String, name: &str, help: &str, v: u64| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} gauge");
            let _ = writeln!(out, "{name} {v}");
        };
        counter(
            &mut out,
            "robouniview_steps_total",
            "Robot steps run (each robot of a batch counts once).",
            self.steps.load(Ordering::Relaxed),
        );
        counter(&mut out, "robouniview_batches_total", "Batches run (one GPU submission each).", self.batch_size.count());
        counter(&mut out, "robouniview_resets_total", "Robot history resets requested.", self.resets.load(Ordering::Relaxed));
        counter(&mut out, "robouniview_connections_total", "Connections that got a robot slot.", self.connections.load(Ordering::Relaxed));
        gauge(&mut out, "robouniview_connected_robots", "Open connections holding a robot slot.", connected as u64);
        gauge(&mut out, "robouniview_max_robots", "Robot slots (--max-robots).", max_robots as u64);
        self.batch_size.write(&mut out, "robouniview_batch_size", "Robots stepped per batch.");
        self.queue_seconds.write(&mut out, "robouniview_queue_seconds", "A step request's arrival to the start of its batch, in seconds.");
        self.step_seconds.write(&mut out, "robouniview_step_seconds", "One batch from its start to its readback, in seconds.");
        let _ = writeln!(out, "# HELP robouniview_errors_total Requests and connections that failed, by kind.");
        let _ = writeln!(out, "# TYPE robouniview_errors_total counter");
        for (k, c) in ErrorKind::ALL.iter().zip(&self.errors) {
            let _ = writeln!(out, "robouniview_errors_total{{kind=\"{}\"}} {}", k.label(), c.load(Ordering::Relaxed));
        }
        out
    }
}

/// Constant-time equality of a presented key with the server's: the time depends on the
/// presented key's length only, never on where the two differ or on the server key's length.
pub fn key_matches(presented: &[u8], key: &[u8]) -> bool {
    if key.is_empty() {
        return false;
    }
    let mut diff = u64::from(presented.len() != key.len());
    for (i, &b) in presented.iter().enumerate() {
        diff |= u64::from(b ^ key[i % key.len()]);
    }
    std::hint::black_box(diff) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_compare_whole() {
        assert!(key_matches(b"secret", b"secret"));
        assert!(!key_matches(b"secreT", b"secret"));
        assert!(!key_matches(b"secret!", b"secret"));
        assert!(!key_matches(b"secre", b"secret"));
        assert!(!key_matches(b"secretsecret", b"secret"));
        assert!(!key_matches(b"", b"secret"));
        assert!(!key_matches(b"", b""));
    }

    #[test]
    fn the_exposition_is_cumulative() {
        let m = Metrics::default();
        m.batch_size.observe(1.0);
        m.batch_size.observe(3.0);
        m.error(ErrorKind::PingTimeout);
        let text = m.render(2, 8);
        assert!(text.contains("robouniview_batch_size_bucket{le=\"1\"} 1\n"), "{text}");
        assert!(text.contains("robouniview_batch_size_bucket{le=\"4\"} 2\n"), "{text}");
        assert!(text.contains("robouniview_batch_size_bucket{le=\"+Inf\"} 2\n"), "{text}");
        assert!(text.contains("robouniview_batch_size_sum 4\n"), "{text}");
        assert!(text.contains("robouniview_errors_total{kind=\"ping_timeout\"} 1\n"), "{text}");
        assert!(text.contains("robouniview_connected_robots 2\n"), "{text}");
    }
}
