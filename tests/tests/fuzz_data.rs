//! Fuzzing the data loaders of `sim/`: the ARS cache (`datagen::snapshots_for_task`, what
//! `cedm datagen --cache` reads back). The loaders of `deploy/` (trajectory, dataset, sim state)
//! are fuzzed through the binary in deploy/tests/fuzz_files.rs.
//!
//! The property: a typed error, or snapshots whose every policy acts on the task's observation
//! without a panic, with finite actions in [-1, 1].

use cedm_sim::datagen::{snapshots_for_task, snapshots_from_bytes, snapshots_to_bytes};
use cedm_sim::{Env, Locomotion, Task};
use cedm_tests::fuzz::{self, corpus, data};
use proptest::prelude::*;

#[test]
fn fuzz_ars_cache() {
    let seed = corpus("ars.safetensors");
    let sp = Locomotion::new(Task::Hopper).expect("hopper").spec();
    fuzz::run("ars_cache", 1, data::mutation(), |m| {
        let bytes = data::apply(&seed, &m);
        fuzz::no_panic(|| {
            match snapshots_for_task(Task::Hopper, &bytes) {
                Err(e) => prop_assert!(!e.is_empty()),
                Ok(snaps) => {
                    let obs = vec![0.3f64; sp.obs_dim];
                    let mut a = vec![0.0f64; sp.act_dim];
                    for s in &snaps {
                        s.policy.actor()(&obs, &mut a);
                        prop_assert!(a.iter().all(|v| v.is_finite() && v.abs() <= 1.0), "{a:?}");
                    }
                }
            }
            Ok(())
        })
    });
}

#[test]
fn the_ars_seed_loads_and_round_trips() {
    let snaps = snapshots_for_task(Task::Hopper, &corpus("ars.safetensors")).expect("loads");
    assert_eq!(snaps.len(), 2);
    let again = snapshots_to_bytes(Task::Hopper, 0, &snaps).expect("writes");
    assert_eq!(snapshots_from_bytes(&again).expect("reads"), snaps);
}

/// Named in issue #10 and reproduced while writing `fuzz_ars_cache` (whose random edits rarely
/// change `w`, `mu` and `sigma` consistently): a cached run of other dimensions (here Walker2d's
/// 17-dim observations under a Hopper name) loaded, and `cedm datagen` panicked with "index out of bounds: the len is 11 but the index is 11" in
/// `LinearPolicy::act`; it is now refused, naming the dimensions, and datagen trains again.
#[test]
fn regression_ars_cache_of_another_env_is_refused() {
    let walker = Locomotion::new(Task::Walker2d).expect("walker2d").spec();
    let mut f = data::File::parse(&corpus("ars.safetensors"));
    for t in f.tensors.iter_mut() {
        match t.0.as_str() {
            "w" => t.2 = vec![2, walker.act_dim, walker.obs_dim],
            "mu" | "sigma" => t.2 = vec![2, walker.obs_dim],
            _ => continue,
        }
        let n: usize = t.2.iter().product();
        t.3 = data::encode(t.1, &vec![0.5; n]);
    }
    let bytes = f.to_bytes();
    assert!(snapshots_for_task(Task::Walker2d, &bytes).is_ok());
    let e = snapshots_for_task(Task::Hopper, &bytes).expect_err("refused");
    assert!(e.contains("17-dim") && e.contains("hopper has 11"), "{e}");
}

/// NaN in a cached policy is refused at load rather than turned into NaN actions.
#[test]
fn regression_ars_cache_with_nan_is_refused() {
    let mut f = data::File::parse(&corpus("ars.safetensors"));
    let sigma = f
        .tensors
        .iter_mut()
        .find(|t| t.0 == "sigma")
        .expect("sigma");
    sigma.3[..8].copy_from_slice(&f64::NAN.to_le_bytes());
    let e = snapshots_for_task(Task::Hopper, &f.to_bytes()).expect_err("refused");
    assert!(e.contains("sigma") && e.contains("NaN"), "{e}");
}
