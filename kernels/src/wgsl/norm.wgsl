// LayerNorm over the last dimension and row softmax, on the plan's one u32 buffer.
// One invocation per row, barrier-free, with the CPU's arithmetic: two-pass mean and
// biased variance; softmax max-subtracted, exp, then divided by the sum.

struct LayerNormParams {
    rows: u32,
    d: u32,
    eps: f32,
    x_off: u32,
    gamma_off: u32,
    beta_off: u32,
    y_off: u32,
    _pad0: u32,
}

struct SoftmaxParams {
    rows: u32,
    n: u32,
    x_off: u32,
    // May equal x_off (in place, as the CPU kernel).
    y_off: u32,
}

@group(0) @binding(0) var<storage, read_write> mem: array<u32>;
@group(0) @binding(1) var<uniform> lp: LayerNormParams;
@group(0) @binding(1) var<uniform> sp: SoftmaxParams;

const WG: u32 = 64u;

fn ld(i: u32) -> f32 {
    return bitcast<f32>(mem[i]);
}

// y[r, :] = (x[r, :] − mean) / √(var + eps) · gamma + beta.
@compute @workgroup_size(WG)
fn layer_norm(@builtin(global_invocation_id) gid: vec3<u32>) {
    let r = gid.x;
    if r >= lp.rows || lp.d == 0u {
        return;
    }
    let x0 = lp.x_off + r * lp.d;
    let y0 = lp.y_off + r * lp.d;
    let n = f32(lp.d);
    var sum = 0.0;
    for (var i = 0u; i < lp.d; i++) {
        sum += ld(x0 + i);
    }
    let mean = sum / n;
    var sq = 0.0;
    for (var i = 0u; i < lp.d; i++) {
        let c = ld(x0 + i) - mean;
        sq += c * c;
    }
    let inv = 1.0 / sqrt(sq / n + lp.eps);
    for (var i = 0u; i < lp.d; i++) {
        let v = (ld(x0 + i) - mean) * inv * ld(lp.gamma_off + i) + ld(lp.beta_off + i);
        mem[y0 + i] = bitcast<u32>(v);
    }
}

// y[r, :] = softmax(x[r, :]).
@compute @workgroup_size(WG)
fn softmax(@builtin(global_invocation_id) gid: vec3<u32>) {
    let r = gid.x;
    if r >= sp.rows || sp.n == 0u {
        return;
    }
    let x0 = sp.x_off + r * sp.n;
    let y0 = sp.y_off + r * sp.n;
    var m = ld(x0);
    for (var i = 1u; i < sp.n; i++) {
        m = max(m, ld(x0 + i));
    }
    var sum = 0.0;
    for (var i = 0u; i < sp.n; i++) {
        let e = exp(ld(x0 + i) - m);
        sum += e;
        mem[y0 + i] = bitcast<u32>(e);
    }
    for (var i = 0u; i < sp.n; i++) {
        mem[y0 + i] = bitcast<u32>(ld(y0 + i) / sum);
    }
}
