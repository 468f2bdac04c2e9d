//! One WebSocket connection: one robot slot. The metadata frame first, then one reply per
//! request frame, in order. A bad request gets an error frame and the connection stays up; a
//! frame over the size limit or a broken frame ends this connection only. When the connection
//! ends, its robot's history is reset and the slot is freed.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

use axum::extract::ws::{CloseFrame, Message, WebSocket};
use rmpv::Value;
use robouniview::policy::RobotId;
use tokio::sync::oneshot;

use super::batcher::Job;
use super::protocol::{self, FieldError, Request, ServerTiming};
use super::State;

/// Close codes (RFC 6455 §7.4.1).
const GOING_AWAY: u16 = 1001;
const TOO_BIG: u16 = 1009;
const INTERNAL: u16 = 1011;
const TRY_AGAIN_LATER: u16 = 1013;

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

async fn close(socket: &mut WebSocket, code: u16, reason: &str) {
    let _ = socket.send(Message::Close(Some(CloseFrame { code, reason: reason.into() }))).await;
}

async fn send_error(socket: &mut WebSocket, e: &FieldError) -> bool {
    socket.send(Message::Text(e.to_text().into())).await.is_ok()
}

pub async fn run(mut socket: WebSocket, state: Arc<State>) {
    let Some(robot) = state.slots.acquire() else {
        let e = FieldError::message(format!("the server is full: all {} robot slots are in use (--max-robots)", state.options.max_robots));
        send_error(&mut socket, &e).await;
        close(&mut socket, TRY_AGAIN_LATER, "server full").await;
        return;
    };
    state.live.fetch_add(1, Ordering::SeqCst);
    let _guard = SlotGuard { robot, state: state.clone() };
    let mut metadata = state.metadata.clone();
    if let Value::Map(m) = &mut metadata {
        m.push((Value::from("robot_id"), Value::from(robot as u64)));
    }
    if socket.send(Message::Binary(protocol::encode(&metadata).into())).await.is_err() {
        return;
    }
    let mut shutdown = state.shutdown.clone();
    let mut prev_total_ms = None;
    loop {
        let msg = tokio::select! {
            msg = socket.recv() => msg,
            _ = shutdown.changed() => {
                close(&mut socket, GOING_AWAY, "server shutting down").await;
                return;
            }
        };
        let arrived = Instant::now();
        let reply = match msg {
            None | Some(Ok(Message::Close(_))) => return,
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            Some(Ok(Message::Text(_))) => {
                let e = FieldError::message("expected a binary frame holding a msgpack map (docs/server.md); got a text frame");
                if !send_error(&mut socket, &e).await {
                    return;
                }
                continue;
            }
            Some(Err(e)) => {
                // Over the size limit, or not a valid WebSocket frame: this connection cannot go on.
                let e = FieldError::message(format!(
                    "the connection's frames cannot be read ({e}); messages are limited to {} bytes (--max-message-bytes)",
                    state.options.max_message_bytes
                ));
                send_error(&mut socket, &e).await;
                close(&mut socket, TOO_BIG, "message too big or malformed frame").await;
                return;
            }
            Some(Ok(Message::Binary(bytes))) => match handle(&state, robot, &bytes, prev_total_ms).await {
                Ok(reply) => reply,
                Err(Stop) => {
                    let e = FieldError::message("the policy stopped (the server is shutting down)");
                    send_error(&mut socket, &e).await;
                    close(&mut socket, INTERNAL, "policy stopped").await;
                    return;
                }
            },
        };
        if socket.send(reply).await.is_err() {
            return;
        }
        prev_total_ms = Some(arrived.elapsed().as_secs_f64() * 1e3);
    }
}

/// The policy's thread is gone.
struct Stop;

fn error_frame(e: &FieldError) -> Message {
    Message::Text(e.to_text().into())
}

/// The reply to one request frame: a binary reply, or a text error frame.
async fn handle(state: &State, robot: RobotId, bytes: &[u8], prev_total_ms: Option<f64>) -> Result<Message, Stop> {
    let queued = Instant::now();
    let request = match protocol::decode_request(bytes) {
        Ok(r) => r,
        Err(e) => return Ok(error_frame(&e)),
    };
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
}
