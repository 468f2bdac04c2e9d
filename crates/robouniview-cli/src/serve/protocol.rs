//! The server's messages (docs/server.md): msgpack maps over binary WebSocket frames, numpy
//! arrays in openpi's msgpack-numpy form (a map `{"__ndarray__": true, "data": <bin>, "dtype":
//! "<f4", "shape": [..]}`, its keys as msgpack bin as openpi's packer writes them; str keys are
//! accepted too). Errors are text frames holding a JSON object `{"error": ..., "field": ...}`:
//! openpi's client raises on any text frame, so it sees them as errors.

use rmpv::Value;
use robouniview::camera::Camera;
use robouniview::policy::{Action, Observation, ROBOT_OBS_LEN};
use robouniview::preprocess::RgbImage;

/// The protocol's name and version, in the metadata frame.
pub const PROTOCOL: &str = "robouniview-ws/1";

/// The observation's fields (all required in a step request).
pub const OBSERVATION_KEYS: [&str; 6] = ["rgb_static", "rgb_gripper", "calib_static", "calib_gripper", "robot_obs", "instruction"];

/// Nesting a request may have (an observation nests 3 deep: request, calibration, matrix rows).
const MAX_DEPTH: usize = 16;

/// Why a request was refused: the field it names (None for the message as a whole) and why.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldError {
    pub field: Option<String>,
    pub message: String,
}

impl FieldError {
    pub fn new(field: &str, message: impl Into<String>) -> Self {
        Self { field: Some(field.to_string()), message: message.into() }
    }

    pub fn message(message: impl Into<String>) -> Self {
        Self { field: None, message: message.into() }
    }

    /// The error frame's text: `{"error": "field `x`: ...", "field": "x"}`.
    pub fn to_text(&self) -> String {
        let error = match &self.field {
            Some(f) => format!("field `{f}`: {}", self.message),
            None => self.message.clone(),
        };
        serde_json::json!({ "error": error, "field": self.field }).to_string()
    }

    /// A step's runtime error, with the field its input names where one does.
    pub fn from_step(e: &robouniview::Error) -> Self {
        let field = match e {
            robouniview::Error::BadInput { what, .. } => field_of(what),
            _ => None,
        };
        Self { field: field.map(str::to_string), message: e.to_string() }
    }
}

/// The request field a runtime input name (`Error::BadInput::what`) refers to.
fn field_of(what: &str) -> Option<&'static str> {
    let role = |static_field, gripper_field| if what.starts_with("static") { Some(static_field) } else { Some(gripper_field) };
    if what.contains("camera image") {
        role("rgb_static", "rgb_gripper")
    } else if what.contains("camera") {
        role("calib_static", "calib_gripper")
    } else if what == "robot state" {
        Some("robot_obs")
    } else if what == "prompt" || what.contains("instruction") {
        Some("instruction")
    } else {
        None
    }
}

/// An RGB image as the policy takes it: width, height, row-major RGB bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

/// One step's input, owned (decoded off the policy's thread).
#[derive(Debug, Clone)]
pub struct OwnedObservation {
    pub rgb_static: Image,
    pub rgb_gripper: Image,
    pub calib_static: Camera,
    pub calib_gripper: Camera,
    pub robot_obs: Vec<f32>,
    pub instruction: String,
}

impl OwnedObservation {
    /// The policy's input, borrowing these buffers.
    pub fn observation(&self) -> robouniview::Result<Observation<'_>> {
        let (s, g) = (&self.rgb_static, &self.rgb_gripper);
        Ok(Observation {
            rgb_static: RgbImage::new("static camera image", s.width, s.height, &s.data)?,
            rgb_gripper: RgbImage::new("gripper camera image", g.width, g.height, &g.data)?,
            calib_static: &self.calib_static,
            calib_gripper: &self.calib_gripper,
            robot_obs: &self.robot_obs,
            instruction: &self.instruction,
        })
    }
}

/// A step request: the observation, whether to reset the robot's history first, and the keys
/// that were not understood (reported back as warnings).
#[derive(Debug, Clone)]
pub struct StepRequest {
    pub obs: OwnedObservation,
    pub reset: bool,
    pub ignored: Vec<String>,
}

#[derive(Debug, Clone)]
pub enum Request {
    /// `{"reset": true}` alone: clear this connection's history.
    Reset,
    Step(Box<StepRequest>),
}

/// A msgpack key or string as text: str, or bin holding UTF-8 (openpi writes its keys as bin).
fn text(v: &Value) -> Option<&str> {
    match v {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

/// A map's entries by text key; an error naming `field` for another value or a repeated key.
fn entries(field: &str, v: Value) -> Result<Vec<(String, Value)>, FieldError> {
    let Value::Map(m) = v else { return Err(FieldError::new(field, format!("expected a map, got {}", kind(&v)))) };
    let mut out: Vec<(String, Value)> = Vec::with_capacity(m.len());
    for (k, v) in m {
        let Some(key) = text(&k).map(str::to_string) else {
            return Err(FieldError::new(field, format!("has a key that is not a string ({})", kind(&k))));
        };
        if out.iter().any(|(o, _)| *o == key) {
            return Err(FieldError::new(field, format!("has the key `{key}` twice")));
        }
        out.push((key, v));
    }
    Ok(out)
}

fn take(m: &mut Vec<(String, Value)>, key: &str) -> Option<Value> {
    let i = m.iter().position(|(k, _)| k == key)?;
    Some(m.remove(i).1)
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "a boolean",
        Value::Integer(_) => "an integer",
        Value::F32(_) | Value::F64(_) => "a float",
        Value::String(_) => "a string",
        Value::Binary(_) => "bytes",
        Value::Array(_) => "an array",
        Value::Map(m) if m.iter().any(|(k, _)| text(k) == Some("__ndarray__")) => "a numpy array",
        Value::Map(_) => "a map",
        Value::Ext(..) => "an extension value",
    }
}

/// A numpy array of msgpack-numpy: dtype string, shape, raw bytes.
struct NdArray {
    dtype: String,
    shape: Vec<usize>,
    data: Vec<u8>,
}

/// `v` as a msgpack-numpy array, `None` when it is not one.
fn ndarray(field: &str, v: &mut Value) -> Result<Option<NdArray>, FieldError> {
    let Value::Map(m) = v else { return Ok(None) };
    if !m.iter().any(|(k, _)| text(k) == Some("__ndarray__")) {
        return Ok(None);
    }
    let mut m = entries(field, Value::Map(std::mem::take(m)))?;
    let dtype = match take(&mut m, "dtype") {
        Some(d) => text(&d).map(str::to_string).ok_or_else(|| FieldError::new(field, "numpy array's `dtype` is not a string"))?,
        None => return Err(FieldError::new(field, "numpy array has no `dtype`")),
    };
    let shape = match take(&mut m, "shape") {
        Some(Value::Array(dims)) => dims
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| FieldError::new(field, "numpy array's `shape` holds a value that is not a size"))?,
        _ => return Err(FieldError::new(field, "numpy array has no `shape` array")),
    };
    let data = match take(&mut m, "data") {
        Some(Value::Binary(b)) => b,
        _ => return Err(FieldError::new(field, "numpy array has no `data` bytes")),
    };
    let item = match itemsize(&dtype) {
        Some(n) => n,
        None => return Err(FieldError::new(field, format!("numpy dtype `{dtype}` is not supported (uint8, float32, float64)"))),
    };
    let want = shape.iter().try_fold(item, |n, &d| n.checked_mul(d));
    if want != Some(data.len()) {
        return Err(FieldError::new(field, format!("numpy array of shape {shape:?} and dtype {dtype} has {} data bytes", data.len())));
    }
    Ok(Some(NdArray { dtype, shape, data }))
}

/// Bytes per element of the little-endian dtypes understood here.
fn itemsize(dtype: &str) -> Option<usize> {
    match dtype {
        "|u1" | "<u1" | "u1" => Some(1),
        "<f4" => Some(4),
        "<f8" => Some(8),
        _ => None,
    }
}

/// An image: a uint8 numpy array `[H, W, 3]`.
fn image(field: &str, mut v: Value) -> Result<Image, FieldError> {
    let Some(a) = ndarray(field, &mut v)? else {
        return Err(FieldError::new(field, format!("expected a uint8 numpy array [H, W, 3], got {}", kind(&v))));
    };
    if !matches!(a.dtype.as_str(), "|u1" | "<u1" | "u1") {
        return Err(FieldError::new(field, format!("expected dtype uint8 (|u1), got {}", a.dtype)));
    }
    match a.shape[..] {
        [h, w, 3] => Ok(Image { width: w, height: h, data: a.data }),
        _ => Err(FieldError::new(field, format!("expected shape [H, W, 3], got {:?}", a.shape))),
    }
}

/// One number: an integer, a float, or a numpy scalar (`__npgeneric__`).
fn number(field: &str, v: &Value) -> Result<f64, FieldError> {
    match v {
        Value::Integer(i) => i.as_f64().ok_or_else(|| FieldError::new(field, "integer out of range")),
        Value::F32(x) => Ok(*x as f64),
        Value::F64(x) => Ok(*x),
        Value::Map(m) if m.iter().any(|(k, _)| text(k) == Some("__npgeneric__")) => match m.iter().find(|(k, _)| text(k) == Some("data")) {
            Some((_, d)) if !matches!(d, Value::Map(_)) => number(field, d),
            _ => Err(FieldError::new(field, "numpy scalar has no numeric `data`")),
        },
        other => Err(FieldError::new(field, format!("expected a number, got {}", kind(other)))),
    }
}

/// Floats of a given shape: a float32/float64 numpy array, or nested arrays of numbers.
fn floats(field: &str, mut v: Value, shape: &[usize]) -> Result<Vec<f64>, FieldError> {
    let (got_shape, values) = match ndarray(field, &mut v)? {
        Some(a) => {
            let values: Vec<f64> = match a.dtype.as_str() {
                "<f4" => a.data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64).collect(),
                "<f8" => a.data.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect(),
                d => return Err(FieldError::new(field, format!("expected dtype float32 or float64, got {d}"))),
            };
            (a.shape, values)
        }
        None => {
            let mut values = Vec::new();
            let got_shape = nested(field, &v, &mut values, 0)?;
            (got_shape, values)
        }
    };
    // A vector may come as any array of the right element count ([15] or [1, 15]).
    let count: usize = shape.iter().product();
    let fits = if shape.len() == 1 { values.len() == count } else { got_shape == shape };
    if !fits {
        return Err(FieldError::new(field, format!("expected shape {shape:?}, got {got_shape:?}")));
    }
    if let Some(i) = values.iter().position(|x| !x.is_finite()) {
        return Err(FieldError::new(field, format!("value {i} is {}", values[i])));
    }
    Ok(values)
}

/// Nested arrays of numbers into `out`; returns their shape (rectangular, or an error).
fn nested(field: &str, v: &Value, out: &mut Vec<f64>, depth: usize) -> Result<Vec<usize>, FieldError> {
    match v {
        Value::Array(items) if depth < 4 => {
            let mut inner: Option<Vec<usize>> = None;
            for it in items {
                let s = nested(field, it, out, depth + 1)?;
                if inner.as_ref().is_some_and(|i| *i != s) {
                    return Err(FieldError::new(field, "nested arrays of different lengths"));
                }
                inner = Some(s);
            }
            let mut shape = vec![items.len()];
            shape.extend(inner.unwrap_or_default());
            Ok(shape)
        }
        other => {
            out.push(number(field, other)?);
            Ok(Vec::new())
        }
    }
}

fn size(field: &str, v: &Value) -> Result<usize, FieldError> {
    let x = number(field, v)?;
    if x.fract() != 0.0 || !(1.0..=1e9).contains(&x) {
        return Err(FieldError::new(field, format!("expected a positive whole number of pixels, got {x}")));
    }
    Ok(x as usize)
}

/// A calibration: `{"extrinsic": [4, 4], "intrinsic": [3, 3], "width": W, "height": H}`.
fn camera(field: &str, v: Value) -> Result<Camera, FieldError> {
    let mut m = entries(field, v)?;
    let mut get = |k: &str| take(&mut m, k).ok_or_else(|| FieldError::new(&format!("{field}.{k}"), "is missing"));
    let (e, k, w, h) = (get("extrinsic")?, get("intrinsic")?, get("width")?, get("height")?);
    let e = floats(&format!("{field}.extrinsic"), e, &[4, 4])?;
    let k = floats(&format!("{field}.intrinsic"), k, &[3, 3])?;
    let mut cam = Camera {
        extrinsic: [[0.0; 4]; 4],
        intrinsic: [[0.0; 3]; 3],
        width: size(&format!("{field}.width"), &w)?,
        height: size(&format!("{field}.height"), &h)?,
    };
    for r in 0..4 {
        cam.extrinsic[r].copy_from_slice(&e[r * 4..r * 4 + 4]);
    }
    for r in 0..3 {
        cam.intrinsic[r].copy_from_slice(&k[r * 3..r * 3 + 3]);
    }
    Ok(cam)
}

/// Decode one request frame.
pub fn decode_request(bytes: &[u8]) -> Result<Request, FieldError> {
    let mut rd = bytes;
    let v = rmpv::decode::read_value_with_max_depth(&mut rd, MAX_DEPTH)
        .map_err(|e| FieldError::message(format!("the message is not msgpack: {e}")))?;
    if !rd.is_empty() {
        return Err(FieldError::message(format!("{} bytes after the msgpack value", rd.len())));
    }
    if !matches!(v, Value::Map(_)) {
        return Err(FieldError::message(format!("expected a msgpack map, got {}", kind(&v))));
    }
    let mut m = entries("request", v)?;
    let reset = match take(&mut m, "reset") {
        None | Some(Value::Nil) => false,
        Some(Value::Boolean(b)) => b,
        Some(other) => return Err(FieldError::new("reset", format!("expected a boolean, got {}", kind(&other)))),
    };
    if m.is_empty() {
        if reset {
            return Ok(Request::Reset);
        }
        return Err(FieldError::message(format!(
            "an empty request: send an observation ({}) or {{\"reset\": true}}",
            OBSERVATION_KEYS.join(", ")
        )));
    }
    let mut get = |k: &str| take(&mut m, k).ok_or_else(|| FieldError::new(k, "is missing"));
    let rgb_static = image("rgb_static", get("rgb_static")?)?;
    let rgb_gripper = image("rgb_gripper", get("rgb_gripper")?)?;
    let calib_static = camera("calib_static", get("calib_static")?)?;
    let calib_gripper = camera("calib_gripper", get("calib_gripper")?)?;
    let robot_obs: Vec<f32> = floats("robot_obs", get("robot_obs")?, &[ROBOT_OBS_LEN])?.into_iter().map(|x| x as f32).collect();
    let instruction = match get("instruction")? {
        Value::String(s) => s.into_str().ok_or_else(|| FieldError::new("instruction", "is not valid UTF-8"))?,
        other => return Err(FieldError::new("instruction", format!("expected a string, got {}", kind(&other)))),
    };
    let ignored = m.into_iter().map(|(k, _)| k).collect();
    let obs = OwnedObservation { rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction };
    Ok(Request::Step(Box::new(StepRequest { obs, reset, ignored })))
}

/// A float32 numpy array in msgpack-numpy form, keys as bin (what openpi's unpacker looks for).
pub fn ndarray_f32(values: &[f32], shape: &[usize]) -> Value {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
        (Value::Binary(b"shape".to_vec()), Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect())),
    ])
}

/// A map with string keys.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect())
}

pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

/// What the server measured for one request, in milliseconds (`server_timing`).
#[derive(Debug, Clone, Copy, Default)]
pub struct ServerTiming {
    /// From the request's arrival at the policy's queue to the start of its batch.
    pub queue_ms: f64,
    /// This robot's step.
    pub infer_ms: f64,
    /// The whole batch it ran in.
    pub batch_ms: f64,
    pub batch_size: usize,
    /// The previous request's time from its frame's arrival to its reply's send (openpi's key).
    pub prev_total_ms: Option<f64>,
}

impl ServerTiming {
    pub fn value(&self) -> Value {
        let mut m = vec![
            ("queue_ms", Value::from(self.queue_ms)),
            ("infer_ms", Value::from(self.infer_ms)),
            ("batch_ms", Value::from(self.batch_ms)),
            ("batch_size", Value::from(self.batch_size as u64)),
        ];
        if let Some(t) = self.prev_total_ms {
            m.push(("prev_total_ms", Value::from(t)));
        }
        map(m)
    }
}

/// A step's reply: `actions` (float32 `[7]`: arm 6, gripper +1 / -1), `gripper_prob`, `warnings`,
/// `robot_steps` (this robot's steps since its reset), `server_timing`.
pub fn step_reply(a: &Action, ignored: &[String], robot_steps: usize, timing: &ServerTiming) -> Vec<u8> {
    let mut warnings: Vec<Value> = a.warnings.iter().map(|w| Value::from(w.as_str())).collect();
    warnings.extend(ignored.iter().map(|k| Value::from(format!("ignored unknown field `{k}`"))));
    encode(&map(vec![
        ("actions", ndarray_f32(&a.as_array(), &[7])),
        ("gripper_prob", Value::from(a.gripper_prob as f64)),
        ("warnings", Value::Array(warnings)),
        ("robot_steps", Value::from(robot_steps as u64)),
        ("server_timing", timing.value()),
    ]))
}

/// The reply to `{"reset": true}`.
pub fn reset_reply(timing: &ServerTiming) -> Vec<u8> {
    encode(&map(vec![("reset", Value::Boolean(true)), ("robot_steps", Value::from(0u64)), ("server_timing", timing.value())]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nd_u8(shape: &[usize], data: Vec<u8>) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
            (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
            (Value::Binary(b"shape".to_vec()), Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect())),
        ])
    }

    fn calib() -> Value {
        let eye: Vec<Value> = (0..4).map(|r| Value::Array((0..4).map(|c| Value::from(if r == c { 1.0 } else { 0.0 })).collect())).collect();
        map(vec![
            ("extrinsic", Value::Array(eye)),
            ("intrinsic", ndarray_f32(&[10., 0., 1., 0., 10., 1., 0., 0., 1.], &[3, 3])),
            ("width", Value::from(2u64)),
            ("height", Value::from(2u64)),
        ])
    }

    fn request(extra: Vec<(&str, Value)>) -> Vec<u8> {
        let mut m = vec![
            ("rgb_static", nd_u8(&[2, 2, 3], vec![7; 12])),
            ("rgb_gripper", nd_u8(&[2, 2, 3], vec![9; 12])),
            ("calib_static", calib()),
            ("calib_gripper", calib()),
            ("robot_obs", ndarray_f32(&[0.5; 15], &[15])),
            ("instruction", Value::from("open the drawer")),
        ];
        for (k, v) in extra {
            m.retain(|(o, _)| *o != k);
            m.push((k, v));
        }
        encode(&map(m))
    }

    #[test]
    fn decodes_an_openpi_style_observation() {
        let Request::Step(s) = decode_request(&request(vec![("extra", Value::from(1u64))])).unwrap() else { panic!("a step") };
        assert_eq!(s.obs.rgb_static, Image { width: 2, height: 2, data: vec![7; 12] });
        assert_eq!(s.obs.calib_static.extrinsic[2], [0.0, 0.0, 1.0, 0.0]);
        assert_eq!(s.obs.calib_gripper.intrinsic[0], [10.0, 0.0, 1.0]);
        assert_eq!(s.obs.robot_obs, vec![0.5; 15]);
        assert_eq!((s.reset, s.ignored.clone()), (false, vec!["extra".to_string()]));
    }

    #[test]
    fn bad_fields_are_named() {
        let cases: Vec<(Vec<(&str, Value)>, &str)> = vec![
            (vec![("rgb_static", nd_u8(&[2, 2, 4], vec![0; 16]))], "rgb_static"),
            (vec![("rgb_gripper", nd_u8(&[2, 2, 3], vec![0; 5]))], "rgb_gripper"),
            (vec![("robot_obs", ndarray_f32(&[0.0; 7], &[7]))], "robot_obs"),
            (vec![("robot_obs", ndarray_f32(&[f32::NAN; 15], &[15]))], "robot_obs"),
            (vec![("instruction", Value::from(3u64))], "instruction"),
            (vec![("calib_static", map(vec![("width", Value::from(2u64))]))], "calib_static.extrinsic"),
            (vec![("reset", Value::from("yes"))], "reset"),
        ];
        for (extra, field) in cases {
            let e = decode_request(&request(extra)).unwrap_err();
            assert_eq!(e.field.as_deref(), Some(field), "{e:?}");
            assert!(e.to_text().contains(field));
        }
        let e = decode_request(&[0xc1]).unwrap_err();
        assert_eq!(e.field, None);
        assert!(matches!(decode_request(&encode(&map(vec![("reset", Value::Boolean(true))]))), Ok(Request::Reset)));
    }

    #[test]
    fn replies_carry_numpy_actions() {
        let a = Action { arm: [0.1; 6], gripper: -1.0, gripper_prob: 0.25, warnings: vec![], latency_ms: 1.0 };
        let bytes = step_reply(&a, &[], 3, &ServerTiming::default());
        let v = rmpv::decode::read_value(&mut &bytes[..]).unwrap();
        let mut m = entries("reply", v).unwrap();
        let mut actions = take(&mut m, "actions").unwrap();
        let nd = ndarray("actions", &mut actions).unwrap().unwrap();
        assert_eq!((nd.dtype.as_str(), nd.shape), ("<f4", vec![7]));
        assert_eq!(f32::from_le_bytes(nd.data[24..28].try_into().unwrap()), -1.0);
        assert!(take(&mut m, "server_timing").is_some());
    }
}
