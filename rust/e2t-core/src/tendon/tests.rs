use super::*;
use crate::boxqp::{kkt_residual, objective};

struct Rng(u64);
impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn sym(&mut self) -> f64 {
        2.0 * self.uniform() - 1.0
    }
}

const NU: usize = 39;
const NV: usize = 23;

fn params(rng: &mut Rng) -> MuscleParams {
    let mut lr = Vec::new();
    let mut gp = Vec::new();
    for _ in 0..NU {
        let l0 = 0.1 + 0.2 * rng.uniform();
        lr.push([l0, l0 + 0.02 + 0.05 * rng.uniform()]);
        gp.push([
            0.75,
            1.05,
            50.0 + 300.0 * rng.uniform(),
            200.0,
            0.5,
            1.6,
            1.5,
            1.3,
            1.2,
        ]);
    }
    MuscleParams::new(
        lr,
        vec![20.0; NU],
        gp.clone(),
        gp,
        vec![[0.01, 0.04, 5.0]; NU],
    )
    .unwrap()
}

/// A sparse-ish random moment matrix (each muscle acts on a few joints), lengths
/// inside the length range, activations in [0, 1], and a qfrc that some
/// activation pattern could produce.
#[allow(clippy::type_complexity)]
fn frame(rng: &mut Rng, pr: &MuscleParams) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut moment = vec![0.0; NU * NV];
    for i in 0..NU {
        for j in 0..NV {
            if rng.uniform() < 0.25 {
                moment[i * NV + j] = 0.02 * rng.sym();
            }
        }
    }
    let length: Vec<f64> = pr
        .lengthrange
        .iter()
        .map(|r| r[0] + (r[1] - r[0]) * rng.uniform())
        .collect();
    let velocity: Vec<f64> = (0..NU).map(|_| 0.05 * rng.sym()).collect();
    let act: Vec<f64> = (0..NU).map(|_| rng.uniform()).collect();
    let qfrc: Vec<f64> = (0..NV).map(|_| 0.5 * rng.sym()).collect();
    (qfrc, moment, length, velocity, act)
}

#[test]
fn qp_matches_the_paper_equations() {
    let mut rng = Rng(11);
    let pr = params(&mut rng);
    let (qfrc, moment, length, velocity, act) = frame(&mut rng, &pr);
    let mut st = TendonStepper::new(pr.clone(), 0.002, Solver::Newton, 0.0).unwrap();
    let mut ctrl = vec![0.0; NU];
    let mut an = vec![0.0; NU];
    let info = st
        .step(&qfrc, &moment, &length, &velocity, &act, &mut ctrl, &mut an)
        .unwrap();
    assert_eq!(info.status, Status::Converged);
    let LastQp { p, q, lb, ub, x } = st.last_qp();
    // recompute independently, naively
    let dt = 0.002;
    let mut gain = vec![0.0; NU];
    let mut k = qfrc.iter().map(|v| -v).collect::<Vec<_>>();
    for i in 0..NU {
        gain[i] = muscle::gain_scalar(
            length[i],
            velocity[i],
            pr.lengthrange[i],
            20.0,
            &pr.gainprm[i],
        )
        .min(-1.0);
        let b = muscle::bias_scalar(length[i], pr.lengthrange[i], 20.0, &pr.biasprm[i]);
        for j in 0..NV {
            k[j] += moment[i * NV + j] * (gain[i] * act[i] + b);
        }
    }
    for i in 0..NU {
        let mut qi = 0.0;
        for j in 0..NV {
            qi += 2.0 * moment[i * NV + j] * k[j];
        }
        assert!((q[i] - qi).abs() <= 1e-12 * qi.abs().max(1e-6));
        for l in 0..NU {
            let pij: f64 = (0..NV)
                .map(|j| 2.0 * moment[i * NV + j] * moment[l * NV + j])
                .sum();
            assert!((p[i * NU + l] - pij).abs() <= 1e-15);
        }
        let a = act[i];
        let ta = 0.01 * (0.5 + 1.5 * a);
        let td = 0.04 / (0.5 + 1.5 * a);
        let (t1, t2) = ((ta - td) * 1.875 / 5.0, (ta + td) / 2.0);
        let l = dt * gain[i] * (1.0 - a) / ((1.0 - a) * t1 + t2);
        let u = dt * gain[i] * (-a) / (-a * t1 + t2);
        assert!((lb[i] - l).abs() <= 1e-15 && (ub[i] - u).abs() <= 1e-15);
        assert!(lb[i] <= 0.0 && ub[i] >= 0.0);
        // the map x -> ctrl inverts ctrl -> x, and the bounds are ctrl = 1 and 0
        let c = |xx: f64| a + xx * t2 / (dt * gain[i] - xx * t1);
        assert!((c(l) - 1.0).abs() < 1e-12 && c(u).abs() < 1e-12);
        assert!((ctrl[i] - c(x[i]).clamp(0.0, 1.0)).abs() < 1e-15);
        let want = muscle::next_activation_scalar(ctrl[i], a, &[0.01, 0.04, 5.0], dt, None);
        assert_eq!(an[i], want);
    }
    // the objective is |AM x + k|^2 - |k|^2
    let mut r2 = 0.0;
    for j in 0..NV {
        let mut r = k[j];
        for i in 0..NU {
            r += moment[i * NV + j] * x[i];
        }
        r2 += r * r;
    }
    let k2: f64 = k.iter().map(|v| v * v).sum();
    assert!((info.objective - (r2 - k2)).abs() <= 1e-9 * k2);
    assert!(kkt_residual(p, q, lb, ub, x, 0.0) < 1e-9);
}

#[test]
fn newton_and_clarabel_agree_on_frames_and_effort_makes_ctrl_unique() {
    let mut rng = Rng(12);
    let pr = params(&mut rng);
    let mut newton = TendonStepper::new(pr.clone(), 0.002, Solver::Newton, 0.0).unwrap();
    let mut clar = TendonStepper::new(pr.clone(), 0.002, Solver::Clarabel, 0.0).unwrap();
    let mut newton_e = TendonStepper::new(pr.clone(), 0.002, Solver::Newton, 1e-4).unwrap();
    let mut clar_e = TendonStepper::new(pr.clone(), 0.002, Solver::Clarabel, 1e-4).unwrap();
    let (mut c1, mut c2, mut a1, mut a2) =
        (vec![0.0; NU], vec![0.0; NU], vec![0.0; NU], vec![0.0; NU]);
    let mut max_dctrl_unreg: f64 = 0.0;
    for _ in 0..10 {
        let (qfrc, moment, length, velocity, act) = frame(&mut rng, &pr);
        let i1 = newton
            .step(&qfrc, &moment, &length, &velocity, &act, &mut c1, &mut a1)
            .unwrap();
        let i2 = clar
            .step(&qfrc, &moment, &length, &velocity, &act, &mut c2, &mut a2)
            .unwrap();
        assert_eq!(i1.status, Status::Converged);
        assert!(i2.status.is_ok());
        let LastQp { p, q, x, .. } = newton.last_qp();
        assert!((objective(p, q, x) - i1.objective).abs() < 1e-12);
        let scale = i1.objective.abs().max(i2.objective.abs());
        assert!(
            (i1.objective - i2.objective).abs() <= 1e-8 * scale,
            "{i1:?} {i2:?}"
        );
        for i in 0..NU {
            max_dctrl_unreg = max_dctrl_unreg.max((c1[i] - c2[i]).abs());
        }
        let i1 = newton_e
            .step(&qfrc, &moment, &length, &velocity, &act, &mut c1, &mut a1)
            .unwrap();
        let i2 = clar_e
            .step(&qfrc, &moment, &length, &velocity, &act, &mut c2, &mut a2)
            .unwrap();
        assert_eq!(i1.status, Status::Converged);
        assert!(i2.status.is_ok());
        for i in 0..NU {
            assert!(
                (c1[i] - c2[i]).abs() < 1e-6,
                "muscle {i}: {} vs {}",
                c1[i],
                c2[i]
            );
            assert!((0.0..=1.0).contains(&c1[i]));
        }
    }
    // without effort the minimiser is not unique: the solvers pick different ones
    assert!(max_dctrl_unreg > 1e-6, "{max_dctrl_unreg}");
}

#[test]
fn run_chains_activation_and_equals_steps() {
    let mut rng = Rng(13);
    let pr = params(&mut rng);
    let t = 5;
    let mut qfrc = Vec::new();
    let mut moment = Vec::new();
    let mut length = Vec::new();
    let mut velocity = Vec::new();
    let mut act0 = Vec::new();
    for f in 0..t {
        let (a, b, c, d, e) = frame(&mut rng, &pr);
        qfrc.extend(a);
        moment.extend(b);
        length.extend(c);
        velocity.extend(d);
        if f == 0 {
            act0 = e;
        }
    }
    let mut st = TendonStepper::new(pr.clone(), 0.002, Solver::Newton, 1e-5).unwrap();
    let mut ctrl = vec![0.0; t * NU];
    let mut act = vec![0.0; t * NU];
    let mut infos = Vec::new();
    st.run(
        NV, &qfrc, &moment, &length, &velocity, &act0, &mut ctrl, &mut act, &mut infos,
    )
    .unwrap();
    assert_eq!(infos.len(), t);
    let mut st2 = TendonStepper::new(pr, 0.002, Solver::Newton, 1e-5).unwrap();
    let mut cur = act0.clone();
    let (mut c, mut a) = (vec![0.0; NU], vec![0.0; NU]);
    for f in 0..t {
        let r = f * NU..(f + 1) * NU;
        let info = st2
            .step(
                &qfrc[f * NV..(f + 1) * NV],
                &moment[f * NU * NV..(f + 1) * NU * NV],
                &length[r.clone()],
                &velocity[r.clone()],
                &cur,
                &mut c,
                &mut a,
            )
            .unwrap();
        assert_eq!(info, infos[f]);
        assert_eq!(&c[..], &ctrl[r.clone()]);
        assert_eq!(&a[..], &act[r]);
        cur.copy_from_slice(&a);
    }
    assert!(st
        .run(
            NV,
            &qfrc[1..],
            &moment,
            &length,
            &velocity,
            &act0,
            &mut ctrl,
            &mut act,
            &mut infos
        )
        .is_err());
}

#[test]
fn validation_and_rejection() {
    let mut rng = Rng(14);
    let pr = params(&mut rng);
    let mut bad = pr.dynprm.clone();
    bad[3][2] = 0.0;
    assert!(MuscleParams::new(
        pr.lengthrange.clone(),
        pr.acc0.clone(),
        pr.gainprm.clone(),
        pr.biasprm.clone(),
        bad
    )
    .is_err());
    assert!(MuscleParams::new(
        pr.lengthrange.clone(),
        vec![1.0; 3],
        pr.gainprm.clone(),
        pr.biasprm.clone(),
        pr.dynprm.clone()
    )
    .is_err());
    assert!(TendonStepper::new(pr.clone(), 0.0, Solver::Newton, 0.0).is_err());
    assert!(TendonStepper::new(pr.clone(), 0.002, Solver::Newton, -1.0).is_err());
    let mut st = TendonStepper::new(pr.clone(), 0.002, Solver::Newton, 0.0).unwrap();
    let (mut qfrc, moment, length, velocity, act) = frame(&mut rng, &pr);
    let (mut c, mut a) = (vec![0.0; NU], vec![0.0; NU]);
    assert!(st
        .step(
            &qfrc,
            &moment[1..],
            &length,
            &velocity,
            &act,
            &mut c,
            &mut a
        )
        .is_err());
    qfrc[0] = f64::NAN;
    let info = st
        .step(&qfrc, &moment, &length, &velocity, &act, &mut c, &mut a)
        .unwrap();
    assert_eq!(info.status, Status::NonFiniteInput);
    assert!(c.iter().all(|v| v.is_nan()));
    // a tiny tausmooth makes the affine time constant negative: invalid bounds
    let mut dp = pr.dynprm.clone();
    dp[0][2] = 0.01;
    let pr2 = MuscleParams::new(
        pr.lengthrange.clone(),
        pr.acc0.clone(),
        pr.gainprm.clone(),
        pr.biasprm.clone(),
        dp,
    )
    .unwrap();
    let mut st = TendonStepper::new(pr2, 0.002, Solver::Newton, 0.0).unwrap();
    qfrc[0] = 0.0;
    let mut act2 = act.clone();
    act2[0] = 0.9;
    let info = st
        .step(&qfrc, &moment, &length, &velocity, &act2, &mut c, &mut a)
        .unwrap();
    assert_eq!(info.status, Status::InvalidBounds);
}

#[test]
fn warm_start_is_used_and_reset_drops_it() {
    let mut rng = Rng(15);
    let pr = params(&mut rng);
    let (qfrc, moment, length, velocity, act) = frame(&mut rng, &pr);
    let mut st = TendonStepper::new(pr, 0.002, Solver::Newton, 1e-5).unwrap();
    let (mut c, mut a) = (vec![0.0; NU], vec![0.0; NU]);
    let cold = st
        .step(&qfrc, &moment, &length, &velocity, &act, &mut c, &mut a)
        .unwrap();
    let again = st
        .step(&qfrc, &moment, &length, &velocity, &act, &mut c, &mut a)
        .unwrap();
    assert!(cold.iterations > 1);
    // the same problem again from its own solution: nothing left to do
    assert_eq!(again.iterations, 0);
    st.reset();
    let after = st
        .step(&qfrc, &moment, &length, &velocity, &act, &mut c, &mut a)
        .unwrap();
    assert_eq!(after.iterations, cold.iterations);
}
