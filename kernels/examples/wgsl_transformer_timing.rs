//! Device time of the transformer WGSL kernels at the policy's shapes, next to the CPU
//! kernels: `cargo run -p kernels --example wgsl_transformer_timing [--release]`.
//!
//! Per kernel: pipeline and buffers made once, then `REPS` dispatches in one submit, timed
//! from submit to completion (host clock; wgpu puts a barrier between the dispatches, as a
//! plan's execution has). On lavapipe the figures are CPU-bound and only relative.

#[cfg(feature = "gpu")]
fn main() {
    timing::main();
}

#[cfg(not(feature = "gpu"))]
fn main() {
    eprintln!("built without the `gpu` feature");
}

#[cfg(feature = "gpu")]
mod timing {
    use kernels::cpu::{Activation, attention::attention, linear::linear, norm::layer_norm};
    use kernels::gpu::ops::{attention as att, linear as lin, norm};
    use kernels::gpu::testing::random;
    use kernels::gpu::{GpuContext, f32_words};
    use std::time::Instant;
    use wgpu::util::DeviceExt;

    const REPS: u32 = 20;

    /// Milliseconds per dispatch of `entry` over `mem`.
    fn device_ms(
        ctx: &GpuContext,
        wgsl: &str,
        entry: &str,
        params: &[u8],
        mem: &[u32],
        groups: [u32; 3],
    ) -> f64 {
        let layout = ctx.kernel_bind_group_layout();
        let pipeline = ctx.create_pipeline(entry, wgsl, entry, &layout).unwrap();
        let usage = wgpu::BufferUsages::STORAGE;
        let storage = ctx
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: None,
                contents: bytemuck::cast_slice(mem),
                usage,
            });
        let uniform = ctx
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: None,
                contents: params,
                usage: wgpu::BufferUsages::UNIFORM,
            });
        let bind = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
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
        let run = |reps: u32| {
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                pass.set_pipeline(&pipeline);
                pass.set_bind_group(0, &bind, &[]);
                for _ in 0..reps {
                    pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
                }
            }
            let t = Instant::now();
            ctx.queue.submit([enc.finish()]);
            ctx.device
                .poll(wgpu::PollType::wait_indefinitely())
                .unwrap();
            t.elapsed().as_secs_f64() * 1e3
        };
        run(1); // warm-up: first use compiles lazily on some drivers
        run(REPS) / f64::from(REPS)
    }

    fn cpu_ms(mut f: impl FnMut()) -> f64 {
        f();
        let t = Instant::now();
        for _ in 0..REPS {
            f();
        }
        t.elapsed().as_secs_f64() * 1e3 / f64::from(REPS)
    }

    fn layout(parts: &[&[f32]], out: usize) -> (Vec<u32>, Vec<u32>, u32) {
        let mut mem = Vec::new();
        let mut offs = Vec::new();
        for p in parts {
            offs.push(mem.len() as u32);
            mem.extend(f32_words(p));
        }
        let y = mem.len() as u32;
        mem.resize(mem.len() + out, 0);
        (mem, offs, y)
    }

    pub fn main() {
        let ctx = match GpuContext::new() {
            Ok(c) => c,
            Err(e) => return eprintln!("no GPU adapter: {e}"),
        };
        println!(
            "adapter: {} ({:?}, {:?})",
            ctx.info.name, ctx.info.device_type, ctx.info.backend
        );
        println!(
            "{:<34} {:>10} {:>10} {:>9}",
            "kernel", "device ms", "cpu ms", "GFLOP/s"
        );
        for (rows, inp, out) in [(10, 256, 256), (10, 256, 1024), (81, 256, 1024)] {
            let (x, w, b) = (random(rows * inp, 1), random(out * inp, 2), random(out, 3));
            let (mem, o, y) = layout(&[&x, &w, &b], rows * out);
            let mut want = vec![0.0; rows * out];
            let cpu = cpu_ms(|| {
                linear(
                    rows,
                    inp,
                    out,
                    &x,
                    &w,
                    Some(&b),
                    Activation::Gelu,
                    &mut want,
                )
            });
            let flop = 2.0 * (rows * inp * out) as f64;
            for v in [lin::LinearVariant::Registers, lin::LinearVariant::Tiled] {
                let (r, i, u) = (rows as u32, inp as u32, out as u32);
                let p =
                    lin::LinearParams::new(r, i, u, o[0], o[1], Some(o[2]), Activation::Gelu, y);
                let ms = device_ms(
                    &ctx,
                    lin::WGSL,
                    v.entry(),
                    bytemuck::bytes_of(&p),
                    &mem,
                    v.dispatch(&p),
                );
                let name = format!("linear+gelu {rows}x{inp}x{out} {v:?}");
                println!("{name:<34} {ms:>10.3} {cpu:>10.3} {:>9.2}", flop / ms / 1e6);
            }
        }
        for (lq, lk, d, heads) in [(10, 10, 256, 8), (10, 85, 256, 8)] {
            let (q, k, v) = (random(lq * d, 4), random(lk * d, 5), random(lk * d, 6));
            let (mem, o, y) = layout(&[&q, &k, &v], lq * d);
            let mut want = vec![0.0; lq * d];
            let cpu = cpu_ms(|| attention(lq, lk, d, heads, &q, &k, &v, &mut want, &mut []));
            let (a, bq, c, h) = (lq as u32, lk as u32, d as u32, heads as u32);
            let p = att::AttentionParams::new(a, bq, c, h, o[0], o[1], o[2], y);
            let ms = device_ms(
                &ctx,
                att::WGSL,
                att::ENTRY,
                bytemuck::bytes_of(&p),
                &mem,
                att::dispatch(&p),
            );
            let flop = 4.0 * (lq * lk * d) as f64;
            let name = format!("attention {lq}x{lk} d{d} h{heads}");
            println!("{name:<34} {ms:>10.3} {cpu:>10.3} {:>9.2}", flop / ms / 1e6);
        }
        let (rows, d) = (85, 256);
        let (x, g, b) = (random(rows * d, 7), random(d, 8), random(d, 9));
        let (mem, o, y) = layout(&[&x, &g, &b], rows * d);
        let mut want = vec![0.0; rows * d];
        let cpu = cpu_ms(|| layer_norm(rows, d, 1e-5, &x, &g, &b, &mut want));
        let p = norm::LayerNormParams::new(rows as u32, d as u32, 1e-5, o[0], o[1], o[2], y);
        let ms = device_ms(
            &ctx,
            norm::WGSL,
            norm::ENTRY_LAYER_NORM,
            bytemuck::bytes_of(&p),
            &mem,
            norm::dispatch_layer_norm(&p),
        );
        println!(
            "{:<34} {ms:>10.3} {cpu:>10.3}",
            format!("layer_norm {rows}x{d}")
        );
    }
}
