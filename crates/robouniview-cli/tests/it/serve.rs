//! `robouniview serve` on 127.0.0.1 (a free port), with the tiny weights and the committed
//! episode: the episode stepped through the server gives the fixture's actions (relative error
//! <= 1e-4, the episode fixture's tolerance; gripper decisions identical) and the in-process
//! policy's (<= 1e-5 relative; bit-identical is expected); 4 concurrent clients replaying
//! different step orders get what each gets alone (<= 1e-5) and are stepped in shared batches; a
//! malformed message, an oversized one and a dropped connection leave the others served; a
//! connection past the robot slots is refused; SIGTERM stops the server cleanly, closing open
//! connections. Every wait is bounded (server start 180 s, each reply 120 s).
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
}

impl Server {
    fn start(extra: &[&str]) -> Server {
        let child = Command::new(env!("CARGO_BIN_EXE_robouniview"))
            .args(["serve", "--weights", &repo_path("tests/fixtures/policy_tiny.safetensors"), "--host", "127.0.0.1", "--port", "0"])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the robouniview binary starts");
        // Killed and waited for on drop, however the start goes.
        let mut server = Server { child, addr: String::new() };
        let stdout = server.child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                println!("server: {line}");
                let _ = tx.send(line);
            }
        });
        loop {
            let line = rx.recv_timeout(Duration::from_secs(180)).expect("the server prints its address within 180 s");
            if let Some(rest) = line.strip_prefix("listening on ws://") {
                let addr = rest.split_whitespace().next().unwrap().to_string();
                assert!(addr.starts_with("127.0.0.1:"), "{line}");
                server.addr = addr;
                return server;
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
                Ok(Message::Close(c)) => return Reply::Closed(format!("{c:?}")),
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

#[test]
fn the_episode_through_the_server_gives_the_fixture_actions() {
    let (ep, steps) = episode();
    let order: Vec<usize> = (0..steps.len()).collect();
    let alone = in_process(&mut load_policy(), &steps, &order);
    let server = Server::start(&[]);
    let health = healthz(&server.addr);
    assert!(health.starts_with("HTTP/1.1 200") && health.ends_with("OK\n"), "{health}");
    let (mut c, meta) = server.connect();
    assert_eq!(get(&meta, "protocol").and_then(Value::as_str), Some("robouniview-ws/1"));
    assert_eq!(get(&meta, "robot_id").and_then(Value::as_u64), Some(0));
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
    // A reset alone, then the first step again gives the first action.
    match c.request(encode(&map(vec![("reset", Value::Boolean(true))]))) {
        Reply::Binary(v) => assert_eq!(get(&v, "robot_steps").and_then(Value::as_u64), Some(0)),
        other => panic!("{other:?}"),
    }
    assert_eq!(c.step(&steps[0]).0, alone[0].0);
    // SIGTERM with a connection open: it is closed with 1001 (going away), the process exits 0.
    let status = server.terminate();
    assert!(status.success(), "exit status after SIGTERM: {status:?}");
    match c.recv() {
        Reply::Closed(why) => assert!(why.contains("shutting down"), "{why}"),
        other => panic!("expected the close frame, got {other:?}"),
    }
}

#[test]
fn connections_past_the_robot_slots_are_refused() {
    let server = Server::start(&["--max-robots", "1"]);
    let (_first, meta) = server.connect();
    assert_eq!(get(&meta, "max_robots").and_then(Value::as_u64), Some(1));
    let (mut ws, _) = tungstenite::connect(format!("ws://{}", server.addr)).expect("connects");
    if let MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(REPLY_TIMEOUT)).unwrap();
    }
    let mut second = Client { ws };
    match second.recv() {
        Reply::Text(t) => assert!(t.contains("full") && t.contains("--max-robots"), "{t}"),
        other => panic!("expected an error frame, got {other:?}"),
    }
    assert!(matches!(second.recv(), Reply::Closed(_)));
}

#[test]
fn four_concurrent_clients_get_their_actions_alone() {
    let (_, steps) = episode();
    let n = steps.len();
    // Different episodes: the recorded steps rotated by 5 per client (each starts with a reset).
    let orders: Vec<Vec<usize>> = (0..4).map(|c| (0..n).map(|s| (s + 5 * c) % n).collect()).collect();
    let mut policy = load_policy();
    let alone: Vec<_> = orders.iter().map(|o| in_process(&mut policy, &steps, o)).collect();
    drop(policy);
    let server = Server::start(&["--max-batch", "4", "--batch-wait-ms", "200"]);
    let steps = Arc::new(steps);
    let barrier = Arc::new(Barrier::new(4));
    let threads: Vec<_> = orders
        .into_iter()
        .map(|order| {
            let (mut c, meta) = server.connect();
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

#[test]
fn bad_messages_and_dropped_connections_leave_the_others_served() {
    let (_, steps) = episode();
    let alone = in_process(&mut load_policy(), &steps, &[0, 1, 2]);
    let server = Server::start(&["--max-message-bytes", "1000000"]);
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

    // Oversized (over the 1,000,000-byte limit): that connection ends, with an error or a close.
    let (mut c, _) = server.connect();
    let reply = match c.send(vec![0u8; 1_500_000]) {
        Ok(()) => c.recv(),
        Err(e) => Reply::Closed(e.to_string()),
    };
    println!("oversized message: {reply:?}");
    match reply {
        Reply::Text(t) => assert!(t.contains("1000000"), "{t}"),
        Reply::Closed(why) => println!("oversized message: connection closed ({why})"),
        Reply::Binary(v) => panic!("an oversized message was answered: {v:?}"),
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
}
