//! Bad input never corrupts the model: wrong dimensions and NaN/±Inf give typed errors naming
//! the bad value, and the serialised state is bit-identical afterwards. Bad parameters are
//! refused by `check`.

use crate::common::*;
use lsogp::{
    InputError, LearnError, Lsogp, ParamError, Params, Precision, PredictError, Which, Workspace,
};

#[test]
fn bad_samples_leave_the_model_bit_identical() {
    let mut m = Lsogp::new(small_tree(4, 3, 20, 4).check().unwrap());
    feed(&mut m, &mut rng(1), 300, 2.0, 0.05);
    let before = m.to_bytes();
    let good_x = [0.1, 0.2, 0.3, 0.4];
    let good_y = [1.0, 2.0, 3.0];
    let cases: Vec<(Vec<f64>, Vec<f64>)> = vec![
        (vec![0.1, 0.2, 0.3], good_y.to_vec()),
        (vec![0.1; 5], good_y.to_vec()),
        (good_x.to_vec(), vec![1.0, 2.0]),
        (vec![], vec![]),
        (vec![0.1, f64::NAN, 0.3, 0.4], good_y.to_vec()),
        (vec![0.1, 0.2, f64::INFINITY, 0.4], good_y.to_vec()),
        (good_x.to_vec(), vec![1.0, f64::NEG_INFINITY, 3.0]),
        (good_x.to_vec(), vec![f64::NAN, 2.0, 3.0]),
    ];
    for (x, y) in &cases {
        assert!(m.learn(x, y).is_err(), "accepted {x:?} {y:?}");
        assert_eq!(m.to_bytes(), before, "state changed after {x:?} {y:?}");
    }
    assert!(matches!(
        m.learn(&[0.1, f64::NAN, 0.3, 0.4], &good_y),
        Err(LearnError::Input(InputError::NotFinite {
            which: Which::Input,
            index: 1,
            ..
        }))
    ));
    assert_eq!(
        m.learn(&[0.1, 0.2], &good_y),
        Err(LearnError::Input(InputError::Dimension {
            which: Which::Input,
            expected: 4,
            got: 2
        }))
    );
    assert_eq!(
        m.learn(&good_x, &[1.0, 2.0]),
        Err(LearnError::Input(InputError::Dimension {
            which: Which::Output,
            expected: 3,
            got: 2
        }))
    );
    assert!(matches!(
        m.learn(&good_x, &[1.0, f64::INFINITY, 3.0]),
        Err(LearnError::Input(InputError::NotFinite { which: Which::Output, index: 1, value })) if value == f64::INFINITY
    ));
    assert_eq!(m.to_bytes(), before);
    // Queries: typed errors, nothing written.
    let mut ws = Workspace::new(&m);
    let (mut mean, mut var) = ([7.0; 3], [7.0; 3]);
    assert!(matches!(
        m.predict(&[0.0; 3], &mut ws, &mut mean, &mut var),
        Err(PredictError::Input(InputError::Dimension {
            which: Which::Input,
            expected: 4,
            got: 3
        }))
    ));
    assert!(matches!(
        m.predict(&[0.0, f64::NAN, 0.0, 0.0], &mut ws, &mut mean, &mut var),
        Err(PredictError::Input(InputError::NotFinite {
            which: Which::Input,
            index: 1,
            ..
        }))
    ));
    let mut short = [0.0; 2];
    assert!(matches!(
        m.predict(&[0.0; 4], &mut ws, &mut short, &mut var),
        Err(PredictError::OutputBuffer {
            name: "mean",
            expected: 3,
            got: 2
        })
    ));
    assert_eq!((mean, var), ([7.0; 3], [7.0; 3]));
    assert_eq!(m.to_bytes(), before);
}

#[test]
fn bad_parameters_are_refused_with_the_value() {
    let bad = |f: &dyn Fn(&mut Params)| {
        let mut p = Params::arm();
        f(&mut p);
        p.check().unwrap_err()
    };
    assert_eq!(
        bad(&|p| p.signal_var = -1.0),
        ParamError::NotPositive {
            name: "signal-var",
            value: -1.0
        }
    );
    assert!(matches!(
        bad(&|p| p.noise_std = vec![f64::NAN]),
        ParamError::NotPositive {
            name: "noise-std",
            ..
        }
    ));
    assert_eq!(
        bad(&|p| p.noise_std = vec![0.1, 0.2]),
        ParamError::Length {
            name: "noise-std",
            expected: 3,
            got: 2
        }
    );
    assert_eq!(
        bad(&|p| p.nu = -0.5),
        ParamError::Negative {
            name: "nu",
            value: -0.5
        }
    );
    assert!(matches!(
        bad(&|p| p.r_max = 0),
        ParamError::OutOfRange {
            name: "r-max",
            got: 0,
            ..
        }
    ));
    assert!(matches!(
        bad(&|p| p.max_children = 1),
        ParamError::OutOfRange {
            name: "max-children",
            got: 1,
            ..
        }
    ));
    assert!(matches!(
        bad(&|p| p.input_dim = 0),
        ParamError::ZeroDimension { which: "input", .. }
    ));
    assert!(matches!(
        bad(&|p| p.precision = Precision::Diagonal(vec![1.0; 6])),
        ParamError::Length {
            name: "precision",
            expected: 7,
            got: 6
        }
    ));
    assert!(matches!(
        bad(&|p| p.precision = Precision::Diagonal(vec![1.0, 1.0, -1.0, 1.0, 1.0, 1.0, 1.0])),
        ParamError::PrecisionNotPsd { pivot: 2, .. }
    ));
    assert!(matches!(
        bad(&|p| p.precision = Precision::Isotropic(f64::INFINITY)),
        ParamError::PrecisionNotFinite { .. }
    ));
    assert!(matches!(
        bad(&|p| p.prediction = lsogp::PredictionMode::Mixture { k: 0 }),
        ParamError::OutOfRange {
            name: "prediction mixture k",
            ..
        }
    ));
}

#[test]
fn huge_inputs_are_refused_before_they_reach_the_model() {
    let p = Params {
        precision: Precision::Isotropic(4.0),
        ..small_tree(2, 1, 10, 3)
    };
    let mut m = Lsogp::new(p.check().unwrap());
    feed(&mut m, &mut rng(2), 100, 1.0, 0.01);
    let before = m.to_bytes();
    assert!(matches!(
        m.learn(&[1e101, 0.0], &[0.0]),
        Err(LearnError::Input(InputError::TooLarge {
            which: Which::Input,
            index: 0,
            ..
        }))
    ));
    assert!(matches!(
        m.learn(&[0.0, 0.0], &[-1e101]),
        Err(LearnError::Input(InputError::TooLarge {
            which: Which::Output,
            index: 0,
            ..
        }))
    ));
    let mut ws = Workspace::new(&m);
    let (mut mean, mut var) = ([0.0], [0.0]);
    assert!(matches!(
        m.predict(&[0.0, 1e200], &mut ws, &mut mean, &mut var),
        Err(PredictError::Input(InputError::TooLarge {
            which: Which::Input,
            index: 1,
            ..
        }))
    ));
    // A full precision matrix whose W x overflows although x is within bounds.
    let big = Params {
        precision: Precision::Full(vec![1e300, 0.0, 0.0, 1e300]),
        ..small_tree(2, 1, 10, 3)
    };
    let mut mb = Lsogp::new(big.check().unwrap());
    assert!(matches!(
        mb.learn(&[1e99, 0.0], &[0.0]),
        Err(LearnError::Input(InputError::TooLarge {
            which: Which::Input,
            index: 0,
            ..
        }))
    ));
    assert_eq!(mb.learned(), 0);
    assert_eq!(m.to_bytes(), before);
}
