//! The conv and image WGSL kernels against their CPU counterparts, on the device (Mesa
//! lavapipe in CI) through `kernels::gpu::testing`. Shapes are tiny and ragged: odd sizes,
//! channel counts not multiples of the 4×4 register tile, stride 2, padding, 1×1/3×3/7×7.

#![cfg(feature = "gpu")]

use kernels::cpu::Activation;
use kernels::cpu::conv::Conv2dShape;
use kernels::cpu::conv::gemm::conv2d;
use kernels::cpu::conv::int8::{ActivationQuant, QuantizedWeights, conv2d_int8, scratch_len};
use kernels::cpu::image::{ResizeShape, resize_normalize};
use kernels::gpu::ops::conv::int8::{self as gpu_int8, Conv2dInt8Params, pack_int8_weights};
use kernels::gpu::ops::conv::{self as gpu_conv, Conv2dParams, ConvOperands};
use kernels::gpu::ops::image::{self as gpu_image, ResizeParams, frame_words, pack_frame};
use kernels::gpu::testing::{self, random};
use kernels::gpu::{GpuContext, f32_words, words_f32};

/// A NaN bit pattern no kernel writes: marks words a kernel must leave alone.
const SENTINEL: u32 = 0x7FC0_BEEF;

/// `parts` laid out with sentinels around each, then `out` output words (sentinels too).
/// Returns the buffer, each part's offset and the output's offset.
fn layout(parts: &[&[u32]], out: usize) -> (Vec<u32>, Vec<usize>, usize) {
    let mut mem = vec![SENTINEL; 3];
    let mut offs = Vec::new();
    for p in parts {
        offs.push(mem.len());
        mem.extend_from_slice(p);
        mem.extend([SENTINEL; 5]);
    }
    let y = mem.len();
    mem.extend(std::iter::repeat_n(SENTINEL, out + 7));
    (mem, offs, y)
}

/// Every word outside `[y, y + out)` is as it was uploaded.
fn assert_only_output_written(before: &[u32], after: &[u32], y: usize, out: usize, what: &str) {
    for (i, (b, a)) in before.iter().zip(after).enumerate() {
        if !(y..y + out).contains(&i) {
            assert_eq!(b, a, "{what}: word {i} outside the output changed");
        }
    }
}

fn assert_close(got: &[f32], want: &[f32], rel: f32, what: &str) {
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let tol = rel * w.abs().max(1.0);
        assert!(
            (g - w).abs() <= tol,
            "{what}: [{i}] gpu {g} vs cpu {w} (tol {tol})"
        );
    }
}

#[derive(Clone, Copy)]
struct Case {
    s: Conv2dShape,
    bias: bool,
    residual: bool,
    act: Activation,
}

#[allow(clippy::too_many_arguments)]
fn case(
    (in_c, in_h, in_w): (usize, usize, usize),
    out_c: usize,
    k: usize,
    stride: usize,
    pad: usize,
    bias: bool,
    residual: bool,
    act: Activation,
) -> Case {
    let s = Conv2dShape {
        in_c,
        in_h,
        in_w,
        out_c,
        kh: k,
        kw: k,
        stride,
        pad,
    };
    Case {
        s,
        bias,
        residual,
        act,
    }
}

/// Fixed ragged cases plus seeded random ones.
fn cases() -> Vec<Case> {
    use Activation::*;
    let mut v = vec![
        case((3, 9, 11), 5, 3, 1, 1, true, false, Relu),
        case((5, 8, 7), 6, 3, 2, 1, true, true, None),
        case((4, 13, 10), 7, 7, 2, 3, true, false, Relu),
        case((6, 5, 6), 9, 1, 1, 0, false, true, Gelu),
        case((2, 5, 4), 3, 1, 2, 0, true, false, None),
        case((1, 3, 3), 1, 3, 1, 0, false, false, Relu),
        case((17, 6, 5), 10, 3, 1, 2, true, true, Gelu),
        case((9, 4, 3), 13, 3, 1, 1, true, true, Relu),
    ];
    let mut seed = 0x2545_f491_u32;
    let mut next = |m: u32| {
        seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        ((seed >> 8) % m) as usize
    };
    for _ in 0..8 {
        let k = [1, 3, 5, 7][next(4)];
        let act = [None, Relu, Gelu][next(3)];
        let hw = (k + next(10), k + next(10));
        let c = case(
            (1 + next(12), hw.0, hw.1),
            1 + next(14),
            k,
            1 + next(2),
            next(k as u32 / 2 + 2),
            next(2) == 0,
            next(2) == 0,
            act,
        );
        v.push(c);
    }
    v
}

fn cpu_conv(c: &Case, x: &[f32], w: &[f32], b: &[f32], r: &[f32]) -> Vec<f32> {
    let mut y = vec![0.0; c.s.output_len()];
    let mut scratch = vec![0.0; c.s.scratch_len()];
    let (b, r) = (c.bias.then_some(b), c.residual.then_some(r));
    conv2d(&c.s, x, w, b, r, c.act, &mut y, &mut scratch);
    y
}

#[test]
fn conv2d_f32_equals_the_cpu_kernel() {
    let Some(ctx) = testing::shared() else { return };
    for (i, c) in cases().iter().enumerate() {
        let s = &c.s;
        let seed = i as u32 * 4;
        let (x, w) = (
            random(s.input_len(), seed),
            random(s.weight_len(), seed + 1),
        );
        let (b, r) = (random(s.out_c, seed + 2), random(s.output_len(), seed + 3));
        let want = cpu_conv(c, &x, &w, &b, &r);
        let parts = [f32_words(&x), f32_words(&w), f32_words(&b), f32_words(&r)];
        let refs: Vec<&[u32]> = parts.iter().map(Vec::as_slice).collect();
        let (mut mem, offs, y) = layout(&refs, s.output_len());
        let at = ConvOperands {
            x: offs[0],
            w: offs[1],
            bias: c.bias.then_some(offs[2]),
            residual: c.residual.then_some(offs[3]),
            y,
        };
        let p = Conv2dParams::new(s, &at, c.act).expect("params");
        let before = mem.clone();
        let groups = gpu_conv::dispatch(&p);
        testing::run_once(
            ctx,
            gpu_conv::WGSL,
            "main",
            bytemuck::bytes_of(&p),
            &mut mem,
            groups,
        )
        .expect("run");
        let what = format!(
            "case {i} {s:?} bias {} res {} {:?}",
            c.bias, c.residual, c.act
        );
        assert_only_output_written(&before, &mem, y, s.output_len(), &what);
        assert_close(&words_f32(&mem[y..y + s.output_len()]), &want, 1e-4, &what);
    }
}

/// Inputs with exact quantisation ties (v / scale + zp = n + ½) mixed into random ones.
fn int8_input(len: usize, seed: u32, aq: ActivationQuant) -> Vec<f32> {
    let mut x = random(len, seed);
    for (i, v) in x.iter_mut().enumerate().step_by(5) {
        *v = ((i % 97) as f32 - 48.0 + 0.5) * aq.scale;
    }
    x
}

struct Int8Inputs<'a> {
    x: &'a [f32],
    q: &'a QuantizedWeights,
    aq: ActivationQuant,
    b: &'a [f32],
    r: &'a [f32],
}

fn gpu_int8(ctx: &GpuContext, c: &Case, v: &Int8Inputs<'_>, what: &str) -> Vec<f32> {
    let s = &c.s;
    let parts = [
        f32_words(v.x),
        pack_int8_weights(v.q),
        f32_words(v.b),
        f32_words(v.r),
    ];
    let refs: Vec<&[u32]> = parts.iter().map(Vec::as_slice).collect();
    let (mut mem, offs, y) = layout(&refs, s.output_len());
    let at = ConvOperands {
        x: offs[0],
        w: offs[1],
        bias: c.bias.then_some(offs[2]),
        residual: c.residual.then_some(offs[3]),
        y,
    };
    let p = Conv2dInt8Params::new(s, v.q, v.aq, &at, c.act).expect("params");
    let before = mem.clone();
    let groups = gpu_int8::dispatch(&p);
    testing::run_once(
        ctx,
        gpu_int8::WGSL,
        "main",
        bytemuck::bytes_of(&p),
        &mut mem,
        groups,
    )
    .expect("run");
    assert_only_output_written(&before, &mem, y, s.output_len(), what);
    words_f32(&mem[y..y + s.output_len()])
}

fn cpu_int8(c: &Case, v: &Int8Inputs<'_>) -> Vec<f32> {
    let mut y = vec![0.0; c.s.output_len()];
    let mut scratch = vec![0u8; scratch_len(&c.s, v.q.k_padded)];
    let (b, r) = (c.bias.then_some(v.b), c.residual.then_some(v.r));
    conv2d_int8(&c.s, v.x, v.q, v.aq, b, r, c.act, &mut y, &mut scratch);
    y
}

/// With power-of-two scales and no bias the requantisation is exact, so the outputs are
/// the int32 accumulators (minus the zero-point correction) themselves: equal bit for bit.
#[test]
fn conv2d_int8_accumulators_equal_the_cpu_kernel_exactly() {
    let Some(ctx) = testing::shared() else { return };
    for (i, c) in cases().iter_mut().enumerate() {
        c.bias = false;
        c.residual = false;
        c.act = if i % 2 == 0 {
            Activation::None
        } else {
            Activation::Relu
        };
        let s = &c.s;
        let aq = ActivationQuant {
            scale: 1.0 / 64.0,
            zero_point: 40,
        };
        let x = int8_input(s.input_len(), i as u32 * 3, aq);
        let w = random(s.weight_len(), i as u32 * 3 + 1);
        let mut q = QuantizedWeights::quantize(&w, s.out_c, s.depth());
        for (ch, scale) in q.scales.iter_mut().enumerate() {
            *scale = [1.0, 0.5, 0.25][ch % 3];
        }
        let v = Int8Inputs {
            x: &x,
            q: &q,
            aq,
            b: &[],
            r: &[],
        };
        let want = cpu_int8(c, &v);
        let what = format!("case {i} {s:?} {:?}", c.act);
        let got = gpu_int8(ctx, c, &v, &what);
        if let Some(j) = got.iter().zip(&want).position(|(g, w)| g != w) {
            panic!("{what}: [{j}] gpu {} vs cpu {}", got[j], want[j]);
        }
        // Not all zero: the comparison would prove nothing.
        assert!(want.iter().any(|v| *v != 0.0), "{what}");
    }
}

/// Real scales, bias, residual and activations: equal to f32 rounding of the epilogue.
#[test]
fn conv2d_int8_equals_the_cpu_kernel() {
    let Some(ctx) = testing::shared() else { return };
    for (i, c) in cases().iter().enumerate() {
        let s = &c.s;
        let seed = 100 + i as u32 * 4;
        let aq = ActivationQuant::from_range(-0.8, 1.1);
        let x = int8_input(s.input_len(), seed, aq);
        let q = QuantizedWeights::quantize(&random(s.weight_len(), seed + 1), s.out_c, s.depth());
        let (b, r) = (random(s.out_c, seed + 2), random(s.output_len(), seed + 3));
        let v = Int8Inputs {
            x: &x,
            q: &q,
            aq,
            b: &b,
            r: &r,
        };
        let want = cpu_int8(c, &v);
        let what = format!(
            "case {i} {s:?} bias {} res {} {:?}",
            c.bias, c.residual, c.act
        );
        let got = gpu_int8(ctx, c, &v, &what);
        assert_close(&got, &want, 1e-5, &what);
    }
}

#[test]
fn resize_normalize_equals_the_cpu_kernel() {
    let Some(ctx) = testing::shared() else { return };
    let mean = [0.485, 0.456, 0.406];
    let std = [0.229, 0.224, 0.225];
    let shapes = [
        (7, 9, 4, 5),
        (5, 3, 8, 11),
        (1, 1, 2, 3),
        (6, 6, 6, 6),
        (30, 40, 12, 16),
        (17, 13, 9, 30),
    ];
    for (i, &(src_h, src_w, dst_h, dst_w)) in shapes.iter().enumerate() {
        let s = ResizeShape {
            src_h,
            src_w,
            dst_h,
            dst_w,
        };
        let frame: Vec<u8> = random(src_h * src_w * 3, i as u32)
            .iter()
            .map(|v| ((v + 1.0) * 127.99) as u8)
            .collect();
        let out = 3 * dst_h * dst_w;
        let mut want = vec![0.0; out];
        resize_normalize(&s, &frame, mean, std, &mut want);
        let mut packed = vec![0u32; frame_words(&s)];
        pack_frame(&frame, &mut packed);
        let (mut mem, offs, y) = layout(&[&packed], out);
        let p = ResizeParams::new(&s, offs[0], y, mean, std).expect("params");
        let before = mem.clone();
        let groups = gpu_image::dispatch(&p);
        testing::run_once(
            ctx,
            gpu_image::WGSL,
            "main",
            bytemuck::bytes_of(&p),
            &mut mem,
            groups,
        )
        .expect("run");
        let what = format!("{s:?}");
        assert_only_output_written(&before, &mem, y, out, &what);
        assert_close(&words_f32(&mem[y..y + out]), &want, 1e-4, &what);
    }
}

/// `groups` reshaped into a 2-D grid of `[1, x·y, 1]`: what `dispatch` returns past 65 535
/// groups, exercised on a tiny shape (the shaders flatten `gid.y · nwg.x · 64 + gid.x`).
fn as_column([x, y, z]: [u32; 3]) -> [u32; 3] {
    [1, x * y, z]
}

#[test]
fn two_dimensional_grids_cover_the_same_outputs() {
    let Some(ctx) = testing::shared() else { return };
    // 23·19 = 437 pixels → 110 pixel tiles × 3 channel tiles = 330 invocations: 6 groups.
    let c = case((2, 23, 19), 9, 3, 1, 1, true, false, Activation::None);
    let s = &c.s;
    let (x, w, b) = (
        random(s.input_len(), 7),
        random(s.weight_len(), 8),
        random(s.out_c, 9),
    );
    let want = cpu_conv(&c, &x, &w, &b, &[]);
    let parts = [f32_words(&x), f32_words(&w), f32_words(&b)];
    let refs: Vec<&[u32]> = parts.iter().map(Vec::as_slice).collect();
    let (mut mem, offs, y) = layout(&refs, s.output_len());
    let at = ConvOperands {
        x: offs[0],
        w: offs[1],
        bias: Some(offs[2]),
        residual: None,
        y,
    };
    let p = Conv2dParams::new(s, &at, c.act).expect("params");
    let groups = gpu_conv::dispatch(&p);
    assert!(
        groups[0] > 1,
        "the 1-D grid must have several groups to reshape"
    );
    testing::run_once(
        ctx,
        gpu_conv::WGSL,
        "main",
        bytemuck::bytes_of(&p),
        &mut mem,
        as_column(groups),
    )
    .expect("run");
    assert_close(
        &words_f32(&mem[y..y + s.output_len()]),
        &want,
        1e-4,
        "conv 2-D grid",
    );

    let aq = ActivationQuant::from_range(-1.0, 1.0);
    let q = QuantizedWeights::quantize(&w, s.out_c, s.depth());
    let v = Int8Inputs {
        x: &x,
        q: &q,
        aq,
        b: &b,
        r: &[],
    };
    let want = cpu_int8(&c, &v);
    let parts = [f32_words(&x), pack_int8_weights(&q), f32_words(&b)];
    let refs: Vec<&[u32]> = parts.iter().map(Vec::as_slice).collect();
    let (mut mem, offs, y) = layout(&refs, s.output_len());
    let at = ConvOperands {
        x: offs[0],
        w: offs[1],
        bias: Some(offs[2]),
        residual: None,
        y,
    };
    let p = Conv2dInt8Params::new(s, &q, aq, &at, c.act).expect("params");
    let groups = as_column(gpu_int8::dispatch(&p));
    testing::run_once(
        ctx,
        gpu_int8::WGSL,
        "main",
        bytemuck::bytes_of(&p),
        &mut mem,
        groups,
    )
    .expect("run");
    assert_close(
        &words_f32(&mem[y..y + s.output_len()]),
        &want,
        1e-5,
        "int8 2-D grid",
    );

    let rs = ResizeShape {
        src_h: 9,
        src_w: 14,
        dst_h: 17,
        dst_w: 23,
    };
    let frame: Vec<u8> = (0..9 * 14 * 3).map(|i| (i * 37 % 256) as u8).collect();
    let out = 3 * rs.dst_h * rs.dst_w;
    let mut want = vec![0.0; out];
    resize_normalize(&rs, &frame, [0.5; 3], [0.25; 3], &mut want);
    let mut packed = vec![0u32; frame_words(&rs)];
    pack_frame(&frame, &mut packed);
    let (mut mem, offs, y) = layout(&[&packed], out);
    let p = ResizeParams::new(&rs, offs[0], y, [0.5; 3], [0.25; 3]).expect("params");
    let groups = gpu_image::dispatch(&p);
    assert!(groups[0] > 1);
    testing::run_once(
        ctx,
        gpu_image::WGSL,
        "main",
        bytemuck::bytes_of(&p),
        &mut mem,
        as_column(groups),
    )
    .expect("run");
    assert_close(&words_f32(&mem[y..y + out]), &want, 1e-4, "image 2-D grid");
}
