//! `robouniview serve`: the policy behind a WebSocket server (docs/server.md), following openpi's
//! policy-server protocol closely enough that its Python client works: a msgpack metadata frame
//! on connect, then one msgpack request and one msgpack reply (with `server_timing`) per step.
//! Each connection is one robot with its own LSTM history; requests of concurrent connections
//! that arrive within the batching window are stepped together by the policy's thread.
//!
//! Threads: the policy's own (it owns the [`Policy`]: [`batcher`]), and a small tokio runtime
//! for the connections ([`connection`]); they talk over a channel. `/healthz` answers `OK`.

pub mod batcher;
pub mod connection;
pub mod protocol;

use std::io::Write;
use std::net::SocketAddr;
use std::sync::atomic::AtomicUsize;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::ws::WebSocketUpgrade;
use axum::extract::State as AxumState;
use axum::response::Response;
use axum::routing::get;
use axum::Router;
use rmpv::Value;
use robouniview::error::{Error, Result};
use robouniview::policy::{Policy, PolicyOptions, ROBOT_OBS_LEN};
use tokio::sync::watch;

use batcher::{Batcher, Job, Slots};
use protocol::{map, OBSERVATION_KEYS, PROTOCOL};

#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub host: String,
    /// 0 picks a free port (printed on the `listening on` line).
    pub port: u16,
    /// Most requests stepped in one batch.
    pub max_batch: usize,
    /// How long a batch's first request waits for others.
    pub batch_wait: Duration,
    /// Robot slots: the most connections served at once.
    pub max_robots: usize,
    /// Largest WebSocket message (and frame) accepted, in bytes.
    pub max_message_bytes: usize,
}

/// Default message limit: 8 MiB, room for a 1024 x 1024 x 3 image per camera plus the rest
/// (CALVIN's 200 x 200 and 84 x 84 images make a request of about 141 kB).
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 8 << 20;

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            port: 8000,
            max_batch: 8,
            batch_wait: Duration::from_millis(2),
            max_robots: 32,
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
        }
    }
}

/// What the connections share.
pub struct State {
    pub jobs: mpsc::Sender<Job>,
    pub slots: Arc<Slots>,
    /// The metadata frame (a map; each connection adds its `robot_id`).
    pub metadata: Value,
    pub options: ServeOptions,
    /// Becomes true when the server shuts down: connections close with 1001.
    pub shutdown: watch::Receiver<bool>,
    /// Open connections.
    pub live: AtomicUsize,
}

fn io_error(what: &str, e: std::io::Error) -> Error {
    Error::Io { path: what.into(), source: e }
}

/// The model's description for the metadata frame.
fn metadata(policy: &Policy, options: &ServeOptions) -> Value {
    let cfg = policy.config();
    let cams = cfg.cameras.clone().unwrap_or_default();
    let size = |c: &robouniview::internals::model::config::CameraSize| {
        map(vec![("width", Value::from(c.width as u64)), ("height", Value::from(c.height as u64))])
    };
    map(vec![
        ("protocol", Value::from(PROTOCOL)),
        ("server", Value::from(format!("robouniview {}", env!("CARGO_PKG_VERSION")))),
        ("adapter", Value::from(policy.adapter_info())),
        ("observation_keys", Value::Array(OBSERVATION_KEYS.iter().map(|&k| Value::from(k)).collect())),
        ("cameras", map(vec![("static", size(&cams.r#static)), ("gripper", size(&cams.gripper))])),
        ("robot_obs_len", Value::from(ROBOT_OBS_LEN as u64)),
        ("action_dim", Value::from(7u64)),
        ("max_robots", Value::from(options.max_robots as u64)),
        ("max_batch", Value::from(options.max_batch as u64)),
        ("batch_wait_ms", Value::from(options.batch_wait.as_secs_f64() * 1e3)),
        ("max_message_bytes", Value::from(options.max_message_bytes as u64)),
        ("config", Value::from(cfg.to_json())),
    ])
}

/// Load the policy on its own thread; returns the metadata, or the load's error.
fn start_policy(
    weights: String,
    tokenizer: Option<String>,
    policy_options: PolicyOptions,
    options: &ServeOptions,
    jobs: mpsc::Receiver<Job>,
    slots: Arc<Slots>,
) -> Result<(Value, std::thread::JoinHandle<()>)> {
    let (ready_tx, ready_rx) = mpsc::channel();
    let options = options.clone();
    let thread = std::thread::Builder::new()
        .name("policy".into())
        .spawn(move || {
            // The batcher's batches run as one submission each (`Policy::step_batch`).
            let policy_options = PolicyOptions { max_robots: options.max_robots, max_batch: options.max_batch, ..policy_options };
            match Policy::load(&weights, tokenizer.as_deref(), &policy_options) {
                Ok(policy) => {
                    for w in policy.load_warnings() {
                        log::warn!("{w}");
                    }
                    let _ = ready_tx.send(Ok(metadata(&policy, &options)));
                    Batcher { policy, jobs, slots, max_batch: options.max_batch.max(1), wait: options.batch_wait }.run();
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                }
            }
        })
        .map_err(|e| io_error("policy thread", e))?;
    match ready_rx.recv() {
        Ok(Ok(meta)) => Ok((meta, thread)),
        Ok(Err(e)) => Err(e),
        Err(_) => Err(Error::BadInput { what: "policy thread".into(), message: "stopped while loading".into() }),
    }
}

async fn websocket(ws: WebSocketUpgrade, AxumState(state): AxumState<Arc<State>>) -> Response {
    let limit = state.options.max_message_bytes;
    ws.max_message_size(limit).max_frame_size(limit).on_upgrade(move |socket| connection::run(socket, state))
}

/// SIGINT (Ctrl-C) or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

/// Load the policy, serve until SIGINT or SIGTERM, then close every connection (code 1001)
/// and stop. `on_listening` gets the bound address once the policy is loaded and the port open.
pub fn serve(
    weights: &str,
    tokenizer: Option<&str>,
    policy_options: PolicyOptions,
    options: ServeOptions,
    on_listening: impl FnOnce(SocketAddr),
) -> Result<()> {
    if options.max_robots == 0 || options.max_robots > robouniview::policy::MAX_ROBOTS {
        return Err(Error::BadInput {
            what: "--max-robots".into(),
            message: format!("is {}, expected 1..={}", options.max_robots, robouniview::policy::MAX_ROBOTS),
        });
    }
    let (jobs_tx, jobs_rx) = mpsc::channel();
    let slots = Arc::new(Slots::new(options.max_robots));
    let (metadata, policy_thread) =
        start_policy(weights.to_string(), tokenizer.map(String::from), policy_options, &options, jobs_rx, slots.clone())?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("serve")
        .enable_all()
        .build()
        .map_err(|e| io_error("tokio runtime", e))?;
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let state =
        Arc::new(State { jobs: jobs_tx, slots, metadata, options: options.clone(), shutdown: shutdown_rx, live: AtomicUsize::new(0) });
    let result = runtime.block_on(async {
        let addr = format!("{}:{}", options.host, options.port);
        let listener = tokio::net::TcpListener::bind(&addr).await.map_err(|e| io_error(&addr, e))?;
        let bound = listener.local_addr().map_err(|e| io_error(&addr, e))?;
        on_listening(bound);
        let app = Router::new()
            .route("/healthz", get(|| async { "OK\n" }))
            .route("/", get(websocket))
            .fallback(get(websocket))
            .with_state(state.clone());
        axum::serve(listener, app).with_graceful_shutdown(shutdown_signal()).await.map_err(|e| io_error("server", e))?;
        // Upgraded connections outlive the HTTP server: tell them, and give them a moment.
        let _ = shutdown_tx.send(true);
        let deadline = Instant::now() + Duration::from_secs(2);
        while state.live.load(std::sync::atomic::Ordering::SeqCst) > 0 && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        Ok::<(), Error>(())
    });
    runtime.shutdown_timeout(Duration::from_secs(1));
    // The last sender goes with the state: the policy's thread ends after its current batch.
    drop(state);
    let _ = policy_thread.join();
    result
}

/// Print the `listening on` line (the tests and scripts read the port from it).
pub fn print_listening(addr: SocketAddr) {
    let mut out = std::io::stdout();
    let _ = writeln!(out, "listening on ws://{addr} (healthz: http://{addr}/healthz)");
    let _ = out.flush();
}
