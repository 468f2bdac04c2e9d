//! GPU tensors: an f32 storage buffer with a shape. Host <-> device copies live here.

use super::GpuContext;
use crate::error::{Error, Result};

#[derive(Clone, Debug)]
pub struct GpuTensor {
    pub buffer: wgpu::Buffer,
    pub shape: Vec<usize>,
}

/// Elements of `shape`, or an error naming `label` when the product overflows (a shape from a
/// file or a configuration is untrusted: a wrapped product would pass every later check).
pub fn checked_numel(label: &str, shape: &[usize]) -> Result<usize> {
    shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)).ok_or_else(|| Error::TooLarge {
        what: format!("tensor `{label}`"),
        message: format!("shape {shape:?} has more elements than the address space"),
    })
}

/// Bytes of `n` f32 values, or an error naming `label` when they overflow.
pub fn f32_bytes(label: &str, n: usize) -> Result<u64> {
    n.checked_mul(4)
        .and_then(|b| u64::try_from(b).ok())
        .ok_or_else(|| Error::TooLarge { what: format!("tensor `{label}`"), message: format!("{n} f32 values overflow a byte count") })
}

impl GpuTensor {
    /// Elements (saturating: a hand-built shape whose product overflows cannot pass a bounds check).
    pub fn numel(&self) -> usize {
        self.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)).unwrap_or(usize::MAX)
    }
    /// Rows when viewed as a matrix [rows, last dim].
    pub fn rows(&self) -> usize {
        self.numel() / self.cols().max(1)
    }
    pub fn cols(&self) -> usize {
        *self.shape.last().unwrap_or(&1)
    }
    /// The first `n` (at most all) entries of the leading dimension, on the same buffer: a plan
    /// over fewer items than the buffer was sized for.
    pub fn leading(&self, n: usize) -> GpuTensor {
        let mut shape = self.shape.clone();
        if let Some(d) = shape.first_mut() {
            *d = n.min(*d);
        }
        GpuTensor { buffer: self.buffer.clone(), shape }
    }
}

const STORAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE.union(wgpu::BufferUsages::COPY_SRC).union(wgpu::BufferUsages::COPY_DST);

impl GpuContext {
    /// A zero-filled f32 tensor (its size checked against the adapter's limits first).
    pub fn tensor(&self, label: &str, shape: &[usize]) -> Result<GpuTensor> {
        let bytes = self.check_tensor(label, shape)?;
        let buffer = self.create_buffer(label, bytes, STORAGE)?;
        Ok(GpuTensor { buffer, shape: shape.to_vec() })
    }

    /// The bytes an f32 tensor of `shape` takes, or an error naming it when the size overflows
    /// or passes the adapter's limits for a storage buffer. Allocates nothing: a caller checks its
    /// sizes with this before it builds host data for them.
    pub fn check_tensor(&self, label: &str, shape: &[usize]) -> Result<u64> {
        let bytes = f32_bytes(label, checked_numel(label, shape)?)?;
        self.check_buffer_size(label, bytes, STORAGE)?;
        Ok(bytes)
    }

    /// A tensor holding `data`, which must have `shape`'s element count.
    pub fn upload(&self, label: &str, shape: &[usize], data: &[f32]) -> Result<GpuTensor> {
        let t = self.tensor(label, shape)?;
        self.write(&t, data)?;
        Ok(t)
    }

    /// Raw bytes into a fresh buffer (u32 tables, f16 weights), zero-padded to a multiple of 4.
    pub fn upload_bytes(&self, label: &str, bytes: &[u8]) -> Result<wgpu::Buffer> {
        let padded = bytes.len().next_multiple_of(4);
        self.upload_with(label, padded as u64, |mut view| {
            let (mut data, mut pad) = view.slice(..).split_at(bytes.len());
            data.copy_from_slice(bytes);
            pad.fill(0);
        })
    }

    /// A fresh storage buffer of `bytes` (a multiple of 4) whose contents `fill` writes straight
    /// into the queue's staging memory: an upload without a host copy of its own.
    pub fn upload_with(&self, label: &str, bytes: u64, fill: impl FnOnce(wgpu::WriteOnly<[u8]>)) -> Result<wgpu::Buffer> {
        if !bytes.is_multiple_of(4) {
            return Err(Error::BadInput { what: format!("upload `{label}`"), message: format!("{bytes} bytes, not a multiple of 4") });
        }
        let buffer = self.create_buffer(label, bytes, STORAGE)?;
        if let Some(size) = std::num::NonZeroU64::new(bytes) {
            let scope = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
            let view = self.queue.write_buffer_with(&buffer, 0, size);
            match view {
                Some(mut view) => fill(view.slice(..)),
                None => {
                    let e = pollster::block_on(scope.pop()).map(|e| format!(": {e}")).unwrap_or_default();
                    return Err(Error::OutOfMemory(format!("staging for buffer `{label}` ({bytes} bytes){e}")));
                }
            }
            if let Some(e) = pollster::block_on(scope.pop()) {
                return Err(Error::OutOfMemory(format!("staging for buffer `{label}` ({bytes} bytes): {e}")));
            }
            self.note_upload(bytes)?;
        }
        Ok(buffer)
    }

    pub fn write(&self, t: &GpuTensor, data: &[f32]) -> Result<()> {
        // `numel` saturates, so a hand-built tensor whose shape overflows never matches.
        if data.len() != t.numel() {
            return Err(Error::BadInput {
                what: "tensor upload".into(),
                message: format!("{} values for shape {:?}", data.len(), t.shape),
            });
        }
        if !data.is_empty() {
            self.queue.write_buffer(&t.buffer, 0, bytemuck::cast_slice(data));
            self.note_upload(data.len() as u64 * 4)?;
        }
        Ok(())
    }

    /// Write `data` at element `offset` of a tensor.
    pub fn write_at(&self, t: &GpuTensor, offset: usize, data: &[f32]) -> Result<()> {
        if offset.checked_add(data.len()).is_none_or(|end| end > t.numel()) {
            return Err(Error::BadInput {
                what: "tensor upload".into(),
                message: format!("{} values at {offset} exceed shape {:?}", data.len(), t.shape),
            });
        }
        if !data.is_empty() {
            self.queue.write_buffer(&t.buffer, f32_bytes("write", offset)?, bytemuck::cast_slice(data));
        }
        Ok(())
    }

    /// Copy a tensor back to the host (allocates a staging buffer: for tests and verify,
    /// the per-step path uses [`Readback`]).
    pub fn read(&self, t: &GpuTensor) -> Result<Vec<f32>> {
        let bytes = f32_bytes("read", t.numel())?;
        if bytes > t.buffer.size() {
            return Err(Error::BadInput { what: "tensor read".into(), message: format!("shape {:?} exceeds its buffer", t.shape) });
        }
        let rb = Readback::new(self, "read", bytes)?;
        let mut enc = self.device.create_command_encoder(&Default::default());
        rb.copy_from(&mut enc, &t.buffer, 0, bytes);
        let idx = self.queue.submit([enc.finish()]);
        self.wait(Some(idx))?;
        let mut out = vec![0f32; t.numel()];
        rb.read_into(self, &mut out)?;
        Ok(out)
    }
}

/// A preallocated staging buffer for reading results back every step without allocating.
pub struct Readback {
    buffer: wgpu::Buffer,
    size: u64,
}

impl Readback {
    pub fn new(ctx: &GpuContext, label: &str, size: u64) -> Result<Self> {
        let size = size.max(4).next_multiple_of(4);
        let buffer = ctx.create_buffer(label, size, wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST)?;
        Ok(Self { buffer, size })
    }

    pub fn copy_from(&self, enc: &mut wgpu::CommandEncoder, src: &wgpu::Buffer, offset: u64, size: u64) {
        self.copy_from_at(enc, src, offset, 0, size);
    }

    /// Copy `size` bytes of `src` from `offset` to byte `at` of the readback (clipped to it);
    /// returns the number of copies recorded (0 when nothing is left to copy).
    pub fn copy_from_at(&self, enc: &mut wgpu::CommandEncoder, src: &wgpu::Buffer, offset: u64, at: u64, size: u64) -> usize {
        let size = size.min(self.size.saturating_sub(at));
        if size > 0 {
            enc.copy_buffer_to_buffer(src, offset, &self.buffer, at, Some(size));
            1
        } else {
            0
        }
    }

    /// Map (after the copy's submission completed) and copy out `out.len()` floats.
    pub fn read_into(&self, ctx: &GpuContext, out: &mut [f32]) -> Result<()> {
        let bytes = f32_bytes("readback", out.len())?;
        if bytes > self.size {
            return Err(Error::Gpu(format!("readback of {bytes} bytes into a {}-byte buffer", self.size)));
        }
        if bytes == 0 {
            return Ok(());
        }
        let slice = self.buffer.slice(0..bytes);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        ctx.wait(None)?;
        match rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(Error::Gpu(format!("mapping readback buffer: {e}"))),
            Err(_) => return Err(Error::DeviceLost("readback never completed".into())),
        }
        {
            let view = slice.get_mapped_range().map_err(|e| Error::Gpu(format!("mapped range: {e}")))?;
            out.copy_from_slice(bytemuck::cast_slice(&view));
        }
        self.buffer.unmap();
        Ok(())
    }
}
