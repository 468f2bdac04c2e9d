//! `robouniview serve`: the policy behind a WebSocket server (docs/server.md), following openpi's
//! policy-server protocol closely enough that its Python client works: a msgpack metadata frame
//! on connect, then one msgpack request and one msgpack reply (with `server_timing`) per step.
//! Each connection is one robot with its own LSTM history; requests of concurrent connections
//! that arrive within the batching window are stepped together by the policy's thread.
//!
//! Threads: the policy's own (it owns the [`Policy`]: [`batcher`]), and a small tokio runtime
//! for the connections ([`connection`]); they talk over a channel. `/healthz` answers `OK`,
//! `/metrics` the Prometheus text ([`metrics`]). With an API key, the WebSocket and `/metrics`
//! need openpi's `Authorization: Api-Key <key>` header.

pub mod batcher;
pub mod connection;
pub mod metrics;
pub mod protocol;

use std::io::Write;
use std::net::SocketAddr;
use std::sync::atomic::AtomicUsize;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::extract::{Request, State as AxumState};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use hyper_util::rt::TokioIo;
use rmpv::Value;
use robouniview::error::{Error, Result};
use robouniview::policy::{Policy, PolicyOptions, ROBOT_OBS_LEN};
use tokio::sync::watch;
use tokio_tungstenite::tungstenite::protocol::{Role, WebSocketConfig};
use tokio_tungstenite::WebSocketStream;

use batcher::{Batcher, Job, Slots};
use metrics::{key_matches, ErrorKind, Metrics};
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
    /// How often the server pings a connection it is waiting on; None: never.
    pub ping_interval: Option<Duration>,
    /// How long a ping may go unanswered (no pong, nor any other frame) before the connection
    /// is closed and its robot slot freed.
    pub ping_timeout: Duration,
    /// Close a connection that sends no request for this long (None: never).
    pub idle_timeout: Option<Duration>,
    /// When set, the WebSocket and `/metrics` need `Authorization: Api-Key <key>`.
    pub api_key: Option<String>,
}

/// The environment variable `robouniview serve` reads the API key from when `--api-key` is not
/// given.
pub const API_KEY_ENV: &str = "ROBOUNIVIEW_API_KEY";
/// Default ping interval and timeout (those of Python's websockets library).
pub const DEFAULT_PING_INTERVAL: Duration = Duration::from_secs(20);
pub const DEFAULT_PING_TIMEOUT: Duration = Duration::from_secs(20);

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
            ping_interval: Some(DEFAULT_PING_INTERVAL),
            ping_timeout: DEFAULT_PING_TIMEOUT,
            idle_timeout: None,
            api_key: None,
        }
    }
}

/// The options of a server on a lab network (`robouniview serve`'s flags).
#[derive(Debug, Clone, clap::Args)]
pub struct LabArgs {
    /// Ping each connection this often while waiting on it, in seconds (0: never).
    #[arg(long, default_value_t = 20.0)]
    pub ping_interval_s: f64,
    /// Close a connection (freeing its robot slot) when a ping goes unanswered this long, in seconds.
    #[arg(long, default_value_t = 20.0)]
    pub ping_timeout_s: f64,
    /// Close a connection that sends no request for this long, in seconds (default: never).
    #[arg(long)]
    pub idle_timeout_s: Option<f64>,
    /// Require `Authorization: Api-Key <KEY>` (openpi's api_key) for the WebSocket and /metrics.
    /// Default: the ROBOUNIVIEW_API_KEY environment variable, else no key.
    #[arg(long)]
    pub api_key: Option<String>,
}

fn seconds(what: &str, s: f64, zero_ok: bool) -> Result<Option<Duration>> {
    if !(s.is_finite() && (0.0..=86_400.0).contains(&s)) || (s == 0.0 && !zero_ok) {
        let range = if zero_ok { "0 to 86400" } else { "more than 0, up to 86400" };
        return Err(Error::BadInput { what: what.into(), message: format!("{s} (use {range} seconds)") });
    }
    Ok((s > 0.0).then(|| Duration::from_secs_f64(s)))
}

impl LabArgs {
    /// These flags (and the API key's environment variable) applied to `options`.
    pub fn apply(&self, options: ServeOptions) -> Result<ServeOptions> {
        let api_key = match &self.api_key {
            Some(k) => Some(k.clone()),
            None => std::env::var(API_KEY_ENV).ok().filter(|k| !k.is_empty()),
        };
        Ok(ServeOptions {
            ping_interval: seconds("--ping-interval-s", self.ping_interval_s, true)?,
            ping_timeout: seconds("--ping-timeout-s", self.ping_timeout_s, false)?.unwrap_or(DEFAULT_PING_TIMEOUT),
            idle_timeout: match self.idle_timeout_s {
                Some(s) => seconds("--idle-timeout-s", s, false)?,
                None => None,
            },
            api_key,
            ..options
        })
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
    pub metrics: Arc<Metrics>,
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
    metrics: Arc<Metrics>,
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
                    Batcher { policy, jobs, slots, max_batch: options.max_batch.max(1), wait: options.batch_wait, metrics }.run();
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

/// A plain-text HTTP reply.
fn text_reply(status: StatusCode, body: String) -> Response {
    let mut r = (status, body).into_response();
    r.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("text/plain; charset=utf-8"));
    r
}

/// None when the request may go on; else the 401 reply (missing or wrong key).
fn check_api_key(state: &State, headers: &HeaderMap) -> Option<Response> {
    let key = state.options.api_key.as_deref()?;
    let presented = headers.get(header::AUTHORIZATION).map(|v| v.as_bytes());
    let why = match presented {
        None => "no API key: this server needs the header `Authorization: Api-Key <key>` (openpi's api_key)",
        Some(v) => match v.strip_prefix(b"Api-Key ") {
            Some(k) if key_matches(k, key.as_bytes()) => return None,
            Some(_) => "wrong API key",
            None => "the Authorization header must be `Api-Key <key>`",
        },
    };
    state.metrics.error(ErrorKind::Unauthorized);
    let mut r = text_reply(StatusCode::UNAUTHORIZED, format!("{why}\n"));
    r.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Api-Key"));
    Some(r)
}

async fn metrics_page(AxumState(state): AxumState<Arc<State>>, headers: HeaderMap) -> Response {
    if let Some(denied) = check_api_key(&state, &headers) {
        return denied;
    }
    let body = state.metrics.render(state.live.load(std::sync::atomic::Ordering::SeqCst), state.options.max_robots);
    let mut r = (StatusCode::OK, body).into_response();
    r.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"));
    r
}

/// The WebSocket upgrade (RFC 6455 §4.2), done here rather than by axum's extractor so that the
/// connection keeps the raw stream: after an oversized frame it must read away what the client
/// is still sending, or closing the socket resets it and the client never sees the 1009 close.
async fn websocket(AxumState(state): AxumState<Arc<State>>, mut req: Request) -> Response {
    if let Some(denied) = check_api_key(&state, req.headers()) {
        return denied;
    }
    let headers = req.headers();
    let has_token = |name: header::HeaderName, token: &str| {
        headers.get_all(name).iter().any(|v| v.to_str().is_ok_and(|v| v.split(',').any(|t| t.trim().eq_ignore_ascii_case(token))))
    };
    if !has_token(header::UPGRADE, "websocket") || !has_token(header::CONNECTION, "upgrade") {
        return text_reply(
            StatusCode::BAD_REQUEST,
            "this is a WebSocket endpoint (docs/server.md); plain HTTP: GET /healthz, GET /metrics\n".into(),
        );
    }
    if headers.get(header::SEC_WEBSOCKET_VERSION).map(|v| v.as_bytes()) != Some(b"13") {
        let mut r = text_reply(StatusCode::UPGRADE_REQUIRED, "WebSocket version 13 only (Sec-WebSocket-Version)\n".into());
        r.headers_mut().insert(header::SEC_WEBSOCKET_VERSION, HeaderValue::from_static("13"));
        return r;
    }
    let Some(key) = headers.get(header::SEC_WEBSOCKET_KEY) else {
        return text_reply(StatusCode::BAD_REQUEST, "missing header Sec-WebSocket-Key\n".into());
    };
    let accept = tokio_tungstenite::tungstenite::handshake::derive_accept_key(key.as_bytes());
    let Ok(accept) = HeaderValue::from_str(&accept) else {
        return text_reply(StatusCode::INTERNAL_SERVER_ERROR, "cannot build Sec-WebSocket-Accept\n".into());
    };
    let on_upgrade = hyper::upgrade::on(&mut req);
    let limit = state.options.max_message_bytes;
    tokio::spawn(async move {
        let Ok(upgraded) = on_upgrade.await else {
            return;
        };
        let config = WebSocketConfig::default().max_message_size(Some(limit)).max_frame_size(Some(limit));
        let ws = WebSocketStream::from_raw_socket(TokioIo::new(upgraded), Role::Server, Some(config)).await;
        connection::run(ws, state).await;
    });
    let mut r = Response::new(Body::empty());
    *r.status_mut() = StatusCode::SWITCHING_PROTOCOLS;
    let h = r.headers_mut();
    h.insert(header::UPGRADE, HeaderValue::from_static("websocket"));
    h.insert(header::CONNECTION, HeaderValue::from_static("upgrade"));
    h.insert(header::SEC_WEBSOCKET_ACCEPT, accept);
    r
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
    if options.api_key.as_deref().is_some_and(str::is_empty) {
        return Err(Error::BadInput { what: "--api-key".into(), message: "is empty".into() });
    }
    for (what, d) in [
        ("--ping-timeout-s", Some(options.ping_timeout)),
        ("--ping-interval-s", options.ping_interval),
        ("--idle-timeout-s", options.idle_timeout),
    ] {
        if d.is_some_and(|d| d.is_zero()) {
            return Err(Error::BadInput { what: what.into(), message: "is 0 (leave the option out, or give a positive time)".into() });
        }
    }
    let (jobs_tx, jobs_rx) = mpsc::channel();
    let slots = Arc::new(Slots::new(options.max_robots));
    let metrics = Arc::new(Metrics::default());
    let (metadata, policy_thread) =
        start_policy(weights.to_string(), tokenizer.map(String::from), policy_options, &options, jobs_rx, slots.clone(), metrics.clone())?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("serve")
        .enable_all()
        .build()
        .map_err(|e| io_error("tokio runtime", e))?;
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let state = Arc::new(State {
        jobs: jobs_tx,
        slots,
        metadata,
        options: options.clone(),
        shutdown: shutdown_rx,
        live: AtomicUsize::new(0),
        metrics,
    });
    let result = runtime.block_on(async {
        let addr = format!("{}:{}", options.host, options.port);
        let listener = tokio::net::TcpListener::bind(&addr).await.map_err(|e| io_error(&addr, e))?;
        let bound = listener.local_addr().map_err(|e| io_error(&addr, e))?;
        if options.api_key.is_none() && !bound.ip().is_loopback() {
            log::warn!(
                "serving on {bound}, beyond this machine, without an API key: anyone who reaches the port can drive \
                 the robots (--api-key or {API_KEY_ENV})"
            );
        }
        on_listening(bound);
        let app = Router::new()
            .route("/healthz", get(|| async { "OK\n" }))
            .route("/metrics", get(metrics_page))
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
