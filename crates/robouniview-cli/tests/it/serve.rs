//! `robouniview serve` on 127.0.0.1 (a free port), with the tiny weights and the committed
//! episode: the episode stepped through the server gives the fixture's actions (relative error
//! <= 1e-4, the episode fixture's tolerance; gripper decisions identical) and the in-process
//! policy's (<= 1e-5 relative; bit-identical is expected); 4 concurrent clients replaying
//! different step orders get what each gets alone (<= 1e-5) and are stepped in shared batches; a
//! malformed message, an oversized one and a dropped connection leave the others served; a
//! connection past the robot slots is refused; SIGTERM stops the server cleanly, closing open
//! connections. An oversized message gets its error frame and the 1009 close; /metrics counts
//! steps, batches, latencies, connections and errors. On a lab-network server: an API key
//! (missing, wrong, right; /healthz open), a client that stops reading closed after the ping
//! timeout with its slot freed, a reading client kept past it, an idle one closed. Every wait is
//! bounded (server start 600 s, each reply 120 s, timeouts polled for at most 20 s).
//!
//! Two server processes, as each compiles the model again (most of a check's time on the
//! software adapter): one whose checks run one after another in one test, one with the
//! lab-network flags; each is killed when its test ends, however it ends.
//!
//! The client here encodes its requests itself, as openpi's msgpack-numpy packer does (numpy
//! arrays as maps with bin keys), independently of the server's codec.
use crate::common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Barrier};
use std::time::Duration;

use common::repo_path;
use rmpv::Value;
use robouniview::internals::weights::SafetensorsFile;
use robouniview::policy::{Policy, PolicyOptions};
use robouniview_cli::episode::{Episode, RecordedStep};
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

const REPLY_TIMEOUT: Duration = Duration::from_secs(120);

struct Server {
    child: Child,
    addr: String,
    /// The server's standard output, line by line, until its address is read.
    lines: Option<std::sync::mpsc::Receiver<String>>,
}

impl Server {
    /// Starts the process; [`Server::ready`] waits for its address. The model compiles in the
    /// meantime (most of a start), so the caller's own work overlaps it.
    fn spawn(extra: &[&str], env: &[(&str, &str)]) -> Server {
        let child = Command::new(env!("CARGO_BIN_EXE_robouniview"))
            .args(["serve", "--weights", &repo_path("tests/fixtures/policy_tiny.safetensors"), "--host", "127.0.0.1", "--port", "0"])
            .args(extra)
            .env_remove("ROBOUNIVIEW_API_KEY")
            .envs(env.iter().copied())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the robouniview binary starts");
        // Killed and waited for on drop, however the start goes.
        let mut server = Server { child, addr: String::new(), lines: None };
        let stdout = server.child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                println!("server: {line}");
                let _ = tx.send(line);
            }
        });
        server.lines = Some(rx);
        server
    }

    /// Waits for the `listening on` line: at most 600 s, a hang detector (a start is a minute of
    /// compiling on the software adapter, several when other processes compile beside it).
    fn ready(mut self) -> Server {
        let rx = self.lines.take().expect("ready once");
        loop {
            let line = rx.recv_timeout(Duration::from_secs(600)).expect("the server prints its address within 600 s");
            if let Some(rest) = line.strip_prefix("listening on ws://") {
                let addr = rest.split_whitespace().next().unwrap().to_string();
                assert!(addr.starts_with("127.0.0.1:"), "{line}");
                self.addr = addr;
                return self;
            }
        }
    }

    fn connect(&self) -> (Client, Value) {
        let (mut ws, _) = tungstenite::connect(format!("ws://{}", self.addr)).expect("connects");
        if let MaybeTlsStream::Plain(s) = ws.get_mut() {
            s.set_read_timeout(Some(REPLY_TIMEOUT)).unwrap();
        }
        let mut c = Client { ws };
        let meta = match c.recv() {
            Reply::Binary(v) => v,
            other => panic!("expected the metadata frame, got {other:?}"),
        };
        (c, meta)
    }

    /// SIGTERM, then the exit status within 30 s.
    fn terminate(mut self) -> std::process::ExitStatus {
        let status = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status().unwrap();
        assert!(status.success());
        for _ in 0..300 {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        panic!("the server did not stop within 30 s of SIGTERM");
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[derive(Debug)]
enum Reply {
    Binary(Value),
    Text(String),
    Closed(String),
}

struct Client {
    ws: WebSocket<MaybeTlsStream<TcpStream>>,
}

impl Client {
    fn send(&mut self, bytes: Vec<u8>) -> Result<(), tungstenite::Error> {
        self.ws.send(Message::Binary(bytes.into()))
    }

    fn recv(&mut self) -> Reply {
        loop {
            match self.ws.read() {
                Ok(Message::Binary(b)) => return Reply::Binary(rmpv::decode::read_value(&mut &b[..]).expect("a msgpack reply")),
                Ok(Message::Text(t)) => return Reply::Text(t.to_string()),
                Ok(Message::Close(c)) => {
                    return Reply::Closed(c.map(|f| format!("close {} {}", u16::from(f.code), f.reason)).unwrap_or_else(|| "close".into()))
                }
                Ok(_) => continue,
                Err(e) => return Reply::Closed(e.to_string()),
            }
        }
    }

    fn request(&mut self, bytes: Vec<u8>) -> Reply {
        self.send(bytes).expect("the request is sent");
        self.recv()
    }

    /// One step: (action, gripper_prob, the reply map).
    fn step(&mut self, st: &RecordedStep) -> ([f32; 7], f32, Value) {
        match self.request(encode(&observation(st, st.reset))) {
            Reply::Binary(v) => {
                let a = get(&v, "actions").and_then(ndarray_f32).expect("actions float32 array");
                let p = get(&v, "gripper_prob").and_then(Value::as_f64).expect("gripper_prob");
                (a.try_into().expect("7 actions"), p as f32, v)
            }
            other => panic!("step failed: {other:?}"),
        }
    }
}

fn get<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    v.as_map()?.iter().find(|(k, _)| k.as_str() == Some(key) || k.as_slice() == Some(key.as_bytes())).map(|(_, v)| v)
}

fn ndarray_f32(v: &Value) -> Option<Vec<f32>> {
    let dtype = get(v, "__ndarray__").and(get(v, "dtype"))?.as_str()?;
    assert_eq!(dtype, "<f4");
    Some(get(v, "data")?.as_slice()?.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// A numpy array as openpi's msgpack_numpy.pack_array writes it.
fn nd(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
        (Value::Binary(b"shape".to_vec()), Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect())),
    ])
}

fn f64s<const R: usize, const C: usize>(m: &[[f64; C]; R]) -> Value {
    nd("<f8", &[R, C], m.iter().flatten().flat_map(|v| v.to_le_bytes()).collect())
}

fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect())
}

fn observation(st: &RecordedStep, reset: bool) -> Value {
    let img = |(w, h, data): &(usize, usize, Vec<u8>)| nd("|u1", &[*h, *w, 3], data.clone());
    let cam = |c: &robouniview::camera::Camera| {
        map(vec![
            ("extrinsic", f64s(&c.extrinsic)),
            ("intrinsic", f64s(&c.intrinsic)),
            ("width", Value::from(c.width as u64)),
            ("height", Value::from(c.height as u64)),
        ])
    };
    map(vec![
        ("rgb_static", img(&st.rgb_static)),
        ("rgb_gripper", img(&st.rgb_gripper)),
        ("calib_static", cam(&st.calib_static)),
        ("calib_gripper", cam(&st.calib_gripper)),
        ("robot_obs", nd("<f4", &[st.robot_obs.len()], st.robot_obs.iter().flat_map(|v| v.to_le_bytes()).collect())),
        ("instruction", Value::from(st.instruction.as_str())),
        ("reset", Value::Boolean(reset)),
    ])
}

fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).unwrap();
    out
}

fn set(v: &mut Value, key: &str, value: Value) {
    if let Value::Map(m) = v {
        m.retain(|(k, _)| k.as_str() != Some(key));
        m.push((Value::from(key), value));
    }
}

/// max|got - want| / max|want| (the fixtures' relative error).
fn rel(got: &[f32], want: &[f32]) -> f64 {
    let diff = got.iter().zip(want).map(|(g, w)| (*g as f64 - *w as f64).abs()).fold(0.0, f64::max);
    diff / want.iter().map(|w| (*w as f64).abs()).fold(1e-30, f64::max)
}

fn episode() -> (Episode, Vec<RecordedStep>) {
    let ep = Episode::open(&repo_path("tests/fixtures/episode_tiny.safetensors")).unwrap();
    let steps = (0..ep.steps).map(|s| ep.step(s).unwrap()).collect();
    (ep, steps)
}

fn load_policy() -> Policy {
    Policy::load(&repo_path("tests/fixtures/policy_tiny.safetensors"), None, &PolicyOptions::default()).unwrap()
}

/// Steps in `order` through the in-process policy (from a reset, then resets as flagged).
fn in_process(p: &mut Policy, steps: &[RecordedStep], order: &[usize]) -> Vec<([f32; 7], f32)> {
    p.reset();
    order
        .iter()
        .map(|&s| {
            if steps[s].reset {
                p.reset();
            }
            let a = p.step(&steps[s].observation().unwrap()).unwrap();
            (a.as_array(), a.gripper_prob)
        })
        .collect()
}

fn healthz(addr: &str) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n").unwrap();
    let mut out = String::new();
    let _ = s.read_to_string(&mut out);
    out
}

/// The shared server's robot slots: the concurrent clients, then as many connections as the
/// bad-message checks hold at once (7 at most, counting those the server is still closing).
const MAX_ROBOTS: usize = 10;

/// Every check on one set of flags shares one server process: each process compiles the model
/// again, most of a check's time on the software adapter. The checks run one after another, in
/// this order: the concurrent clients need a fresh server's slots (robots 0 to 3), the metrics
/// are compared with their values before the bad messages, the full server needs the slots the
/// others leave, and SIGTERM ends the server.
#[test]
fn one_server_batches_clients_steps_the_episode_and_survives_bad_messages() {
    let max_robots = MAX_ROBOTS.to_string();
    let flags = ["--max-robots", &max_robots, "--max-batch", "4", "--batch-wait-ms", "200", "--max-message-bytes", "1000000"];
    let starting = Server::spawn(&flags, &[]);
    // The in-process actions, while the server compiles: the recorded steps rotated by 5 per
    // client (each order starts with a reset); client 0's order is the episode's own.
    let (ep, steps) = episode();
    let n = steps.len();
    let orders: Vec<Vec<usize>> = (0..4).map(|c| (0..n).map(|s| (s + 5 * c) % n).collect()).collect();
    let mut policy = load_policy();
    let alone: Vec<_> = orders.iter().map(|o| in_process(&mut policy, &steps, o)).collect();
    drop(policy);
    let server = starting.ready();
    let steps = Arc::new(steps);
    four_concurrent_clients_get_their_actions_alone(&server, &steps, &orders, &alone);
    the_episode_through_the_server_gives_the_fixture_actions(&server, &ep, &steps, &alone[0]);
    let mut open = bad_messages_and_dropped_connections_leave_the_others_served(&server, &steps, &alone[0]);
    open.extend(connections_past_the_robot_slots_are_refused(&server));
    // SIGTERM with connections open: each is closed with 1001 (going away), the process exits 0.
    let status = server.terminate();
    assert!(status.success(), "exit status after SIGTERM: {status:?}");
    for (i, mut c) in open.into_iter().enumerate() {
        match c.recv() {
            Reply::Closed(why) => assert!(why.contains("shutting down"), "connection {i}: {why}"),
            other => panic!("connection {i}: expected the close frame, got {other:?}"),
        }
    }
}

/// 4 clients replaying different step orders at once get what each gets alone, in shared
/// batches; one robot slot per connection.
fn four_concurrent_clients_get_their_actions_alone(
    server: &Server,
    steps: &Arc<Vec<RecordedStep>>,
    orders: &[Vec<usize>],
    alone: &[Vec<([f32; 7], f32)>],
) {
    let barrier = Arc::new(Barrier::new(4));
    let threads: Vec<_> = orders
        .iter()
        .cloned()
        .map(|order| {
            let (mut c, meta) = server.connect();
            assert_eq!(get(&meta, "max_robots").and_then(Value::as_u64), Some(MAX_ROBOTS as u64));
            let (steps, barrier) = (steps.clone(), barrier.clone());
            std::thread::spawn(move || {
                barrier.wait();
                let mut out = Vec::new();
                let mut largest_batch = 0;
                for (i, &s) in order.iter().enumerate() {
                    let obs = observation(&steps[s], steps[s].reset || i == 0);
                    let reply = match c.request(encode(&obs)) {
                        Reply::Binary(v) => v,
                        other => panic!("step {i}: {other:?}"),
                    };
                    let a = get(&reply, "actions").and_then(ndarray_f32).unwrap();
                    let p = get(&reply, "gripper_prob").and_then(Value::as_f64).unwrap() as f32;
                    let timing = get(&reply, "server_timing").unwrap();
                    largest_batch = largest_batch.max(get(timing, "batch_size").and_then(Value::as_u64).unwrap());
                    out.push((a, p));
                }
                (get(&meta, "robot_id").and_then(Value::as_u64).unwrap(), out, largest_batch)
            })
        })
        .collect();
    let mut robots = Vec::new();
    let mut largest = 0;
    for (c, t) in threads.into_iter().enumerate() {
        let (robot, got, largest_batch) = t.join().expect("client thread");
        robots.push(robot);
        largest = largest.max(largest_batch);
        let worst = got.iter().zip(&alone[c]).map(|((a, p), (wa, wp))| rel(a, wa).max(rel(&[*p], &[*wp]))).fold(0.0, f64::max);
        println!("client {c} (robot {robot}): action rel {worst:.2e} vs alone");
        assert!(worst <= 1e-5, "client {c}: {worst}");
    }
    robots.sort();
    assert_eq!(robots, vec![0, 1, 2, 3], "one robot slot per connection");
    println!("largest batch: {largest}");
    assert!(largest > 1, "requests arriving within the 200 ms window were never stepped together");
}

/// The episode stepped through the server gives the fixture's actions and the in-process
/// policy's (`alone`: the episode in order); a reset alone, then the first step again gives the
/// first action.
fn the_episode_through_the_server_gives_the_fixture_actions(
    server: &Server,
    ep: &Episode,
    steps: &[RecordedStep],
    alone: &[([f32; 7], f32)],
) {
    let health = healthz(&server.addr);
    assert!(health.starts_with("HTTP/1.1 200") && health.ends_with("OK\n"), "{health}");
    let (mut c, meta) = server.connect();
    assert_eq!(get(&meta, "protocol").and_then(Value::as_str), Some("robouniview-ws/1"));
    // Whichever slot it gets (a fresh server hands out robot 0 first: the concurrent clients
    // got 0 to 3 in the order they connected).
    assert!(get(&meta, "robot_id").and_then(Value::as_u64).is_some_and(|r| r < MAX_ROBOTS as u64), "{meta:?}");
    assert!(get(&meta, "config").and_then(Value::as_str).is_some_and(|c| c.contains("policy")));
    let f = SafetensorsFile::open(repo_path("tests/fixtures/episode_tiny.safetensors")).unwrap();
    let (mut worst_fixture, mut worst_alone) = (0f64, 0f64);
    let mut since_reset = 0;
    for (s, st) in steps.iter().enumerate().take(ep.steps) {
        let (a, prob, reply) = c.step(st);
        let want = f.f32_any(&format!("expected.step.{s}.action")).unwrap().1;
        let want_prob = f.f32_any(&format!("expected.step.{s}.gripper_prob")).unwrap().1;
        worst_fixture = worst_fixture.max(rel(&a[..6], &want[..6])).max(rel(&[prob], &want_prob));
        assert_eq!(a[6], want[6], "step {s}: gripper decision");
        worst_alone = worst_alone.max(rel(&a, &alone[s].0)).max(rel(&[prob], &[alone[s].1]));
        let timing = get(&reply, "server_timing").expect("server_timing");
        assert!(get(timing, "infer_ms").and_then(Value::as_f64).is_some_and(|t| t > 0.0), "{timing:?}");
        since_reset = if st.reset { 1 } else { since_reset + 1 };
        assert_eq!(get(&reply, "robot_steps").and_then(Value::as_u64), Some(since_reset), "step {s}");
    }
    println!("episode through the server: action rel {worst_fixture:.2e} vs the fixture, {worst_alone:.2e} vs the in-process policy");
    assert!(worst_fixture <= 1e-4, "{worst_fixture}");
    assert!(worst_alone <= 1e-5, "{worst_alone}");
    match c.request(encode(&map(vec![("reset", Value::Boolean(true))]))) {
        Reply::Binary(v) => assert_eq!(get(&v, "robot_steps").and_then(Value::as_u64), Some(0)),
        other => panic!("{other:?}"),
    }
    assert_eq!(c.step(&steps[0]).0, alone[0].0);
}

/// Malformed messages, an oversized one and a dropped connection leave the others served, and
/// /metrics counts what happened (against its values before); the connections still open.
fn bad_messages_and_dropped_connections_leave_the_others_served(
    server: &Server,
    steps: &[RecordedStep],
    alone: &[([f32; 7], f32)],
) -> Vec<Client> {
    // The earlier connections closed: every count below is this check's own.
    let before = wait_metrics(&server.addr, None, Duration::from_secs(20), |m| metric(m, "robouniview_connected_robots") == Some(0.0));
    assert_eq!(metric(&before, "robouniview_connected_robots"), Some(0.0), "{before}");
    let (mut a, _) = server.connect();
    assert_eq!(a.step(&steps[0]).0, alone[0].0);

    // Malformed: not msgpack, a wrong field, a text frame; each answered, the connection stays up.
    let (mut b, _) = server.connect();
    let text = |r: Reply| match r {
        Reply::Text(t) => serde_json::from_str::<serde_json::Value>(&t).expect("a JSON error"),
        other => panic!("expected an error frame, got {other:?}"),
    };
    let e = text(b.request(vec![0xc1, 0xff, 0x00]));
    assert!(e["error"].as_str().unwrap().contains("msgpack") && e["field"].is_null(), "{e}");
    let mut obs = observation(&steps[0], false);
    set(&mut obs, "rgb_static", nd("|u1", &[2, 2], vec![0; 4]));
    let e = text(b.request(encode(&obs)));
    assert_eq!(e["field"], "rgb_static", "{e}");
    let mut obs = observation(&steps[0], false);
    set(&mut obs, "robot_obs", nd("<f4", &[3], vec![0; 12]));
    assert_eq!(text(b.request(encode(&obs)))["field"], "robot_obs");
    let mut obs = observation(&steps[0], false);
    set(&mut obs, "calib_gripper", map(vec![("width", Value::from(84u64))]));
    assert_eq!(text(b.request(encode(&obs)))["field"], "calib_gripper.extrinsic");
    b.ws.send(Message::Text("hello".into())).unwrap();
    assert!(text(b.recv())["error"].as_str().unwrap().contains("binary"));
    assert_eq!(b.step(&steps[0]).0, alone[0].0, "the connection is still up after its bad messages");

    // Oversized (9 MiB, over the 1,000,000-byte limit): an error frame naming the limit, then the
    // close frame with 1009 (message too big), which must reach the client although it was
    // still sending (the server reads away the rest before closing the socket).
    let (mut c, _) = server.connect();
    c.send(vec![0u8; 9 << 20]).expect("the whole oversized frame is written (the server reads it away)");
    match c.recv() {
        Reply::Text(t) => assert!(t.contains("1000000") && t.contains("--max-message-bytes"), "{t}"),
        other => panic!("expected the error frame, got {other:?}"),
    }
    match c.recv() {
        Reply::Closed(why) => assert!(why.starts_with("close 1009"), "{why}"),
        other => panic!("expected the 1009 close frame, got {other:?}"),
    }

    // Dropped without a close frame after two steps: its history goes with it.
    let (mut d, meta) = server.connect();
    let d_robot = get(&meta, "robot_id").and_then(Value::as_u64).unwrap();
    d.step(&steps[0]);
    d.step(&steps[1]);
    drop(d);

    // The first client's history is intact: its second step is the episode's second step.
    assert_eq!(a.step(&steps[1]).0, alone[1].0);
    assert_eq!(a.step(&steps[2]).0, alone[2].0);
    // A new connection starts from an empty history, whichever slot it gets (the dropped one's
    // is reset before it is handed out again).
    std::thread::sleep(Duration::from_millis(200));
    let (mut e2, meta) = server.connect();
    println!("dropped robot {d_robot}, new robot {:?}", get(&meta, "robot_id"));
    let (act, _, reply) = e2.step(&steps[0]);
    assert_eq!(act, alone[0].0);
    assert_eq!(get(&reply, "robot_steps").and_then(Value::as_u64), Some(1));
    assert!(healthz(&server.addr).ends_with("OK\n"));

    // The load-test command's client against the same server: every request answered.
    let port: u16 = server.addr.rsplit(':').next().unwrap().parse().unwrap();
    let report = robouniview_cli::load_test::load_test("127.0.0.1", port, 2, 3, REPLY_TIMEOUT).expect("load test runs");
    assert_eq!((report.round_trip_ms.len(), report.batch_sizes.iter().filter(|b| **b >= 1.0).count()), (6, 6));

    // What /metrics counted: a: 3 steps, b: 1, d: 2, e2: 1, the load test 6 (13 steps); b's 4
    // refused requests and 1 text frame (refused while decoding, or by the runtime's checks); c's oversized message; a, b, e2 still connected (the
    // load test's connections are gone once the server has read their close frames).
    let m = wait_metrics(&server.addr, None, Duration::from_secs(20), |m| metric(m, "robouniview_connected_robots") == Some(3.0));
    assert!(m.starts_with("HTTP/1.1 200") && m.contains("text/plain; version=0.0.4"), "{m}");
    // A count's growth since `before`.
    let grew = |name: &str| metric(&m, name).unwrap_or_else(|| panic!("no {name}: {m}")) - metric(&before, name).unwrap();
    assert_eq!(grew("robouniview_steps_total"), 13.0, "{m}");
    let refused = ["bad_request", "step_failed"].map(|k| grew(&format!("robouniview_errors_total{{kind=\"{k}\"}}")));
    assert_eq!(refused[0] + refused[1], 5.0, "{m}");
    assert_eq!(grew("robouniview_errors_total{kind=\"message_too_big\"}"), 1.0, "{m}");
    assert_eq!(metric(&m, "robouniview_connected_robots"), Some(3.0), "{m}");
    let batches = grew("robouniview_batch_size_count");
    assert!((1.0..=13.0).contains(&batches) && grew("robouniview_batch_size_sum") == 13.0, "{m}");
    assert_eq!(grew("robouniview_queue_seconds_count"), 13.0, "{m}");
    assert_eq!(grew("robouniview_step_seconds_count"), batches, "{m}");
    assert_eq!(grew("robouniview_step_seconds_bucket{le=\"+Inf\"}"), batches, "{m}");
    vec![a, b, e2]
}

/// Connections until one is refused (the others still hold their slots, and the server may
/// still be closing earlier ones): the one past the robot slots gets an error frame naming
/// `--max-robots`, then the close. The connections that got a slot.
fn connections_past_the_robot_slots_are_refused(server: &Server) -> Vec<Client> {
    let mut held = Vec::new();
    for _ in 0..=MAX_ROBOTS {
        let (mut ws, _) = tungstenite::connect(format!("ws://{}", server.addr)).expect("connects");
        if let MaybeTlsStream::Plain(s) = ws.get_mut() {
            s.set_read_timeout(Some(REPLY_TIMEOUT)).unwrap();
        }
        let mut c = Client { ws };
        match c.recv() {
            Reply::Binary(_) => held.push(c),
            Reply::Text(t) => {
                let all = format!("all {MAX_ROBOTS} robot slots");
                assert!(t.contains("full") && t.contains(&all) && t.contains("--max-robots"), "{t}");
                assert!(matches!(c.recv(), Reply::Closed(_)));
                let m = http_get(&server.addr, "/metrics", None);
                assert!(metric(&m, "robouniview_errors_total{kind=\"server_full\"}").is_some_and(|n| n >= 1.0), "{m}");
                return held;
            }
            other => panic!("expected the metadata or an error frame, got {other:?}"),
        }
    }
    panic!("{} connections past the 3 open ones and none refused with {MAX_ROBOTS} slots", held.len());
}

/// `GET path` over HTTP/1.1 with an optional Authorization header; the whole response.
fn http_get(addr: &str, path: &str, authorization: Option<&str>) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let auth = authorization.map(|a| format!("Authorization: {a}\r\n")).unwrap_or_default();
    write!(s, "GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{auth}Connection: close\r\n\r\n").unwrap();
    let mut out = String::new();
    let _ = s.read_to_string(&mut out);
    out
}

/// One sample's value from the Prometheus text (`name` with its labels, as written).
fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines().filter(|l| !l.starts_with('#')).find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
}

/// A WebSocket handshake with an optional Authorization header: the connection, or the HTTP
/// status and body of the refusal.
fn connect_with(addr: &str, authorization: Option<&str>) -> Result<Client, (u16, String)> {
    use tungstenite::client::IntoClientRequest;
    let mut req = format!("ws://{addr}").into_client_request().unwrap();
    if let Some(a) = authorization {
        req.headers_mut().insert("Authorization", a.parse().unwrap());
    }
    match tungstenite::connect(req) {
        Ok((mut ws, _)) => {
            if let MaybeTlsStream::Plain(s) = ws.get_mut() {
                s.set_read_timeout(Some(REPLY_TIMEOUT)).unwrap();
            }
            Ok(Client { ws })
        }
        Err(tungstenite::Error::Http(resp)) => {
            let body = resp.body().as_ref().map(|b| String::from_utf8_lossy(b).into_owned()).unwrap_or_default();
            Err((resp.status().as_u16(), body))
        }
        Err(e) => panic!("handshake failed: {e}"),
    }
}

impl Client {
    /// Read for `dur` with short timeouts (answering the server's pings, as any reading client
    /// does); the pings seen, or the close that ended it.
    fn pump(&mut self, dur: Duration) -> Result<usize, String> {
        if let MaybeTlsStream::Plain(s) = self.ws.get_mut() {
            s.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
        }
        let end = std::time::Instant::now() + dur;
        let mut pings = 0;
        let out = loop {
            if std::time::Instant::now() >= end {
                break Ok(pings);
            }
            match self.ws.read() {
                Ok(Message::Ping(_)) => pings += 1,
                Ok(Message::Close(c)) => {
                    break Err(c.map(|f| format!("close {} {}", u16::from(f.code), f.reason)).unwrap_or_else(|| "close".into()))
                }
                Ok(other) => break Err(format!("unexpected {other:?}")),
                Err(tungstenite::Error::Io(e)) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
                Err(e) => break Err(e.to_string()),
            }
        };
        if let MaybeTlsStream::Plain(s) = self.ws.get_mut() {
            s.set_read_timeout(Some(REPLY_TIMEOUT)).unwrap();
        }
        out
    }
}

/// Polls /metrics (every 100 ms, at most `within`) until `ok` holds; the last text.
fn wait_metrics(addr: &str, auth: Option<&str>, within: Duration, ok: impl Fn(&str) -> bool) -> String {
    let end = std::time::Instant::now() + within;
    loop {
        let m = http_get(addr, "/metrics", auth);
        if ok(&m) || std::time::Instant::now() >= end {
            return m;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn lab_network_api_key_ping_and_idle_timeouts() {
    let (_, steps) = episode();
    let key = "Api-Key s3cret-key";
    // The key from the environment variable (as --api-key would give it); one robot slot, so a
    // slot held by a vanished client would lock everyone out.
    // `--kernels gpu`: on the software adapter its kernels compile in a third of the default
    // tier's time, and nothing here depends on the kernels (one step, its action unchecked).
    let server = Server::spawn(
        &["--max-robots", "1", "--ping-interval-s", "0.2", "--ping-timeout-s", "0.5", "--idle-timeout-s", "1.5", "--kernels", "gpu"],
        &[("ROBOUNIVIEW_API_KEY", "s3cret-key")],
    )
    .ready();
    let addr = server.addr.clone();
    // healthz stays open; /metrics and the WebSocket need the key.
    assert!(http_get(&addr, "/healthz", None).ends_with("OK\n"));
    let denied = http_get(&addr, "/metrics", None);
    assert!(denied.starts_with("HTTP/1.1 401") && denied.contains("Authorization: Api-Key"), "{denied}");
    assert!(http_get(&addr, "/metrics", Some("Api-Key wrong")).starts_with("HTTP/1.1 401"));
    assert!(http_get(&addr, "/metrics", Some(key)).starts_with("HTTP/1.1 200"));
    match connect_with(&addr, None) {
        Err((401, body)) => assert!(body.contains("no API key"), "{body}"),
        Err(other) => panic!("expected 401, got {other:?}"),
        Ok(_) => panic!("connected without the API key"),
    }
    for wrong in ["Api-Key s3cret-kez", "Api-Key s3cret-key2", "Api-Key ", "Bearer s3cret-key"] {
        match connect_with(&addr, Some(wrong)) {
            Err((401, body)) => assert!(body.contains("API key") || body.contains("Api-Key"), "{wrong}: {body}"),
            Err(other) => panic!("{wrong}: expected 401, got {other:?}"),
            Ok(_) => panic!("connected with {wrong:?}"),
        }
    }

    // A client that connects and then never reads (it answers no ping): closed after the ping
    // timeout, its slot freed.
    let mut dead = connect_with(&addr, Some(key)).expect("the right key connects");
    assert!(matches!(dead.recv(), Reply::Binary(_)), "metadata frame");
    let t0 = std::time::Instant::now();
    let auth = Some(key);
    let m = wait_metrics(&addr, auth, Duration::from_secs(20), |m| {
        metric(m, "robouniview_connected_robots") == Some(0.0) && metric(m, "robouniview_errors_total{kind=\"ping_timeout\"}") == Some(1.0)
    });
    println!("silent client closed after {:.2} s", t0.elapsed().as_secs_f64());
    assert_eq!(metric(&m, "robouniview_connected_robots"), Some(0.0), "{m}");
    assert_eq!(metric(&m, "robouniview_errors_total{kind=\"ping_timeout\"}"), Some(1.0), "{m}");
    assert!(metric(&m, "robouniview_errors_total{kind=\"unauthorized\"}").unwrap() >= 7.0, "{m}");
    drop(dead);

    // A reading client answers the pings: still served well past the ping timeout.
    let mut live = connect_with(&addr, Some(key)).expect("the freed slot is handed out");
    assert!(matches!(live.recv(), Reply::Binary(_)), "metadata frame");
    let pings = live.pump(Duration::from_millis(1000)).expect("a client answering pings stays connected");
    assert!(pings >= 2, "{pings} pings in 1 s at a 0.2 s interval");
    live.step(&steps[0]);
    // Then idle (still answering pings): closed with 1000 after 1.5 s without a request.
    let t0 = std::time::Instant::now();
    let why = live.pump(Duration::from_secs(20)).expect_err("closed for idleness");
    let idle = t0.elapsed().as_secs_f64();
    println!("idle client: {why} after {idle:.2} s");
    assert!(why.starts_with("close 1000") && why.contains("--idle-timeout-s"), "{why}");
    assert!(idle >= 1.3, "closed after {idle} s, before the 1.5 s idle timeout");
    let m = wait_metrics(&addr, auth, Duration::from_secs(10), |m| metric(m, "robouniview_connected_robots") == Some(0.0));
    assert_eq!(metric(&m, "robouniview_errors_total{kind=\"idle_timeout\"}"), Some(1.0), "{m}");
    assert_eq!(metric(&m, "robouniview_steps_total"), Some(1.0), "{m}");
}
