//! Sensitivity Score, Robustness Index and the performance measures.

use super::*;

proptest! {
    #[test]
    fn sensitivity_score_is_the_arithmetic_mean(xs in prop::collection::vec(0.0f32..10.0, 1..200)) {
        let mut ss = SensitivityScore::new(Kind::Trace2d);
        for &x in &xs {
            ss.add(x).unwrap();
        }
        let mean = xs.iter().map(|&x| f64::from(x)).sum::<f64>() / xs.len() as f64;
        prop_assert_eq!(ss.count(), xs.len() as u64);
        prop_assert!((ss.score().unwrap() - mean).abs() <= 1e-12 * mean.max(1.0));
    }

    #[test]
    fn robustness_of_identical_performance_is_one(p in 1e-6f64..1e6, m in 1usize..20) {
        prop_assert_eq!(robustness_index(p, &vec![p; m]).unwrap(), 1.0);
    }
}

#[test]
fn sensitivity_score() {
    let mut ss = SensitivityScore::new(Kind::Bbox2d);
    assert_eq!(ss.score(), Err(MetricError::NoSamples));
    for a in [0.1, 0.2, 0.6] {
        ss.add(a).unwrap();
    }
    assert!((ss.score().unwrap() - 0.3).abs() < 1e-7);
    assert_eq!((ss.count(), ss.kind()), (3, Kind::Bbox2d));
    assert!(ss.add(-0.1).is_err() && ss.add(f32::INFINITY).is_err());
    assert_eq!(ss.count(), 3, "rejected values are not counted");
    // A long constant stream stays exact (no growing sum).
    let mut ss = SensitivityScore::new(Kind::Grasp);
    for _ in 0..1_000_000 {
        ss.add(0.1).unwrap();
    }
    assert_eq!(ss.score().unwrap(), f64::from(0.1f32));
}

#[test]
fn robustness_index_by_hand() {
    // Ratios 0.5, 1, 1.5.
    assert!((robustness_index(0.8, &[0.4, 0.8, 1.2]).unwrap() - 1.0).abs() < 1e-12);
    // Ratios 0.5, 0.75.
    assert!((robustness_index(0.8, &[0.4, 0.6]).unwrap() - 0.625).abs() < 1e-12);
    assert_eq!(
        robustness_index(0.0, &[0.5]),
        Err(MetricError::NonPositiveBaseline(0.0))
    );
    assert!(robustness_index(f64::NAN, &[0.5]).is_err());
    assert_eq!(robustness_index(0.5, &[]), Err(MetricError::NoSamples));
    assert!(matches!(
        robustness_index(0.5, &[-0.1]),
        Err(MetricError::Negative { .. })
    ));
    assert!(matches!(
        robustness_index(1e-300, &[1e300]),
        Err(MetricError::NonFinite { .. })
    ));
}

#[test]
fn action_error_performance() {
    let mut p = ActionErrorPerformance::new();
    assert_eq!(p.value(), Err(MetricError::NoSamples));
    p.add(&[1.0, 2.0], &[1.0, 4.0]).unwrap(); // squared errors 0, 4
    p.add(&[0.0, 0.0], &[1.0, 1.0]).unwrap(); // 1, 1
    // MSE = 6 / 4 = 1.5 → P = 1 / 2.5.
    assert!((p.mean_squared_error().unwrap() - 1.5).abs() < 1e-12);
    assert!((Performance::value(&p).unwrap() - 0.4).abs() < 1e-12);
    assert_eq!(p.name(), "action_error");
    assert_eq!(
        p.add(&[1.0], &[1.0, 2.0]),
        Err(MetricError::ActionLength {
            predicted: 1,
            recorded: 2
        })
    );
    assert!(p.add(&[], &[]).is_err());
    assert!(p.add(&[f32::NAN], &[0.0]).is_err());
    let mut perfect = ActionErrorPerformance::new();
    perfect.add(&[0.3; 14], &[0.3; 14]).unwrap();
    assert_eq!(perfect.value().unwrap(), 1.0);
}

#[test]
fn task_success_performance() {
    let mut p = TaskSuccessPerformance::new();
    assert_eq!(p.value(), Err(MetricError::NoSamples));
    let target = Point3::new(0.0, 0.1, 0.05);
    assert!(
        p.add_reached(&Point3::new(0.0, 0.12, 0.05), &target, 0.03)
            .unwrap()
    );
    assert!(
        !p.add_reached(&Point3::new(0.0, 0.2, 0.05), &target, 0.03)
            .unwrap()
    );
    p.add_episode(false);
    p.add_episode(false);
    assert_eq!((p.successes(), p.episodes()), (1, 4));
    assert_eq!(Performance::value(&p).unwrap(), 0.25);
    assert!(p.add_reached(&target, &target, -1.0).is_err());
    let mut never = TaskSuccessPerformance::new();
    never.add_episode(false);
    assert_eq!(never.value().unwrap(), SUCCESS_FLOOR);
    // RI stays defined when the baseline never succeeds.
    assert_eq!(
        robustness_index(never.value().unwrap(), &[SUCCESS_FLOOR]).unwrap(),
        1.0
    );
}
