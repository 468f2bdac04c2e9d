//! GPU tensors: an f32 storage buffer with a shape. Host <-> device copies live here.

use super::GpuContext;
use crate::error::{Error, Result};

#[derive(Clone, Debug)]
pub struct GpuTensor {
    pub buffer: wgpu::Buffer,
    pub shape: Vec<usize>,
}

impl GpuTensor {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    /// Rows when viewed as a matrix [rows, last dim].
    pub fn rows(&self) -> usize {
        self.numel() / self.cols().max(1)
    }
    pub fn cols(&self) -> usize {
        *self.shape.last().unwrap_or(&1)
    }
}

const STORAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE.union(wgpu::BufferUsages::COPY_SRC).union(wgpu::BufferUsages::COPY_DST);

impl GpuContext {
    /// A zero-filled f32 tensor.
    pub fn tensor(&self, label: &str, shape: &[usize]) -> Result<GpuTensor> {
        let n: usize = shape.iter().product();
        let buffer = self.create_buffer(label, (n * 4) as u64, STORAGE)?;
        Ok(GpuTensor { buffer, shape: shape.to_vec() })
    }

    /// A tensor holding `data`, which must have `shape`'s element count.
    pub fn upload(&self, label: &str, shape: &[usize], data: &[f32]) -> Result<GpuTensor> {
        let t = self.tensor(label, shape)?;
        self.write(&t, data)?;
        Ok(t)
    }

    /// Raw bytes into a fresh buffer (u32 tables, f16 weights).
    pub fn upload_bytes(&self, label: &str, bytes: &[u8]) -> Result<wgpu::Buffer> {
        let buffer = self.create_buffer(label, bytes.len() as u64, STORAGE)?;
        if !bytes.is_empty() {
            let mut padded;
            let data = if bytes.len().is_multiple_of(4) {
                bytes
            } else {
                padded = bytes.to_vec();
                padded.resize(bytes.len().next_multiple_of(4), 0);
                &padded
            };
            self.queue.write_buffer(&buffer, 0, data);
            self.note_upload(data.len() as u64)?;
        }
        Ok(buffer)
    }

    pub fn write(&self, t: &GpuTensor, data: &[f32]) -> Result<()> {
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
        if offset + data.len() > t.numel() {
            return Err(Error::BadInput {
                what: "tensor upload".into(),
                message: format!("{} values at {offset} exceed shape {:?}", data.len(), t.shape),
            });
        }
        if !data.is_empty() {
            self.queue.write_buffer(&t.buffer, (offset * 4) as u64, bytemuck::cast_slice(data));
        }
        Ok(())
    }

    /// Copy a tensor back to the host (allocates a staging buffer: for tests and verify,
    /// the per-step path uses [`Readback`]).
    pub fn read(&self, t: &GpuTensor) -> Result<Vec<f32>> {
        let rb = Readback::new(self, "read", (t.numel() * 4) as u64)?;
        let mut enc = self.device.create_command_encoder(&Default::default());
        rb.copy_from(&mut enc, &t.buffer, 0, (t.numel() * 4) as u64);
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
        enc.copy_buffer_to_buffer(src, offset, &self.buffer, 0, Some(size.min(self.size)));
    }

    /// Map (after the copy's submission completed) and copy out `out.len()` floats.
    pub fn read_into(&self, ctx: &GpuContext, out: &mut [f32]) -> Result<()> {
        let bytes = (out.len() * 4) as u64;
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
