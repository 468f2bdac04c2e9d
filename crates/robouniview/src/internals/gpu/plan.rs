//! A forward pass, recorded once at model load and replayed every step.
//!
//! Every dispatch's small parameters live in one uniform buffer at aligned offsets, bind groups
//! are built once, and a run records all dispatches into one command encoder and submits once.
//! Dispatches are grouped into named stages (one compute pass each, split where a copy into a
//! texture sits between two dispatches), which get GPU timestamps when the adapter offers them.

use super::kernels::Kernel;
use super::GpuContext;
use crate::error::{Error, Result};

/// A resource bound to a dispatch (bindings 1..): a storage buffer, or a texture (the matmul
/// weights held as textures, [`crate::ops::Placement`]).
#[derive(Clone, Debug)]
pub enum Binding {
    Buffer(wgpu::Buffer),
    Texture(wgpu::TextureView),
}

struct PendingDispatch {
    name: &'static str,
    pipeline: wgpu::ComputePipeline,
    bindings: Vec<Binding>,
    uniform_offset: u64,
    uniform_size: u64,
    groups: [u32; 3],
}

enum Pending {
    Dispatch(PendingDispatch),
    Copy(TextureCopy),
}

struct Dispatch {
    /// The kernel variant's name, for the load's log.
    name: &'static str,
    pipeline: wgpu::ComputePipeline,
    bind_group: wgpu::BindGroup,
    groups: [u32; 3],
}

/// A buffer's floats copied into the first texels of a rows-of-`width` rgba32float texture
/// (`copy_buffer_to_texture`, between compute passes): whole rows, then what is left of the last.
#[derive(Clone, Debug)]
struct TextureCopy {
    buffer: wgpu::Buffer,
    /// Bytes into the buffer: a multiple of 16.
    offset: u64,
    texture: wgpu::Texture,
    texels: u32,
}

impl TextureCopy {
    /// The copies it records (one or two).
    fn count(&self) -> usize {
        let width = self.texture.width();
        usize::from(self.texels >= width) + usize::from(!self.texels.is_multiple_of(width))
    }

    fn encode(&self, enc: &mut wgpu::CommandEncoder) {
        let width = self.texture.width();
        let (rows, tail) = (self.texels / width, self.texels % width);
        let row_bytes = u64::from(width) * 16;
        let copy = |enc: &mut wgpu::CommandEncoder, row: u32, w: u32, h: u32| {
            enc.copy_buffer_to_texture(
                wgpu::TexelCopyBufferInfo {
                    buffer: &self.buffer,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: self.offset + u64::from(row) * row_bytes,
                        bytes_per_row: Some(width * 16),
                        rows_per_image: Some(h),
                    },
                },
                wgpu::TexelCopyTextureInfo {
                    texture: &self.texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d { x: 0, y: row, z: 0 },
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 },
            );
        };
        if rows > 0 {
            copy(enc, 0, width, rows);
        }
        if tail > 0 {
            copy(enc, rows, tail, 1);
        }
    }
}

/// What a plan replays, in order: dispatches, and copies that end one compute pass and start
/// the next.
enum Step {
    Dispatch(Dispatch),
    Copy(TextureCopy),
}

/// The compute passes a stage's `steps` take: one, plus one after each copy.
fn passes(steps: &[Step]) -> usize {
    1 + steps.iter().filter(|s| matches!(s, Step::Copy(_))).count()
}

/// What a stage records into a command encoder: compute dispatches, compute passes and
/// copies (`copy_buffer_to_buffer`, and `copy_buffer_to_texture` for the CPU tile kernels' x).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct StageCounts {
    pub name: String,
    pub dispatches: usize,
    pub passes: usize,
    pub copies: usize,
}

/// The counts of what a submission recorded, per stage name (a stage recorded twice, as a
/// batch's per-robot stages, counts twice), and the buffer copies outside every stage
/// (readbacks, timestamp resolves, a batch's moves between slots).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PlanStats {
    pub stages: Vec<StageCounts>,
    pub other_copies: usize,
}

impl PlanStats {
    /// Zero every count, keeping the stage rows (a step recounts without allocating).
    pub fn clear(&mut self) {
        for s in &mut self.stages {
            (s.dispatches, s.passes, s.copies) = (0, 0, 0);
        }
        self.other_copies = 0;
    }

    /// Add to stage `name`'s counts (a new row, in order, the first time).
    pub fn add(&mut self, name: &str, dispatches: usize, passes: usize, copies: usize) {
        let i = match self.stages.iter().position(|s| s.name == name) {
            Some(i) => i,
            None => {
                self.stages.push(StageCounts { name: name.to_string(), ..Default::default() });
                self.stages.len() - 1
            }
        };
        let row = &mut self.stages[i];
        row.dispatches += dispatches;
        row.passes += passes;
        row.copies += copies;
    }

    /// The counts of stage `name`, if it recorded anything.
    pub fn stage(&self, name: &str) -> Option<&StageCounts> {
        self.stages.iter().find(|s| s.name == name && (s.dispatches, s.passes, s.copies) != (0, 0, 0))
    }

    /// The whole submission: every stage and the copies outside them, named `step`.
    pub fn total(&self) -> StageCounts {
        let mut t = StageCounts { name: "step".into(), copies: self.other_copies, ..Default::default() };
        for s in &self.stages {
            t.dispatches += s.dispatches;
            t.passes += s.passes;
            t.copies += s.copies;
        }
        t
    }
}

#[derive(Debug, Clone)]
pub struct Stage {
    pub name: String,
    start: usize,
    end: usize,
}

pub struct PlanBuilder<'a> {
    ctx: &'a GpuContext,
    uniforms: Vec<u8>,
    pending: Vec<Pending>,
    stages: Vec<Stage>,
    /// Profile mode: every dispatch becomes a stage of its own, named `stage/kernel`.
    profile: bool,
    /// Record GPU timestamps per stage (when the adapter has them).
    timestamps: bool,
    current: String,
}

/// Split a 1-D workgroup count over x and y so no dimension exceeds the adapter limit. Kernels
/// that use this compute their linear workgroup id as `wg.y * num_workgroups.x + wg.x` and return
/// when it is past the end.
pub fn groups_1d(ctx: &GpuContext, n: u32) -> [u32; 3] {
    let max = ctx.limits.max_compute_workgroups_per_dimension.max(1);
    if n <= max {
        [n.max(1), 1, 1]
    } else {
        [max, n.div_ceil(max), 1]
    }
}

impl<'a> PlanBuilder<'a> {
    pub fn new(ctx: &'a GpuContext) -> Self {
        Self {
            ctx,
            uniforms: Vec::new(),
            pending: Vec::new(),
            stages: Vec::new(),
            profile: false,
            timestamps: true,
            current: "main".into(),
        }
    }

    /// A builder whose every dispatch is timed as a stage of its own (see `bench --profile`).
    pub fn profiling(ctx: &'a GpuContext) -> Self {
        Self { profile: true, ..Self::new(ctx) }
    }

    /// No timestamp queries: for plans replayed every step by the runtime.
    pub fn without_timestamps(mut self) -> Self {
        self.timestamps = false;
        self
    }

    pub fn ctx(&self) -> &'a GpuContext {
        self.ctx
    }

    /// Start a named stage; following dispatches belong to it.
    pub fn stage(&mut self, name: &str) {
        self.current = name.to_string();
        self.push_stage(name);
    }

    fn push_stage(&mut self, name: &str) {
        let at = self.pending.len();
        if let Some(last) = self.stages.last_mut() {
            last.end = at;
        }
        self.stages.push(Stage { name: name.to_string(), start: at, end: at });
    }

    /// Add one dispatch: binding 0 is `params` (a uniform), bindings 1.. are `buffers` in order.
    pub fn dispatch<P: bytemuck::Pod>(&mut self, kernel: &Kernel<P>, params: &P, buffers: &[&wgpu::Buffer], groups: [u32; 3]) {
        self.dispatch_bound(kernel, params, buffers.iter().map(|b| Binding::Buffer((*b).clone())).collect(), groups);
    }

    /// [`Self::dispatch`] with any resources as bindings 1.. .
    pub fn dispatch_bound<P: bytemuck::Pod>(&mut self, kernel: &Kernel<P>, params: &P, bindings: Vec<Binding>, groups: [u32; 3]) {
        if self.profile {
            let name = format!("{}/{}", self.current, kernel.name);
            self.push_stage(&name);
        } else if self.stages.is_empty() {
            self.stage("main");
        }
        let pipeline = &kernel.pipeline;
        let align = self.ctx.limits.min_uniform_buffer_offset_alignment.max(16) as usize;
        let offset = self.uniforms.len().next_multiple_of(align);
        self.uniforms.resize(offset, 0);
        let bytes = bytemuck::bytes_of(params);
        self.uniforms.extend_from_slice(bytes);
        let size = bytes.len().next_multiple_of(16);
        self.uniforms.resize(offset + size, 0);
        self.pending.push(Pending::Dispatch(PendingDispatch {
            name: kernel.name,
            pipeline: pipeline.clone(),
            bindings,
            uniform_offset: offset as u64,
            uniform_size: size as u64,
            groups,
        }));
    }

    /// Copy `texels` x 16 bytes of `buffer`, from byte `offset` (a multiple of 16), into the
    /// first texels of `texture` (rgba32float, rows of its width), before the next dispatch: the
    /// pass is ended, the copy recorded, a new pass begun. In profile mode it is a stage of its
    /// own, `stage/copy_to_texture`.
    pub fn copy_to_texture(&mut self, buffer: &wgpu::Buffer, offset: u64, texels: u32, texture: &wgpu::Texture) {
        if self.profile {
            let name = format!("{}/copy_to_texture", self.current);
            self.push_stage(&name);
        } else if self.stages.is_empty() {
            self.stage("main");
        }
        self.pending.push(Pending::Copy(TextureCopy { buffer: buffer.clone(), offset, texture: texture.clone(), texels }));
    }

    pub fn finish(mut self) -> Result<Plan> {
        let n = self.pending.len();
        if let Some(last) = self.stages.last_mut() {
            last.end = n;
        }
        let ctx = self.ctx;
        let uniform = ctx.create_buffer(
            "plan uniforms",
            self.uniforms.len().max(16) as u64,
            wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        )?;
        if !self.uniforms.is_empty() {
            ctx.queue.write_buffer(&uniform, 0, &self.uniforms);
        }
        let scope = ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut steps = Vec::with_capacity(n);
        for p in self.pending {
            let p = match p {
                Pending::Dispatch(p) => p,
                Pending::Copy(c) => {
                    steps.push(Step::Copy(c));
                    continue;
                }
            };
            let layout = p.pipeline.get_bind_group_layout(0);
            let mut entries = vec![wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &uniform,
                    offset: p.uniform_offset,
                    size: wgpu::BufferSize::new(p.uniform_size),
                }),
            }];
            for (i, b) in p.bindings.iter().enumerate() {
                let resource = match b {
                    Binding::Buffer(b) => b.as_entire_binding(),
                    Binding::Texture(t) => wgpu::BindingResource::TextureView(t),
                };
                entries.push(wgpu::BindGroupEntry { binding: i as u32 + 1, resource });
            }
            let bind_group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor { label: None, layout: &layout, entries: &entries });
            steps.push(Step::Dispatch(Dispatch { name: p.name, pipeline: p.pipeline, bind_group, groups: p.groups }));
        }
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Gpu(format!("building the dispatch plan: {e}")));
        }
        let timestamps = if self.timestamps && ctx.has_timestamps() && !self.stages.is_empty() {
            Some(Timestamps::new(ctx, self.stages.len())?)
        } else {
            None
        };
        Ok(Plan { steps, stages: self.stages, _uniform: uniform, timestamps })
    }
}

struct Timestamps {
    query_set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    readback: wgpu::Buffer,
    count: u32,
}

impl Timestamps {
    fn new(ctx: &GpuContext, stages: usize) -> Result<Self> {
        let count = (stages * 2) as u32;
        let query_set = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("stage timestamps"),
            ty: wgpu::QueryType::Timestamp,
            count,
        });
        let bytes = count as u64 * 8;
        let resolve = ctx.create_buffer("timestamp resolve", bytes, wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC)?;
        let readback = ctx.create_buffer("timestamp readback", bytes, wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST)?;
        Ok(Self { query_set, resolve, readback, count })
    }
}

/// A recorded forward pass.
pub struct Plan {
    steps: Vec<Step>,
    stages: Vec<Stage>,
    _uniform: wgpu::Buffer,
    timestamps: Option<Timestamps>,
}

impl Plan {
    pub fn stage_names(&self) -> Vec<&str> {
        self.stages.iter().map(|s| s.name.as_str()).collect()
    }

    pub fn dispatch_count(&self) -> usize {
        self.steps.iter().filter(|s| matches!(s, Step::Dispatch(_))).count()
    }

    /// A stage's dispatches, passes and copies.
    fn stage_counts(&self, stage: &Stage) -> (usize, usize, usize) {
        let steps = &self.steps[stage.start..stage.end];
        let dispatches = steps.iter().filter(|s| matches!(s, Step::Dispatch(_))).count();
        let copies: usize = steps.iter().map(|s| if let Step::Copy(c) = s { c.count() } else { 0 }).sum();
        (dispatches, passes(steps), copies)
    }

    /// What one [`Plan::encode`] records, counted as [`Plan::encode_counted`] does.
    pub fn stats(&self) -> PlanStats {
        let mut stats = PlanStats::default();
        self.count(0..self.stages.len(), &mut stats);
        stats
    }

    /// Record stages `range` (all: `0..n`) into `enc`, one compute pass per stage.
    pub fn encode_stages(&self, enc: &mut wgpu::CommandEncoder, range: std::ops::Range<usize>) {
        self.record(enc, range, None);
    }

    /// [`Plan::encode`], adding what it records to `stats`.
    pub fn encode_counted(&self, enc: &mut wgpu::CommandEncoder, stats: &mut PlanStats) {
        self.record(enc, 0..self.stages.len(), Some(stats));
    }

    /// What [`Plan::record`] records for `range`, from the same stage spans, without an encoder.
    fn count(&self, range: std::ops::Range<usize>, stats: &mut PlanStats) {
        for stage in range.filter_map(|si| self.stages.get(si)) {
            let (dispatches, passes, copies) = self.stage_counts(stage);
            stats.add(&stage.name, dispatches, passes, copies);
        }
        if self.timestamps.is_some() {
            stats.other_copies += 1;
        }
    }

    /// Record stages `range` into `enc`; `stats`: count each pass, dispatch and copy as it is recorded.
    /// A stage is one compute pass, or several when it copies into a texture between its
    /// dispatches: its first pass writes the begin timestamp, its last the end one.
    fn record(&self, enc: &mut wgpu::CommandEncoder, range: std::ops::Range<usize>, mut stats: Option<&mut PlanStats>) {
        for si in range {
            let Some(stage) = self.stages.get(si) else { break };
            let steps = &self.steps[stage.start..stage.end];
            let last = passes(steps) - 1;
            let (mut pass, mut dispatches, mut copies) = (0, 0, 0);
            let mut rest = steps;
            loop {
                let end = rest.iter().position(|s| matches!(s, Step::Copy(_))).unwrap_or(rest.len());
                // A pass between two copies writes neither (wgpu refuses a write with no index).
                let timestamp_writes =
                    self.timestamps.as_ref().filter(|_| pass == 0 || pass == last).map(|t| wgpu::ComputePassTimestampWrites {
                        query_set: &t.query_set,
                        beginning_of_pass_write_index: (pass == 0).then_some(si as u32 * 2),
                        end_of_pass_write_index: (pass == last).then_some(si as u32 * 2 + 1),
                    });
                {
                    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some(&stage.name), timestamp_writes });
                    for step in &rest[..end] {
                        if let Step::Dispatch(d) = step {
                            pass.set_pipeline(&d.pipeline);
                            pass.set_bind_group(0, &d.bind_group, &[]);
                            pass.dispatch_workgroups(d.groups[0], d.groups[1], d.groups[2]);
                            dispatches += 1;
                        }
                    }
                }
                pass += 1;
                let Some(Step::Copy(c)) = rest.get(end) else { break };
                c.encode(enc);
                copies += c.count();
                rest = &rest[end + 1..];
            }
            if let Some(stats) = stats.as_deref_mut() {
                stats.add(&stage.name, dispatches, pass, copies);
            }
        }
        if let Some(t) = &self.timestamps {
            // Resolve the whole set (offsets must be 256-aligned); stages not run read 0.
            enc.resolve_query_set(&t.query_set, 0..t.count, &t.resolve, 0);
            enc.copy_buffer_to_buffer(&t.resolve, 0, &t.readback, 0, Some(t.count as u64 * 8));
            if let Some(stats) = stats {
                stats.other_copies += 1;
            }
        }
    }

    pub fn encode(&self, enc: &mut wgpu::CommandEncoder) {
        self.encode_stages(enc, 0..self.stages.len());
    }

    /// The first dispatch of each pipeline not in `seen` (which it adds), for [`warm_up`].
    // wgpu hashes a pipeline by its id, which its interior mutability does not change.
    #[allow(clippy::mutable_key_type)]
    fn first_dispatches<'p>(&'p self, seen: &mut std::collections::HashSet<wgpu::ComputePipeline>) -> Vec<&'p Dispatch> {
        let mut out = Vec::new();
        for step in &self.steps {
            if let Step::Dispatch(d) = step {
                if !d.groups.contains(&0) && seen.insert(d.pipeline.clone()) {
                    out.push(d);
                }
            }
        }
        out
    }

    /// Record, submit once, wait.
    /// Validation errors (an engine bug) become an Err instead of a panic or a log line.
    pub fn run(&self, ctx: &GpuContext) -> Result<()> {
        self.run_stages(ctx, 0..self.stages.len())
    }

    /// Record, submit and wait for stages `range` only (per-stage wall-clock timing).
    pub fn run_stages(&self, ctx: &GpuContext, range: std::ops::Range<usize>) -> Result<()> {
        ctx.check_lost()?;
        let scope = ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        self.encode_stages(&mut enc, range);
        let idx = ctx.queue.submit([enc.finish()]);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Gpu(format!("running the plan: {e}")));
        }
        ctx.wait(Some(idx))
    }

    /// GPU milliseconds per stage of the last completed run, when the adapter has timestamps.
    pub fn stage_gpu_ms(&self, ctx: &GpuContext) -> Result<Option<Vec<(String, f64)>>> {
        let Some(t) = &self.timestamps else { return Ok(None) };
        let slice = t.readback.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        ctx.wait(None)?;
        match rx.recv() {
            Ok(Ok(())) => {}
            _ => return Err(Error::Gpu("mapping timestamps failed".into())),
        }
        let period = ctx.queue.get_timestamp_period() as f64;
        let mut out = Vec::new();
        {
            let view = slice.get_mapped_range().map_err(|e| Error::Gpu(format!("timestamps: {e}")))?;
            let ticks: &[u64] = bytemuck::cast_slice(&view);
            for (i, s) in self.stages.iter().enumerate() {
                let (a, b) = (ticks[2 * i], ticks[2 * i + 1]);
                out.push((s.name.clone(), b.saturating_sub(a) as f64 * period / 1e6));
            }
        }
        t.readback.unmap();
        Ok(Some(out))
    }
}

/// The first dispatch of each distinct pipeline of `plans`, whole (its bind group, parameters
/// and workgroups), waited for. Run at load, it makes drivers that compile on first use
/// (lavapipe JIT-compiles a pipeline at its first dispatch) do so then, not in the first step,
/// and touches what that dispatch touches. What it writes is like a stale step's, and every step
/// writes what it reads. One submission, or one per pipeline with its time logged when debug
/// logging is on (`RUST_LOG=robouniview=debug`).
#[allow(clippy::mutable_key_type)] // see `Plan::first_dispatches`
pub(crate) fn warm_up<'a>(ctx: &GpuContext, plans: impl IntoIterator<Item = &'a Plan>) -> Result<usize> {
    let mut seen = std::collections::HashSet::new();
    let dispatches: Vec<&Dispatch> = plans.into_iter().flat_map(|p| p.first_dispatches(&mut seen)).collect();
    let each = log::log_enabled!(log::Level::Debug);
    for batch in dispatches.chunks(if each { 1 } else { dispatches.len().max(1) }) {
        let started = std::time::Instant::now();
        let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("warm-up") });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("warm-up"), timestamp_writes: None });
            for d in batch {
                pass.set_pipeline(&d.pipeline);
                pass.set_bind_group(0, &d.bind_group, &[]);
                pass.dispatch_workgroups(d.groups[0], d.groups[1], d.groups[2]);
            }
        }
        let idx = ctx.queue.submit([enc.finish()]);
        ctx.wait(Some(idx))?;
        if each {
            log::debug!("warm-up {}: {:.0} ms", batch[0].name, started.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(dispatches.len())
}
