//! Weights by name, read where they are used, in the spirit of candle's `VarBuilder`.
//!
//! Each stage reads its weights in one generic function over a [`Scope`]:
//! `vb.pp("transformer.resblocks").pp(i).linear("attn.out_proj", d, d)` names the tensors
//! (`….attn.out_proj.weight` `[d, d]`, `….attn.out_proj.bias` `[d]`), their shapes and their
//! synthetic initialisation at the call site. That function runs twice:
//!
//! 1. against a [`Collector`], a dry run that records every tensor's spec and uploads nothing:
//!    the list of expected tensors ([`expected`]), which the source validates as a whole before
//!    anything is uploaded, and which gives the synthetic initializer its specs, the
//!    unused-tensor warnings their reference and the progress line its total;
//! 2. against a [`Loader`], which uploads. The loader refuses a tensor the dry run did not record
//!    and [`Loader::finish`] names any it recorded that was never read, so the two runs cannot
//!    drift apart, and every tensor (the token embedding, gate scalars and LSTM biases too) goes
//!    through the loader: counted by the progress line and released from the page cache.
//!
//! The results are typed by [`Kind`]: GPU objects when uploading ([`Gpu`]), `()` in the dry run
//! ([`Dry`]), so a stage's weight struct (`Weights<K>`) is the same for both.

use std::cell::{Cell, RefCell};
use std::collections::{HashMap, HashSet};
use std::fmt::Display;

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor};
use crate::ops::layernorm::LayerNormW;
use crate::ops::matmul::WeightValues;
use crate::ops::{Linear, WeightStorage};
use crate::weights::{Init, TensorSpec, WeightSource};

/// What a store hands out for each kind of weight.
pub trait Kind {
    /// A tensor on the GPU as stored (embeddings, latents).
    type Tensor;
    /// A Linear layer: weight transposed to `[K, N]` in the loader's storage, f32 bias.
    type Linear;
    /// A LayerNorm.
    type Norm;
    /// A host copy (rows gathered per step on the CPU, tensors split before upload).
    type Host;
}

/// Uploading: GPU objects.
pub enum Gpu {}

impl Kind for Gpu {
    type Tensor = GpuTensor;
    type Linear = Linear;
    type Norm = LayerNormW;
    type Host = Vec<f32>;
}

/// The dry run: nothing; the specs are recorded.
pub enum Dry {}

impl Kind for Dry {
    type Tensor = ();
    type Linear = ();
    type Norm = ();
    type Host = ();
}

/// How one Linear layer is assembled from the file's tensors.
#[derive(Debug, Clone)]
pub struct LinearParts {
    /// `[N, ...]`; the trailing dimensions flatten to K (convolutions).
    weight: TensorSpec,
    /// Added together into the one bias (the LSTM's `bias_ih + bias_hh`); none: no bias.
    biases: Vec<TensorSpec>,
    /// A `[1]` tensor `g`: the weight is multiplied by `tanh(g)` at load (OpenFlamingo's gated
    /// cross-attention: the gate is a constant at inference, so it is folded into the weight;
    /// with f16 storage the scaled weight is what gets rounded).
    tanh_gate: Option<TensorSpec>,
    /// Outputs reordered at load from `groups` blocks of n / groups (PyTorch's LSTM: the i, f, g,
    /// o gates of every unit, block after block) to the blocks interleaved: output
    /// `groups * u + q` is output `q * (n / groups) + u` of the file, for weight rows and bias
    /// alike. 1: as stored. The fused LSTM step (`ops::matmul::matmul_lstm`) needs a unit's gates
    /// side by side.
    interleave: usize,
}

impl LinearParts {
    pub fn new(weight: TensorSpec) -> Self {
        Self { weight, biases: Vec::new(), tanh_gate: None, interleave: 1 }
    }
    /// See the `interleave` field: `groups` blocks of outputs interleaved at load.
    pub fn interleave_gates(mut self, groups: usize) -> Self {
        self.interleave = groups.max(1);
        self
    }
    pub fn bias(mut self, bias: TensorSpec) -> Self {
        self.biases.push(bias);
        self
    }
    pub fn tanh_gate(mut self, gate: TensorSpec) -> Self {
        self.tanh_gate = Some(gate);
        self
    }
}

/// The backend of a [`Scope`]: uploads ([`Loader`]) or records ([`Collector`]).
pub trait Store<K: Kind> {
    fn tensor(&self, spec: TensorSpec) -> Result<K::Tensor>;
    fn host(&self, spec: TensorSpec) -> Result<K::Host>;
    fn linear(&self, parts: LinearParts) -> Result<K::Linear>;
    fn layernorm(&self, gamma: TensorSpec, beta: Option<TensorSpec>, eps: f64) -> Result<K::Norm>;
}

/// A name prefix over a store: `pp` descends, the other methods read tensors under the prefix.
pub struct Scope<'a, K: Kind> {
    store: &'a dyn Store<K>,
    prefix: String,
}

impl<'a, K: Kind> Scope<'a, K> {
    pub fn root(store: &'a dyn Store<K>) -> Self {
        Self { store, prefix: String::new() }
    }

    /// The scope `prefix.part` (`part` may itself hold dots, or be a layer index).
    pub fn pp(&self, part: impl Display) -> Self {
        let prefix = if self.prefix.is_empty() { part.to_string() } else { format!("{}.{part}", self.prefix) };
        Self { store: self.store, prefix }
    }

    /// The full name of `leaf` in this scope.
    pub fn name(&self, leaf: &str) -> String {
        if self.prefix.is_empty() {
            leaf.to_string()
        } else {
            format!("{}.{leaf}", self.prefix)
        }
    }

    pub fn spec(&self, leaf: &str, shape: &[usize], init: Init) -> TensorSpec {
        TensorSpec::new(self.name(leaf), shape, init)
    }

    /// A tensor uploaded as stored.
    pub fn tensor(&self, leaf: &str, shape: &[usize], init: Init) -> Result<K::Tensor> {
        self.store.tensor(self.spec(leaf, shape, init))
    }

    /// A tensor kept on the host.
    pub fn host(&self, leaf: &str, shape: &[usize], init: Init) -> Result<K::Host> {
        self.store.host(self.spec(leaf, shape, init))
    }

    /// nn.Linear `leaf`: `leaf.weight` `[n, k]` and `leaf.bias` `[n]`.
    pub fn linear(&self, leaf: &str, n: usize, k: usize) -> Result<K::Linear> {
        self.linear_parts(
            LinearParts::new(self.weight_spec(&format!("{leaf}.weight"), &[n, k])).bias(self.bias_spec(&format!("{leaf}.bias"), n)),
        )
    }

    /// nn.Linear without bias: `leaf.weight` `[n, k]`.
    pub fn linear_no_bias(&self, leaf: &str, n: usize, k: usize) -> Result<K::Linear> {
        self.linear_parts(LinearParts::new(self.weight_spec(&format!("{leaf}.weight"), &[n, k])))
    }

    pub fn linear_parts(&self, parts: LinearParts) -> Result<K::Linear> {
        self.store.linear(parts)
    }

    /// A Linear/conv weight (`[n, ...]`, fan-in the product of the trailing dimensions).
    pub fn weight_spec(&self, leaf: &str, shape: &[usize]) -> TensorSpec {
        let fan_in = shape.iter().skip(1).product();
        self.spec(leaf, shape, Init::FanIn(fan_in))
    }

    pub fn bias_spec(&self, leaf: &str, n: usize) -> TensorSpec {
        self.spec(leaf, &[n], Init::Small)
    }

    /// nn.LayerNorm `leaf` over `d`: `leaf.weight` and `leaf.bias`.
    pub fn layernorm(&self, leaf: &str, d: usize, eps: f64) -> Result<K::Norm> {
        let gamma = self.spec(&format!("{leaf}.weight"), &[d], Init::One);
        self.store.layernorm(gamma, Some(self.bias_spec(&format!("{leaf}.bias"), d)), eps)
    }

    /// A weight-only LayerNorm (MPT's `no_bias`): `leaf.weight`.
    pub fn layernorm_no_bias(&self, leaf: &str, d: usize, eps: f64) -> Result<K::Norm> {
        self.store.layernorm(self.spec(&format!("{leaf}.weight"), &[d], Init::One), None, eps)
    }
}

/// Weights read by one generic function: the dry run and the upload run the same code.
pub(crate) trait HasWeights {
    type Weights<K: Kind>;
    fn weights<K: Kind>(&self, vb: &Scope<K>) -> Result<Self::Weights<K>>;
}

/// The dry run: records every spec, in reading order.
#[derive(Default)]
pub struct Collector {
    specs: RefCell<Vec<TensorSpec>>,
    seen: RefCell<HashSet<String>>,
}

impl Collector {
    fn record(&self, spec: TensorSpec) -> Result<()> {
        if !self.seen.borrow_mut().insert(spec.name.clone()) {
            return Err(Error::Config(format!("the model reads tensor `{}` twice (a copy-paste slip in a stage)", spec.name)));
        }
        self.specs.borrow_mut().push(spec);
        Ok(())
    }

    pub fn into_specs(self) -> Vec<TensorSpec> {
        self.specs.into_inner()
    }
}

impl Store<Dry> for Collector {
    fn tensor(&self, spec: TensorSpec) -> Result<()> {
        self.record(spec)
    }
    fn host(&self, spec: TensorSpec) -> Result<()> {
        self.record(spec)
    }
    fn linear(&self, parts: LinearParts) -> Result<()> {
        self.record(parts.weight)?;
        for b in parts.biases {
            self.record(b)?;
        }
        match parts.tanh_gate {
            Some(g) => self.record(g),
            None => Ok(()),
        }
    }
    fn layernorm(&self, gamma: TensorSpec, beta: Option<TensorSpec>, _eps: f64) -> Result<()> {
        self.record(gamma)?;
        match beta {
            Some(b) => self.record(b),
            None => Ok(()),
        }
    }
}

/// Every tensor `w` reads, in reading order (the dry run).
pub fn expected<W: HasWeights>(w: &W) -> Result<Vec<TensorSpec>> {
    let c = Collector::default();
    w.weights(&Scope::root(&c))?;
    Ok(c.into_specs())
}

/// The rows of a row-major `[n, k]` matrix in `groups` blocks of n / groups, interleaved: row
/// `groups * u + q` of the result is row `q * (n / groups) + u` (n a multiple of groups; 1: `v`
/// itself, not a copy: every weight of a load passes through here).
pub fn interleave(v: Vec<f32>, n: usize, k: usize, groups: usize) -> Vec<f32> {
    if groups <= 1 {
        return v;
    }
    let per = n / groups;
    let mut out = Vec::with_capacity(v.len());
    for u in 0..per {
        for q in 0..groups {
            let r = q * per + u;
            out.extend_from_slice(&v[r * k..(r + 1) * k]);
        }
    }
    out
}

/// Uploads the tensors a dry run recorded, from a source that has validated them.
pub struct Loader<'a> {
    ctx: &'a GpuContext,
    src: &'a dyn WeightSource,
    /// How Linear weights (not biases, norms, embeddings or other tensors) are stored on the GPU.
    storage: WeightStorage,
    /// Where the context holds weights ([`crate::ops::placement_for`]).
    placement: crate::ops::Placement,
    expected: HashMap<String, Vec<usize>>,
    read: RefCell<HashSet<String>>,
    progress: Progress,
}

/// Bytes loaded of the total; shown as a one-line report on stderr while a large model loads
/// (terminals only).
struct Progress {
    total: u64,
    done: Cell<u64>,
    show: bool,
    shown: Cell<u64>,
}

impl Progress {
    fn add(&self, bytes: u64) {
        use std::io::IsTerminal;
        let done = self.done.get() + bytes;
        self.done.set(done);
        let pct = done * 100 / self.total.max(1);
        // A terminal gets one line redrawn per percent; a log (not a terminal) a line per quarter,
        // no carriage returns.
        let terminal = std::io::stderr().is_terminal();
        let step = if terminal { pct } else { pct / 25 * 25 };
        if self.show && step != self.shown.get() {
            self.shown.set(step);
            // A closed or full standard error must not stop (or panic) a load.
            use std::io::Write;
            let mut err = std::io::stderr().lock();
            let (d, t) = (done as f64 / 1e9, self.total as f64 / 1e9);
            if terminal {
                let _ = write!(err, "\rloading weights: {pct:>3}% ({d:.2} / {t:.2} GB)");
                if pct >= 100 {
                    let _ = writeln!(err);
                }
            } else {
                let _ = writeln!(err, "loading weights: {step:>3}% ({d:.2} / {t:.2} GB)");
            }
        }
    }
}

impl<'a> Loader<'a> {
    /// `specs`: the dry run's list (see [`expected`]), already validated by `src`.
    pub fn new(ctx: &'a GpuContext, src: &'a dyn WeightSource, storage: WeightStorage, specs: &[TensorSpec]) -> Self {
        let expected = specs.iter().map(|s| (s.name.clone(), s.shape.clone())).collect();
        let progress = Progress { total: src.bytes(specs), done: Cell::new(0), show: false, shown: Cell::new(u64::MAX) };
        let placement = crate::ops::placement_for(ctx);
        Self { ctx, src, storage, placement, expected, read: RefCell::new(HashSet::new()), progress }
    }

    /// Report progress on stderr when the model is large (over 256 MB): a redrawn line on a
    /// terminal, a line per quarter otherwise.
    pub fn with_progress(mut self) -> Self {
        self.progress.show = self.progress.total > 256 << 20;
        self
    }

    /// Validate `w`'s tensors in `src` (every problem at once), then upload them.
    pub fn load_validated<W: HasWeights>(
        ctx: &GpuContext,
        src: &dyn WeightSource,
        storage: WeightStorage,
        w: &W,
    ) -> Result<W::Weights<Gpu>> {
        let specs = expected(w)?;
        src.validate(&specs)?;
        Loader::new(ctx, src, storage, &specs).load(w)
    }

    /// Run `w`'s weight code against this loader, then check that it read every expected tensor.
    pub fn load<W: HasWeights>(self, w: &W) -> Result<W::Weights<Gpu>> {
        let out = w.weights(&Scope::root(&self));
        // The uploads' staging buffers are not needed after the load, whether it worked or not.
        self.ctx.release_staging();
        let out = out?;
        self.finish()?;
        Ok(out)
    }

    /// Every tensor the dry run recorded was read.
    fn finish(&self) -> Result<()> {
        let read = self.read.borrow();
        let mut missed: Vec<&str> = self.expected.keys().filter(|n| !read.contains(n.as_str())).map(|n| n.as_str()).collect();
        if missed.is_empty() {
            return Ok(());
        }
        missed.sort();
        Err(Error::Config(format!(
            "the dry run recorded tensors the load never read (a stage loaded outside its weight code): {}",
            missed.join(", ")
        )))
    }

    /// The tensor's values, after checking the dry run recorded it with this shape.
    fn fetch(&self, spec: &TensorSpec) -> Result<Vec<f32>> {
        self.expect(spec)?;
        self.src.load(spec)
    }

    /// [`Self::fetch`], borrowed from the source where it holds the values as f32.
    fn fetch_values(&self, spec: &TensorSpec) -> Result<std::borrow::Cow<'a, [f32]>> {
        self.expect(spec)?;
        match self.src.f32_values(spec) {
            Some(v) => Ok(std::borrow::Cow::Borrowed(v)),
            None => self.src.load(spec).map(std::borrow::Cow::Owned),
        }
    }

    /// The dry run recorded `spec`, and this is its first read.
    fn expect(&self, spec: &TensorSpec) -> Result<()> {
        if self.expected.get(&spec.name) != Some(&spec.shape) {
            return Err(Error::Config(format!(
                "tensor `{}` {:?} is read but the dry run did not record it (a stage loaded outside its weight code)",
                spec.name, spec.shape
            )));
        }
        if !self.read.borrow_mut().insert(spec.name.clone()) {
            return Err(Error::Config(format!("tensor `{}` is read twice", spec.name)));
        }
        Ok(())
    }

    /// The tensor is on the GPU (or copied to the host): count it and drop its source pages.
    fn uploaded(&self, spec: &TensorSpec) {
        self.progress.add(self.src.bytes(std::slice::from_ref(spec)));
        self.src.release(spec);
    }
}

impl Store<Gpu> for Loader<'_> {
    fn tensor(&self, spec: TensorSpec) -> Result<GpuTensor> {
        let v = self.fetch(&spec)?;
        let t = self.ctx.upload(&spec.name, &spec.shape, &v)?;
        self.uploaded(&spec);
        Ok(t)
    }

    fn host(&self, spec: TensorSpec) -> Result<Vec<f32>> {
        let v = self.fetch(&spec)?;
        self.uploaded(&spec);
        Ok(v)
    }

    fn linear(&self, parts: LinearParts) -> Result<Linear> {
        let w = &parts.weight;
        let n = w.shape.first().copied().unwrap_or(0);
        let k: usize = w.shape.iter().skip(1).product();
        let scale = match &parts.tanh_gate {
            Some(g) => {
                let v = self.host(g.clone())?;
                v.first().ok_or_else(|| Error::TensorShape { name: g.name.clone(), expected: vec![1], found: vec![0] })?.tanh()
            }
            None => 1.0,
        };
        let groups = parts.interleave;
        if groups > 1 && !n.is_multiple_of(groups) {
            return Err(Error::shape("loader", format!("`{}`: {n} outputs do not split into {groups} gate blocks", w.name)));
        }
        // Scaled, interleaved and laid out in panels in one pass, from the file's own pages where
        // it holds f32 (`WeightSource::f32_values`).
        let values = self.fetch_values(w)?;
        let rows = WeightValues::Rows { values: &values, scale, groups };
        let mut lin = Linear::upload_values(self.ctx, &w.name, k, n, rows, None, self.storage, self.placement)?;
        drop(values);
        self.uploaded(w);
        lin.bias = match parts.biases.split_first() {
            None => None,
            Some((first, rest)) => {
                let mut sum = self.fetch(first)?;
                self.uploaded(first);
                for b in rest {
                    let v = self.fetch(b)?;
                    self.uploaded(b);
                    sum.iter_mut().zip(&v).for_each(|(s, x)| *s += x);
                }
                Some(self.ctx.upload(&first.name, &first.shape, &interleave(sum, n, 1, groups))?)
            }
        };
        Ok(lin)
    }

    fn layernorm(&self, gamma: TensorSpec, beta: Option<TensorSpec>, eps: f64) -> Result<LayerNormW> {
        Ok(LayerNormW {
            gamma: self.tensor(gamma)?,
            beta: match beta {
                Some(b) => Some(self.tensor(b)?),
                None => None,
            },
            eps: eps as f32,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::GpuOptions;
    use crate::weights::Synthetic;

    /// A toy stage whose weight code reads `a.w` and `a.b` on its first run, and on later
    /// runs whatever `later` says: a stage that drifted between the dry run and the upload.
    struct Toy {
        later: &'static [&'static str],
        runs: Cell<usize>,
    }

    impl HasWeights for Toy {
        type Weights<K: Kind> = Vec<K::Tensor>;
        fn weights<K: Kind>(&self, vb: &Scope<K>) -> Result<Vec<K::Tensor>> {
            let run = self.runs.replace(self.runs.get() + 1);
            let names: &[&str] = if run == 0 { &["w", "b"] } else { self.later };
            names.iter().map(|n| vb.pp("a").tensor(n, &[2], Init::Small)).collect()
        }
    }

    #[test]
    fn the_dry_run_records_names_shapes_and_inits_where_they_are_read() {
        let c = Collector::default();
        let vb = Scope::<Dry>::root(&c);
        let l = vb.pp("x").pp(3);
        l.linear("proj", 4, 6).unwrap();
        l.layernorm_no_bias("ln", 4, 1e-5).unwrap();
        l.linear_parts(LinearParts::new(l.weight_spec("conv.weight", &[4, 3, 2, 2])).tanh_gate(l.spec("gate", &[1], Init::Std(0.5))))
            .unwrap();
        let got: Vec<(String, Vec<usize>, Init)> = c.into_specs().into_iter().map(|s| (s.name, s.shape, s.init)).collect();
        let want = vec![
            ("x.3.proj.weight".to_string(), vec![4, 6], Init::FanIn(6)),
            ("x.3.proj.bias".to_string(), vec![4], Init::Small),
            ("x.3.ln.weight".to_string(), vec![4], Init::One),
            ("x.3.conv.weight".to_string(), vec![4, 3, 2, 2], Init::FanIn(12)),
            ("x.3.gate".to_string(), vec![1], Init::Std(0.5)),
        ];
        assert_eq!(got, want);
    }

    #[test]
    fn a_name_read_twice_is_an_error() {
        let c = Collector::default();
        let vb = Scope::<Dry>::root(&c);
        vb.linear("a", 2, 2).unwrap();
        let e = vb.linear_no_bias("a", 2, 2).unwrap_err().to_string();
        assert!(e.contains("`a.weight`") && e.contains("twice"), "{e}");
    }

    /// Synthetic weights that count what is released.
    struct Counting {
        inner: Synthetic,
        released: RefCell<Vec<String>>,
    }

    impl WeightSource for Counting {
        fn describe(&self) -> String {
            self.inner.describe()
        }
        fn load(&self, spec: &TensorSpec) -> Result<Vec<f32>> {
            self.inner.load(spec)
        }
        fn validate(&self, specs: &[TensorSpec]) -> Result<()> {
            self.inner.validate(specs)
        }
        fn release(&self, spec: &TensorSpec) {
            self.released.borrow_mut().push(spec.name.clone());
        }
    }

    #[test]
    fn every_tensor_is_counted_and_released() {
        // The tiny policy: embeddings on the host, gates, LSTM biases and all.
        let full = crate::model::config::ModelConfig::tiny().full().unwrap();
        let specs = expected(&full).unwrap();
        let ctx = GpuContext::new(&GpuOptions::default()).unwrap();
        let src = Counting { inner: Synthetic { seed: 0 }, released: RefCell::new(Vec::new()) };
        let loader = Loader::new(&ctx, &src, WeightStorage::F32, &specs);
        full.weights(&Scope::root(&loader)).unwrap();
        loader.finish().unwrap();
        assert_eq!(loader.progress.done.get(), loader.progress.total);
        let mut released = src.released.into_inner();
        released.sort();
        let mut want: Vec<String> = specs.iter().map(|s| s.name.clone()).collect();
        want.sort();
        assert_eq!(released, want);
        assert!(want.iter().any(|n| n == "lang_encoder.transformer.wte.weight"));
    }

    #[test]
    fn a_load_that_drifts_from_its_dry_run_is_an_error() {
        let ctx = GpuContext::new(&GpuOptions::default()).unwrap();
        let src = Synthetic { seed: 0 };
        let load = |later| Loader::load_validated(&ctx, &src, WeightStorage::F32, &Toy { later, runs: Cell::new(0) }).map(|_| ());
        load(&["w", "b"]).unwrap();
        // Reads a tensor the dry run never saw.
        let e = load(&["w", "b", "extra"]).unwrap_err().to_string();
        assert!(e.contains("`a.extra`") && e.contains("did not record"), "{e}");
        // Skips one the dry run recorded.
        let e = load(&["w"]).unwrap_err().to_string();
        assert!(e.contains("a.b") && e.contains("never read"), "{e}");
    }
}
