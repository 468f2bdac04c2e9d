//! Weight sources: a memory-mapped safetensors file read by the authors' tensor names, or a
//! seeded synthetic initializer that builds paper-size weights without a file (benchmarks).
//!
//! A source knows nothing about the model: the stages say which tensors they read (name, shape,
//! synthetic initialisation) where they read them (`model::loader`), and
//! [`WeightSource::validate`] checks that whole list at once (present, shape, dtype, finite),
//! reporting every problem, before anything is uploaded.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, Metadata};

use crate::error::{Error, Result};

/// A tensor a model reads, and how its synthetic values should look.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub init: Init,
}

/// Synthetic initialisation kinds (values of a realistic scale, so activations stay finite).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// Uniform with the variance of N(0, 1/fan_in): weights of a Linear/conv.
    FanIn(usize),
    /// 1 + small noise: LayerNorm gains.
    One,
    /// Small noise: biases.
    Small,
    /// Uniform of the given standard deviation: embeddings.
    Std(f32),
}

impl TensorSpec {
    pub fn new(name: impl Into<String>, shape: &[usize], init: Init) -> Self {
        Self { name: name.into(), shape: shape.to_vec(), init }
    }

    /// Elements (saturating: shapes come from bounded configurations, but never wrap).
    pub fn numel(&self) -> usize {
        self.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)).unwrap_or(usize::MAX)
    }
}

pub trait WeightSource {
    /// A human-readable description (file path or "synthetic seed N").
    fn describe(&self) -> String;
    /// The tensor as f32 in its stored (PyTorch) layout; `spec.shape` must match.
    fn load(&self, spec: &TensorSpec) -> Result<Vec<f32>>;
    /// Check every spec at once, before any upload.
    fn validate(&self, specs: &[TensorSpec]) -> Result<()>;
    /// The tensor's values in place, where the source holds them as f32 in memory (a mapped
    /// file's little-endian f32 at an aligned address): the loader then reads them without a copy.
    /// `None`: [`WeightSource::load`] it.
    fn f32_values(&self, _spec: &TensorSpec) -> Option<&[f32]> {
        None
    }
    /// The tensor has been uploaded (or copied to the host): its source pages may be dropped.
    fn release(&self, _spec: &TensorSpec) {}
    /// Every tensor name the source holds (a file; synthetic weights hold none until asked).
    fn names(&self) -> Vec<String> {
        Vec::new()
    }
    /// Total bytes of the specs' tensors as stored (for progress reports).
    fn bytes(&self, specs: &[TensorSpec]) -> u64 {
        specs.iter().map(|s| (s.numel() as u64).saturating_mul(4)).fold(0, u64::saturating_add)
    }
}

/// A memory-mapped `.safetensors` file (or one held in memory, [`SafetensorsFile::from_bytes`]).
pub struct SafetensorsFile {
    path: String,
    mmap: Bytes,
    data_start: usize,
    meta: Metadata,
}

/// The file's bytes: mapped from disk, or owned.
enum Bytes {
    Mapped(memmap2::Mmap),
    Owned(Vec<u8>),
}

impl std::ops::Deref for Bytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            Bytes::Mapped(m) => m,
            Bytes::Owned(v) => v,
        }
    }
}

fn dtype_name(d: Dtype) -> String {
    format!("{d:?}")
}

impl SafetensorsFile {
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let p = path.as_ref();
        let path = p.display().to_string();
        let file = std::fs::File::open(p).map_err(|source| Error::Io { path: path.clone(), source })?;
        // SAFETY: the file is mapped read-only; a file truncated by another process while mapped
        // is outside what any reader can defend against.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|source| Error::Io { path: path.clone(), source })?;
        Self::parse(path, Bytes::Mapped(mmap))
    }

    /// A file's bytes held in memory (`name` names it in errors): what tests and fuzzing check
    /// without writing files.
    pub fn from_bytes(name: &str, bytes: Vec<u8>) -> Result<Self> {
        Self::parse(name.to_string(), Bytes::Owned(bytes))
    }

    fn parse(path: String, mmap: Bytes) -> Result<Self> {
        let (n, meta) = safetensors::SafeTensors::read_metadata(&mmap)
            .map_err(|e| Error::Format { path: path.clone(), message: format!("not a valid safetensors file: {e}") })?;
        let data_start = n.checked_add(8).ok_or_else(|| Error::Format { path: path.clone(), message: "header too large".into() })?;
        Ok(Self { path, mmap, data_start, meta })
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    pub fn metadata(&self) -> HashMap<String, String> {
        self.meta.metadata().clone().unwrap_or_default()
    }

    pub fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = self.meta.tensors().into_keys().collect();
        v.sort();
        v
    }

    pub fn contains(&self, name: &str) -> bool {
        self.meta.info(name).is_some()
    }

    /// Raw bytes, dtype and shape of a tensor.
    pub fn raw(&self, name: &str) -> Result<(Dtype, Vec<usize>, &[u8])> {
        let info = self.meta.info(name).ok_or_else(|| Error::MissingTensor { name: name.to_string() })?;
        let (a, b) = info.data_offsets;
        let range = self.data_start.checked_add(a).zip(self.data_start.checked_add(b));
        let bytes = range
            .and_then(|(a, b)| self.mmap.get(a..b))
            .ok_or_else(|| Error::Format { path: self.path.clone(), message: format!("tensor `{name}` lies outside the file") })?;
        Ok((info.dtype, info.shape.clone(), bytes))
    }

    /// A tensor as f32 (f16 and bf16 are widened), any shape.
    pub fn f32_any(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
        let (dtype, shape, bytes) = self.raw(name)?;
        let v = match dtype {
            Dtype::F32 => bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
            Dtype::F16 => bytes.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
            Dtype::BF16 => bytes.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
            other => return Err(Error::TensorDtype { name: name.into(), expected: "F32, F16 or BF16".into(), found: dtype_name(other) }),
        };
        Ok((shape, v))
    }

    /// An f64 tensor (calibrations and reference points in fixtures).
    pub fn f64_any(&self, name: &str) -> Result<(Vec<usize>, Vec<f64>)> {
        let (dtype, shape, bytes) = self.raw(name)?;
        if dtype != Dtype::F64 {
            return Err(Error::TensorDtype { name: name.into(), expected: "F64".into(), found: dtype_name(dtype) });
        }
        Ok((shape, bytes.chunks_exact(8).map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])).collect()))
    }

    /// An f64 `[R, C]` tensor as a row-major matrix (calibrations).
    pub fn f64_matrix<const R: usize, const C: usize>(&self, name: &str) -> Result<[[f64; C]; R]> {
        let (shape, v) = self.f64_any(name)?;
        if shape != [R, C] {
            return Err(Error::TensorShape { name: name.into(), expected: vec![R, C], found: shape });
        }
        let mut m = [[0f64; C]; R];
        for (r, row) in m.iter_mut().enumerate() {
            row.copy_from_slice(&v[r * C..(r + 1) * C]);
        }
        Ok(m)
    }

    /// A u8 `[H, W, 3]` RGB image: (width, height, bytes).
    pub fn rgb(&self, name: &str) -> Result<(usize, usize, &[u8])> {
        let (shape, data) = self.u8_any(name)?;
        if shape.len() != 3 || shape[2] != 3 {
            return Err(Error::TensorShape { name: name.into(), expected: vec![0, 0, 3], found: shape });
        }
        Ok((shape[1], shape[0], data))
    }

    /// A u8 tensor (images in fixtures).
    pub fn u8_any(&self, name: &str) -> Result<(Vec<usize>, &[u8])> {
        let (dtype, shape, bytes) = self.raw(name)?;
        if dtype != Dtype::U8 {
            return Err(Error::TensorDtype { name: name.into(), expected: "U8".into(), found: dtype_name(dtype) });
        }
        Ok((shape, bytes))
    }

    fn check_one(&self, spec: &TensorSpec) -> Result<()> {
        let (dtype, shape, bytes) = self.raw(&spec.name)?;
        if !matches!(dtype, Dtype::F32 | Dtype::F16 | Dtype::BF16) {
            return Err(Error::TensorDtype { name: spec.name.clone(), expected: "F32, F16 or BF16".into(), found: dtype_name(dtype) });
        }
        if shape != spec.shape {
            return Err(Error::TensorShape { name: spec.name.clone(), expected: spec.shape.clone(), found: shape });
        }
        if !all_finite(dtype, bytes) {
            return Err(Error::NonFinite { name: spec.name.clone() });
        }
        Ok(())
    }
}

/// No NaN or infinity among a tensor's values (f32, f16 or bf16 bits: an all-ones exponent),
/// read from the file's bytes without converting them, in blocks without early exit so the scan
/// vectorises.
fn all_finite(dtype: Dtype, bytes: &[u8]) -> bool {
    fn clear<const N: usize>(bytes: &[u8], exp: u32) -> bool {
        let word =
            |c: &[u8]| if N == 4 { u32::from_le_bytes([c[0], c[1], c[2], c[3]]) } else { u32::from(u16::from_le_bytes([c[0], c[1]])) };
        bytes.chunks(N * 1024).all(|block| !block.chunks_exact(N).fold(false, |bad, c| bad | (word(c) & exp == exp)))
    }
    match dtype {
        Dtype::F32 => clear::<4>(bytes, 0x7f80_0000),
        Dtype::F16 => clear::<2>(bytes, 0x7c00),
        Dtype::BF16 => clear::<2>(bytes, 0x7f80),
        _ => true,
    }
}

impl WeightSource for SafetensorsFile {
    fn describe(&self) -> String {
        self.path.clone()
    }

    fn release(&self, spec: &TensorSpec) {
        #[cfg(unix)]
        if let (Some(info), Bytes::Mapped(mmap)) = (self.meta.info(&spec.name), &self.mmap) {
            let page = 4096;
            let start = (self.data_start + info.data_offsets.0).next_multiple_of(page);
            let end = (self.data_start + info.data_offsets.1) / page * page;
            if end > start {
                // SAFETY: a read-only, file-backed mapping: dropped pages are re-read from the
                // file if touched again, so no data is lost.
                let _ = unsafe { mmap.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, start, end - start) };
            }
        }
        #[cfg(not(unix))]
        let _ = spec;
    }

    fn names(&self) -> Vec<String> {
        SafetensorsFile::names(self)
    }

    fn bytes(&self, specs: &[TensorSpec]) -> u64 {
        specs.iter().filter_map(|s| self.meta.info(&s.name)).map(|i| (i.data_offsets.1 - i.data_offsets.0) as u64).sum()
    }

    fn load(&self, spec: &TensorSpec) -> Result<Vec<f32>> {
        let (shape, v) = self.f32_any(&spec.name)?;
        if shape != spec.shape {
            return Err(Error::TensorShape { name: spec.name.clone(), expected: spec.shape.clone(), found: shape });
        }
        Ok(v)
    }

    fn f32_values(&self, spec: &TensorSpec) -> Option<&[f32]> {
        let (dtype, shape, bytes) = self.raw(&spec.name).ok()?;
        let native = cfg!(target_endian = "little") && dtype == Dtype::F32 && shape == spec.shape;
        native.then(|| bytemuck::try_cast_slice(bytes).ok()).flatten()
    }

    /// Every spec checked, on the load's threads (`gpu::in_parallel`: a paper-size file is 10 GB
    /// to scan for non-finite values), the errors in spec order.
    fn validate(&self, specs: &[TensorSpec]) -> Result<()> {
        let checked = crate::gpu::in_parallel(specs.len(), |i| Ok(self.check_one(&specs[i]).err()))?;
        let errors: Vec<Error> = checked.into_iter().flatten().collect();
        match errors.len() {
            0 => Ok(()),
            1 => Err(errors.into_iter().next().unwrap_or(Error::Config("unreachable".into()))),
            _ => Err(Error::Many(errors)),
        }
    }
}

/// Seeded synthetic weights: every tensor's values depend only on (seed, name), so runs and
/// machines agree. Used for paper-size benchmarks, where no real checkpoint is at hand.
pub struct Synthetic {
    pub seed: u64,
}

/// xorshift64*, the synthetic weights' generator: fast enough to make a billion values in seconds,
/// and linear over GF(2) in its state, so a thread can jump ahead to its share of a tensor and
/// make exactly the values one stream would.
struct Xorshift;

impl Xorshift {
    /// Values per thread's share of a large tensor (and the jump between shares).
    const CHUNK: usize = 1 << 22;

    fn step(mut s: u64) -> u64 {
        s ^= s >> 12;
        s ^= s << 25;
        s ^= s >> 27;
        s
    }

    /// The value of a state, in [-1, 1).
    fn value(s: u64) -> f32 {
        let r = s.wrapping_mul(0x2545F4914F6CDD1D);
        ((r >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    /// `out[i]` = `f` of the stream's value i from `state`: in shares of [`Self::CHUNK`] on the
    /// load's threads (`gpu::compile_threads`) for large tensors, each starting from the state the
    /// one stream would have there.
    fn fill(state: u64, out: &mut [f32], f: impl Fn(f32) -> f32 + Sync) {
        let run = |mut s: u64, part: &mut [f32]| {
            for v in part {
                s = Self::step(s);
                *v = f(Self::value(s));
            }
        };
        let threads = crate::gpu::compile_threads();
        if threads <= 1 || out.len() <= Self::CHUNK {
            return run(state, out);
        }
        let jump = Self::jump(Self::CHUNK);
        let mut starts = Vec::with_capacity(out.len().div_ceil(Self::CHUNK));
        let mut s = state;
        for _ in 0..out.len().div_ceil(Self::CHUNK) {
            starts.push(s);
            s = apply(&jump, s);
        }
        let mut parts: Vec<(u64, &mut [f32])> = starts.into_iter().zip(out.chunks_mut(Self::CHUNK)).collect();
        let share = parts.len().div_ceil(threads);
        std::thread::scope(|scope| {
            for group in parts.chunks_mut(share) {
                let run = &run;
                scope.spawn(move || group.iter_mut().for_each(|(s, part)| run(*s, part)));
            }
        });
    }

    /// The matrix of `n` steps (column j: the state one bit j becomes), by squaring.
    fn jump(n: usize) -> [u64; 64] {
        let mut step = [0u64; 64];
        for (j, col) in step.iter_mut().enumerate() {
            *col = Self::step(1 << j);
        }
        let mut out: [u64; 64] = std::array::from_fn(|j| 1u64 << j);
        let mut n = n;
        while n > 0 {
            if n & 1 == 1 {
                out = std::array::from_fn(|j| apply(&step, out[j]));
            }
            step = std::array::from_fn(|j| apply(&step, step[j]));
            n >>= 1;
        }
        out
    }
}

/// A GF(2) matrix (columns) times a state.
fn apply(m: &[u64; 64], s: u64) -> u64 {
    (0..64).filter(|j| s >> j & 1 == 1).fold(0, |acc, j| acc ^ m[j])
}

fn fnv1a(s: &str) -> u64 {
    let mut h = 0xcbf29ce484222325u64;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

impl WeightSource for Synthetic {
    fn describe(&self) -> String {
        format!("synthetic weights (seed {})", self.seed)
    }

    fn load(&self, spec: &TensorSpec) -> Result<Vec<f32>> {
        // A uniform in [-a, a] has std a / sqrt(3).
        let (offset, amp) = match spec.init {
            Init::FanIn(f) => (0.0, (3.0 / f.max(1) as f32).sqrt()),
            Init::One => (1.0, 0.1),
            Init::Small => (0.0, 0.02),
            Init::Std(s) => (0.0, s * 3f32.sqrt()),
        };
        let mut out = vec![0f32; spec.numel()];
        Xorshift::fill(self.seed ^ fnv1a(&spec.name) | 1, &mut out, |r| offset + amp * r);
        Ok(out)
    }

    fn validate(&self, _specs: &[TensorSpec]) -> Result<()> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The synthetic stream split over threads at jumps makes the values of the one stream, bit
    /// for bit, across share boundaries.
    #[test]
    fn synthetic_values_split_over_threads_equal_one_stream() {
        let n = 2 * Xorshift::CHUNK + 12345;
        let state = 0x1234_5678_9abc_def1u64;
        let mut s = state;
        let want: Vec<f32> = (0..n)
            .map(|_| {
                s = Xorshift::step(s);
                0.5 + 0.25 * Xorshift::value(s)
            })
            .collect();
        let mut got = vec![0f32; n];
        Xorshift::fill(state, &mut got, |r| 0.5 + 0.25 * r);
        assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()));
        assert_eq!(apply(&Xorshift::jump(3), state), Xorshift::step(Xorshift::step(Xorshift::step(state))));
    }

    /// A safetensors file of one f32 tensor `[2, 3]` whose data starts `pad` bytes after an
    /// 8-byte boundary (the header padded with spaces, as any writer may).
    fn file_with_data_at(pad: usize) -> (SafetensorsFile, Vec<f32>) {
        let values: Vec<f32> = (0..6).map(|i| i as f32 * 0.5 - 1.0).collect();
        let mut header = r#"{"w":{"dtype":"F32","shape":[2,3],"data_offsets":[0,24]}}"#.to_string();
        while (8 + header.len()) % 8 != pad {
            header.push(' ');
        }
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend(values.iter().flat_map(|v| v.to_le_bytes()));
        (SafetensorsFile::from_bytes("test.safetensors", bytes).unwrap(), values)
    }

    /// f32 values are read in place where they are aligned, and copied where they are not: the
    /// same values either way.
    #[test]
    fn f32_values_are_borrowed_only_where_aligned() {
        let spec = TensorSpec::new("w", &[2, 3], Init::Small);
        for pad in [0, 1, 2, 3, 4] {
            let (file, want) = file_with_data_at(pad);
            assert_eq!(file.load(&spec).unwrap(), want, "pad {pad}");
            match file.f32_values(&spec) {
                Some(v) => assert_eq!(v, want.as_slice(), "pad {pad}"),
                None => assert!(pad % 4 != 0, "pad {pad}: aligned f32 not borrowed"),
            }
            assert!(file.f32_values(&TensorSpec::new("w", &[3, 2], Init::Small)).is_none(), "a shape mismatch is never borrowed");
        }
    }

    /// A NaN or an infinity anywhere (first value, inside a block, the last value, past the first
    /// 1,024-value block) is found in each dtype; finite extremes are not.
    #[test]
    fn every_non_finite_value_is_found_in_the_file_bytes() {
        let n = 3000;
        let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let f16s = |v: &[f32]| v.iter().flat_map(|x| half::f16::from_f32(*x).to_le_bytes()).collect::<Vec<u8>>();
        let bf16s = |v: &[f32]| v.iter().flat_map(|x| half::bf16::from_f32(*x).to_le_bytes()).collect::<Vec<u8>>();
        type Encode<'a> = &'a dyn Fn(&[f32]) -> Vec<u8>;
        let encodings: [(Dtype, Encode, f32); 3] =
            [(Dtype::F32, &f32s, f32::MAX), (Dtype::F16, &f16s, 65504.0), (Dtype::BF16, &bf16s, 3.0e38)];
        for (dtype, encode, max) in encodings {
            let mut v: Vec<f32> = (0..n).map(|i| (i as f32 - 1500.0) * 0.01).collect();
            v[7] = max;
            v[8] = -max;
            v[9] = 1e-40;
            assert!(all_finite(dtype, &encode(&v)), "{dtype:?}: finite values flagged");
            for at in [0, 5, 1023, 1024, 2047, n - 1] {
                for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                    let mut w = v.clone();
                    w[at] = bad;
                    assert!(!all_finite(dtype, &encode(&w)), "{dtype:?}: {bad} at {at} not found");
                }
            }
        }
    }
}
