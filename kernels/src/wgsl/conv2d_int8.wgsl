// Conv2d int8 (plan op Conv2dInt8), the arithmetic of kernels::cpu::conv::int8::conv2d_int8:
//   q(x)  = u32(clamp(x · inv_scale + zero_point, 0, 127) + 0.5)   (7-bit, per tensor)
//   acc   = Σₖ q(x)ₖ · wₖ   (int32; taps outside the image are q = zero_point)
//   y     = act(f32(acc − zero_point · row_sum[c]) · (x_scale · w_scale[c]) + bias + residual)
// Weights: [out_c, k_words] words, k = in_c·kh·kw in (ic, ky, kx) order zero padded to
// 4·k_words; word j of a row holds elements 4j..4j+3, byte l = element 4j+l (little-endian).
// Activations 0..=127 are non-negative as i8, so signed×signed dot4I8Packed equals the CPU's
// u8×i8 products exactly. Register-blocked like conv2d.wgsl: OC_TILE channels × PX_TILE pixels.

struct Params {
    x_off: u32,
    w_off: u32,
    scales_off: u32,
    row_sums_off: u32,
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
    k_words: u32,
    flags: u32,
    act: u32,
    x_inv_scale: f32,
    x_scale: f32,
    zero_point: u32,
    // Always 1.0: multiplying by a value the compiler cannot see keeps x · inv_scale rounded
    // on its own (as on the CPU) even where the driver contracts a · b + c into an FMA.
    unit: f32,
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

// The CPU's quantize_input, operation for operation.
fn quantize(x: vec4<f32>) -> vec4<u32> {
    let scaled = (x * p.x_inv_scale) * p.unit;
    let clamped = clamp(scaled + f32(p.zero_point), vec4<f32>(0.0), vec4<f32>(127.0));
    return vec4<u32>(clamped + 0.5);
}

fn store_row(oc: u32, acc: vec4<i32>, px0: u32, n: u32) {
    if oc >= p.out_c {
        return;
    }
    let correction = i32(p.zero_point) * bitcast<i32>(mem[p.row_sums_off + oc]);
    let scale = p.x_scale * bitcast<f32>(mem[p.scales_off + oc]);
    var bias = 0.0;
    if (p.flags & HAS_BIAS) != 0u {
        bias = bitcast<f32>(mem[p.b_off + oc]);
    }
    for (var q = 0u; q < PX_TILE; q++) {
        let j = px0 + q;
        if j >= n {
            return;
        }
        var v = f32(acc[q] - correction) * scale;
        if (p.flags & HAS_BIAS) != 0u {
            v += bias;
        }
        if (p.flags & HAS_RESIDUAL) != 0u {
            v += bitcast<f32>(mem[p.res_off + oc * n + j]);
        }
        mem[p.y_off + oc * n + j] = bitcast<u32>(activate(v));
    }
}

fn dot4(a: vec4<u32>, w: u32) -> vec4<i32> {
    return vec4<i32>(
        dot4I8Packed(a.x, w),
        dot4I8Packed(a.y, w),
        dot4I8Packed(a.z, w),
        dot4I8Packed(a.w, w),
    );
}

@compute @workgroup_size(WORKGROUP)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = p.out_h * p.out_w;
    let px_tiles = (n + PX_TILE - 1u) / PX_TILE;
    let oc_tiles = (p.out_c + OC_TILE - 1u) / OC_TILE;
    let t = gid.y * (nwg.x * WORKGROUP) + gid.x;
    if n == 0u || t >= px_tiles * oc_tiles {
        return;
    }
    let px0 = (t % px_tiles) * PX_TILE;
    let oc0 = (t / px_tiles) * OC_TILE;
    let j = min(vec4<u32>(px0) + vec4<u32>(0u, 1u, 2u, 3u), vec4<u32>(n - 1u));
    let iy0 = vec4<i32>((j / p.out_w) * p.stride) - i32(p.pad);
    let ix0 = vec4<i32>((j % p.out_w) * p.stride) - i32(p.pad);
    let depth = p.in_c * p.kh * p.kw;
    let last = p.out_c - 1u;
    let w0 = p.w_off + min(oc0, last) * p.k_words;
    let w1 = p.w_off + min(oc0 + 1u, last) * p.k_words;
    let w2 = p.w_off + min(oc0 + 2u, last) * p.k_words;
    let w3 = p.w_off + min(oc0 + 3u, last) * p.k_words;
    let h = i32(p.in_h);
    let w = i32(p.in_w);
    let zp = vec4<u32>(p.zero_point);
    var acc0 = vec4<i32>(0);
    var acc1 = vec4<i32>(0);
    var acc2 = vec4<i32>(0);
    var acc3 = vec4<i32>(0);
    // The tap (ic, ky, kx) of element e, advanced with e instead of divided out.
    var ic = 0u;
    var ky = 0u;
    var kx = 0u;
    for (var kw_i = 0u; kw_i < p.k_words; kw_i++) {
        // Four pixels' activation words for elements 4·kw_i .. 4·kw_i + 3 (0 past depth).
        var a = vec4<u32>(0u);
        for (var lane = 0u; lane < 4u; lane++) {
            if kw_i * 4u + lane >= depth {
                break;
            }
            let iy = iy0 + i32(ky);
            let ix = ix0 + i32(kx);
            let ok = (iy >= vec4<i32>(0)) & (iy < vec4<i32>(h)) & (ix >= vec4<i32>(0)) & (ix < vec4<i32>(w));
            let at = vec4<u32>(select(vec4<i32>(0), iy * w + ix, ok)) + p.x_off + ic * p.in_h * p.in_w;
            let x = vec4<f32>(
                bitcast<f32>(mem[at.x]),
                bitcast<f32>(mem[at.y]),
                bitcast<f32>(mem[at.z]),
                bitcast<f32>(mem[at.w]),
            );
            let q = select(zp, quantize(x), ok);
            a |= q << vec4<u32>(8u * lane);
            kx += 1u;
            if kx == p.kw {
                kx = 0u;
                ky += 1u;
                if ky == p.kh {
                    ky = 0u;
                    ic += 1u;
                }
            }
        }
        acc0 += dot4(a, mem[w0 + kw_i]);
        acc1 += dot4(a, mem[w1 + kw_i]);
        acc2 += dot4(a, mem[w2 + kw_i]);
        acc3 += dot4(a, mem[w3 + kw_i]);
    }
    store_row(oc0, acc0, px0, n);
    store_row(oc0 + 1u, acc1, px0, n);
    store_row(oc0 + 2u, acc2, px0, n);
    store_row(oc0 + 3u, acc3, px0, n);
}
