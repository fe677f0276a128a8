use super::*;

fn prm() -> [f64; 3] {
    [0.01, 0.04, 5.0]
}

#[test]
fn inversion_recovers_the_control() {
    let dt = 0.002;
    for &act in &[0.0, 0.01, 0.3, 0.7, 0.99, 1.0] {
        let lo = muscle::next_activation_scalar(0.0, act, &prm(), dt, None);
        let hi = muscle::next_activation_scalar(1.0, act, &prm(), dt, None);
        for k in 0..=50 {
            let c = k as f64 / 50.0;
            let target = muscle::next_activation_scalar(c, act, &prm(), dt, None);
            let got = invert_activation(target, act, &prm(), dt, lo, hi);
            let back = muscle::next_activation_scalar(got, act, &prm(), dt, None);
            assert!(
                (back - target).abs() < 1e-13,
                "act {act} c {c}: {back} vs {target}"
            );
            if hi > lo {
                assert!((got - c).abs() < 1e-9, "act {act} c {c}: got {got}");
            }
        }
    }
}

#[test]
fn the_activation_step_is_increasing_in_the_control() {
    let dt = 0.002;
    for &act in &[0.0, 0.2, 0.5, 0.9] {
        let mut prev = f64::NEG_INFINITY;
        for k in 0..=1000 {
            let v = muscle::next_activation_scalar(k as f64 / 1000.0, act, &prm(), dt, None);
            assert!(
                v > prev,
                "act {act}: not increasing at ctrl {}",
                k as f64 / 1000.0
            );
            prev = v;
        }
    }
}

fn stepper(nu: usize, effort: f64, solver: Solver) -> TrackStepper {
    let params = MuscleParams::new(
        vec![[0.2, 0.3]; nu],
        vec![10.0; nu],
        vec![[0.75, 1.05, 100.0, 200.0, 0.5, 1.6, 1.5, 1.3, 1.2]; nu],
        vec![[0.75, 1.05, 100.0, 200.0, 0.5, 1.6, 1.5, 1.3, 1.2]; nu],
        vec![prm(); nu],
    )
    .unwrap();
    TrackStepper::new(params, 0.002, solver, effort).unwrap()
}

/// Weights are the fit of rows scaled by their square roots: forming the problem with
/// weights equals forming it with each joint's moments and force scaled by sqrt(w).
#[test]
fn weights_scale_the_rows_of_the_fit() {
    let (nu, nv) = (6, 3);
    let moment: Vec<f64> = (0..nu * nv)
        .map(|k| 0.01 * (((k * 7919) % 13) as f64 - 6.0))
        .collect();
    let length = vec![0.25; nu];
    let velocity = vec![0.1; nu];
    let qfrc = vec![0.3, -0.2, 0.5];
    let w = [1.0, 0.0, 0.25];
    let mut a = stepper(nu, 1e-3, Solver::Newton);
    a.set_weights(&w).unwrap();
    a.form(&qfrc, &moment, &length, &velocity);
    let mut b = stepper(nu, 1e-3, Solver::Newton);
    let scaled_m: Vec<f64> = (0..nu * nv).map(|k| moment[k] * w[k % nv].sqrt()).collect();
    let scaled_f: Vec<f64> = (0..nv).map(|j| qfrc[j] * w[j].sqrt()).collect();
    b.form(&scaled_f, &scaled_m, &length, &velocity);
    for (x, y) in a.p.iter().zip(&b.p).chain(a.q.iter().zip(&b.q)) {
        assert!((x - y).abs() < 1e-12 * (1.0 + y.abs()), "{x} vs {y}");
    }
    assert!(a.set_weights(&[1.0, -1.0, 1.0]).is_err());
    a.set_weights(&[1.0, 1.0]).unwrap();
    let (mut c, mut n) = (vec![0.0; nu], vec![0.0; nu]);
    assert!(a
        .step(&qfrc, &moment, &length, &velocity, &[0.3; 6], &mut c, &mut n)
        .is_err());
}

/// A reachable force is met exactly: the activations that make it are found, and the
/// controls bring the activation there in one step.
#[test]
fn reachable_force_is_met() {
    let (nu, nv) = (6, 3);
    let mut s = stepper(nu, 0.0, Solver::Newton);
    let moment: Vec<f64> = (0..nu * nv)
        .map(|k| 0.01 * (((k * 7919) % 13) as f64 - 6.0))
        .collect();
    let length = vec![0.25; nu];
    let velocity = vec![0.0; nu];
    let act = vec![0.3; nu];
    // a target activation inside the reachable box, and the force it would make
    let mut s0 = stepper(nu, 0.0, Solver::Newton);
    s0.form(&vec![0.0; nv], &moment, &length, &velocity);
    let target: Vec<f64> = (0..nu).map(|i| 0.3 + 0.01 * (i as f64 - 2.5)).collect();
    let mut qfrc = vec![0.0; nv];
    for (j, q) in qfrc.iter_mut().enumerate() {
        for i in 0..nu {
            *q += moment[i * nv + j] * (s0.gain[i] * target[i] + s0.bias[i]);
        }
    }
    let (mut ctrl, mut next) = (vec![0.0; nu], vec![0.0; nu]);
    let info = s
        .step(
            &qfrc, &moment, &length, &velocity, &act, &mut ctrl, &mut next,
        )
        .unwrap();
    assert!(info.status.is_ok(), "{:?}", info.status);
    let mut resid = 0.0_f64;
    for (j, &q) in qfrc.iter().enumerate() {
        let mut f = 0.0;
        for i in 0..nu {
            f += moment[i * nv + j] * (s.gain[i] * next[i] + s.bias[i]);
        }
        resid = resid.max((f - q).abs());
    }
    assert!(
        resid < 1e-9 * qfrc.iter().fold(1.0_f64, |m, v| m.max(v.abs())),
        "residual {resid}"
    );
    assert!(ctrl.iter().all(|c| (0.0..=1.0).contains(c)));
}

#[test]
fn newton_and_clarabel_agree_with_effort() {
    let (nu, nv) = (8, 3);
    let moment: Vec<f64> = (0..nu * nv)
        .map(|k| 0.01 * (((k * 104729) % 17) as f64 - 8.0))
        .collect();
    let length = vec![0.26; nu];
    let velocity = vec![0.01; nu];
    let act = vec![0.2; nu];
    let qfrc = vec![0.5, -0.2, 0.1];
    let mut out = vec![];
    for solver in [Solver::Newton, Solver::Clarabel] {
        let mut s = stepper(nu, 1e-4, solver);
        let (mut ctrl, mut next) = (vec![0.0; nu], vec![0.0; nu]);
        let info = s
            .step(
                &qfrc, &moment, &length, &velocity, &act, &mut ctrl, &mut next,
            )
            .unwrap();
        assert!(info.status.is_ok(), "{solver:?}: {:?}", info.status);
        out.push(next);
    }
    for i in 0..nu {
        assert!(
            (out[0][i] - out[1][i]).abs() < 1e-7,
            "{i}: {} vs {}",
            out[0][i],
            out[1][i]
        );
    }
}
