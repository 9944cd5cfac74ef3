// Camera-frame preprocessing, the arithmetic of kernels::cpu::image::resize_normalize:
// uint8 HWC RGB (byte i = (y·src_w + x)·3 + c, packed 4 per word, byte l of word w is
// byte 4w + l) → bilinear resize (align_corners = false, no antialias) → /255 →
// (v − mean[c]) / std[c] → f32 [3, dst_h, dst_w]. One invocation per destination pixel.

struct Params {
    src_off: u32,
    y_off: u32,
    src_h: u32,
    src_w: u32,
    dst_h: u32,
    dst_w: u32,
    // src_len / dst_len, computed on the host in f32 as the CPU does.
    scale_y: f32,
    scale_x: f32,
    mean_r: f32,
    mean_g: f32,
    mean_b: f32,
    std_r: f32,
    std_g: f32,
    std_b: f32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<storage, read_write> mem: array<u32>;
@group(0) @binding(1) var<uniform> p: Params;

const WORKGROUP: u32 = 64u;

// One destination index's source taps i0, i1 and the weight of i1.
struct Taps {
    i0: u32,
    i1: u32,
    frac: f32,
}

fn source(dst: u32, src_len: u32, scale: f32) -> Taps {
    let s = max((f32(dst) + 0.5) * scale - 0.5, 0.0);
    let i0 = min(u32(floor(s)), src_len - 1u);
    let i1 = min(i0 + 1u, src_len - 1u);
    return Taps(i0, i1, s - f32(i0));
}

fn pixel(y: u32, x: u32, c: u32) -> f32 {
    let i = (y * p.src_w + x) * 3u + c;
    let byte = (mem[p.src_off + i / 4u] >> (8u * (i % 4u))) & 0xffu;
    return f32(byte) / 255.0;
}

fn sample(ty: Taps, tx: Taps, c: u32) -> f32 {
    let top = pixel(ty.i0, tx.i0, c) * (1.0 - tx.frac) + pixel(ty.i0, tx.i1, c) * tx.frac;
    let bottom = pixel(ty.i1, tx.i0, c) * (1.0 - tx.frac) + pixel(ty.i1, tx.i1, c) * tx.frac;
    return top * (1.0 - ty.frac) + bottom * ty.frac;
}

@compute @workgroup_size(WORKGROUP)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = p.dst_h * p.dst_w;
    let t = gid.y * (nwg.x * WORKGROUP) + gid.x;
    if p.src_h == 0u || p.src_w == 0u || t >= n {
        return;
    }
    let oy = t / p.dst_w;
    let ox = t % p.dst_w;
    let ty = source(oy, p.src_h, p.scale_y);
    let tx = source(ox, p.src_w, p.scale_x);
    mem[p.y_off + t] = bitcast<u32>((sample(ty, tx, 0u) - p.mean_r) / p.std_r);
    mem[p.y_off + n + t] = bitcast<u32>((sample(ty, tx, 1u) - p.mean_g) / p.std_g);
    mem[p.y_off + 2u * n + t] = bitcast<u32>((sample(ty, tx, 2u) - p.mean_b) / p.std_b);
}
