//! `robouniview load-test`: N WebSocket clients against a running `robouniview serve`, each a
//! robot stepping synthetic observations (CALVIN's cameras) as fast as its replies come back.
//! Reports the server's throughput, each request's round-trip latency, and the batch sizes and
//! step times the server reported in `server_timing`.

use std::net::TcpStream;
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

use rmpv::Value;
use robouniview::camera::Camera;
use robouniview::error::{Error, Result};
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

use crate::bench::percentiles;
use crate::serve::protocol::{encode, map, ndarray_f32};
use crate::synthetic::synthetic_image;

#[derive(Debug, Clone, Default)]
pub struct LoadReport {
    pub clients: usize,
    pub steps: usize,
    pub wall_s: f64,
    pub round_trip_ms: Vec<f64>,
    pub infer_ms: Vec<f64>,
    pub batch_sizes: Vec<f64>,
}

fn failed(message: String) -> Error {
    Error::BadInput { what: "load-test".into(), message }
}

fn get<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    v.as_map()?.iter().find(|(k, _)| k.as_str() == Some(key)).map(|(_, v)| v)
}

fn uint8_image(w: usize, h: usize, seed: usize) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(synthetic_image(w, h, seed))),
        (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
        (Value::Binary(b"shape".to_vec()), Value::Array(vec![Value::from(h as u64), Value::from(w as u64), Value::from(3u64)])),
    ])
}

fn calibration(c: &Camera) -> Value {
    let flat = |m: &[f64]| Value::Array(m.iter().map(|&x| Value::from(x)).collect());
    map(vec![
        ("extrinsic", Value::Array(c.extrinsic.iter().map(|r| flat(r)).collect())),
        ("intrinsic", Value::Array(c.intrinsic.iter().map(|r| flat(r)).collect())),
        ("width", Value::from(c.width as u64)),
        ("height", Value::from(c.height as u64)),
    ])
}

/// One client's request bytes (its own images), with or without the reset flag.
fn request(seed: usize, reset: bool) -> Vec<u8> {
    let (cs, cg) = (Camera::calvin_static(), Camera::example_gripper());
    let mut robot_obs = [0.1f32; 15];
    robot_obs[14] = 1.0;
    encode(&map(vec![
        ("rgb_static", uint8_image(cs.width, cs.height, seed)),
        ("rgb_gripper", uint8_image(cg.width, cg.height, seed + 1)),
        ("calib_static", calibration(&cs)),
        ("calib_gripper", calibration(&cg)),
        ("robot_obs", ndarray_f32(&robot_obs, &[15])),
        ("instruction", Value::from("push the pink block to the left")),
        ("reset", Value::Boolean(reset)),
    ]))
}

type Socket = WebSocket<MaybeTlsStream<TcpStream>>;

fn read_binary(ws: &mut Socket) -> Result<Value> {
    loop {
        match ws.read().map_err(|e| failed(format!("reading a reply: {e}")))? {
            Message::Binary(b) => return rmpv::decode::read_value(&mut &b[..]).map_err(|e| failed(format!("a reply is not msgpack: {e}"))),
            Message::Text(t) => return Err(failed(format!("the server refused a request: {t}"))),
            Message::Close(c) => return Err(failed(format!("the server closed the connection: {c:?}"))),
            _ => continue,
        }
    }
}

/// `clients` connections to `ws://host:port`, `steps` requests each (the first with `reset`).
pub fn load_test(host: &str, port: u16, clients: usize, steps: usize, timeout: Duration) -> Result<LoadReport> {
    if clients == 0 || steps == 0 {
        return Err(failed("needs at least one client and one step".into()));
    }
    let url = format!("ws://{host}:{port}");
    let mut sockets = Vec::with_capacity(clients);
    for c in 0..clients {
        let (mut ws, _) = tungstenite::connect(&url).map_err(|e| failed(format!("client {c}: connecting to {url}: {e}")))?;
        if let MaybeTlsStream::Plain(s) = ws.get_mut() {
            let _ = s.set_read_timeout(Some(timeout));
        }
        read_binary(&mut ws)?; // the metadata frame
        sockets.push(ws);
    }
    let barrier = Arc::new(Barrier::new(clients + 1));
    let threads: Vec<_> = sockets
        .into_iter()
        .enumerate()
        .map(|(c, mut ws)| {
            let barrier = barrier.clone();
            std::thread::spawn(move || -> Result<Vec<(f64, f64, f64)>> {
                let (first, rest) = (request(2 * c, true), request(2 * c, false));
                barrier.wait();
                let mut out = Vec::with_capacity(steps);
                for s in 0..steps {
                    let t = Instant::now();
                    let bytes = if s == 0 { first.clone() } else { rest.clone() };
                    ws.send(Message::Binary(bytes.into())).map_err(|e| failed(format!("client {c}: sending: {e}")))?;
                    let reply = read_binary(&mut ws)?;
                    let rtt = t.elapsed().as_secs_f64() * 1e3;
                    let timing = get(&reply, "server_timing");
                    let num = |k: &str| timing.and_then(|t| get(t, k)).and_then(Value::as_f64).unwrap_or(f64::NAN);
                    out.push((rtt, num("infer_ms"), num("batch_size")));
                }
                let _ = ws.close(None);
                Ok(out)
            })
        })
        .collect();
    barrier.wait();
    let start = Instant::now();
    let mut report = LoadReport { clients, steps, ..Default::default() };
    for t in threads {
        let samples = t.join().map_err(|_| failed("a client thread panicked".into()))??;
        for (rtt, infer, batch) in samples {
            report.round_trip_ms.push(rtt);
            report.infer_ms.push(infer);
            report.batch_sizes.push(batch);
        }
    }
    report.wall_s = start.elapsed().as_secs_f64();
    Ok(report)
}

impl LoadReport {
    pub fn to_text(&self) -> String {
        let (rtt50, rtt90) = percentiles(&self.round_trip_ms);
        let (inf50, inf90) = percentiles(&self.infer_ms);
        let mean_batch = self.batch_sizes.iter().sum::<f64>() / self.batch_sizes.len().max(1) as f64;
        let max_batch = self.batch_sizes.iter().copied().fold(0.0, f64::max);
        format!(
            "{} clients x {} steps in {:.2} s: {:.2} steps/s\nround trip ms: median {rtt50:.2}, p90 {rtt90:.2}\nserver step (infer_ms): median {inf50:.2}, p90 {inf90:.2}\nbatch size: mean {mean_batch:.2}, max {max_batch:.0}\n",
            self.clients,
            self.steps,
            self.wall_s,
            (self.clients * self.steps) as f64 / self.wall_s.max(1e-9),
        )
    }

    pub fn to_json(&self) -> String {
        let (rtt50, rtt90) = percentiles(&self.round_trip_ms);
        let (inf50, inf90) = percentiles(&self.infer_ms);
        serde_json::json!({
            "clients": self.clients,
            "steps_per_client": self.steps,
            "wall_s": self.wall_s,
            "steps_per_s": (self.clients * self.steps) as f64 / self.wall_s.max(1e-9),
            "round_trip_median_ms": rtt50,
            "round_trip_p90_ms": rtt90,
            "infer_median_ms": inf50,
            "infer_p90_ms": inf90,
            "batch_size_mean": self.batch_sizes.iter().sum::<f64>() / self.batch_sizes.len().max(1) as f64,
        })
        .to_string()
    }
}
