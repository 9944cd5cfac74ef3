// Pooling over NCHW feature maps (f32 values as u32 bits in the plan's one buffer).

const WG: u32 = 64u;
// Below every finite f32: a window is never empty (pad < k), so this never survives.
const LOWEST: f32 = -3.4028235e38;

@group(0) @binding(0) var<storage, read_write> mem: array<u32>;

fn ld(i: u32) -> f32 { return bitcast<f32>(mem[i]); }
fn flat(gid: vec3<u32>, nwg: vec3<u32>) -> u32 { return gid.x + gid.y * nwg.x * WG; }

// k×k max pool, stride, padding that never wins (PyTorch); one invocation per output.
struct MaxPoolParams {
    c: u32, h: u32, w: u32, k: u32,
    stride: u32, pad: u32, oh: u32, ow: u32,
    x_off: u32, y_off: u32, _p0: u32, _p1: u32,
}
@group(0) @binding(1) var<uniform> max_p: MaxPoolParams;

@compute @workgroup_size(WG)
fn max_pool2d(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let o = flat(gid, nwg);
    if (o >= max_p.c * max_p.oh * max_p.ow) { return; }
    let ox = o % max_p.ow;
    let oy = (o / max_p.ow) % max_p.oh;
    let ch = o / (max_p.ow * max_p.oh);
    // Window clamped to the image, in unsigned arithmetic: [y0, y1) × [x0, x1).
    let sy = oy * max_p.stride;
    let sx = ox * max_p.stride;
    let y0 = select(0u, sy - max_p.pad, sy >= max_p.pad);
    let x0 = select(0u, sx - max_p.pad, sx >= max_p.pad);
    let y1 = min(sy + max_p.k - max_p.pad, max_p.h);
    let x1 = min(sx + max_p.k - max_p.pad, max_p.w);
    let plane = max_p.x_off + ch * max_p.h * max_p.w;
    var m = LOWEST;
    for (var iy = y0; iy < y1; iy++) {
        for (var ix = x0; ix < x1; ix++) {
            m = max(m, ld(plane + iy * max_p.w + ix));
        }
    }
    mem[max_p.y_off + o] = bitcast<u32>(m);
}

// [c, hw] → [c]: each channel's mean, summed in order like the CPU kernel.
struct AvgPoolParams { c: u32, hw: u32, x_off: u32, y_off: u32 }
@group(0) @binding(1) var<uniform> avg_p: AvgPoolParams;

@compute @workgroup_size(WG)
fn global_avg_pool(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let ch = flat(gid, nwg);
    if (ch >= avg_p.c) { return; }
    let base = avg_p.x_off + ch * avg_p.hw;
    var s = 0.0;
    for (var i = 0u; i < avg_p.hw; i++) {
        s += ld(base + i);
    }
    mem[avg_p.y_off + ch] = bitcast<u32>(s / f32(max(avg_p.hw, 1u)));
}
