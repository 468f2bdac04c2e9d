//! One WebSocket connection: one robot slot. The metadata frame first, then one reply per
//! request frame, in order. A bad request gets an error frame and the connection stays up; a
//! frame over the size limit or a broken frame ends this connection only (1009 for the former,
//! after reading away what the client still sends, so that the close frame reaches it). The
//! server pings a connection every `ping_interval` and closes it when no frame comes back within
//! `ping_timeout` (a client that vanished without a close), and closes one that sends no request
//! within `idle_timeout`. While a request is being stepped the connection keeps reading, so
//! pings and pongs flow during a long step and a client that goes away then is noticed too.
//! When the connection ends, its robot's history is reset and the slot is freed.

use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use hyper::upgrade::Upgraded;
use hyper_util::rt::TokioIo;
use rmpv::Value;
use robouniview::policy::RobotId;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::oneshot;
use tokio_tungstenite::tungstenite::error::{CapacityError, Error as WsError};
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::frame::CloseFrame;
use tokio_tungstenite::tungstenite::{Bytes, Message};
use tokio_tungstenite::WebSocketStream;

use super::batcher::Job;
use super::metrics::ErrorKind;
use super::protocol::{self, FieldError, Request, ServerTiming};
use super::State;

pub type Socket = WebSocketStream<TokioIo<Upgraded>>;

/// Close codes (RFC 6455 §7.4.1).
const NORMAL: u16 = 1000;
const GOING_AWAY: u16 = 1001;
const POLICY: u16 = 1008;
const TOO_BIG: u16 = 1009;
const INTERNAL: u16 = 1011;
const TRY_AGAIN_LATER: u16 = 1013;

/// The longest a send to a client may take (a client that stopped reading cannot hold the
/// connection's task, nor its robot slot).
const SEND_TIMEOUT: Duration = Duration::from_secs(10);
/// After an oversized frame: how long, and how much, to read away before closing the socket.
const DRAIN_TIME: Duration = Duration::from_secs(5);

/// Data frames read ahead while a request is in flight (a client that sends before its reply;
/// openpi's does not). Past this the server stops reading until the reply is sent.
const MAX_PENDING: usize = 2;

/// Gives the robot back (reset, then freed) however the connection ends.
struct SlotGuard {
    robot: RobotId,
    state: Arc<State>,
}

impl Drop for SlotGuard {
    fn drop(&mut self) {
        let _ = self.state.jobs.send(Job::Release { robot: self.robot });
        self.state.live.fetch_sub(1, Ordering::SeqCst);
    }
}

async fn send(socket: &mut Socket, msg: Message) -> bool {
    matches!(tokio::time::timeout(SEND_TIMEOUT, socket.send(msg)).await, Ok(Ok(())))
}

async fn close(socket: &mut Socket, code: u16, reason: &str) {
    let frame = CloseFrame { code: CloseCode::from(code), reason: reason.to_string().into() };
    send(socket, Message::Close(Some(frame))).await;
}

async fn send_error(socket: &mut Socket, e: &FieldError) -> bool {
    send(socket, error_frame(e)).await
}

fn error_frame(e: &FieldError) -> Message {
    Message::Text(e.to_text().into())
}

/// Read and discard what the client is still sending (bounded in time and bytes), then shut
/// the socket down: a socket closed with unread bytes is reset, and the reset discards the
/// close frame in the client's receive buffer before it reads it.
async fn drain_and_shutdown(socket: &mut Socket, limit: usize) {
    let io = socket.get_mut();
    let mut buf = vec![0u8; 64 << 10];
    let mut left = limit.saturating_mul(2).max(16 << 20);
    let deadline = tokio::time::Instant::now() + DRAIN_TIME;
    while left > 0 {
        match tokio::time::timeout_at(deadline, io.read(&mut buf)).await {
            Ok(Ok(n)) if n > 0 => left = left.saturating_sub(n),
            _ => break,
        }
    }
    let _ = tokio::time::timeout(Duration::from_secs(1), io.shutdown()).await;
}

type Reply = Pin<Box<dyn Future<Output = Result<Message, Stop>> + Send>>;

pub async fn run(mut socket: Socket, state: Arc<State>) {
    let Some(robot) = state.slots.acquire() else {
        state.metrics.error(ErrorKind::ServerFull);
        let e = FieldError::message(format!("the server is full: all {} robot slots are in use (--max-robots)", state.options.max_robots));
        send_error(&mut socket, &e).await;
        close(&mut socket, TRY_AGAIN_LATER, "server full").await;
        return;
    };
    state.live.fetch_add(1, Ordering::SeqCst);
    state.metrics.connections.fetch_add(1, Ordering::Relaxed);
    let _guard = SlotGuard { robot, state: state.clone() };
    let mut metadata = state.metadata.clone();
    if let Value::Map(m) = &mut metadata {
        m.push((Value::from("robot_id"), Value::from(robot as u64)));
    }
    if !send(&mut socket, Message::Binary(protocol::encode(&metadata).into())).await {
        return;
    }
    let options = &state.options;
    let mut shutdown = state.shutdown.clone();
    let mut prev_total_ms = None;
    // The request being stepped (with its arrival), and data frames read while it runs.
    let mut inflight: Option<(Reply, Instant)> = None;
    let mut pending: VecDeque<(Message, Instant)> = VecDeque::new();
    // Liveness: when a frame last came in, and the ping waiting for an answer.
    let mut last_heard = Instant::now();
    let mut ping_sent: Option<Instant> = None;
    // Idleness: when the connection last had a request (arrival or reply).
    let mut last_request = Instant::now();
    loop {
        // A pending request starts as soon as the previous reply is out.
        if inflight.is_none() {
            if let Some((msg, arrived)) = pending.pop_front() {
                match first_reply(&state, robot, msg, prev_total_ms) {
                    Immediate::Reply(reply) => {
                        if !send(&mut socket, reply).await {
                            return;
                        }
                        prev_total_ms = Some(arrived.elapsed().as_secs_f64() * 1e3);
                        last_request = Instant::now();
                    }
                    Immediate::Run(fut) => inflight = Some((fut, arrived)),
                }
                continue;
            }
        }
        let reading = pending.len() < MAX_PENDING;
        // The next timer: the answer to the ping in flight is due; the next ping; the idle limit.
        let ping_due = match (options.ping_interval, ping_sent) {
            (Some(_), Some(sent)) if reading => Some(sent + options.ping_timeout),
            (Some(interval), None) if reading => Some(last_heard + interval),
            _ => None,
        };
        let idle_due = match options.idle_timeout {
            Some(t) if inflight.is_none() && pending.is_empty() => Some(last_request + t),
            _ => None,
        };
        let next_timer = [ping_due, idle_due].into_iter().flatten().min();
        tokio::select! {
            result = async {
                match inflight.as_mut() {
                    Some((fut, _)) => fut.as_mut().await,
                    None => std::future::pending().await,
                }
            } => {
                let arrived = inflight.take().map_or_else(Instant::now, |(_, a)| a);
                let reply = match result {
                    Ok(reply) => reply,
                    Err(Stop) => {
                        let e = FieldError::message("the policy stopped (the server is shutting down)");
                        send_error(&mut socket, &e).await;
                        close(&mut socket, INTERNAL, "policy stopped").await;
                        return;
                    }
                };
                if let Message::Text(_) = &reply {
                    state.metrics.error(ErrorKind::StepFailed);
                }
                if !send(&mut socket, reply).await {
                    return;
                }
                prev_total_ms = Some(arrived.elapsed().as_secs_f64() * 1e3);
                last_request = Instant::now();
            }
            msg = socket.next(), if reading => {
                last_heard = Instant::now();
                ping_sent = None;
                match msg {
                    None | Some(Ok(Message::Close(_))) => return,
                    Some(Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_))) => {}
                    Some(Ok(m @ (Message::Text(_) | Message::Binary(_)))) => {
                        last_request = last_heard;
                        pending.push_back((m, last_heard));
                    }
                    Some(Err(e)) => {
                        // Over the size limit, or not a valid WebSocket frame: this connection cannot go on.
                        let too_big = matches!(e, WsError::Capacity(CapacityError::MessageTooLong { .. }));
                        state.metrics.error(if too_big { ErrorKind::MessageTooBig } else { ErrorKind::BrokenFrame });
                        let why = if too_big {
                            format!("{e}; messages are limited to {} bytes (--max-message-bytes)", options.max_message_bytes)
                        } else {
                            format!("the connection's frames cannot be read ({e})")
                        };
                        send_error(&mut socket, &FieldError::message(why)).await;
                        if too_big {
                            close(&mut socket, TOO_BIG, "message too big").await;
                        } else {
                            close(&mut socket, 1002, "malformed frame").await;
                        }
                        drain_and_shutdown(&mut socket, options.max_message_bytes).await;
                        return;
                    }
                }
            }
            _ = async {
                match next_timer {
                    Some(t) => tokio::time::sleep_until(t.into()).await,
                    None => std::future::pending().await,
                }
            } => {
                let now = Instant::now();
                if let Some(sent) = ping_sent {
                    if now >= sent + options.ping_timeout {
                        state.metrics.error(ErrorKind::PingTimeout);
                        let ms = options.ping_timeout.as_millis();
                        close(&mut socket, POLICY, &format!("no pong within {ms} ms (--ping-timeout-s)")).await;
                        return;
                    }
                }
                if let Some(due) = idle_due {
                    if now >= due {
                        state.metrics.error(ErrorKind::IdleTimeout);
                        let s = options.idle_timeout.unwrap_or_default().as_secs_f64();
                        close(&mut socket, NORMAL, &format!("no request for {s} s (--idle-timeout-s)")).await;
                        return;
                    }
                }
                if let (Some(interval), None) = (options.ping_interval, ping_sent) {
                    if now >= last_heard + interval {
                        if !send(&mut socket, Message::Ping(Bytes::new())).await {
                            return;
                        }
                        ping_sent = Some(now);
                    }
                }
            }
            _ = shutdown.changed() => {
                close(&mut socket, GOING_AWAY, "server shutting down").await;
                return;
            }
        }
    }
}

/// The policy's thread is gone.
struct Stop;

enum Immediate {
    /// Answered without the policy (an error frame).
    Reply(Message),
    /// Waits for the policy's thread.
    Run(Reply),
}

/// Decode one data frame and hand it to the policy's thread.
fn first_reply(state: &Arc<State>, robot: RobotId, msg: Message, prev_total_ms: Option<f64>) -> Immediate {
    let bytes = match msg {
        Message::Binary(b) => b,
        _ => {
            state.metrics.error(ErrorKind::BadRequest);
            let e = FieldError::message("expected a binary frame holding a msgpack map (docs/server.md); got a text frame");
            return Immediate::Reply(error_frame(&e));
        }
    };
    let queued = Instant::now();
    let request = match protocol::decode_request(&bytes) {
        Ok(r) => r,
        Err(e) => {
            state.metrics.error(ErrorKind::BadRequest);
            return Immediate::Reply(error_frame(&e));
        }
    };
    let state = state.clone();
    Immediate::Run(Box::pin(async move {
        match request {
            Request::Reset => {
                let (tx, rx) = oneshot::channel();
                state.jobs.send(Job::Reset { robot, reply: tx }).map_err(|_| Stop)?;
                rx.await.map_err(|_| Stop)?;
                let timing = ServerTiming { queue_ms: queued.elapsed().as_secs_f64() * 1e3, prev_total_ms, ..Default::default() };
                Ok(Message::Binary(protocol::reset_reply(&timing).into()))
            }
            Request::Step(request) => {
                let ignored = request.ignored.clone();
                let (tx, rx) = oneshot::channel();
                state.jobs.send(Job::Step { robot, request, queued, reply: tx }).map_err(|_| Stop)?;
                let outcome = rx.await.map_err(|_| Stop)?;
                let timing = ServerTiming { prev_total_ms, ..outcome.timing };
                Ok(match outcome.result {
                    Ok(action) => Message::Binary(protocol::step_reply(&action, &ignored, outcome.robot_steps, &timing).into()),
                    Err(e) => error_frame(&FieldError::from_step(&e)),
                })
            }
        }
    }))
}
