//! cedm-sim against Gymnasium v4 (MuJoCo 3.17) step for step, and its own guarantees: reset
//! noise, determinism, truncation, errors.

use std::collections::HashMap;

use cedm_sim::{Env, Locomotion, SimError, Task, score};
use cedm_tests::{golden_bytes, max_diff, read_arrays_f64};

type Arrays = HashMap<String, (Vec<f64>, Vec<usize>)>;

fn f64s(st: &Arrays, name: &str) -> (Vec<f64>, Vec<usize>) {
    st.get(name)
        .cloned()
        .unwrap_or_else(|| panic!("golden has no numeric tensor {name}"))
}

/// One Gymnasium reference recording (exporter/cedm_export/simref.py).
struct Recording {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    qpos_before: Vec<f64>,
    qvel_before: Vec<f64>,
    actions: Vec<f64>,
    observations: Vec<f64>,
    rewards: Vec<f64>,
    terminated: Vec<f64>,
    x_velocity: Vec<f64>,
    steps: usize,
    act_dim: usize,
}

impl Recording {
    fn load(task: Task, case: &str) -> Recording {
        let bytes = golden_bytes(&format!("sim_{}_{case}.safetensors", task.name()));
        let st = read_arrays_f64(&bytes);
        let (actions, ashape) = f64s(&st, "actions");
        Recording {
            qpos: f64s(&st, "qpos").0,
            qvel: f64s(&st, "qvel").0,
            qpos_before: f64s(&st, "qpos_before").0,
            qvel_before: f64s(&st, "qvel_before").0,
            observations: f64s(&st, "observations").0,
            rewards: f64s(&st, "rewards").0,
            terminated: f64s(&st, "terminated").0,
            x_velocity: f64s(&st, "x_velocity").0,
            actions,
            steps: ashape[0],
            act_dim: ashape[1],
        }
    }
}

fn worst(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Open loop: from Gymnasium's start state, the recorded actions, every observation and reward,
/// bit for bit, for every task and case. The random and saturating cases run a whole episode
/// (or until the env terminates): their contacts make any difference in the model, even 1 ulp in
/// one mass, grow to order 1 within a few hundred steps.
#[test]
fn open_loop_parity_with_gymnasium_v4() {
    for task in Task::ALL {
        for case in ["random", "saturating", "long"] {
            let r = Recording::load(task, case);
            let (qpos, qvel, acts, obs) = (&r.qpos, &r.qvel, &r.actions, &r.observations);
            let (rew, term, xv) = (&r.rewards, &r.terminated, &r.x_velocity);
            let (steps, a) = (r.steps, r.act_dim);
            let mut env = Locomotion::new(task).expect("env");
            let s = env.spec().obs_dim;
            let o0 = env.set_state(qpos, qvel).expect("state").to_vec();
            let (mut wo, mut wr, mut wx) = (worst(&o0, &obs[..s]), 0.0f64, 0.0f64);
            let mut terminated_at = None;
            for t in 0..steps {
                let step = env.step(&acts[t * a..(t + 1) * a]).expect("step");
                wo = wo.max(worst(step.obs, &obs[(t + 1) * s..(t + 2) * s]));
                wr = wr.max((step.reward - rew[t]).abs());
                wx = wx.max((step.info.x_velocity - xv[t]).abs());
                assert_eq!(
                    step.terminated,
                    term[t] == 1.0,
                    "{task:?} {case}: termination differs at step {t}"
                );
                if step.terminated {
                    terminated_at = Some(t);
                }
            }
            println!(
                "{:>11} {case:>10}: {steps:4} steps, max |obs diff| {wo:.2e}, max |reward diff| {wr:.2e}, max |x-velocity diff| {wx:.2e}",
                task.name()
            );
            assert!(
                wo == 0.0 && wr == 0.0 && wx == 0.0,
                "{task:?} {case}: obs {wo:e}, reward {wr:e}, x-velocity {wx:e}"
            );
            if term[steps - 1] == 1.0 {
                assert_eq!(terminated_at, Some(steps - 1));
                assert_eq!(env.step(&acts[..a]).err(), Some(SimError::EpisodeOver));
            }
        }
    }
}

/// Re-synced: before every step both simulators are in Gymnasium's recorded state, so each
/// comparison is one step of dynamics, reward and health check, for every task and case. Not bit
/// for bit: setting the state starts the constraint solver without the warm start that Gymnasium
/// carried over from the previous step, which is worth up to about 1e-9 (HalfCheetah, long).
#[test]
fn re_synced_step_parity_with_gymnasium_v4() {
    for task in Task::ALL {
        for case in ["random", "saturating", "long"] {
            let r = Recording::load(task, case);
            let (qpos, qvel, acts, obs) =
                (&r.qpos_before, &r.qvel_before, &r.actions, &r.observations);
            let (rew, term) = (&r.rewards, &r.terminated);
            let (steps, a) = (r.steps, r.act_dim);
            let mut env = Locomotion::new(task).expect("env");
            let sp = env.spec();
            let (s, nq, nv) = (sp.obs_dim, sp.nq, sp.nv);
            let (mut wo, mut wr) = (0.0f64, 0.0f64);
            for t in 0..steps {
                env.set_state(&qpos[t * nq..(t + 1) * nq], &qvel[t * nv..(t + 1) * nv])
                    .expect("state");
                let step = env.step(&acts[t * a..(t + 1) * a]).expect("step");
                wo = wo.max(worst(step.obs, &obs[(t + 1) * s..(t + 2) * s]));
                wr = wr.max((step.reward - rew[t]).abs());
                assert_eq!(
                    step.terminated,
                    term[t] == 1.0,
                    "{task:?} {case}: termination differs at step {t}"
                );
            }
            println!(
                "{:>11} {case:>10}: {steps:4} re-synced steps, max |obs diff| {wo:.2e}, max |reward diff| {wr:.2e}",
                task.name()
            );
            assert!(
                wo <= 1e-6 && wr <= 1e-6,
                "{task:?} {case}: obs {wo:e}, reward {wr:e}"
            );
        }
    }
}

/// The compiled model's mass-derived constants and statistics equal Gymnasium's compiled v4 model
/// bit for bit (HalfCheetah's through `mj_setTotalmass` and `mj_setConst` in place of the
/// deprecated `settotalmass`).
#[test]
fn compiled_model_constants_equal_gymnasium_v4() {
    for task in Task::ALL {
        let bytes = golden_bytes(&format!("sim_{}_model.safetensors", task.name()));
        let st = read_arrays_f64(&bytes);
        let m = Locomotion::compile(task).expect("env");
        let s = m.stat();
        let ours: [(&str, Vec<f64>); 15] = [
            ("body_mass", m.body_mass().to_vec()),
            ("body_inertia", m.body_inertia().as_flattened().to_vec()),
            ("body_ipos", m.body_ipos().as_flattened().to_vec()),
            ("body_iquat", m.body_iquat().as_flattened().to_vec()),
            ("body_subtreemass", m.body_subtreemass().to_vec()),
            (
                "body_invweight0",
                m.body_invweight0().as_flattened().to_vec(),
            ),
            ("dof_invweight0", m.dof_invweight0().to_vec()),
            ("dof_M0", m.dof_m0().to_vec()),
            ("actuator_acc0", m.actuator_acc0().to_vec()),
            ("actuator_length0", m.actuator_length0().to_vec()),
            ("stat_meanmass", vec![s.meanmass]),
            ("stat_meaninertia", vec![s.meaninertia]),
            ("stat_meansize", vec![s.meansize]),
            ("stat_extent", vec![s.extent]),
            ("stat_center", s.center.to_vec()),
        ];
        for (name, v) in ours {
            let (want, _) = f64s(&st, name);
            assert_eq!(v.len(), want.len(), "{task:?} {name}: length");
            let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert!(
                bits(&v) == bits(&want),
                "{task:?} {name}: ours {v:?}, Gymnasium's {want:?} (max diff {:e})",
                worst(&v, &want)
            );
        }
    }
}

#[test]
fn the_terminating_step_still_pays_the_healthy_bonus() {
    let mut env = Locomotion::new(Task::Hopper).expect("env");
    env.reset(3);
    let a = [1.0, -1.0, 1.0];
    loop {
        let s = env.step(&a).expect("step");
        let ctrl = 1e-3 * 3.0;
        let bonus = s.reward - s.info.x_velocity + ctrl;
        assert!((bonus - 1.0).abs() < 1e-9, "bonus {bonus}");
        if s.terminated {
            break;
        }
    }
}

#[test]
fn specs_and_compiled_masses_match_the_v4_models() {
    let want = [
        (Task::HalfCheetah, 17, 6, 0.05, 8, 14.0),
        (Task::Hopper, 11, 3, 0.008, 5, 15.820014),
        (Task::Walker2d, 17, 6, 0.008, 8, 23.677137),
    ];
    for (task, s, a, dt, xi, mass) in want {
        let env = Locomotion::new(task).expect("env");
        let sp = env.spec();
        assert_eq!(
            (sp.obs_dim, sp.act_dim, sp.x_velocity_index, sp.max_steps),
            (s, a, xi, 1000),
            "{task:?}"
        );
        assert!((sp.dt - dt).abs() < 1e-15, "{task:?} dt {}", sp.dt);
        let total: f64 = Locomotion::compile(task)
            .expect("model")
            .body_mass()
            .iter()
            .sum();
        assert!((total - mass).abs() < 1e-5, "{task:?}: total mass {total}");
    }
}

#[test]
fn reset_noise_has_the_v4_distribution() {
    for (task, q_scale, v_gauss) in [
        (Task::HalfCheetah, 0.1, true),
        (Task::Hopper, 5e-3, false),
        (Task::Walker2d, 5e-3, false),
    ] {
        let mut env = Locomotion::new(task).expect("env");
        let qpos0: Vec<f64> = {
            let m = Locomotion::compile(task).expect("model");
            m.qpos0().to_vec()
        };
        let n = 3000usize;
        let (mut qs, mut vs) = (Vec::new(), Vec::new());
        for seed in 0..n as u64 {
            env.reset(seed);
            qs.extend(env.qpos().iter().zip(&qpos0).map(|(q, q0)| q - q0));
            vs.extend_from_slice(env.qvel());
        }
        let stats = |x: &[f64]| {
            let m = x.iter().sum::<f64>() / x.len() as f64;
            (
                m,
                (x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / x.len() as f64).sqrt(),
            )
        };
        let (qm, qsd) = stats(&qs);
        assert!(
            qs.iter().all(|d| d.abs() <= q_scale),
            "{task:?}: qpos noise outside ±{q_scale}"
        );
        assert!(
            qm.abs() < 4.0 * q_scale / (qs.len() as f64).sqrt(),
            "{task:?}: qpos noise mean {qm}"
        );
        assert!(
            (qsd / (q_scale / 3f64.sqrt()) - 1.0).abs() < 0.03,
            "{task:?}: qpos noise sd {qsd}"
        );
        let (vm, vsd) = stats(&vs);
        let want_sd = if v_gauss {
            q_scale
        } else {
            q_scale / 3f64.sqrt()
        };
        assert!(
            vm.abs() < 4.0 * want_sd / (vs.len() as f64).sqrt(),
            "{task:?}: qvel noise mean {vm}"
        );
        assert!(
            (vsd / want_sd - 1.0).abs() < 0.03,
            "{task:?}: qvel noise sd {vsd}, want {want_sd}"
        );
        if v_gauss {
            // a Gaussian reaches past 3 sd; a uniform of the same sd would stop at 1.73 sd
            assert!(
                vs.iter().any(|v| v.abs() > 3.0 * q_scale),
                "{task:?}: qvel noise is not Gaussian"
            );
        } else {
            assert!(vs.iter().all(|v| v.abs() <= q_scale));
        }
    }
}

#[test]
fn same_seed_same_bits_and_different_seeds_differ() {
    for task in Task::ALL {
        let run = |seed: u64| {
            let mut env = Locomotion::new(task).expect("env");
            let mut trace: Vec<u64> = env.reset(seed).iter().map(|v| v.to_bits()).collect();
            let a = env.spec().act_dim;
            for t in 0..200 {
                let act: Vec<f64> = (0..a)
                    .map(|i| ((t * 7 + i * 3) as f64 * 0.37).sin())
                    .collect();
                match env.step(&act) {
                    Ok(s) => trace.extend(s.obs.iter().chain([&s.reward]).map(|v| v.to_bits())),
                    Err(SimError::EpisodeOver) => break,
                    Err(e) => panic!("{e}"),
                }
            }
            trace
        };
        assert_eq!(run(42), run(42), "{task:?}: same seed, different result");
        assert_ne!(run(42), run(43), "{task:?}: different seeds, same result");
    }
}

#[test]
fn truncation_at_1000_steps() {
    let mut env = Locomotion::new(Task::HalfCheetah).expect("env");
    env.reset(0);
    let a = [0.0; 6];
    for t in 1..=1000 {
        let s = env.step(&a).expect("step");
        assert_eq!(s.truncated, t == 1000, "step {t}");
        assert!(!s.terminated);
    }
    assert_eq!(env.step(&a).err(), Some(SimError::EpisodeOver));
    env.reset(1);
    assert!(env.step(&a).is_ok());
}

#[test]
fn bad_actions_and_states_are_refused_and_change_nothing() {
    let mut env = Locomotion::new(Task::Walker2d).expect("env");
    let before = env.reset(5).to_vec();
    let e = env.step(&[0.0; 5]).expect_err("refused");
    assert_eq!(
        e,
        SimError::ActionLength {
            expected: 6,
            found: 5
        }
    );
    assert!(e.to_string().contains("6 actuators"));
    let e = env
        .step(&[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0])
        .expect_err("refused");
    assert_eq!(
        e,
        SimError::NonFinite {
            what: "action",
            index: 2
        }
    );
    assert_eq!(env.observation(), &before[..]);
    assert_eq!(env.steps(), 0);
    assert!(matches!(
        env.set_state(&[0.0; 3], &[0.0; 9]),
        Err(SimError::StateLength { what: "qpos", .. })
    ));
    assert!(matches!(
        env.set_state(&[0.0; 9], &[f64::INFINITY; 9]),
        Err(SimError::NonFinite { what: "qvel", .. })
    ));
    assert!(matches!(
        Task::from_name("ant"),
        Err(SimError::UnknownEnv { .. })
    ));
    let _ = max_diff(&[0.0], &[0.0]);
    assert_eq!(score::normalized_score("walker2d", 1.629008), Some(0.0));
}

/// Gymnasium v4's health bounds, each side of every bound: a state just outside one ends the
/// episode on the next step, the same state just inside does not (one step of MuJoCo moves the
/// pose by well under the margins used here).
#[test]
fn each_health_bound_terminates_just_outside_and_not_inside() {
    // (task, qpos index, value inside, value outside); index 1 is the torso's z, 2 its angle
    let cases = [
        (Task::Hopper, 1, 0.75, 0.65),
        (Task::Hopper, 2, 0.15, 0.25),
        (Task::Hopper, 2, -0.15, -0.25),
        (Task::Walker2d, 1, 0.85, 0.75),
        (Task::Walker2d, 1, 1.95, 2.05),
        (Task::Walker2d, 2, 0.95, 1.05),
        (Task::Walker2d, 2, -0.95, -1.05),
    ];
    for (task, index, inside, outside) in cases {
        for (value, want) in [(inside, false), (outside, true)] {
            let mut env = Locomotion::new(task).expect("env");
            env.reset(0);
            let spec = env.spec();
            let mut qpos = vec![0.0; spec.nq];
            qpos[1] = 1.25; // the reset pose's height
            qpos[index] = value;
            env.set_state(&qpos, &vec![0.0; spec.nv]).expect("state");
            let s = env.step(&vec![0.0; spec.act_dim]).expect("step");
            assert_eq!(s.terminated, want, "{task:?} qpos[{index}] = {value}");
        }
    }
    // Hopper also ends when any joint position or velocity leaves (-100, 100)
    let mut env = Locomotion::new(Task::Hopper).expect("env");
    env.reset(0);
    let (mut qpos, mut qvel) = (vec![0.0; 6], vec![0.0; 6]);
    qpos[1] = 1.25;
    qvel[5] = 150.0;
    env.set_state(&qpos, &qvel).expect("state");
    assert!(env.step(&[0.0; 3]).expect("step").terminated);
    // HalfCheetah never does
    let mut env = Locomotion::new(Task::HalfCheetah).expect("env");
    env.reset(0);
    let mut qpos = vec![0.0; 9];
    qpos[1] = -5.0;
    qpos[2] = 3.0;
    env.set_state(&qpos, &[0.0; 9]).expect("state");
    assert!(!env.step(&[0.0; 6]).expect("step").terminated);
}
