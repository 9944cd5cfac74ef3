//! Kernel choice by measurement ([`models::tuning`]): every form a convolution may be given
//! computes the same convolution (f32 forms to the reference's tolerance, int8 forms bit for
//! bit), measuring picks the fastest of those this CPU runs, int8 is kept only where it
//! pays, and a tuning file round-trips and is refused, by name, for another CPU, ISA, build
//! or plan. Each step builds with a tuning value of its own: nothing is process-wide.

use std::sync::Arc;

use kernels::cpu::Activation;
use kernels::cpu::conv::Conv2dShape;
use kernels::cpu::conv::form::ConvForm;
use kernels::cpu::conv::int8_packed::Int8Kernel;
use kernels::cpu::conv::reference::reference_conv2d;
use models::exec_cpu::CpuExecutor;
use models::plan::{Op, Plan, PlanBuilder};
use models::tuning::{
    self, ConvKey, KernelTuning, Selection, Source, TuningFile, TuningFileError, TuningKey,
};

const SHAPE: Conv2dShape = Conv2dShape {
    in_c: 16,
    in_h: 20,
    in_w: 24,
    out_c: 16,
    kh: 3,
    kw: 3,
    stride: 1,
    pad: 1,
};

fn values(n: usize, seed: usize) -> Vec<f32> {
    (0..n)
        .map(|i| (((i * 7919 + seed * 104_729) % 1000) as f32 / 500.0) - 1.0)
        .collect()
}

/// One 3×3 conv with bias and ReLU.
fn conv_plan() -> Arc<Plan> {
    let s = SHAPE;
    let mut b = PlanBuilder::new();
    let x = b.input("x", &[s.in_c, s.in_h, s.in_w]);
    let w = b
        .weight(
            "conv.weight",
            &[s.out_c, s.in_c, 3, 3],
            &values(s.weight_len(), 1),
        )
        .unwrap();
    let bias = b
        .weight("conv.bias", &[s.out_c], &values(s.out_c, 2))
        .unwrap();
    let y = b.tensor("y", &[s.out_c, s.out_h(), s.out_w()]);
    b.push(Op::Conv2d {
        x,
        w,
        b: Some(bias),
        residual: None,
        y,
        shape: s,
        act: Activation::Relu,
    })
    .unwrap();
    b.output("y", y);
    Arc::new(b.finish())
}

fn run(plan: &Arc<Plan>, x: &[f32], tuning: &KernelTuning) -> Vec<f32> {
    let mut ex = CpuExecutor::tuned(Arc::clone(plan), tuning);
    ex.set_input("x", x).unwrap();
    ex.run();
    ex.output("y").unwrap().to_vec()
}

fn quantized(plan: &Arc<Plan>, x: &[f32], tuning: &KernelTuning) -> Arc<Plan> {
    let cal = models::quant::calibrate(plan, &[vec![("x".to_owned(), x.to_vec())]]).unwrap();
    Arc::new(models::quant::quantize_tuned(plan, &cal, |_| true, tuning).unwrap())
}

fn int8_ops(plan: &Plan) -> usize {
    plan.ops
        .iter()
        .filter(|op| matches!(op, Op::Conv2dInt8 { .. }))
        .count()
}

fn choice(t: &KernelTuning, key: ConvKey) -> tuning::Choice {
    t.choices()
        .into_iter()
        .find(|c| c.key == key)
        .unwrap_or_else(|| panic!("no choice for {}", key.label()))
}

#[test]
fn kernel_choice_by_measurement() {
    let s = SHAPE;
    let plan = conv_plan();
    let x = values(s.input_len(), 3);
    let (w, b) = (values(s.weight_len(), 1), values(s.out_c, 2));
    let mut want = vec![0.0; s.output_len()];
    reference_conv2d(
        &s,
        &x,
        &w,
        Some(&b),
        None,
        Activation::Relu,
        &mut want,
        &mut [],
    );
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    let f32_key = ConvKey::new(&s, false);
    let int8_key = ConvKey::new(&s, true);

    // Every f32 form this CPU runs, forced, computes the reference conv.
    let f32_forms = ConvForm::f32_candidates(&s);
    assert!(f32_forms.contains(&ConvForm::Packed) && f32_forms.contains(&ConvForm::Winograd));
    for &form in &f32_forms {
        let forced = KernelTuning::new(Selection::Force(form));
        let got = run(&plan, &x, &forced);
        let err = got
            .iter()
            .zip(&want)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            err <= 1e-5 * scale,
            "{}: error {err} (scale {scale})",
            form.name()
        );
        let c = choice(&forced, f32_key);
        assert_eq!((c.form, c.source), (form, Source::Forced));
    }

    // Measuring times every candidate and keeps the fastest median.
    let measuring = KernelTuning::new(Selection::Measure);
    run(&plan, &x, &measuring);
    let c = choice(&measuring, f32_key);
    assert_eq!(c.source, Source::Measured);
    let timed: Vec<ConvForm> = c.timings_us.iter().map(|t| t.0).collect();
    assert_eq!(timed, f32_forms, "every candidate is timed");
    let fastest = c
        .timings_us
        .iter()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    assert_eq!(c.form, fastest.0);
    assert!(c.timings_us.iter().all(|t| t.1 > 0.0));

    // int8: the built-in rules quantise what the config marks; every int8 kernel gives the
    // same bits; an f32 form forced keeps the layer f32; measuring keeps int8 only where
    // its best time beats f32's.
    let fixed = KernelTuning::fixed();
    let q = quantized(&plan, &x, &fixed);
    assert_eq!(int8_ops(&q), 1);
    let int8_out = run(&q, &x, &fixed);
    for k in Int8Kernel::available() {
        let forced = KernelTuning::new(Selection::Force(ConvForm::Int8(k)));
        assert_eq!(
            run(&q, &x, &forced),
            int8_out,
            "{} differs from the fixed choice",
            k.name()
        );
        assert_eq!(choice(&forced, int8_key).form, ConvForm::Int8(k));
    }
    let f32_forced = KernelTuning::new(Selection::Force(ConvForm::Packed));
    assert_eq!(
        int8_ops(&quantized(&plan, &x, &f32_forced)),
        0,
        "f32 forced: nothing quantised"
    );
    // Each tuning keeps its own choices: the forced ones above never reached `fixed`.
    assert_eq!(choice(&fixed, int8_key).source, Source::Fixed);
    assert!(
        fixed.choices().iter().all(|c| c.source == Source::Fixed),
        "another tuning's choices leaked into this one"
    );
    let measuring = KernelTuning::new(Selection::Measure);
    let measured = quantized(&plan, &x, &measuring);
    let best = |key| {
        let c = choice(&measuring, key);
        c.timings_us.iter().find(|t| t.0 == c.form).unwrap().1
    };
    let (int8_us, f32_us) = (best(int8_key), best(f32_key));
    assert_eq!(
        int8_ops(&measured),
        usize::from(int8_us < f32_us),
        "int8 {int8_us} µs, f32 {f32_us} µs"
    );

    // The tuning file round-trips and is refused, by name, for anything else.
    let dir = std::env::temp_dir().join(format!("midmoe-tuning-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("tuning.json");
    let key = TuningKey::here(tuning::fingerprint("conv_plan"));
    TuningFile::current(key.clone(), &measuring)
        .save(&path)
        .unwrap();
    let made = measuring.choices();
    let file = TuningFile::load(&path, &key).unwrap();
    assert_eq!(file.len(), made.len());
    let loaded = KernelTuning::with_file(Selection::Measure, &file).choices();
    assert_eq!(loaded.len(), made.len());
    for (l, m) in loaded.iter().zip(&made) {
        assert_eq!((l.key, l.form, l.source), (m.key, m.form, Source::Loaded));
    }
    let refused = |k: TuningKey| TuningFile::load(&path, &k).unwrap_err();
    for (what, other) in [
        (
            "CPU",
            TuningKey {
                cpu: "another CPU".into(),
                ..key.clone()
            },
        ),
        (
            "ISA",
            TuningKey {
                isa: "portable".into(),
                ..key.clone()
            },
        ),
        (
            "midmoe version",
            TuningKey {
                midmoe: "0.0.0".into(),
                ..key.clone()
            },
        ),
        (
            "plan",
            TuningKey {
                plan: tuning::fingerprint("another plan"),
                ..key.clone()
            },
        ),
    ] {
        let err = refused(other);
        assert!(
            matches!(err, TuningFileError::Mismatch { what: w, .. } if w == what),
            "{what}: {err}"
        );
        assert!(err.to_string().contains(what), "{err}");
    }
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, text.replace("f32-", "f64-")).unwrap();
    assert!(matches!(refused(key.clone()), TuningFileError::Form { .. }));
    std::fs::write(&path, "{").unwrap();
    assert!(matches!(refused(key), TuningFileError::Parse { .. }));
    std::fs::remove_dir_all(&dir).unwrap();
}
