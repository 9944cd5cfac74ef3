//! Per-dispatch time of the WGSL conv kernels (f32 and int8) next to the CPU kernels, on
//! ResNet-18 convolutions of a small frame, on whatever adapter wgpu picks (lavapipe on a
//! CPU-only machine: CPU-bound figures, see ../shared/reference/policy.md).
//! `cargo run --release -p kernels --example wgsl_conv_speed [-- ITERS]`

use std::time::Instant;

use kernels::cpu::Activation;
use kernels::cpu::conv::Conv2dShape;
use kernels::cpu::conv::gemm::conv2d;
use kernels::cpu::conv::int8::{ActivationQuant, QuantizedWeights, conv2d_int8, scratch_len};
use kernels::gpu::ops::conv::int8::{self as gpu_int8, Conv2dInt8Params, pack_int8_weights};
use kernels::gpu::ops::conv::{self as gpu_conv, Conv2dParams, ConvOperands};
use kernels::gpu::testing::random;
use kernels::gpu::{GpuContext, GpuError, f32_words};
use wgpu::util::DeviceExt;

/// Seconds per dispatch of `wgsl` over `mem`: one warm-up submit, then `iters` dispatches
/// in one encoder and one submit (pipeline, buffers and bind group made once, untimed).
fn time_kernel(
    ctx: &GpuContext,
    wgsl: &str,
    params: &[u8],
    mem: &[u32],
    groups: [u32; 3],
    iters: u32,
) -> Result<f64, GpuError> {
    let device = &ctx.device;
    let layout = ctx.kernel_bind_group_layout();
    let pipeline = ctx.create_pipeline("speed", wgsl, "main", &layout)?;
    let storage = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("speed mem"),
        contents: bytemuck::cast_slice(mem),
        usage: wgpu::BufferUsages::STORAGE,
    });
    let uniform = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("speed params"),
        contents: params,
        usage: wgpu::BufferUsages::UNIFORM,
    });
    let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("speed"),
        layout: &layout,
        entries: &[
            wgpu::BindGroupEntry {
                binding: 0,
                resource: storage.as_entire_binding(),
            },
            wgpu::BindGroupEntry {
                binding: 1,
                resource: uniform.as_entire_binding(),
            },
        ],
    });
    let run = |n: u32| -> Result<f64, GpuError> {
        let start = Instant::now();
        let mut encoder = device.create_command_encoder(&Default::default());
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            pass.set_pipeline(&pipeline);
            pass.set_bind_group(0, &bind_group, &[]);
            for _ in 0..n {
                pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
            }
        }
        ctx.queue.submit([encoder.finish()]);
        device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| GpuError::DeviceLost(e.to_string()))?;
        ctx.check_health()?;
        Ok(start.elapsed().as_secs_f64() / f64::from(n))
    };
    run(1)?;
    run(iters)
}

fn main() -> Result<(), GpuError> {
    let iters: u32 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(3);
    let ctx = GpuContext::new()?;
    println!(
        "adapter: {} ({:?}, {:?})",
        ctx.info.name, ctx.info.device_type, ctx.info.backend
    );
    let sh = |in_c, in_h, in_w, out_c, k, stride, pad| Conv2dShape {
        in_c,
        in_h,
        in_w,
        out_c,
        kh: k,
        kw: k,
        stride,
        pad,
    };
    // ResNet-18 at a 60×80 frame (a quarter of the compact expert's 120×160).
    let layers = [
        sh(3, 60, 80, 64, 7, 2, 3),
        sh(64, 15, 20, 64, 3, 1, 1),
        sh(64, 15, 20, 128, 3, 2, 1),
        sh(128, 8, 10, 128, 3, 1, 1),
        sh(256, 4, 5, 256, 3, 1, 1),
    ];
    println!(
        "{:<34} {:>10} {:>10} {:>10} {:>10}",
        "conv (in_c,h,w -> out_c, k, s)", "wgsl f32", "cpu f32", "wgsl int8", "cpu int8"
    );
    for s in layers {
        let gflop = 2.0 * s.macs() as f64 / 1e9;
        let x = random(s.input_len(), 1);
        let w = random(s.weight_len(), 2);
        let b = random(s.out_c, 3);
        let (xw, ww, bw) = (f32_words(&x), f32_words(&w), f32_words(&b));
        let at = |w_len: usize| ConvOperands {
            x: 0,
            w: xw.len(),
            bias: Some(xw.len() + w_len),
            residual: None,
            y: xw.len() + w_len + bw.len(),
        };
        let mut mem = [xw.as_slice(), &ww, &bw].concat();
        mem.resize(mem.len() + s.output_len(), 0);
        let p = Conv2dParams::new(&s, &at(ww.len()), Activation::Relu).expect("params");
        let gpu_f32 = time_kernel(
            &ctx,
            gpu_conv::WGSL,
            bytemuck::bytes_of(&p),
            &mem,
            gpu_conv::dispatch(&p),
            iters,
        )?;

        let mut y = vec![0.0; s.output_len()];
        let mut scratch = vec![0.0; s.scratch_len()];
        let start = Instant::now();
        for _ in 0..iters {
            conv2d(
                &s,
                &x,
                &w,
                Some(&b),
                None,
                Activation::Relu,
                &mut y,
                &mut scratch,
            );
        }
        let cpu_f32 = start.elapsed().as_secs_f64() / f64::from(iters);

        let q = QuantizedWeights::quantize(&w, s.out_c, s.depth());
        let aq = ActivationQuant::from_range(-1.0, 1.0);
        let qw = pack_int8_weights(&q);
        let mut mem = [xw.as_slice(), &qw, &bw].concat();
        mem.resize(mem.len() + s.output_len(), 0);
        let p = Conv2dInt8Params::new(&s, &q, aq, &at(qw.len()), Activation::Relu).expect("params");
        let gpu_i8 = time_kernel(
            &ctx,
            gpu_int8::WGSL,
            bytemuck::bytes_of(&p),
            &mem,
            gpu_int8::dispatch(&p),
            iters,
        )?;

        let mut scratch = vec![0u8; scratch_len(&s, q.k_padded)];
        let start = Instant::now();
        for _ in 0..iters {
            conv2d_int8(
                &s,
                &x,
                &q,
                aq,
                Some(&b),
                None,
                Activation::Relu,
                &mut y,
                &mut scratch,
            );
        }
        let cpu_i8 = start.elapsed().as_secs_f64() / f64::from(iters);

        let cell = |t: f64| format!("{:.2} ms", t * 1e3);
        println!(
            "{:<34} {:>10} {:>10} {:>10} {:>10}   ({:.3} GFLOP; wgsl f32 {:.2} GFLOP/s, int8 {:.2} GOP/s)",
            format!(
                "{},{},{} -> {}, {}x{}, s{}",
                s.in_c, s.in_h, s.in_w, s.out_c, s.kh, s.kw, s.stride
            ),
            cell(gpu_f32),
            cell(cpu_f32),
            cell(gpu_i8),
            cell(cpu_i8),
            gflop,
            gflop / gpu_f32,
            gflop / gpu_i8
        );
    }
    Ok(())
}
