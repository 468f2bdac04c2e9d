//! The CPU family's row-vector kernel (`shaders/matmul_cpu.wgsl`, 16 columns per lane): every
//! weight read once for up to 32 rows (the decoder's tokens, the LSTM, the heads); taller
//! products in blocks of 32 rows. Runs where the CPU tiles run (`cpu_tiles::supports`); its
//! `LSTM` variants step the cell in the epilogue.

use super::{cpu_tiles, MatmulKey, Product};
use crate::error::Result;
use crate::gpu::PlanBuilder;

/// Columns of a workgroup: 8 lanes x 16 (two panels).
const COLS: usize = 128;
const _: () = assert!(COLS == 2 * cpu_tiles::COLS);

pub(super) fn record(plan: &mut PlanBuilder, p: Product, key: MatmulKey) -> Result<()> {
    cpu_tiles::record_blocks(plan, p, key, COLS)
}
