//! Plans on the WGSL backend against the CPU executor, on whatever adapter exists (Mesa
//! lavapipe in CI; `MIDMOE_REQUIRE_GPU=1` makes a missing one fail): outputs within 1e-3 of
//! the output's scale. Also: nothing is created on the device after load (the device's own
//! live-object counters), per-kernel timing, and a clear error for ops not lowered.

use std::sync::Arc;

use kernels::cpu::Activation;
use kernels::cpu::conv::Conv2dShape;
use kernels::gpu::{GpuContext, GpuError, testing};
use models::config::ModelConfig;
use models::ddim::{DdimLoop, DdimScheduler, StepOptions};
use models::exec_cpu::CpuExecutor;
use models::exec_gpu::{DenoiseLoop, GpuExecutor};
use models::expert::{expert_plan, expert_spec};
use models::plan::{Op, Plan, PlanBuilder};
use models::policy::plans::io;
use models::policy::plans::{self, Cameras, Dims};
use models::quant::{calibrate, quantize};
use models::transformer::timestep_sinusoid;
use models::weights::{WeightSet, deterministic_tensor};

/// Every input of `plan` filled deterministically (by name), both executors run, every
/// output compared: max |gpu − cpu| ≤ 1e-3 · max(1, max |cpu|).
fn assert_parity(what: &str, ctx: Arc<GpuContext>, plan: Arc<Plan>) -> GpuExecutor {
    let mut cpu = CpuExecutor::new(Arc::clone(&plan));
    let mut gpu = GpuExecutor::new(ctx, Arc::clone(&plan)).unwrap();
    for (name, id) in &plan.inputs {
        let data = deterministic_tensor(name, &plan.tensor(*id).shape);
        cpu.set_input(name, &data).unwrap();
        gpu.set_input(name, &data).unwrap();
    }
    cpu.run();
    gpu.run().unwrap();
    for (name, _) in &plan.outputs {
        let (want, got) = (cpu.output(name).unwrap(), gpu.output(name).unwrap());
        assert_eq!(want.len(), got.len());
        let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
        let err = want
            .iter()
            .zip(got)
            .fold(0f32, |m, (w, g)| m.max((w - g).abs()));
        assert!(
            err <= 1e-3 * scale,
            "{what}: output {name}: max error {err} (scale {scale})"
        );
        assert!(
            want.iter().any(|v| *v != 0.0),
            "{what}: output {name} is all zeros: the comparison would prove nothing"
        );
        eprintln!(
            "{what}: {name}: {} values, max error {err:.2e}, scale {scale:.3}",
            want.len()
        );
    }
    eprintln!(
        "{what}: {} ops in {} dispatches",
        plan.ops.len(),
        gpu.dispatch_count()
    );
    gpu
}

/// Every op the data/pool kernels lower, on ragged shapes: a feature map pooled two ways,
/// transposed to tokens, sliced, row-biased, concatenated, added.
fn data_plan() -> Arc<Plan> {
    let (c, h, w) = (5usize, 11usize, 9usize);
    let mut b = PlanBuilder::new();
    let x = b.input("image", &[c, h, w]);
    let (oh, ow) = ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1);
    let pooled = b.tensor("pooled", &[c, oh, ow]);
    b.push(Op::MaxPool2d {
        x,
        y: pooled,
        c,
        h,
        w,
        k: 3,
        stride: 2,
        pad: 1,
    })
    .unwrap();
    let gap = b.tensor("gap", &[c]);
    b.push(Op::GlobalAvgPool {
        x: pooled,
        y: gap,
        c,
        hw: oh * ow,
    })
    .unwrap();
    let tokens = b.tensor("tokens", &[oh * ow, c]);
    b.push(Op::Transpose {
        x: pooled,
        y: tokens,
        rows: c,
        cols: oh * ow,
    })
    .unwrap();
    let biased = b.tensor("biased", &[oh * ow, c]);
    b.push(Op::AddRow {
        x: tokens,
        row: gap,
        y: biased,
        d: c,
    })
    .unwrap();
    let first = b.tensor("first", &[2, c]);
    b.push(Op::Slice {
        x: biased,
        y: first,
        start: c,
    })
    .unwrap();
    let extra = b.input("extra", &[3, c]);
    let cat = b.tensor("cat", &[oh * ow + 5, c]);
    b.push(Op::Concat {
        parts: vec![biased, first, extra],
        y: cat,
    })
    .unwrap();
    let table = b
        .weight(
            "table",
            &[oh * ow + 5, c],
            &deterministic_tensor("table", &[oh * ow + 5, c]),
        )
        .unwrap();
    let sum = b.tensor("sum", &[oh * ow + 5, c]);
    b.push(Op::Add {
        a: cat,
        b: table,
        y: sum,
    })
    .unwrap();
    b.output("sum", sum);
    b.output("gap", gap);
    Arc::new(b.finish())
}

#[test]
fn data_and_pool_ops_equal_the_cpu() {
    let Some(ctx) = testing::shared_arc() else {
        return;
    };
    assert_parity("data plan", Arc::clone(ctx), data_plan());
}

/// Live buffers, bind groups, pipelines, shader modules and query sets on a device of its
/// own (other tests share theirs): the same after ten runs as after load.
#[test]
fn runs_create_nothing_on_the_device() {
    if testing::shared().is_none() {
        return;
    }
    let ctx = Arc::new(GpuContext::new().unwrap());
    let counts = |ctx: &GpuContext| {
        let h = ctx.device.get_internal_counters().hal;
        [
            h.buffers.read(),
            h.bind_groups.read(),
            h.compute_pipelines.read(),
            h.shader_modules.read(),
            h.query_sets.read(),
            h.pipeline_layouts.read(),
            h.bind_group_layouts.read(),
        ]
    };
    let before_load = counts(&ctx);
    let mut gpu = assert_parity("data plan", Arc::clone(&ctx), data_plan());
    let loaded = counts(&ctx);
    assert!(
        loaded[0] > before_load[0] && loaded[1] > before_load[1],
        "the counters see the load: {before_load:?} → {loaded:?}"
    );
    let created = gpu.device_objects_created();
    let image = deterministic_tensor("image", &[5, 11, 9]);
    for _ in 0..10 {
        gpu.set_input("image", &image).unwrap();
        gpu.run().unwrap();
    }
    ctx.device
        .poll(kernels::gpu::wgpu::PollType::wait_indefinitely())
        .unwrap();
    assert_eq!(
        counts(&ctx),
        loaded,
        "[buffers, bind groups, pipelines, modules, query sets, pipeline layouts, bind group layouts]"
    );
    assert_eq!(gpu.device_objects_created(), created);
}

#[test]
fn per_kernel_timing_reports_every_op_or_says_why_not() {
    let Some(ctx) = testing::shared_arc() else {
        return;
    };
    let plan = data_plan();
    let mut gpu = assert_parity("data plan", Arc::clone(ctx), Arc::clone(&plan));
    match gpu.run_timed() {
        Ok(per_op) => {
            let ops: Vec<usize> = per_op.iter().map(|&(i, _)| i).collect();
            assert_eq!(ops, (0..plan.ops.len()).collect::<Vec<_>>());
            eprintln!("per-op GPU ns on {}: {per_op:?}", ctx.info.name);
        }
        Err(e) => {
            assert_eq!(e, GpuError::NoTimestamps);
            assert!(
                !ctx.features
                    .contains(kernels::gpu::wgpu::Features::TIMESTAMP_QUERY)
            );
        }
    }
    // A timed run computes the same outputs as a plain one.
    let timed = gpu.output("sum").unwrap().to_vec();
    gpu.run().unwrap();
    assert_eq!(gpu.output("sum").unwrap(), timed);
}

#[test]
fn bad_inputs_are_typed_errors() {
    let Some(ctx) = testing::shared_arc() else {
        return;
    };
    let mut gpu = GpuExecutor::new(Arc::clone(ctx), data_plan()).unwrap();
    use models::exec_cpu::ExecError;
    assert!(matches!(
        gpu.set_input("nope", &[]),
        Err(ExecError::UnknownInput(_))
    ));
    assert!(matches!(
        gpu.set_input("extra", &[0.0]),
        Err(ExecError::InputLength { .. })
    ));
    assert!(matches!(
        gpu.set_input("extra", &[f32::INFINITY; 15]),
        Err(ExecError::NonFinite { index: 0, .. })
    ));
}

/// Two ragged convs (stride 2 with bias and ReLU; 3×3 with a residual and GELU), in f32 and
/// with int8 weights (calibrated and quantised as the CPU path does).
#[test]
fn convs_f32_and_int8_equal_the_cpu() {
    let Some(ctx) = testing::shared_arc() else {
        return;
    };
    let s1 = Conv2dShape {
        in_c: 3,
        in_h: 13,
        in_w: 11,
        out_c: 10,
        kh: 3,
        kw: 3,
        stride: 2,
        pad: 1,
    };
    let s2 = Conv2dShape {
        in_c: 10,
        in_h: s1.out_h(),
        in_w: s1.out_w(),
        out_c: 10,
        kh: 3,
        kw: 3,
        stride: 1,
        pad: 1,
    };
    let mut b = PlanBuilder::new();
    let x = b.input("image", &[3, 13, 11]);
    let tensor = |b: &mut PlanBuilder, name: &str, shape: &[usize]| {
        b.weight(name, shape, &deterministic_tensor(name, shape))
            .unwrap()
    };
    let w1 = tensor(&mut b, "convs.1.weight", &[10, 3, 3, 3]);
    let b1 = tensor(&mut b, "convs.1.bias", &[10]);
    let w2 = tensor(&mut b, "convs.2.weight", &[10, 10, 3, 3]);
    let y1 = b.tensor("y1", &[10, s1.out_h(), s1.out_w()]);
    b.push(Op::Conv2d {
        x,
        w: w1,
        b: Some(b1),
        residual: None,
        y: y1,
        shape: s1,
        act: Activation::Relu,
    })
    .unwrap();
    let y2 = b.tensor("y2", &[10, s2.out_h(), s2.out_w()]);
    b.push(Op::Conv2d {
        x: y1,
        w: w2,
        b: None,
        residual: Some(y1),
        y: y2,
        shape: s2,
        act: Activation::Gelu,
    })
    .unwrap();
    b.output("y2", y2);
    let plan = Arc::new(b.finish());
    assert_parity("f32 convs", Arc::clone(ctx), Arc::clone(&plan));

    let sample = vec![(
        "image".to_owned(),
        deterministic_tensor("image", &[3, 13, 11]),
    )];
    let cal = calibrate(&plan, std::slice::from_ref(&sample)).unwrap();
    let int8 = Arc::new(quantize(&plan, &cal, |t| t.name.starts_with("convs.")).unwrap());
    assert!(
        int8.ops
            .iter()
            .all(|op| matches!(op, Op::Conv2dInt8 { .. }))
    );
    assert_parity("int8 convs", Arc::clone(ctx), int8);
}

/// Every expert of the `tiny` model (deterministic weights), whole, on wgpu.
#[test]
fn tiny_experts_equal_the_cpu() {
    let Some(ctx) = testing::shared_arc() else {
        return;
    };
    let cfg = ModelConfig::load("tiny").unwrap();
    let d = cfg.transformer.d_model;
    for e in &cfg.experts {
        let ws = WeightSet::deterministic(&expert_spec(e, d, ""));
        let plan = expert_plan(e, d, &ws, "").unwrap();
        assert_parity(&format!("{:?} expert", e.kind), Arc::clone(ctx), plan);
    }
}

/// The `tiny` policy's observation plan (camera trunks inside) and its denoise-step plan.
#[test]
fn tiny_observation_and_denoise_plans_equal_the_cpu() {
    let Some(ctx) = testing::shared_arc() else {
        return;
    };
    let cfg = ModelConfig::load("tiny").unwrap();
    let ws = WeightSet::deterministic(&models::policy::policy_spec(&cfg).unwrap());
    let dims = Dims::of(&cfg);
    let obs = plans::observation(&dims, &ws, Cameras::Trunks { cfg: &cfg, ws: &ws }).unwrap();
    assert_parity("observation", Arc::clone(ctx), Arc::new(obs));
    let step = plans::denoise(&dims, &ws, true).unwrap();
    assert_parity("denoise step", Arc::clone(ctx), Arc::new(step));
}

/// The tiny policy's whole DDIM loop (every inference step) in one submit on wgpu, against
/// the CPU: the denoise plan per step on CpuExecutor and the scheduler's step, from the same
/// cached K/V and starting noise.
#[test]
fn tiny_ddim_loop_in_one_submit_equals_the_cpu() {
    let Some(ctx) = testing::shared_arc() else {
        return;
    };
    let cfg = ModelConfig::load("tiny").unwrap();
    let ws = WeightSet::deterministic(&models::policy::policy_spec(&cfg).unwrap());
    let dims = Dims::of(&cfg);
    let plan = Arc::new(plans::denoise(&dims, &ws, true).unwrap());
    let mut scheduler = DdimScheduler::new(cfg.diffusion.scheduler.clone()).unwrap();
    scheduler
        .set_timesteps(cfg.diffusion.inference_steps)
        .unwrap();
    assert!(scheduler.timesteps().len() > 1);
    let options = StepOptions::default();
    let noise = deterministic_tensor("noise", &[dims.chunk, dims.action]);

    let mut cpu = CpuExecutor::new(Arc::clone(&plan));
    let mut gpu = GpuExecutor::with_denoise_loop(
        Arc::clone(ctx),
        Arc::clone(&plan),
        &DenoiseLoop {
            scheduler: &scheduler,
            options,
            noisy: io::NOISY,
            sinusoid: io::SINUSOID,
            model_output: io::MODEL_OUTPUT,
        },
    )
    .unwrap();
    for (name, id) in &plan.inputs {
        if name != io::NOISY && name != io::SINUSOID {
            let data = deterministic_tensor(name, &plan.tensor(*id).shape);
            cpu.set_input(name, &data).unwrap();
            gpu.set_input(name, &data).unwrap();
        }
    }

    let mut want = noise.clone();
    let mut sinusoid = vec![0.0; dims.d];
    DdimLoop::new(want.len())
        .run(&scheduler, &mut want, options, None, |x, t, eps| {
            cpu.set_input(io::NOISY, x)?;
            timestep_sinusoid(t as f32, &mut sinusoid);
            cpu.set_input(io::SINUSOID, &sinusoid)?;
            cpu.run();
            eps.copy_from_slice(cpu.output(io::MODEL_OUTPUT).unwrap());
            Ok::<_, models::exec_cpu::ExecError>(())
        })
        .unwrap();

    gpu.set_sample(&noise).unwrap();
    gpu.run().unwrap();
    let got = gpu.sample().unwrap().to_vec();
    let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
    let err = want
        .iter()
        .zip(&got)
        .fold(0f32, |m, (w, g)| m.max((w - g).abs()));
    eprintln!(
        "ddim loop: {} steps in {} dispatches, one submit; max error {err:.2e}, scale {scale:.3}",
        scheduler.timesteps().len(),
        gpu.dispatch_count()
    );
    assert!(err <= 1e-3 * scale, "max error {err} (scale {scale})");
    assert!(
        got.iter().zip(&noise).any(|(g, n)| g != n),
        "the loop changed the sample"
    );
    // Runs again from a fresh sample: the same result (nothing left over between runs).
    gpu.set_sample(&noise).unwrap();
    gpu.run().unwrap();
    assert_eq!(gpu.sample().unwrap(), got);
}

#[test]
fn a_loop_it_cannot_run_is_a_typed_error() {
    let Some(ctx) = testing::shared_arc() else {
        return;
    };
    let cfg = ModelConfig::load("tiny").unwrap();
    let ws = WeightSet::deterministic(&models::policy::policy_spec(&cfg).unwrap());
    let plan = Arc::new(plans::denoise(&Dims::of(&cfg), &ws, true).unwrap());
    let unset = DdimScheduler::new(cfg.diffusion.scheduler.clone()).unwrap();
    let mut scheduler = unset.clone();
    scheduler.set_timesteps(3).unwrap();
    let spec = |scheduler, eta, noisy| DenoiseLoop {
        scheduler,
        options: StepOptions {
            eta,
            use_clipped_model_output: false,
        },
        noisy,
        sinusoid: io::SINUSOID,
        model_output: io::MODEL_OUTPUT,
    };
    use models::exec_gpu::DenoiseLoopError as E;
    let build =
        |s: &DenoiseLoop| GpuExecutor::with_denoise_loop(Arc::clone(ctx), Arc::clone(&plan), s);
    assert!(
        matches!(build(&spec(&unset, 0.0, io::NOISY)), Err(E::Ddim(_))),
        "timesteps not set"
    );
    assert!(matches!(
        build(&spec(&scheduler, 0.5, io::NOISY)),
        Err(E::Stochastic(_))
    ));
    assert!(matches!(
        build(&spec(&scheduler, 0.0, "nope")),
        Err(E::Missing { .. })
    ));
    let mut plain = GpuExecutor::new(Arc::clone(ctx), Arc::clone(&plan)).unwrap();
    assert!(plain.sample().is_none());
    assert!(plain.set_sample(&[0.0]).is_err(), "no loop, no sample");
}
