// Multi-head scaled dot-product attention on projected Q, K, V (no masks), on the plan's
// one u32 buffer: q [lq, d], k, v [lk, d], head h = columns h·dh .. (h+1)·dh with
// dh = d / heads; y [lq, d] = softmax(Q_h K_hᵀ · scale) V_h per head (scale = 1/√dh).
// Flash style and barrier-free: one invocation per (query, head) makes one pass over the
// keys with a running max m and sum l (online softmax), accumulating Σ p·v in private
// memory (rescaled when m grows), then writes it divided by l. No score matrix.

struct AttentionParams {
    lq: u32,
    lk: u32,
    d: u32,
    heads: u32,
    q_off: u32,
    k_off: u32,
    v_off: u32,
    y_off: u32,
    scale: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<storage, read_write> mem: array<u32>;
@group(0) @binding(1) var<uniform> p: AttentionParams;

const WG: u32 = 64u;
// Output columns one invocation accumulates in private memory per pass over the keys.
const ACC: u32 = 64u;

fn ld(i: u32) -> f32 {
    return bitcast<f32>(mem[i]);
}

// Invocation x = query · heads + head.
@compute @workgroup_size(WG)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if p.heads == 0u || p.lk == 0u || gid.x >= p.lq * p.heads {
        return;
    }
    let i = gid.x / p.heads;
    let h = gid.x % p.heads;
    let dh = p.d / p.heads;
    let col = h * dh;
    let qi = p.q_off + i * p.d + col;
    let yi = p.y_off + i * p.d + col;
    // Columns in chunks of ACC (one chunk for every model head: dh ≤ 64); a wider head
    // recomputes its scores per chunk rather than spilling the accumulator to `mem`.
    for (var c0 = 0u; c0 < dh; c0 += ACC) {
        let nc = min(ACC, dh - c0);
        var acc: array<f32, ACC>;
        var m = -3.40282347e38;
        var l = 0.0;
        for (var j = 0u; j < p.lk; j++) {
            let kj = p.k_off + j * p.d + col;
            var dot = 0.0;
            for (var c = 0u; c < dh; c++) {
                dot += ld(qi + c) * ld(kj + c);
            }
            let s = dot * p.scale;
            let vj = p.v_off + j * p.d + col + c0;
            if s > m {
                // New running max: rescale what was accumulated (exp(−huge) = 0 at first).
                let corr = exp(m - s);
                m = s;
                l = l * corr + 1.0;
                for (var c = 0u; c < nc; c++) {
                    acc[c] = acc[c] * corr + ld(vj + c);
                }
            } else {
                let e = exp(s - m);
                l += e;
                for (var c = 0u; c < nc; c++) {
                    acc[c] += e * ld(vj + c);
                }
            }
        }
        let inv = 1.0 / l;
        for (var c = 0u; c < nc; c++) {
            mem[yi + c0 + c] = bitcast<u32>(acc[c] * inv);
        }
    }
}
