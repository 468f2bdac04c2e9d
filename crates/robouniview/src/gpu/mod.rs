//! Device ownership, buffers, recorded dispatch plans and the kernel sources.
mod context;
pub mod kernels;
mod plan;
mod tensor;

pub use context::{describe_adapter, list_adapters, make_instance, AdapterKind, BackendChoice, GpuContext, GpuOptions, KernelTier};
pub use plan::{groups_1d, Binding, Plan, PlanBuilder, PlanStats, Stage, StageCounts};
pub use tensor::{checked_numel, f32_bytes, GpuTensor, Readback};
