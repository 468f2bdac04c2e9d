// flags |= bit when any of x[offset .. offset + n] is NaN or infinite: the policy's guard at stage
// boundaries, so a broken model returns an error instead of a finite, wrong action.
// The test is on the bits (exponent all ones), since WGSL lets compilers assume floats are finite
// and fold `x != x` away.
#params CheckFiniteParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<u32>;
@group(0) @binding(2) var<storage, read_write> flags: array<atomic<u32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let lanes = nwg.x * 64u;
    var bad = false;
    for (var j = 0u; j < p.per_invocation; j++) {
        // Strided so neighbouring lanes read neighbouring words.
        let i = j * lanes + gid.x;
        if (i < p.n) {
            bad = bad || (x[p.offset + i] & 0x7f800000u) == 0x7f800000u;
        }
    }
    if (bad) { atomicOr(&flags[0], p.bit); }
}
