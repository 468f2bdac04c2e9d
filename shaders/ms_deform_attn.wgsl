// Multi-scale deformable attention core (Deformable-DETR's ms_deform_attn_core_pytorch):
// for query q and head h, softmax the L*P attention logits, then sum over levels and points of
//   weight * bilinear(value[level], ref[q, l] + offset[q, h, l, p] / (G, G))
// with grid_sample(align_corners=False, padding zeros) semantics: pixel = loc * G - 0.5, corners
// outside the map contribute zero. Levels share value maps: level l reads camera map l % cams
// (the value sequence repeats the cameras' tokens per z anchor). One invocation per
// (q, h, 4 channels).
#params DeformParams
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> value: array<vec4<f32>>;   // [cams*G*G, heads*hd]
@group(0) @binding(2) var<storage, read> offsets: array<f32>;       // [Q, heads*L*P*2] (x, y)
@group(0) @binding(3) var<storage, read> logits: array<f32>;        // [Q, heads*L*P]
@group(0) @binding(4) var<storage, read> ref_pts: array<f32>;       // [Q, L, 2] (x, y)
@group(0) @binding(5) var<storage, read_write> o: array<vec4<f32>>; // [Q, heads*hd]

fn corner(cam: u32, yy: i32, xx: i32, c4: u32, width4: u32) -> vec4<f32> {
    let g = i32(p.grid);
    if (yy < 0 || xx < 0 || yy >= g || xx >= g) { return vec4<f32>(0.0); }
    let row = cam * p.value_rows_per_cam + u32(yy) * p.grid + u32(xx);
    return value[row * width4 + c4];
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = gid.y * nwg.x * 64u + gid.x;
    let hd4 = p.head_dim / 4u;
    let width4 = p.heads * hd4;
    if (idx >= p.queries * width4) { return; }
    let q = idx / width4;
    let h = (idx % width4) / hd4;
    let c4 = idx % width4;
    let lp = p.levels * p.points;
    let lbase = (q * p.heads + h) * lp;
    var mx = -3.0e38;
    for (var t = 0u; t < lp; t++) { mx = max(mx, logits[lbase + t]); }
    var z = 0.0;
    for (var t = 0u; t < lp; t++) { z += exp(logits[lbase + t] - mx); }
    let g = f32(p.grid);
    var acc = vec4<f32>(0.0);
    for (var l = 0u; l < p.levels; l++) {
        let rx = ref_pts[(q * p.levels + l) * 2u];
        let ry = ref_pts[(q * p.levels + l) * 2u + 1u];
        let cam = l % p.cams;
        for (var pt = 0u; pt < p.points; pt++) {
            let t = l * p.points + pt;
            let w = exp(logits[lbase + t] - mx) / z;
            let ob = (lbase + t) * 2u;
            let px = (rx + offsets[ob] / g) * g - 0.5;
            let py = (ry + offsets[ob + 1u] / g) * g - 0.5;
            if (!(px > -1.0 && py > -1.0 && px < g && py < g)) { continue; }
            let x0 = floor(px);
            let y0 = floor(py);
            let fx = px - x0;
            let fy = py - y0;
            let xi = i32(x0);
            let yi = i32(y0);
            let v = corner(cam, yi, xi, c4, width4) * ((1.0 - fy) * (1.0 - fx))
                  + corner(cam, yi, xi + 1, c4, width4) * ((1.0 - fy) * fx)
                  + corner(cam, yi + 1, xi, c4, width4) * (fy * (1.0 - fx))
                  + corner(cam, yi + 1, xi + 1, c4, width4) * (fy * fx);
            acc += w * v;
        }
    }
    o[idx] = acc;
}
