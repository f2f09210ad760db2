//! MuJoCo 2.2.2 beside 3.17 (issue #18): both load every task, and from the same state through
//! the same actions their gap is measured, printed and bounded. Needs the `mujoco22` feature and
//! Debian's libmujoco2.2.2 at run time; without either, the tests say they are skipped.

#[cfg(not(feature = "mujoco22"))]
#[test]
fn mujoco_2_2_is_skipped_in_a_build_without_the_feature() {
    eprintln!(
        "skipped: built without the mujoco22 feature (make setup MUJOCO22=1 installs Debian's \
         libmujoco2.2.2; make test then turns the feature on)"
    );
    assert!(!cedm_sim::Mujoco::V22.built());
}

#[cfg(feature = "mujoco22")]
mod on_both {
    use cedm_sim::versions::{Actions, Gap, divergence};
    use cedm_sim::{Env, Locomotion, Mujoco, Task};

    /// Whether 2.2.2 opens here; if not, the reason is printed and the test passes as skipped.
    fn have_2_2() -> bool {
        match Locomotion::on(Task::Hopper, Mujoco::V22) {
            Ok(_) => true,
            Err(e) => {
                eprintln!("skipped: {e}");
                false
            }
        }
    }

    #[test]
    fn both_libraries_load_every_task_with_the_same_spec_and_first_observation() {
        if !have_2_2() {
            return;
        }
        for task in Task::ALL {
            let mut a = Locomotion::on(task, Mujoco::V317).expect("3.17");
            let mut b = Locomotion::on(task, Mujoco::V22).expect("2.2.2");
            assert_eq!((a.mujoco(), b.mujoco()), (Mujoco::V317, Mujoco::V22));
            assert_eq!(a.spec(), b.spec(), "{task:?}");
            assert_eq!(
                a.reset(3),
                b.reset(3),
                "{task:?}: the reset noise and mj_forward"
            );
        }
    }

    /// The largest gap over `steps`.
    fn worst(gaps: &[Gap]) -> Gap {
        gaps.iter().fold(Gap::default(), |w, g| Gap {
            qpos: w.qpos.max(g.qpos),
            qvel: w.qvel.max(g.qvel),
        })
    }

    #[test]
    fn a_library_against_itself_has_no_gap() {
        if !have_2_2() {
            return;
        }
        for m in Mujoco::ALL {
            let g = worst(
                &divergence(Task::Hopper, m, m, Actions::Uniform, 0, 200).expect("divergence"),
            );
            assert_eq!((g.qpos, g.qvel), (0.0, 0.0), "{m}");
        }
    }

    /// After one control period the libraries agree to 2.9e-9 in qpos and 1.3e-6 in qvel (Hopper
    /// from rest, where the contact solver starts; the other tasks to 1e-16), measured on an Intel
    /// Xeon (Sapphire Rapids); bounded here at about 3x that. Later they part: the table this
    /// prints is docs/physics-versions.md's.
    #[test]
    fn the_gap_between_2_2_2_and_3_17_is_measured_and_small_at_first() {
        if !have_2_2() {
            return;
        }
        eprintln!("task        actions  |dqpos| after 1, 10, 100, 1000 steps");
        for task in Task::ALL {
            for actions in Actions::ALL {
                let gaps = divergence(task, Mujoco::V317, Mujoco::V22, actions, 0, 1000)
                    .expect("divergence");
                let at = |t: usize| gaps[t - 1].qpos;
                eprintln!(
                    "{:<11} {:<8} {:.1e} {:.1e} {:.1e} {:.1e}   |dqvel| {:.1e} {:.1e} {:.1e} {:.1e}",
                    task.name(),
                    actions.name(),
                    at(1),
                    at(10),
                    at(100),
                    at(1000),
                    gaps[0].qvel,
                    gaps[9].qvel,
                    gaps[99].qvel,
                    gaps[999].qvel
                );
                let first = gaps[0];
                assert!(
                    first.qpos < 1e-8 && first.qvel < 5e-6,
                    "{task:?} {actions:?}: after one period |dqpos| {:e}, |dqvel| {:e}",
                    first.qpos,
                    first.qvel
                );
            }
        }
    }
}
