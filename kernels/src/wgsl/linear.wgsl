// Linear layers y = act(x Wᵀ + b) and standalone GELU, on the plan's one u32 buffer.
// x [rows, inp], w [out, inp] (PyTorch layout), b [out], y [rows, out]; f32 as bits.
// Two variants of the same arithmetic (select at lowering):
// - linear_regs: barrier-free, each invocation a 4-row × 8-output block in registers
//   (what runs tolerably on CPU adapters such as lavapipe, where barriers are very slow;
//   12 loads per 32 multiply-adds, measured faster there than 4×4's 8 per 16);
// - linear_tiled: 16×16 invocations share 64×16 slabs of x and w in workgroup memory
//   (real GPUs), each invocation a 4×4 register block strided by 16.

struct LinearParams {
    rows: u32,
    inp: u32,
    out: u32,
    x_off: u32,
    w_off: u32,
    b_off: u32,
    y_off: u32,
    // 0: no bias, else b_off is read.
    has_bias: u32,
    // 0 none, 1 ReLU, 2 exact GELU (erf).
    act: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

struct GeluParams {
    n: u32,
    x_off: u32,
    y_off: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<storage, read_write> mem: array<u32>;
@group(0) @binding(1) var<uniform> p: LinearParams;
@group(0) @binding(1) var<uniform> gp: GeluParams;

const WG: u32 = 64u;
const TILE: u32 = 4u;
// Outputs per invocation of linear_regs (two 4-wide halves).
const REGS_OUTS: u32 = 8u;
// Tiled variant: a workgroup of TW×TW invocations computes a (TW·TILE)² output tile.
const TW: u32 = 16u;
const BM: u32 = 64u;
const BK: u32 = 16u;
const BM_PADDED: u32 = 65u;

fn ld(i: u32) -> f32 {
    return bitcast<f32>(mem[i]);
}

// erf: Numerical Recipes' erfcc Chebyshev fit (fractional error < 1.2e-7), the CPU's.
fn erf(x: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.5 * abs(x));
    let poly = -x * x - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418
        + t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587
        + t * (-0.82215223 + t * 0.17087277))))))));
    let y = 1.0 - t * exp(poly);
    return select(-y, y, x >= 0.0);
}

fn gelu_f(x: f32) -> f32 {
    return 0.5 * x * (1.0 + erf(x * 0.70710678118654752));
}

fn activate(v: f32, act: u32) -> f32 {
    if act == 1u {
        return max(v, 0.0);
    }
    if act == 2u {
        return gelu_f(v);
    }
    return v;
}

// Adds the bias, applies the activation and stores the in-range part of a 4×4 block.
fn store_block(r0: u32, o0: u32, acc: array<vec4<f32>, 4>) {
    for (var i = 0u; i < TILE; i++) {
        let r = r0 + i;
        if r >= p.rows {
            break;
        }
        for (var j = 0u; j < TILE; j++) {
            let o = o0 + j;
            if o >= p.out {
                break;
            }
            var v = acc[i][j];
            if p.has_bias != 0u {
                v += ld(p.b_off + o);
            }
            mem[p.y_off + r * p.out + o] = bitcast<u32>(activate(v, p.act));
        }
    }
}

// x: 8-wide output blocks along `out`; y: 4-row blocks.
@compute @workgroup_size(WG)
fn linear_regs(@builtin(global_invocation_id) gid: vec3<u32>) {
    let o0 = gid.x * REGS_OUTS;
    let r0 = gid.y * TILE;
    if o0 >= p.out || r0 >= p.rows {
        return;
    }
    // Ragged edges read a clamped (valid) row and drop it at the store.
    var xr: array<u32, 4>;
    var wr: array<u32, 8>;
    for (var i = 0u; i < TILE; i++) {
        xr[i] = p.x_off + min(r0 + i, p.rows - 1u) * p.inp;
    }
    for (var j = 0u; j < REGS_OUTS; j++) {
        wr[j] = p.w_off + min(o0 + j, p.out - 1u) * p.inp;
    }
    // lo: outputs o0..o0+4, hi: o0+4..o0+8; one vec4 per row.
    var lo: array<vec4<f32>, 4>;
    var hi: array<vec4<f32>, 4>;
    for (var k = 0u; k < p.inp; k++) {
        let wl = vec4<f32>(ld(wr[0] + k), ld(wr[1] + k), ld(wr[2] + k), ld(wr[3] + k));
        let wh = vec4<f32>(ld(wr[4] + k), ld(wr[5] + k), ld(wr[6] + k), ld(wr[7] + k));
        for (var i = 0u; i < TILE; i++) {
            let x = ld(xr[i] + k);
            lo[i] += x * wl;
            hi[i] += x * wh;
        }
    }
    store_block(r0, o0, lo);
    store_block(r0, o0 + TILE, hi);
}

// k-major slabs, each row padded by one word: the slab stores (consecutive invocations,
// consecutive m) and the reads (consecutive tx) both hit distinct banks.
var<workgroup> xs: array<array<f32, BM_PADDED>, BK>;
var<workgroup> ws: array<array<f32, BM_PADDED>, BK>;

// Workgroup (bx, by) computes y[by·64.., bx·64..]; invocation (tx, ty) the 16-strided
// 4×4 block of rows by·64 + ty + 16i and outputs bx·64 + tx + 16j (coalesced stores).
// Every invocation reaches every barrier.
@compute @workgroup_size(TW, TW)
fn linear_tiled(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let row_base = wid.y * BM;
    let out_base = wid.x * BM;
    // acc[i][j]: row ty + 16i, output tx + 16j.
    var acc: array<vec4<f32>, 4>;
    for (var k0 = 0u; k0 < p.inp; k0 += BK) {
        // 64×16 elements of each operand, 4 per invocation, consecutive k across
        // invocations (coalesced loads); zeros outside the matrices.
        for (var e = li; e < BM * BK; e += TW * TW) {
            let m = e / BK;
            let kk = e % BK;
            let k = k0 + kk;
            let r = row_base + m;
            let o = out_base + m;
            var xv = 0.0;
            if r < p.rows && k < p.inp {
                xv = ld(p.x_off + r * p.inp + k);
            }
            var wv = 0.0;
            if o < p.out && k < p.inp {
                wv = ld(p.w_off + o * p.inp + k);
            }
            xs[kk][m] = xv;
            ws[kk][m] = wv;
        }
        workgroupBarrier();
        for (var k = 0u; k < BK; k++) {
            let w = vec4<f32>(ws[k][lid.x], ws[k][lid.x + TW], ws[k][lid.x + 2u * TW], ws[k][lid.x + 3u * TW]);
            acc[0] += xs[k][lid.y] * w;
            acc[1] += xs[k][lid.y + TW] * w;
            acc[2] += xs[k][lid.y + 2u * TW] * w;
            acc[3] += xs[k][lid.y + 3u * TW] * w;
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < TILE; i++) {
        let r = row_base + lid.y + i * TW;
        if r >= p.rows {
            break;
        }
        for (var j = 0u; j < TILE; j++) {
            let o = out_base + lid.x + j * TW;
            if o >= p.out {
                break;
            }
            var v = acc[i][j];
            if p.has_bias != 0u {
                v += ld(p.b_off + o);
            }
            mem[p.y_off + r * p.out + o] = bitcast<u32>(activate(v, p.act));
        }
    }
}

// y[i] = gelu(x[i]) for i < n (in place when y_off == x_off).
@compute @workgroup_size(WG)
fn gelu(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) groups: vec3<u32>,
) {
    // Large n spill into y (at most 65535 workgroups per dimension).
    let i = gid.x + gid.y * groups.x * WG;
    if i >= gp.n {
        return;
    }
    mem[gp.y_off + i] = bitcast<u32>(gelu_f(ld(gp.x_off + i)));
}
