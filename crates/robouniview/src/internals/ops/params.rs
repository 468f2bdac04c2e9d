// The kernels' interface to the host, defined once: the activation codes and flag bits the
// kernels read, and every kernel's uniform `Params` (binding 0). The library compiles this file
// as `ops::params`; `build.rs` includes it too and writes the WGSL side from it: `#params NAME`
// in a shader becomes `struct Params { ... }` with these fields in this order, and each code or
// constant is a name a shader can substitute (`{{ACT_GELU}}`, `{{MATMUL_HAS_BIAS}}`).
//
// Keep this file to the three macro invocations (build.rs reads them with macros of its own) and
// the Params fields to u32, i32 and f32, whose WGSL uniform layout is the `#[repr(C)]` one.
// `tests/it/kernel_sources.rs` checks every kernel's Params offsets against these structs.

activation_codes! {
    /// The activation fused into a matmul: its code is bits 0-7 of the matmul flags and, in the
    /// shaders, `ACT_<NAME>` (`ACT_QUICK_GELU`; see `shaders/common/activation.wgsl`).
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Activation {
        None = 0,
        /// x sigmoid(1.702 x) (CLIP).
        QuickGelu = 1,
        /// The exact (erf) GELU.
        Gelu = 2,
        Relu = 3,
        Tanh = 4,
        Sigmoid = 5,
    }
}

kernel_constants! {
    /// Matmul flags bits 0-7: the [`Activation`] code.
    pub const MATMUL_ACT_MASK: u32 = 0xff;
    /// Matmul flags bit 8: a bias is bound.
    pub const MATMUL_HAS_BIAS: u32 = 0x100;
    /// Matmul flags bit 9: add into y (a fused residual).
    pub const MATMUL_ACCUMULATE: u32 = 0x200;
    /// Texels per row of a weight stored as a texture ([`crate::ops::Placement`]).
    pub const TEXTURE_WIDTH: u32 = 2048;
}

kernel_params! {
    /// `matmul_*`: y rows at `y_offset + row * ldy`, x rows at `x_offset + row * ldx` (f32
    /// elements); flags: [`MATMUL_ACT_MASK`], [`MATMUL_HAS_BIAS`], [`MATMUL_ACCUMULATE`].
    /// `h_offset`: the `LSTM` variants' first h output (the others ignore it).
    pub struct MatmulParams {
        pub m: u32,
        pub n: u32,
        pub k: u32,
        pub flags: u32,
        pub x_offset: u32,
        pub ldx: u32,
        pub y_offset: u32,
        pub ldy: u32,
        pub h_offset: u32,
    }

    /// `attention` and `attention_cpu`: offsets and strides in vec4 units;
    /// flags bit 0: a key mask is bound. `q_first`: the first query of a dispatch (the CPU
    /// kernel adds it to its tiles' first rows; the host passes 0, the other kernels ignore it).
    pub struct AttentionParams {
        pub batch: u32,
        pub heads: u32,
        pub seq_q: u32,
        pub seq_k: u32,
        pub head_dim4: u32,
        pub q_stride4: u32,
        pub k_stride4: u32,
        pub o_stride4: u32,
        pub q_offset4: u32,
        pub k_offset4: u32,
        pub v_offset4: u32,
        pub causal: u32,
        pub scale: f32,
        pub alibi_max: f32,
        pub flags: u32,
        pub v_stride4: u32,
        pub q_first: u32,
        pub pad0: u32,
        pub pad1: u32,
        pub pad2: u32,
    }

    /// `layernorm`: flags bit 0: a beta (bias) is bound. Each row holds `groups` LayerNorms of
    /// `dim` side by side, group g normalised with gamma/beta `g * dim ..`.
    pub struct LayerNormParams {
        pub rows: u32,
        pub dim: u32,
        pub groups: u32,
        pub flags: u32,
        pub eps: f32,
        pub x_offset: u32,
        pub ldx: u32,
        pub y_offset: u32,
        pub ldy: u32,
    }

    /// `add`.
    pub struct AddParams {
        pub n: u32,
        pub b_len: u32,
        pub a_offset: u32,
        pub b_offset: u32,
        pub y_offset: u32,
        pub _p0: u32,
        pub _p1: u32,
        pub _p2: u32,
    }

    /// `copy`.
    pub struct CopyParams {
        pub n: u32,
        pub x_offset: u32,
        pub y_offset: u32,
        pub _p: u32,
    }

    /// `scale_rows`.
    pub struct ScaleRowsParams {
        pub rows: u32,
        pub cols: u32,
        pub _p0: u32,
        pub _p1: u32,
    }

    /// `patchify`.
    pub struct PatchifyParams {
        pub batch: u32,
        pub size: u32,
        pub psize: u32,
        pub grid: u32,
    }

    /// `vit_embed`.
    pub struct VitEmbedParams {
        pub batch: u32,
        pub tokens: u32,
        pub width: u32,
        pub _p: u32,
    }

    /// `max_rows`.
    pub struct MaxRowsParams {
        pub rows: u32,
        pub cols: u32,
        pub _p0: u32,
        pub _p1: u32,
    }

    /// `lstm_cell`: flags bit 0: the previous cell state is zero.
    pub struct LstmCellParams {
        pub hidden: u32,
        pub gates_offset: u32,
        pub h_offset: u32,
        pub flags: u32,
    }

    /// `cosformer_feats`: mode 0 q features, 1 k features transposed, 2 one head's augmented v.
    pub struct CosformerFeatsParams {
        pub seq: u32,
        pub heads: u32,
        pub head_dim: u32,
        pub mode: u32,
        pub pad: u32,
        pub head: u32,
        pub _p0: u32,
        pub _p1: u32,
    }

    /// `cosformer_norm`.
    pub struct CosformerNormParams {
        pub seq: u32,
        pub heads: u32,
        pub head_dim: u32,
        pub pad: u32,
    }

    /// `ms_deform_attn`.
    pub struct DeformParams {
        pub queries: u32,
        pub heads: u32,
        pub head_dim: u32,
        pub levels: u32,
        pub points: u32,
        pub cams: u32,
        pub grid: u32,
        pub value_rows_per_cam: u32,
    }

    /// `conv3d`: flags bit 0: ReLU; bit 1: a residual is added. `k` is the cube's edge (odd).
    pub struct Conv3dParams {
        pub cin: u32,
        pub cout: u32,
        pub cout_pad: u32,
        pub d: u32,
        pub h: u32,
        pub w: u32,
        pub k: u32,
        pub flags: u32,
    }

    /// `max_pool3d`: [c, d, h, w] -> [c, od, oh, ow].
    pub struct MaxPool3dParams {
        pub c: u32,
        pub d: u32,
        pub h: u32,
        pub w: u32,
        pub od: u32,
        pub oh: u32,
        pub ow: u32,
        pub _p0: u32,
    }

    /// `upsample_trilinear`: [c, d, h, w] -> [c, od, oh, ow]; flags bit 0: a skip is added.
    pub struct UpsampleTrilinearParams {
        pub c: u32,
        pub d: u32,
        pub h: u32,
        pub w: u32,
        pub od: u32,
        pub oh: u32,
        pub ow: u32,
        pub flags: u32,
    }

    /// `transpose`: y = x^T for x viewed as [rows, cols].
    pub struct TransposeParams {
        pub rows: u32,
        pub cols: u32,
        pub _p0: u32,
        pub _p1: u32,
    }

    /// `check_finite`: `bit` is or-ed into the flags word when a value of
    /// `x[offset .. offset + n]` is NaN or infinite; each invocation checks `per_invocation` values.
    pub struct CheckFiniteParams {
        pub n: u32,
        pub bit: u32,
        pub offset: u32,
        pub per_invocation: u32,
    }
}
