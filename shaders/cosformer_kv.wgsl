// cosFormer, first half: per head, the key-value summary of the re-weighted keys
//   kv[h, a, d] = sum_j k~_j[a] v_j[d],   ksum[h, a] = sum_j k~_j[a],
// with k~_j = [k_j sin(pi (j+1) / 2m), k_j cos(pi (j+1) / 2m)] (a < hd: sin half, else cos half).
// k has already been through ReLU (fused into its projection). One invocation per (h, a, d);
// the d == hd column slot writes ksum. The sin/cos weights come from a table computed once
// (`trig`: [sin(pi (i+1) / 2m) for i < m, then the cosines]): trigonometry in the inner loop
// would dominate on a CPU adapter.
struct Params { seq: u32, heads: u32, head_dim: u32, m: f32 }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> k: array<f32>;   // [seq, heads*hd]
@group(0) @binding(2) var<storage, read> v: array<f32>;   // [seq, heads*hd]
@group(0) @binding(3) var<storage, read> trig: array<f32>;      // [2, seq]: sines, then cosines
@group(0) @binding(4) var<storage, read_write> kv: array<f32>;  // [heads, 2hd, hd+1] (last column: ksum)

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.y * nwg.x * 64u + gid.x;
    let hd = p.head_dim;
    let cols = hd + 1u;
    if (idx >= p.heads * 2u * hd * cols) { return; }
    let d = idx % cols;
    let a = (idx / cols) % (2u * hd);
    let h = idx / (cols * 2u * hd);
    let width = p.heads * hd;
    let kc = h * hd + (a % hd);
    let tbase = select(p.seq, 0u, a < hd);
    var acc = 0.0;
    for (var j = 0u; j < p.seq; j++) {
        let kt = k[j * width + kc] * trig[tbase + j];
        if (d == hd) {
            acc += kt;
        } else {
            acc += kt * v[j * width + h * hd + d];
        }
    }
    kv[idx] = acc;
}
