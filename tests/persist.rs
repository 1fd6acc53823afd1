//! Snapshots: binary and JSON round trips predict bit for bit what the original did (and keep
//! learning identically); wrong dimensions, versions and corrupt bytes are refused with typed
//! errors, never a panic.

use crate::common::*;
use lsogp::{Lsogp, Params, PredictionMode, RestoreError, Workspace};

fn model(mode: PredictionMode) -> Lsogp {
    let p = Params {
        prediction: mode,
        noise_std: vec![0.01, 0.02, 0.03],
        ..small_tree(5, 3, 25, 4)
    };
    let mut m = Lsogp::new(p.check().unwrap());
    feed(&mut m, &mut rng(11), 1500, 2.0, 0.02);
    m
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn assert_same_answers(a: &Lsogp, b: &Lsogp, seed: u64) {
    let (mut wa, mut wb) = (Workspace::new(a), Workspace::new(b));
    let mut r = rng(seed);
    let (dx, dy) = (a.input_dim(), a.output_dim());
    for _ in 0..100 {
        let x = uniform(&mut r, dx, 2.5);
        let mut oa = [
            vec![0.0; dy],
            vec![0.0; dy],
            vec![0.0; dx * dy],
            vec![0.0; dx * dy],
        ];
        let mut ob = oa.clone();
        let [m1, v1, j1, g1] = &mut oa;
        a.jacobian(&x, &mut wa, m1, v1, j1, g1).unwrap();
        let [m2, v2, j2, g2] = &mut ob;
        b.jacobian(&x, &mut wb, m2, v2, j2, g2).unwrap();
        for (p, q) in oa.iter().zip(&ob) {
            assert_eq!(bits(p), bits(q));
        }
    }
}

#[test]
fn binary_and_json_round_trips_are_bit_exact() {
    for mode in [PredictionMode::Nearest, PredictionMode::Mixture { k: 3 }] {
        let m = model(mode);
        assert!(m.leaf_count() > 3);
        let from_bin = Lsogp::from_bytes(&m.to_bytes()).unwrap();
        let from_json = Lsogp::from_json(&m.to_json()).unwrap();
        assert!(from_bin == m && from_json == m);
        assert_same_answers(&m, &from_bin, 1);
        assert_same_answers(&m, &from_json, 2);
        assert_eq!(from_json.to_bytes(), m.to_bytes());
        // Learning continues identically after a restore.
        let (mut a, mut b) = (m.clone(), from_bin);
        feed(&mut a, &mut rng(99), 500, 2.0, 0.02);
        feed(&mut b, &mut rng(99), 500, 2.0, 0.02);
        assert_same_answers(&a, &b, 3);
        assert_eq!(a.to_bytes(), b.to_bytes());
    }
}

#[test]
fn restore_refuses_other_dimensions_versions_and_garbage() {
    let m = model(PredictionMode::Nearest);
    let bytes = m.to_bytes();
    assert!(matches!(
        Lsogp::from_bytes_expecting(&bytes, 7, 3),
        Err(RestoreError::DimensionMismatch {
            expected: (7, 3),
            got: (5, 3)
        })
    ));
    assert!(Lsogp::from_bytes_expecting(&bytes, 5, 3).is_ok());
    // Version: the header is magic (5 raw bytes) then the version as a varint.
    let mut v1 = bytes.clone();
    v1[5] = 1;
    assert!(matches!(
        Lsogp::from_bytes(&v1),
        Err(RestoreError::Version {
            expected: 4,
            got: 1
        })
    ));
    let mut bad_magic = bytes.clone();
    bad_magic[0] = b'X';
    assert!(matches!(
        Lsogp::from_bytes(&bad_magic),
        Err(RestoreError::Format(_))
    ));
    let json = m.to_json().replacen("\"version\":4", "\"version\":9", 1);
    assert!(matches!(
        Lsogp::from_json(&json),
        Err(RestoreError::Version {
            expected: 4,
            got: 9
        })
    ));
    // Truncations and bit flips: an error or a valid model, never a panic.
    for cut in (0..bytes.len()).step_by(bytes.len() / 97 + 1) {
        assert!(
            Lsogp::from_bytes(&bytes[..cut]).is_err(),
            "truncated at {cut} accepted"
        );
    }
    let mut r = rng(7);
    for _ in 0..300 {
        let mut b = bytes.clone();
        let i = rand::Rng::random_range(&mut r, 0..b.len());
        b[i] ^= 1 << rand::Rng::random_range(&mut r, 0..8);
        let _ = Lsogp::from_bytes(&b);
    }
}

#[test]
fn json_round_trip_right_after_a_rebuild() {
    // A rebuild leaves NaN in the leaves' drift baseline until their next health check; JSON
    // has no NaN, so the snapshot must carry it some other way.
    let mut m = model(PredictionMode::Nearest);
    assert_eq!(m.rebuild(), 0);
    let back = Lsogp::from_json(&m.to_json()).unwrap();
    assert!(back == m);
    assert_same_answers(&m, &back, 4);
    assert!(matches!(
        Lsogp::from_json_expecting(&m.to_json(), 4, 3),
        Err(RestoreError::DimensionMismatch {
            expected: (4, 3),
            got: (5, 3)
        })
    ));
}

#[test]
fn a_snapshot_whose_nodes_do_not_match_its_topology_is_refused() {
    // The paper's tree has parents with child lists; the split tree must not accept them.
    let m = model(PredictionMode::Nearest);
    let json = m.to_json();
    assert!(json.contains("\"topology\":\"tree\""));
    let forged = json.replacen("\"topology\":\"tree\"", "\"topology\":\"split\"", 1);
    assert!(matches!(
        Lsogp::from_json(&forged),
        Err(RestoreError::Corrupt(_))
    ));
}

#[test]
fn format_2_snapshots_restore_and_answer_as_a_model_learned_today() {
    // Written by the build before forgetting (commit b1742c2): the paper's tree after 300
    // samples (binary), and the split tree in the middle of a split after 805 (JSON).
    let tree = Lsogp::from_bytes(include_bytes!("fixtures/v2-tree.bin")).unwrap();
    let p = Params {
        noise_std: vec![0.01, 0.02, 0.03],
        ..small_tree(5, 3, 25, 4)
    };
    let mut today = Lsogp::new(p.check().unwrap());
    feed(&mut today, &mut rng(11), 300, 2.0, 0.02);
    assert_eq!(tree.params(), today.params());
    assert_same_answers(&tree, &today, 4);
    let split = Lsogp::from_json(include_str!("fixtures/v2-split.json")).unwrap();
    assert!(split.split_in_progress());
    let mut today = Lsogp::new(
        Params {
            r_max: 30,
            ..Params::new(2, 1)
        }
        .check()
        .unwrap(),
    );
    let mut r = rng(12);
    for _ in 0..805 {
        feed(&mut today, &mut r, 1, 2.0, 0.02);
    }
    assert_same_answers(&split, &today, 5);
    // Restored with forgetting off and a fresh gauge; they learn on as today's models do.
    assert_eq!(split.params().params().forgetting, lsogp::Forgetting::None);
    assert_eq!(split.stats().surprise.forgetting_steps, 0);
    let (mut a, mut b) = (split, today);
    feed(&mut a, &mut rng(13), 300, 2.0, 0.02);
    feed(&mut b, &mut rng(13), 300, 2.0, 0.02);
    assert_same_answers(&a, &b, 6);
}

#[test]
fn format_3_snapshots_restore_and_answer_as_a_model_learned_today() {
    // Written by the build before the memory budget (commit 4a20d2c): the split tree with
    // forgetting (auto) in the middle of a split, after 601 samples of a smooth 3 → 2 target.
    use rand::{Rng, SeedableRng};
    let old = Lsogp::from_bytes(include_bytes!("fixtures/v3-split.bin")).unwrap();
    assert!(old.split_in_progress());
    let p = Params {
        r_max: 20,
        prune_after: 10,
        forgetting: lsogp::Forgetting::Auto,
        ..Params::new(3, 2)
    };
    let mut today = Lsogp::new(p.check().unwrap());
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(21);
    let mut sample = move || {
        let x: Vec<f64> = (0..3).map(|_| r.random_range(-2.0..2.0)).collect();
        let y = vec![
            x[0].sin() * x[1],
            (x[2] * 0.7).cos() + 0.02 * r.random_range(-1.0..1.0),
        ];
        (x, y)
    };
    for _ in 0..601 {
        let (x, y) = sample();
        today.learn(&x, &y).unwrap();
    }
    // No budget, as format 3's models had.
    assert_eq!(old.params(), today.params());
    assert_eq!(old.params().params().max_basis_points, 0);
    assert_same_answers(&old, &today, 7);
    let (mut a, mut b) = (old, today);
    for _ in 0..400 {
        let (x, y) = sample();
        a.learn(&x, &y).unwrap();
        b.learn(&x, &y).unwrap();
    }
    assert_same_answers(&a, &b, 8);
}

#[test]
fn a_restored_learned_count_at_its_maximum_saturates_instead_of_wrapping() {
    let m = model(PredictionMode::Nearest);
    let text = m.to_json();
    let field = format!("\"learned\":{}", m.learned());
    assert!(text.contains(&field), "the count is in the JSON");
    let text = text.replacen(&field, &format!("\"learned\":{}", u64::MAX), 1);
    let mut back = Lsogp::from_json(&text).unwrap();
    assert_eq!(back.learned(), u64::MAX);
    let x = uniform(&mut rng(5), 5, 1.0);
    back.learn(&x, &[0.1, 0.2, 0.3]).unwrap();
    assert_eq!(back.learned(), u64::MAX);
}
