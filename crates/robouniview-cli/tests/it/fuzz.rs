//! Fuzz-style robustness: a few thousand seeded cases of random bytes and random mutations of
//! the tiny weight file and episode (header bytes, tensor shapes, dtypes, offsets and names,
//! configuration values replaced by hostile ones, tokenizer and metadata edits, non-finite and
//! huge values, truncation) through everything a load and a step check on the host. No case may
//! panic, and none may take long (a hang fails the test). Every weight mutant that passes
//! `check_weights` must also load; a sample of them is loaded and stepped on the GPU, and so is
//! a sample of the episode mutants that parse.
use crate::common;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::{Duration, Instant};

use common::repo_path;
use robouniview::internals::gpu::{GpuContext, GpuOptions};
use robouniview::internals::weights::SafetensorsFile;
use robouniview::policy::{check_weights_file, Policy, PolicyOptions};
use robouniview_cli::episode::Episode;
use serde_json::{json, Value};

const CASES_RANDOM: usize = 600;
const CASES_WEIGHTS: usize = 1600;
const CASES_EPISODE: usize = 900;
/// Mutants of each kind that also run on the GPU.
const GPU_SAMPLE: usize = 10;
/// The longest any one case may take: a hang detector, not a benchmark (host-side cases take
/// milliseconds). A mutant whose configuration changes a shape compiles kernels of its own
/// (seconds each on lavapipe), and every test of the binary shares one device, whose queue runs
/// their submissions in order: a step can wait behind another test's long one (53 s seen).
const CASE_LIMIT: Duration = Duration::from_secs(120);

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn pick<'a, T>(&mut self, v: &'a [T]) -> &'a T {
        &v[self.below(v.len())]
    }
}

/// A safetensors file as its header (JSON) and data section.
#[derive(Clone)]
struct Parts {
    header: Value,
    data: Vec<u8>,
}

impl Parts {
    fn split(bytes: &[u8]) -> Self {
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        Self { header: serde_json::from_slice(&bytes[8..8 + n]).unwrap(), data: bytes[8 + n..].to_vec() }
    }
    fn join(&self) -> Vec<u8> {
        let h = self.header.to_string();
        let mut out = (h.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(h.as_bytes());
        out.extend_from_slice(&self.data);
        out
    }
    fn tensor_names(&self) -> Vec<String> {
        self.header.as_object().unwrap().keys().filter(|k| *k != "__metadata__").cloned().collect()
    }
    fn metadata(&mut self) -> &mut serde_json::Map<String, Value> {
        self.header["__metadata__"].as_object_mut().unwrap()
    }
}

/// Values a hostile configuration or header puts where a number belongs.
fn hostile_value(r: &mut Rng) -> Value {
    let v = [
        json!(0),
        json!(1),
        json!(-1),
        json!(2),
        json!(3),
        json!(7),
        json!(63),
        json!(64),
        json!(65),
        json!(1000),
        json!(3000),
        json!(65536),
        json!(1u64 << 31),
        json!(1u64 << 32),
        json!(1u64 << 53),
        json!(1u64 << 58),
        json!(u64::MAX),
        json!(1e300),
        json!(-1e300),
        json!(0.5),
        json!(1e-30),
        json!(-0.0),
        json!("x"),
        json!(null),
        json!([]),
        json!({}),
    ];
    r.pick(&v).clone()
}

/// Every path to a leaf of `v`.
fn leaves(v: &Value, at: Vec<Value>, out: &mut Vec<Vec<Value>>) {
    match v {
        Value::Object(m) => m.iter().for_each(|(k, x)| leaves(x, [at.clone(), vec![json!(k)]].concat(), out)),
        Value::Array(a) => a.iter().enumerate().for_each(|(i, x)| leaves(x, [at.clone(), vec![json!(i)]].concat(), out)),
        _ => out.push(at),
    }
}

fn at_path<'a>(v: &'a mut Value, path: &[Value]) -> &'a mut Value {
    path.iter().fold(v, |v, k| match k {
        Value::String(s) => &mut v[s.as_str()],
        Value::Number(n) => &mut v[n.as_u64().unwrap() as usize],
        _ => v,
    })
}

/// One random mutation of a valid file's bytes.
fn mutate(r: &mut Rng, original: &[u8], parts: &Parts) -> Vec<u8> {
    let mut p = parts.clone();
    let names = p.tensor_names();
    let name = r.pick(&names).clone();
    match r.below(12) {
        // Raw bytes: flips (mostly in the header), truncation, garbage appended.
        0 => {
            let mut b = original.to_vec();
            let header_end = 8 + (b.len() - p.data.len());
            for _ in 0..1 + r.below(4) {
                let i = if r.below(4) == 0 { r.below(b.len()) } else { r.below(header_end) };
                b[i] ^= 1 << r.below(8);
            }
            return b;
        }
        1 => return original[..r.below(original.len())].to_vec(),
        2 => {
            let mut b = original.to_vec();
            b.extend((0..1 + r.below(64)).map(|_| r.next() as u8));
            return b;
        }
        // Tensor entries: shapes (same size or not), dtypes, offsets, names, removal.
        3 => {
            let shape: Vec<u64> = p.header[&name]["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap()).collect();
            let numel: u64 = shape.iter().product();
            let new = match r.below(6) {
                0 => vec![],
                1 => vec![numel],
                2 => shape.iter().rev().copied().collect(),
                3 if numel.is_multiple_of(2) => vec![2, numel / 2],
                4 => vec![1 << 40, 1 << 40],
                _ => [shape.clone(), vec![1]].concat(),
            };
            p.header[&name]["shape"] = json!(new);
        }
        4 => p.header[&name]["dtype"] = json!(r.pick(&["F32", "F16", "BF16", "I32", "U32", "U8", "F64", "I64", "BOOL", "XYZ"])),
        5 => {
            let off = &mut p.header[&name]["data_offsets"];
            let i = r.below(2);
            off[i] = match r.below(3) {
                0 => json!(off[i].as_u64().unwrap() + 4),
                1 => json!(off[i].as_u64().unwrap().saturating_sub(4)),
                _ => hostile_value(r),
            };
        }
        6 => {
            let entry = p.header.as_object_mut().unwrap().remove(&name).unwrap();
            if r.below(2) == 0 {
                p.header[format!("{name}{}", r.pick(&["x", ".weight", "_", ""]))] = entry;
            }
        }
        // Values: NaN, infinities, huge finite values in an f32 tensor.
        7 => {
            let e = &p.header[&name];
            if e["dtype"] == "F32" {
                let (a, b) = (e["data_offsets"][0].as_u64().unwrap() as usize, e["data_offsets"][1].as_u64().unwrap() as usize);
                if b > a {
                    let v = *r.pick(&[f32::NAN, f32::INFINITY, -f32::INFINITY, 3e38, -3e37, 1e-45, 0.0]);
                    for _ in 0..1 + r.below(3) {
                        let i = a + r.below((b - a) / 4) * 4;
                        p.data[i..i + 4].copy_from_slice(&v.to_le_bytes());
                    }
                }
            }
        }
        // The configuration: a value replaced by a hostile one, a section dropped, an unknown
        // field, or no configuration at all.
        8..=10 => {
            let Some(text) = p.metadata().get("robouniview.config").and_then(Value::as_str).map(String::from) else {
                return p.join();
            };
            let mut cfg: Value = serde_json::from_str(&text).unwrap();
            match r.below(8) {
                0 => {
                    let sections: Vec<String> = cfg.as_object().unwrap().keys().cloned().collect();
                    cfg.as_object_mut().unwrap().remove(r.pick(&sections));
                }
                1 => cfg["policy"]["unknown_field"] = json!(1),
                2 => cfg = json!({}),
                _ => {
                    let mut paths = Vec::new();
                    leaves(&cfg, vec![], &mut paths);
                    for _ in 0..1 + r.below(2) {
                        let path = r.pick(&paths).clone();
                        *at_path(&mut cfg, &path) = hostile_value(r);
                    }
                }
            }
            let text = if r.below(20) == 0 { "not json".to_string() } else { cfg.to_string() };
            p.metadata().insert("robouniview.config".into(), json!(text));
        }
        // Other metadata: the format, the tokenizer.
        _ => {
            let md = p.metadata();
            match r.below(4) {
                0 => {
                    md.insert("robouniview.format".into(), json!(r.pick(&["weights", "episode", "fixture", "", "x"])));
                }
                1 => {
                    md.remove("robouniview.tokenizer");
                }
                2 => {
                    if let Some(t) = md.get("robouniview.tokenizer").and_then(Value::as_str) {
                        let cut = t.len() * r.below(100) / 100;
                        let cut = (0..=cut).rev().find(|&i| t.is_char_boundary(i)).unwrap_or(0);
                        let t = t[..cut].to_string();
                        md.insert("robouniview.tokenizer".into(), json!(t));
                    }
                }
                _ => {
                    if let Some(t) = md.get("robouniview.tokenizer").and_then(Value::as_str) {
                        let mut tok: Value = serde_json::from_str(t).unwrap();
                        tok["padding"] = json!({"strategy": "BatchLongest", "direction": "Left", "pad_to_multiple_of": 8,
                            "pad_id": 0, "pad_type_id": 0, "pad_token": "<|endoftext|>"});
                        md.insert("robouniview.tokenizer".into(), json!(tok.to_string()));
                    }
                }
            }
        }
    }
    p.join()
}

/// What a load checks on the host, and what a step checks before the GPU, for an episode.
fn host_checks_of_episode(f: SafetensorsFile, tokenizer: &mut robouniview::internals::tokenizer::PromptTokenizer) -> Option<Episode> {
    let ep = Episode::from_file(f).ok()?;
    let mut pre = robouniview::internals::model::config::ModelConfig::tiny().vision.preprocessor(2);
    for s in 0..ep.steps.min(21) {
        let Ok(st) = ep.step(s) else { continue };
        let Ok(obs) = st.observation() else { continue };
        for (cam, img, name) in [(obs.calib_static, &obs.rgb_static, "static"), (obs.calib_gripper, &obs.rgb_gripper, "gripper")] {
            let _ = cam.validate(name).and_then(|()| cam.check_image(name, img.width, img.height));
            if img.width * img.height <= 1 << 20 {
                let _ = robouniview::internals::model::reference_points::reference_points(&Default::default(), &[cam]);
            }
        }
        if obs.rgb_static.width * obs.rgb_static.height <= 1 << 20 && obs.rgb_gripper.width * obs.rgb_gripper.height <= 1 << 20 {
            let _ = pre.prepare(&[("static", &obs.rgb_static), ("gripper", &obs.rgb_gripper)]);
        }
        let _ = tokenizer.encode(&st.instruction);
    }
    Some(ep)
}

/// Every case; returns (cases, weight mutants that passed the checks, weight and episode mutants
/// run on the GPU) or the failures.
fn run_all() -> Result<(usize, usize, usize, usize), Vec<String>> {
    let mut r = Rng(0x005e_ed0f_f022);
    let mut failures = Vec::new();
    let mut cases = 0;
    let weights = std::fs::read(repo_path("tests/fixtures/policy_tiny.safetensors")).unwrap();
    let episode = std::fs::read(repo_path("tests/fixtures/episode_tiny.safetensors")).unwrap();
    let (wparts, eparts) = (Parts::split(&weights), Parts::split(&episode));
    let ctx = GpuContext::shared(&GpuOptions::default()).unwrap();
    let mut stepper = Policy::load_file_on(
        ctx.clone(),
        &SafetensorsFile::open(repo_path("tests/fixtures/policy_tiny.safetensors")).unwrap(),
        None,
        &PolicyOptions::default(),
    )
    .unwrap();
    let mut tokenizer =
        robouniview_cli::episode::tokenizer_of(&SafetensorsFile::open(repo_path("tests/fixtures/policy_tiny.safetensors")).unwrap())
            .unwrap();
    let good_episode = Episode::open(&repo_path("tests/fixtures/episode_tiny.safetensors")).unwrap();
    let good_step = good_episode.step(0).unwrap();
    let (mut passed, mut gpu_runs, mut episode_runs) = (0, 0, 0);

    let mut case = |what: String, f: &mut dyn FnMut() -> Result<(), String>| {
        cases += 1;
        let t = Instant::now();
        match catch_unwind(AssertUnwindSafe(&mut *f)) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => failures.push(format!("{what}: {e}")),
            Err(_) => failures.push(format!("{what}: panicked")),
        }
        if t.elapsed() > CASE_LIMIT {
            failures.push(format!("{what}: took {:?}", t.elapsed()));
        }
    };

    for i in 0..CASES_RANDOM {
        let len = r.below(4096);
        let mut bytes: Vec<u8> = (0..len).map(|_| r.next() as u8).collect();
        if len >= 8 && i % 2 == 0 {
            // A plausible header length and JSON-looking text.
            let n = r.below(len - 7) as u64;
            bytes[..8].copy_from_slice(&n.to_le_bytes());
            if len > 9 {
                bytes[8] = b'{';
            }
        }
        case(format!("random bytes #{i}"), &mut || {
            if let Ok(f) = SafetensorsFile::from_bytes("random", bytes.clone()) {
                let _ = check_weights_file(&f, None);
                let _ = host_checks_of_episode(f, &mut tokenizer);
            }
            Ok(())
        });
    }

    for i in 0..CASES_WEIGHTS {
        let bytes = mutate(&mut r, &weights, &wparts);
        let sample = r.below(12) == 0;
        case(format!("weight mutant #{i}"), &mut || {
            let Ok(f) = SafetensorsFile::from_bytes("weights", bytes.clone()) else { return Ok(()) };
            if check_weights_file(&f, None).is_err() {
                return Ok(());
            }
            passed += 1;
            if sample && gpu_runs < GPU_SAMPLE {
                gpu_runs += 1;
                // What check_weights accepts loads; its step is an action or an error.
                let mut p = Policy::load_file_on(ctx.clone(), &f, None, &PolicyOptions::default())
                    .map_err(|e| format!("passed check_weights but did not load: {e}"))?;
                let _ = p.step(&good_step.observation().map_err(|e| e.to_string())?);
            }
            Ok(())
        });
    }

    for i in 0..CASES_EPISODE {
        let bytes = mutate(&mut r, &episode, &eparts);
        let sample = r.below(20) == 0;
        case(format!("episode mutant #{i}"), &mut || {
            let Ok(f) = SafetensorsFile::from_bytes("episode", bytes.clone()) else { return Ok(()) };
            let Some(ep) = host_checks_of_episode(f, &mut tokenizer) else { return Ok(()) };
            if sample && episode_runs < GPU_SAMPLE {
                episode_runs += 1;
                stepper.reset();
                for s in 0..ep.steps.min(3) {
                    if let Ok(st) = ep.step(s) {
                        if let Ok(obs) = st.observation() {
                            let _ = stepper.step(&obs);
                        }
                    }
                }
            }
            Ok(())
        });
    }
    if failures.is_empty() {
        Ok((cases, passed, gpu_runs, episode_runs))
    } else {
        Err(failures)
    }
}

#[test]
fn random_files_and_mutations_never_panic_or_hang() {
    // Panics are caught per case; quiet their messages so the report is readable.
    std::panic::set_hook(Box::new(|_| {}));
    let (tx, rx) = std::sync::mpsc::channel();
    let start = Instant::now();
    std::thread::spawn(move || {
        let _ = tx.send(run_all());
    });
    let result = rx.recv_timeout(Duration::from_secs(600)).expect("the fuzz cases hung");
    let _ = std::panic::take_hook();
    match result {
        Ok((cases, passed, weights, episodes)) => {
            let secs = start.elapsed().as_secs_f64();
            println!("{cases} cases in {secs:.1} s; {passed} weight mutants passed check_weights; on the GPU {weights} weight and {episodes} episode mutants");
            assert!(cases >= CASES_RANDOM + CASES_WEIGHTS + CASES_EPISODE);
            assert!(weights == GPU_SAMPLE && episodes == GPU_SAMPLE, "too few mutants ran on the GPU ({weights}, {episodes})");
        }
        Err(failures) => panic!("{} cases failed:\n{}", failures.len(), failures.join("\n")),
    }
}
