//! λ choices and the self-consistency weight.

use super::*;

#[test]
fn lambdas() {
    let p = Lambdas::paper();
    let table = [
        (Kind::Bbox2d, 4.0),
        (Kind::Grasp, 1.0),
        (Kind::Trace2d, 2.0),
        (Kind::TraceDepth, 2.0),
        (Kind::TracePose, 1.0),
        (Kind::Bbox3d, 1.0),
        (Kind::Keypoints, 1.0),
        (Kind::Language, 1.0),
    ];
    for (kind, l) in table {
        assert_eq!(p.get(kind), l, "{kind:?}");
        assert_eq!(Lambdas::uniform().get(kind), 1.0);
    }
    let s = Lambdas::scale(&[
        (Kind::Bbox2d, 0.5),
        (Kind::Trace2d, 0.25),
        (Kind::Bbox2d, 0.2),
    ])
    .unwrap();
    assert_eq!(
        (
            s.get(Kind::Bbox2d),
            s.get(Kind::Trace2d),
            s.get(Kind::Grasp)
        ),
        (2.0, 4.0, 1.0)
    );
    for bad in [0.0, -1.0, f32::NAN, f32::INFINITY, 1e-40] {
        assert!(
            matches!(
                Lambdas::scale(&[(Kind::Grasp, bad)]),
                Err(MetricError::NonPositiveMax { .. })
            ),
            "{bad}"
        );
    }
    assert_eq!(
        Lambdas::from_choice(LambdaChoice::Paper, &[]).unwrap(),
        Lambdas::paper()
    );
    assert_eq!(
        Lambdas::from_choice(LambdaChoice::Scale, &[(Kind::Grasp, 0.5)])
            .unwrap()
            .get(Kind::Grasp),
        2.0
    );
    assert_eq!("uniform".parse::<LambdaChoice>(), Ok(LambdaChoice::Uniform));
    assert!("Paper".parse::<LambdaChoice>().is_err());
    assert_eq!(
        serde_json::to_string(&LambdaChoice::Scale).unwrap(),
        "\"scale\""
    );
}

#[test]
fn weights_by_hand() {
    let a = [(Kind::Bbox2d, 0.1), (Kind::Trace2d, 0.2)];
    // paper: (4·0.1 + 2·0.2) / 2 = 0.4.
    let w = self_consistency_weight(&a, &Lambdas::paper()).unwrap();
    assert!(close(w, (-0.4f32).exp(), 1e-7), "{w}");
    // uniform: 0.3 / 2.
    let w = self_consistency_weight(&a, &Lambdas::uniform()).unwrap();
    assert!(close(w, (-0.15f32).exp(), 1e-7));
    // scale with maxima 0.5 and 0.25: λ = 2, 4 → (0.2 + 0.8) / 2.
    let l = Lambdas::scale(&[(Kind::Bbox2d, 0.5), (Kind::Trace2d, 0.25)]).unwrap();
    assert!(close(
        self_consistency_weight(&a, &l).unwrap(),
        (-0.5f32).exp(),
        1e-7
    ));
    // Perfect adherence: exactly 1; any imperfection: below 1; huge: still positive.
    let p = Lambdas::paper();
    assert_eq!(
        self_consistency_weight(&[(Kind::Grasp, 0.0)], &p).unwrap(),
        1.0
    );
    assert!(self_consistency_weight(&[(Kind::Grasp, 1e-12)], &p).unwrap() < 1.0);
    assert!(self_consistency_weight(&[(Kind::Bbox2d, 1e30)], &p).unwrap() > 0.0);

    assert_eq!(
        self_consistency_weight(&[], &p),
        Err(MetricError::NoSamples)
    );
    assert!(matches!(
        self_consistency_weight(&[(Kind::Grasp, -0.1)], &p),
        Err(MetricError::Negative { .. })
    ));
    assert!(matches!(
        self_consistency_weight(&[(Kind::Grasp, f32::NAN)], &p),
        Err(MetricError::NonFinite { .. })
    ));
}

fn kinds() -> impl Strategy<Value = Kind> {
    prop::sample::select(vec![
        Kind::Bbox2d,
        Kind::Grasp,
        Kind::Trace2d,
        Kind::TraceDepth,
    ])
}

fn adherences() -> impl Strategy<Value = Vec<(Kind, f32)>> {
    prop::collection::vec(
        (kinds(), prop_oneof![Just(0.0f32), 0.0f32..2.0, 0.0f32..1e4]),
        1..6,
    )
}

proptest! {
    #[test]
    fn weight_is_in_unit_interval_and_one_iff_perfect(a in adherences()) {
        for lambdas in [Lambdas::paper(), Lambdas::uniform()] {
            let w = self_consistency_weight(&a, &lambdas).unwrap();
            prop_assert!(w > 0.0 && w <= 1.0, "{w}");
            prop_assert_eq!(w == 1.0, a.iter().all(|(_, x)| *x == 0.0));
        }
    }

    #[test]
    fn weight_decreases_as_adherence_grows(
        a in adherences(),
        index in any::<prop::sample::Index>(),
        grow in 0.0f32..5.0,
    ) {
        let lambdas = Lambdas::paper();
        let before = self_consistency_weight(&a, &lambdas).unwrap();
        let mut b = a.clone();
        let i = index.index(b.len());
        b[i].1 += grow;
        let after = self_consistency_weight(&b, &lambdas).unwrap();
        prop_assert!(after <= before, "{before} → {after}");
        // Strictly, whenever the change is visible in f32.
        let step = f64::from(lambdas.get(b[i].0)) * f64::from(b[i].1 - a[i].1) / a.len() as f64;
        if step > 1e-5 && before > 1e-30 {
            prop_assert!(after < before, "{before} → {after} (step {step})");
        }
    }
}
