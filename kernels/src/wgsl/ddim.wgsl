// The denoising loop's own kernels, so a whole DDIM loop runs on the device without a
// readback: the policy's sinusoidal timestep embedding and diffusers' DDIM step. Every
// scalar the step derives from ᾱ_t, ᾱ_prev and eta is computed on the host (exactly as the
// CPU scheduler does) and passed in the params; per element the kernel does the CPU's
// f32 operations in the CPU's order.

struct EmbeddingParams {
    // Frequencies in the table (out gets 2·half values: sin then cos).
    half: u32,
    // half f32 frequencies, written at load by the host (see ddim.rs).
    freq_off: u32,
    out_off: u32,
    t: f32,
}

struct DdimStepParams {
    n: u32,
    sample_off: u32,
    model_off: u32,
    // May equal sample_off (in place).
    out_off: u32,
    noise_off: u32,
    // 0 epsilon, 1 sample, 2 v_prediction.
    prediction: u32,
    // Booleans: clip x₀ to ±clip_range; re-derive ε from the clipped x₀; add σ_t · noise.
    clip: u32,
    use_clipped_model_output: u32,
    has_noise: u32,
    clip_range: f32,
    sqrt_a: f32,
    sqrt_b: f32,
    sqrt_a_prev: f32,
    dir_coeff: f32,
    std_dev_t: f32,
    _pad0: u32,
}

@group(0) @binding(0) var<storage, read_write> mem: array<u32>;
@group(0) @binding(1) var<uniform> ep: EmbeddingParams;
@group(0) @binding(1) var<uniform> dp: DdimStepParams;

const WG: u32 = 64u;
const PIO2_1: f32 = 1.5703125;
const PIO2_2: f32 = 4.837512969970703125e-4;
const PIO2_3: f32 = 7.54978995489188216e-8;
const TWO_OVER_PI: f32 = 0.636619772367581343;

fn ld(i: u32) -> f32 {
    return bitcast<f32>(mem[i]);
}

// sin and cos of a (|a| ≲ 1e5) to ~1 ulp of the reduced argument: Cody–Waite reduction by
// π/2 in three parts and Cephes' minimax polynomials on [−π/4, π/4]. WGSL's own sin/cos
// only promise 2⁻¹¹ absolute error on [−π, π], far from the CPU's libm.
fn sin_cos(a: f32) -> vec2<f32> {
    let q = round(a * TWO_OVER_PI);
    let r = ((a - q * PIO2_1) - q * PIO2_2) - q * PIO2_3;
    let z = r * r;
    let s = r + r * z * (-1.6666654611e-1 + z * (8.3321608736e-3 + z * -1.9515295891e-4));
    let c = 1.0 - 0.5 * z
        + z * z * (4.166664568298827e-2 + z * (-1.388731625493765e-3 + z * 2.443315711809948e-5));
    let quadrant = u32(i32(q) & 3);
    switch quadrant {
        case 0u: { return vec2<f32>(s, c); }
        case 1u: { return vec2<f32>(c, -s); }
        case 2u: { return vec2<f32>(-s, -c); }
        default: { return vec2<f32>(-c, s); }
    }
}

// out[i] = sin(t·f_i), out[half + i] = cos(t·f_i) for i < half.
@compute @workgroup_size(WG)
fn timestep_embedding(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if i >= ep.half {
        return;
    }
    let sc = sin_cos(ep.t * ld(ep.freq_off + i));
    mem[ep.out_off + i] = bitcast<u32>(sc.x);
    mem[ep.out_off + ep.half + i] = bitcast<u32>(sc.y);
}

// out[i] = √ᾱ_prev · x₀ + dir_coeff · ε (+ σ_t · noise[i]).
@compute @workgroup_size(WG)
fn ddim_step(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) groups: vec3<u32>,
) {
    let i = gid.x + gid.y * groups.x * WG;
    if i >= dp.n {
        return;
    }
    let s = ld(dp.sample_off + i);
    let m = ld(dp.model_off + i);
    var x0: f32;
    var eps: f32;
    switch dp.prediction {
        case 0u: {
            x0 = (s - dp.sqrt_b * m) / dp.sqrt_a;
            eps = m;
        }
        case 1u: {
            x0 = m;
            eps = (s - dp.sqrt_a * m) / dp.sqrt_b;
        }
        default: {
            x0 = dp.sqrt_a * s - dp.sqrt_b * m;
            eps = dp.sqrt_a * m + dp.sqrt_b * s;
        }
    }
    if dp.clip != 0u {
        x0 = clamp(x0, -dp.clip_range, dp.clip_range);
    }
    if dp.use_clipped_model_output != 0u {
        eps = (s - dp.sqrt_a * x0) / dp.sqrt_b;
    }
    var prev = dp.sqrt_a_prev * x0 + dp.dir_coeff * eps;
    if dp.has_noise != 0u {
        prev += dp.std_dev_t * ld(dp.noise_off + i);
    }
    mem[dp.out_off + i] = bitcast<u32>(prev);
}
