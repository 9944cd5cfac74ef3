// Conv2d f32 (plan op Conv2d): y = act(conv(x, w) + bias + residual), batch 1.
// x: NCHW [in_c, in_h, in_w]; w: [out_c, in_c, kh, kw]; y, residual: [out_c, out_h, out_w].
// Register-blocked, barrier-free: each invocation computes OC_TILE output channels × PX_TILE
// consecutive output pixels (flattened oy·out_w + ox), so every input load feeds OC_TILE
// FMAs and every weight load PX_TILE. Ragged tiles clamp their reads and skip their writes.

struct Params {
    x_off: u32,
    w_off: u32,
    b_off: u32,
    res_off: u32,
    y_off: u32,
    in_c: u32,
    in_h: u32,
    in_w: u32,
    out_c: u32,
    out_h: u32,
    out_w: u32,
    kh: u32,
    kw: u32,
    stride: u32,
    pad: u32,
    flags: u32,
    act: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<storage, read_write> mem: array<u32>;
@group(0) @binding(1) var<uniform> p: Params;

const WORKGROUP: u32 = 64u;
const OC_TILE: u32 = 4u;
const PX_TILE: u32 = 4u;
const HAS_BIAS: u32 = 1u;
const HAS_RESIDUAL: u32 = 2u;
const ACT_RELU: u32 = 1u;
const ACT_GELU: u32 = 2u;

// Exact GELU x·Φ(x) with the CPU kernel's erfc fit (Numerical Recipes' erfcc), in f32.
fn gelu(x: f32) -> f32 {
    let z = abs(x) * 0.70710678118654752;
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418
        + t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587
        + t * (-0.82215223 + t * 0.17087277))))))));
    let erfc = t * exp(poly);
    // 1 + erf(x/√2) = 2 − erfc(|x|/√2) for x ≥ 0, erfc(|x|/√2) for x < 0.
    return 0.5 * x * select(2.0 - erfc, erfc, x < 0.0);
}

fn activate(v: f32) -> f32 {
    if p.act == ACT_RELU {
        return max(v, 0.0);
    }
    if p.act == ACT_GELU {
        return gelu(v);
    }
    return v;
}

// The epilogue of one output channel's PX_TILE pixels (bias, then residual, then act).
fn store_row(oc: u32, acc: vec4<f32>, px0: u32, n: u32) {
    if oc >= p.out_c {
        return;
    }
    var bias = 0.0;
    if (p.flags & HAS_BIAS) != 0u {
        bias = bitcast<f32>(mem[p.b_off + oc]);
    }
    for (var q = 0u; q < PX_TILE; q++) {
        let j = px0 + q;
        if j >= n {
            return;
        }
        var v = acc[q] + bias;
        if (p.flags & HAS_RESIDUAL) != 0u {
            v += bitcast<f32>(mem[p.res_off + oc * n + j]);
        }
        mem[p.y_off + oc * n + j] = bitcast<u32>(activate(v));
    }
}

@compute @workgroup_size(WORKGROUP)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = p.out_h * p.out_w;
    let px_tiles = (n + PX_TILE - 1u) / PX_TILE;
    let oc_tiles = (p.out_c + OC_TILE - 1u) / OC_TILE;
    // 2-D grids only when one dimension's 65 535 workgroups do not suffice.
    let t = gid.y * (nwg.x * WORKGROUP) + gid.x;
    if n == 0u || t >= px_tiles * oc_tiles {
        return;
    }
    // Neighbouring invocations share the output channels (same weights), adjacent pixels.
    let px0 = (t % px_tiles) * PX_TILE;
    let oc0 = (t / px_tiles) * OC_TILE;
    let j = min(vec4<u32>(px0) + vec4<u32>(0u, 1u, 2u, 3u), vec4<u32>(n - 1u));
    let iy0 = vec4<i32>((j / p.out_w) * p.stride) - i32(p.pad);
    let ix0 = vec4<i32>((j % p.out_w) * p.stride) - i32(p.pad);
    let taps = p.kh * p.kw;
    let depth = p.in_c * taps;
    let last = p.out_c - 1u;
    let w0 = p.w_off + min(oc0, last) * depth;
    let w1 = p.w_off + min(oc0 + 1u, last) * depth;
    let w2 = p.w_off + min(oc0 + 2u, last) * depth;
    let w3 = p.w_off + min(oc0 + 3u, last) * depth;
    let h = i32(p.in_h);
    let w = i32(p.in_w);
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var ic = 0u; ic < p.in_c; ic++) {
        let plane = p.x_off + ic * p.in_h * p.in_w;
        for (var ky = 0u; ky < p.kh; ky++) {
            let iy = iy0 + i32(ky);
            let row_ok = (iy >= vec4<i32>(0)) & (iy < vec4<i32>(h));
            for (var kx = 0u; kx < p.kw; kx++) {
                let ix = ix0 + i32(kx);
                let ok = row_ok & (ix >= vec4<i32>(0)) & (ix < vec4<i32>(w));
                // Out-of-image taps read the plane's first word and are zeroed.
                let at = vec4<u32>(select(vec4<i32>(0), iy * w + ix, ok)) + plane;
                let loaded = vec4<f32>(
                    bitcast<f32>(mem[at.x]),
                    bitcast<f32>(mem[at.y]),
                    bitcast<f32>(mem[at.z]),
                    bitcast<f32>(mem[at.w]),
                );
                let xv = select(vec4<f32>(0.0), loaded, ok);
                let tap = ic * taps + ky * p.kw + kx;
                acc0 += bitcast<f32>(mem[w0 + tap]) * xv;
                acc1 += bitcast<f32>(mem[w1 + tap]) * xv;
                acc2 += bitcast<f32>(mem[w2 + tap]) * xv;
                acc3 += bitcast<f32>(mem[w3 + tap]) * xv;
            }
        }
    }
    store_row(oc0, acc0, px0, n);
    store_row(oc0 + 1u, acc1, px0, n);
    store_row(oc0 + 2u, acc2, px0, n);
    store_row(oc0 + 3u, acc3, px0, n);
}
