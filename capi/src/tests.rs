//! The C ABI called as C would: null and misaligned pointers, wrong lengths, bad files, every
//! error path returning a code (never a panic), `cedm_last_error`, and the same actions as the
//! Rust `replay`.
//!
//! Every `unsafe` call below passes pointers to live, correctly sized Rust buffers (or
//! deliberately null / misaligned / short-length ones, which the functions must refuse without
//! reading them), so each meets the function's safety contract.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::ffi::c_char;
use std::ptr;

use cedm_models::Model;
use cedm_runtime::{Feed, SequenceModel, replay};
use cedm_tensorfile::{File, Writer};

use super::*;

const DEMO: &[u8] = include_bytes!("../../zoo/dt-hopper-demo.f16.safetensors");
const TRAJ: &[u8] = include_bytes!("../../zoo/hopper-demo.trajectory.safetensors");

/// The system allocator, counting the bytes each thread holds: a test can then tell that
/// freeing a policy gives back everything making it took, whatever other tests' threads do.
struct ThreadCounting;

thread_local! {
    static HELD: Cell<isize> = const { Cell::new(0) };
}

fn held(delta: isize) {
    // a const-initialised cell without a destructor: no allocation, nothing to reenter
    let _ = HELD.try_with(|h| h.set(h.get() + delta));
}

// SAFETY: every call is passed to `System` unchanged; only the thread's count is added to.
unsafe impl GlobalAlloc for ThreadCounting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: the caller's contract, passed on.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            held(layout.size() as isize);
        }
        p
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        // SAFETY: the caller's contract, passed on.
        unsafe { System.dealloc(p, layout) };
        held(-(layout.size() as isize));
    }

    unsafe fn realloc(&self, p: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: the caller's contract, passed on.
        let q = unsafe { System.realloc(p, layout, new_size) };
        if !q.is_null() {
            held(new_size as isize - layout.size() as isize);
        }
        q
    }
}

#[global_allocator]
static ALLOCATOR: ThreadCounting = ThreadCounting;

/// The thread's last error as a Rust string, through the C call.
fn last_error() -> String {
    // SAFETY: NULL with length 0 only asks for the length.
    let n = unsafe { cedm_last_error(ptr::null_mut(), 0) };
    assert!(n >= 0);
    let mut buf = vec![0 as c_char; n as usize + 1];
    // SAFETY: `buf` holds `buf.len()` writable bytes.
    let m = unsafe { cedm_last_error(buf.as_mut_ptr(), buf.len()) };
    assert_eq!(m, n);
    let bytes: Vec<u8> = buf.iter().map(|&c| c as u8).collect();
    assert_eq!(bytes[n as usize], 0, "NUL-terminated");
    String::from_utf8(bytes[..n as usize].to_vec()).expect("UTF-8")
}

/// A policy from bytes, or the status code.
fn load(bytes: &[u8]) -> Result<*mut CedmPolicy, c_int> {
    let mut p: *mut CedmPolicy = ptr::dangling_mut();
    // SAFETY: `bytes` is a live slice; `p` is writable.
    let rc = unsafe { cedm_policy_new(bytes.as_ptr(), bytes.len(), &mut p) };
    if rc == CEDM_OK {
        assert!(!p.is_null());
        Ok(p)
    } else {
        assert!(p.is_null(), "*out is NULL after an error");
        Err(rc)
    }
}

/// Frees the policy when the test ends, even on a failed assertion.
struct Owned(*mut CedmPolicy);

impl Drop for Owned {
    fn drop(&mut self) {
        // SAFETY: from `cedm_policy_new`, freed once.
        assert_eq!(unsafe { cedm_policy_free(self.0) }, CEDM_OK);
    }
}

fn demo() -> Owned {
    Owned(load(DEMO).expect("the demo policy loads"))
}

fn step(p: &Owned, obs: &[f32], reward: f64, out: &mut [f32]) -> c_int {
    // SAFETY: live policy; `obs` and `out` are live slices of the lengths given.
    unsafe {
        cedm_policy_step(
            p.0,
            obs.as_ptr(),
            obs.len(),
            reward,
            out.as_mut_ptr(),
            out.len(),
        )
    }
}

fn feed(p: &Owned, action: &[f32]) -> c_int {
    // SAFETY: live policy; `action` is a live slice.
    unsafe { cedm_policy_feed_action(p.0, action.as_ptr(), action.len()) }
}

/// (observations, actions, rewards, steps) of the bundled trajectory.
fn trajectory() -> (Vec<f32>, Vec<f32>, Vec<f32>, usize) {
    let st = File::parse(TRAJ).expect("trajectory parses");
    let f = |name: &str| -> Vec<f32> {
        let t = st.tensor(name).expect("tensor present");
        assert_eq!(t.dtype(), cedm_tensorfile::Dtype::F32);
        t.to_f32().expect("f32")
    };
    let r = f("rewards");
    let n = r.len();
    (f("observations"), f("actions"), r, n)
}

/// The demo DT turned into a CEDT (histogram-conditioned, 4 bins, a 2-row target), to check the
/// histogram paths without golden files.
fn histogram_policy_bytes() -> Vec<u8> {
    let mut w = Writer::from_file(&File::parse(DEMO).expect("parses"));
    let mut cfg: serde_json::Value =
        serde_json::from_str(&w.metadata["config"]).expect("config JSON");
    let hidden = cfg["hidden_size"].as_u64().expect("hidden_size") as usize;
    cfg["arch"] = "cedt".into();
    cfg["conditioning"] = "histogram".into();
    cfg["n_bins"] = 4.into();
    cfg["feature_index"] = 5.into();
    cfg["hist_mode"] = "cdt".into();
    cfg["target_len"] = 2.into();
    let embed: Vec<f32> = (0..hidden * 4)
        .map(|i| ((i % 7) as f32 - 3.0) * 0.01)
        .collect();
    w.meta("config", cfg)
        .f32("embed_return.weight", &[hidden, 4], &embed)
        .f64("cedm.bin_edges", &[5], &[-1.0, -0.5, 0.0, 0.5, 1.0])
        .f32(
            "cedm.target_rows",
            &[2, 4],
            &[0.25, 0.25, 0.25, 0.25, 1.0, 2.0, 0.0, 0.0],
        )
        .f64("cedm.target_hist", &[4], &[0.25; 4]);
    w.to_bytes().expect("serialises")
}

/// A freed policy leaves nothing behind: the handle owns its model and episode together, and
/// `cedm_policy_free` drops both (a `Box::leak`ed model, or a handle never dropped, would
/// keep the model's bytes held).
#[test]
fn freeing_a_policy_gives_back_everything_it_made() {
    let obs = [0.1f32; 11];
    let mut act = [0.0f32; 3];
    let held_now = || HELD.with(Cell::get);
    let mut round = || {
        let p = demo();
        for t in 0..5 {
            assert_eq!(step(&p, &obs, f64::from(t), &mut act), CEDM_OK);
        }
    };
    round(); // anything made once per thread or process is made here
    let before = held_now();
    for _ in 0..3 {
        round();
    }
    assert_eq!(
        held_now() - before,
        0,
        "bytes left held after three policies were freed"
    );
}

#[test]
fn loads_and_reports_dims() {
    let p = demo();
    let (mut s, mut a, mut k) = (0usize, 0usize, 0usize);
    // SAFETY: live policy, writable outputs.
    let rc = unsafe { cedm_policy_dims(p.0, &mut s, &mut a, &mut k) };
    assert_eq!(rc, CEDM_OK);
    assert_eq!((s, a, k), (11, 3, 20));
}

#[test]
fn same_actions_as_the_rust_replay_bit_for_bit() {
    let (obs, act, rew, n) = trajectory();
    let model = Model::from_bytes(DEMO).expect("loads");
    let mut expected = vec![0.0f32; n * 3];
    let steps = replay(
        &mut model.policy(),
        &obs,
        &act,
        &rew,
        Feed::Recorded,
        &mut expected,
    )
    .expect("replays");
    assert_eq!(steps, n);

    let p = demo();
    let mut got = vec![0.0f32; n * 3];
    // twice, so reset is covered too
    for _ in 0..2 {
        // SAFETY: live policy.
        assert_eq!(unsafe { cedm_policy_reset(p.0) }, CEDM_OK);
        for t in 0..n {
            let r = if t == 0 { 0.0 } else { rew[t - 1] as f64 };
            let rc = step(
                &p,
                &obs[t * 11..(t + 1) * 11],
                r,
                &mut got[t * 3..(t + 1) * 3],
            );
            assert_eq!(rc, CEDM_OK, "step {t}: {}", last_error());
            assert_eq!(feed(&p, &act[t * 3..(t + 1) * 3]), CEDM_OK);
        }
        assert_eq!(got, expected);
    }
}

/// One wild sensor reading (finite, but 3e38 or 1e37 overflows the model once normalised) is
/// refused with `CEDM_ERR_NON_FINITE`, naming the observation, and changes nothing: every later
/// step gives the action a policy that never saw it gives, bit for bit. Before the runtime's
/// input bound, 3e38 made the action NaN and every later step `CEDM_ERR_MODEL_OUTPUT`.
#[test]
fn a_wild_observation_is_refused_and_the_episode_goes_on() {
    let (obs, act, rew, n) = trajectory();
    let (p, clean) = (demo(), demo());
    let (mut got, mut want) = ([0.0f32; 3], [0.0f32; 3]);
    for t in 0..n.min(30) {
        let r = if t == 0 { 0.0 } else { rew[t - 1] as f64 };
        let o = &obs[t * 11..(t + 1) * 11];
        if t % 7 == 3 {
            for wild in [3e38f32, -1e37, 1e30] {
                let mut w = o.to_vec();
                w[t % 11] = wild;
                assert_eq!(step(&p, &w, r, &mut got), CEDM_ERR_NON_FINITE, "step {t}");
                assert!(
                    last_error().contains(&format!("observation[{}] is finite but", t % 11)),
                    "{}",
                    last_error()
                );
            }
        }
        assert_eq!(
            step(&p, o, r, &mut got),
            CEDM_OK,
            "step {t}: {}",
            last_error()
        );
        assert_eq!(step(&clean, o, r, &mut want), CEDM_OK);
        assert_eq!(got, want, "step {t}");
        assert_eq!(feed(&p, &act[t * 3..(t + 1) * 3]), CEDM_OK);
        assert_eq!(feed(&clean, &act[t * 3..(t + 1) * 3]), CEDM_OK);
    }
}

#[test]
fn null_pointers_are_refused() {
    let p = demo();
    let obs = [0.0f32; 11];
    let mut out = [7.0f32; 3];
    let mut n = 0usize;
    let mut q: *mut CedmPolicy = ptr::dangling_mut();
    let np: *mut CedmPolicy = ptr::null_mut();
    // SAFETY (every call): each pointer is either NULL or a live buffer of the length given.
    unsafe {
        assert_eq!(cedm_policy_new(ptr::null(), 10, &mut q), CEDM_ERR_POINTER);
        assert!(q.is_null());
        assert!(last_error().contains("bytes is NULL"), "{}", last_error());
        assert_eq!(
            cedm_policy_new(DEMO.as_ptr(), DEMO.len(), ptr::null_mut()),
            CEDM_ERR_POINTER
        );
        assert_eq!(
            cedm_policy_dims(np, &mut n, &mut n, &mut n),
            CEDM_ERR_POINTER
        );
        assert_eq!(
            cedm_policy_dims(p.0, &mut n, ptr::null_mut(), &mut n),
            CEDM_ERR_POINTER
        );
        assert!(last_error().contains("act_dim"));
        assert_eq!(n, 0, "no output written on an error");
        assert_eq!(cedm_policy_reset(np), CEDM_ERR_POINTER);
        assert_eq!(cedm_policy_reset_with_return(np, 1.0), CEDM_ERR_POINTER);
        assert_eq!(
            cedm_policy_step(np, obs.as_ptr(), 11, 0.0, out.as_mut_ptr(), 3),
            CEDM_ERR_POINTER
        );
        assert_eq!(
            cedm_policy_step(p.0, ptr::null(), 11, 0.0, out.as_mut_ptr(), 3),
            CEDM_ERR_POINTER
        );
        assert_eq!(
            cedm_policy_step(p.0, obs.as_ptr(), 11, 0.0, ptr::null_mut(), 3),
            CEDM_ERR_POINTER
        );
        assert!(last_error().contains("action_out"));
        // NULL is an error even with length 0
        assert_eq!(
            cedm_policy_step(p.0, ptr::null(), 0, 0.0, out.as_mut_ptr(), 3),
            CEDM_ERR_POINTER
        );
        assert_eq!(
            cedm_policy_feed_action(np, obs.as_ptr(), 3),
            CEDM_ERR_POINTER
        );
        assert_eq!(
            cedm_policy_feed_action(p.0, ptr::null(), 3),
            CEDM_ERR_POINTER
        );
        assert_eq!(cedm_policy_free(ptr::null_mut()), CEDM_OK);
        assert_eq!(cedm_last_error(ptr::null_mut(), 8), CEDM_ERR_POINTER);
    }
    assert_eq!(out, [7.0; 3], "nothing written on an error");
    // none of it touched the episode: the first step is still step 0
    assert_eq!(step(&p, &obs, 0.0, &mut out), CEDM_OK);
    let fresh = demo();
    let mut out2 = [0.0f32; 3];
    assert_eq!(step(&fresh, &obs, 0.0, &mut out2), CEDM_OK);
    assert_eq!(out, out2);
}

#[test]
fn misaligned_pointers_are_refused() {
    let p = demo();
    let buf = [0.0f32; 16];
    let mut out = [0.0f32; 4];
    let odd_obs = buf.as_ptr().cast::<u8>().wrapping_add(1).cast::<f32>();
    let odd_out = out.as_mut_ptr().cast::<u8>().wrapping_add(1).cast::<f32>();
    let odd_policy = p.0.cast::<u8>().wrapping_add(1).cast::<CedmPolicy>();
    let mut n = 0usize;
    let odd_n = (&mut n as *mut usize)
        .cast::<u8>()
        .wrapping_add(1)
        .cast::<usize>();
    // SAFETY: the misaligned pointers are refused before any read or write.
    unsafe {
        assert_eq!(
            cedm_policy_step(p.0, odd_obs, 11, 0.0, out.as_mut_ptr(), 3),
            CEDM_ERR_POINTER
        );
        assert_eq!(
            cedm_policy_step(p.0, buf.as_ptr(), 11, 0.0, odd_out, 3),
            CEDM_ERR_POINTER
        );
        assert_eq!(cedm_policy_reset(odd_policy), CEDM_ERR_POINTER);
        assert_eq!(cedm_policy_free(odd_policy), CEDM_ERR_POINTER);
        assert_eq!(
            cedm_policy_dims(p.0, odd_n, &mut n, &mut n),
            CEDM_ERR_POINTER
        );
    }
}

#[test]
fn wrong_lengths_are_refused_and_change_nothing() {
    let p = demo();
    let obs = [0.1f32; 12];
    let mut out = [9.0f32; 4];
    assert_eq!(step(&p, &obs[..10], 0.0, &mut out[..3]), CEDM_ERR_LENGTH);
    let msg = last_error();
    assert!(
        msg.starts_with("cedm_policy_step: observation has 10 values but the policy expects 11"),
        "the runtime's message: {msg}"
    );
    assert_eq!(step(&p, &obs, 0.0, &mut out[..3]), CEDM_ERR_LENGTH);
    assert_eq!(step(&p, &obs[..11], 0.0, &mut out[..2]), CEDM_ERR_LENGTH);
    assert!(last_error().contains("action_out has length 2 but the policy needs 3"));
    assert_eq!(step(&p, &obs[..11], 0.0, &mut out), CEDM_ERR_LENGTH);
    assert_eq!(out, [9.0; 4]);
    // obs and action_out sharing memory is refused, not undefined behaviour
    let mut both = [0.1f32; 11];
    // SAFETY: both pointers are into one live buffer; the overlap is refused before use.
    let rc = unsafe {
        cedm_policy_step(
            p.0,
            both.as_ptr(),
            11,
            0.0,
            both.as_mut_ptr().wrapping_add(8),
            3,
        )
    };
    assert_eq!(rc, CEDM_ERR_LENGTH);
    assert!(last_error().contains("overlap"));

    assert_eq!(step(&p, &obs[..11], 0.0, &mut out[..3]), CEDM_OK);
    assert_eq!(feed(&p, &[0.0; 2]), CEDM_ERR_LENGTH);
    assert!(last_error().contains("action has 2 values but the policy acts in 3 dimensions"));
    assert_eq!(feed(&p, &[0.0; 4]), CEDM_ERR_LENGTH);

    // the refused calls left the episode as a fresh one that took the same single step
    let fresh = demo();
    let mut a = [0.0f32; 3];
    let mut b = [0.0f32; 3];
    assert_eq!(step(&fresh, &obs[..11], 0.0, &mut a), CEDM_OK);
    assert_eq!(step(&p, &obs[..11], 0.5, &mut a), CEDM_OK);
    assert_eq!(step(&fresh, &obs[..11], 0.5, &mut b), CEDM_OK);
    assert_eq!(a, b);
}

#[test]
fn bad_bytes_are_refused_with_the_loaders_message() {
    assert_eq!(load(b"not a policy").unwrap_err(), CEDM_ERR_LOAD);
    assert!(last_error().starts_with("cedm_policy_new: "));
    assert!(last_error().len() > "cedm_policy_new: ".len() + 10);
    // an empty file (a valid pointer, length 0)
    assert_eq!(load(&[]).unwrap_err(), CEDM_ERR_LOAD);
    // the message is LoadError's Display, word for word
    let bytes = &DEMO[..DEMO.len() / 2];
    let want = Model::from_bytes(bytes).expect_err("truncated").to_string();
    assert_eq!(load(bytes).unwrap_err(), CEDM_ERR_LOAD);
    assert_eq!(last_error(), format!("cedm_policy_new: {want}"));
    // a trajectory is a safetensors file but not a policy
    assert_eq!(load(TRAJ).unwrap_err(), CEDM_ERR_LOAD);
}

#[test]
fn error_paths_return_codes_and_never_panic() {
    // truncations and single-byte corruptions of a real file: always CEDM_ERR_LOAD or a
    // policy, never CEDM_ERR_PANIC
    let cuts = (0..DEMO.len()).step_by(DEMO.len() / 97 + 1).chain(0..64);
    for n in cuts {
        assert_eq!(load(&DEMO[..n]).unwrap_err(), CEDM_ERR_LOAD, "cut at {n}");
    }
    let header = u64::from_le_bytes(DEMO[..8].try_into().expect("8 bytes")) as usize;
    for i in (0..8 + header).step_by(37) {
        for v in [0u8, b'"', b'9', 0xff] {
            let mut b = DEMO.to_vec();
            b[i] = v;
            match load(&b) {
                Ok(p) => drop(Owned(p)),
                Err(rc) => assert_eq!(rc, CEDM_ERR_LOAD, "byte {i} = {v}: {}", last_error()),
            }
        }
    }

    // every step error is a code with the runtime's message, and the episode goes on
    let p = demo();
    let obs = [0.0f32; 11];
    let mut out = [0.0f32; 3];
    assert_eq!(feed(&p, &[0.0; 3]), CEDM_ERR_NO_PENDING_STEP);
    assert!(last_error().contains("feed_action needs a step() first"));
    let mut nan = obs;
    nan[4] = f32::NAN;
    assert_eq!(step(&p, &nan, 0.0, &mut out), CEDM_ERR_NON_FINITE);
    assert!(last_error().contains("observation[4] is NaN or infinite"));
    assert_eq!(step(&p, &obs, 0.0, &mut out), CEDM_OK);
    assert_eq!(step(&p, &obs, f64::INFINITY, &mut out), CEDM_ERR_NON_FINITE);
    assert_eq!(feed(&p, &[0.0, f32::NAN, 0.0]), CEDM_ERR_NON_FINITE);
    // a finite fed action outside the tanh range is refused where it is fed, named
    for v in [3e38f32, 1e30, -1.5] {
        assert_eq!(feed(&p, &[0.0, 0.0, v]), CEDM_ERR_ACTION_RANGE, "{v}");
        assert!(
            last_error().contains(&format!("action[2] = {v} is outside [-1, 1]")),
            "{}",
            last_error()
        );
    }
    assert_eq!(feed(&p, &[1.0, -1.0, 0.0]), CEDM_OK);
    // SAFETY: live policy.
    let rc = unsafe { cedm_policy_reset_with_return(p.0, f64::NAN) };
    assert_eq!(rc, CEDM_ERR_CONDITIONING);
    assert!(last_error().contains("a finite target return"));
    // the episode runs to max_ep_len, then says so
    // SAFETY: live policy.
    assert_eq!(unsafe { cedm_policy_reset(p.0) }, CEDM_OK);
    let max_ep_len = Model::from_bytes(DEMO).expect("loads").spec().max_ep_len;
    for t in 0..max_ep_len {
        assert_eq!(step(&p, &obs, 0.0, &mut out), CEDM_OK, "step {t}");
    }
    assert_eq!(step(&p, &obs, 0.0, &mut out), CEDM_ERR_EPISODE_END);
    assert!(last_error().contains("max_ep_len = 1000"));
    // no feed to an ended episode (serve's `no_episode`), until a reset and a step
    assert_eq!(feed(&p, &[0.0; 3]), CEDM_ERR_EPISODE_END);
    assert!(
        last_error().contains("the episode is over"),
        "{}",
        last_error()
    );
    // SAFETY: live policy.
    assert_eq!(unsafe { cedm_policy_reset(p.0) }, CEDM_OK);
    assert_eq!(feed(&p, &[0.0; 3]), CEDM_ERR_NO_PENDING_STEP);
    assert_eq!(step(&p, &obs, 0.0, &mut out), CEDM_OK);
    assert_eq!(feed(&p, &[0.0; 3]), CEDM_OK);
}

#[test]
fn a_panic_becomes_a_code_and_a_message() {
    let rc = guard("cedm_test", || panic!("boom {}", 42));
    assert_eq!(rc, CEDM_ERR_PANIC);
    let msg = last_error();
    assert!(msg.starts_with("cedm_test: internal error"), "{msg}");
    assert!(msg.ends_with("panicked: boom 42"), "{msg}");
    assert_eq!(
        guard("cedm_test", || std::panic::panic_any(7u8)),
        CEDM_ERR_PANIC
    );
    assert!(last_error().ends_with("panicked: (no message)"));
    assert_eq!(guard("cedm_test", || Ok(())), CEDM_OK);
    assert!(
        last_error().contains("(no message)"),
        "success keeps the message"
    );
}

#[test]
fn last_error_truncates_terminates_and_is_per_thread() {
    std::thread::spawn(|| {
        // a fresh thread has no error
        assert_eq!(last_error(), "");
        let mut buf = [b'x' as c_char; 4];
        // SAFETY: `buf` holds 4 writable bytes.
        assert_eq!(unsafe { cedm_last_error(buf.as_mut_ptr(), 4) }, 0);
        assert_eq!(buf[0], 0);

        assert_eq!(load(b"junk").unwrap_err(), CEDM_ERR_LOAD);
        let full = last_error();
        let mut small = [b'x' as c_char; 6];
        // SAFETY: `small` holds 6 writable bytes.
        let n = unsafe { cedm_last_error(small.as_mut_ptr(), small.len()) };
        assert_eq!(
            n as usize,
            full.len(),
            "the full length, not the copied one"
        );
        let got: Vec<u8> = small.iter().map(|&c| c as u8).collect();
        assert_eq!(&got[..5], &full.as_bytes()[..5]);
        assert_eq!(got[5], 0);
        let mut one = [b'x' as c_char; 1];
        // SAFETY: `one` holds 1 writable byte.
        assert_eq!(
            unsafe { cedm_last_error(one.as_mut_ptr(), 1) } as usize,
            full.len()
        );
        assert_eq!(one[0], 0);

        // truncation never splits a UTF-8 character
        set_last_error("ab\u{e9}cd".into()); // a b [c3 a9] c d
        let mut buf = [b'x' as c_char; 6];
        // SAFETY: `buf` holds 6 writable bytes; each call below is given at most that.
        unsafe {
            assert_eq!(cedm_last_error(buf.as_mut_ptr(), 3), 6);
            assert_eq!(buf.map(|c| c as u8), [b'a', b'b', 0, b'x', b'x', b'x']);
            // room for 3 bytes would split the 2-byte character: it stops before it
            assert_eq!(cedm_last_error(buf.as_mut_ptr(), 4), 6);
            assert_eq!(buf.map(|c| c as u8), [b'a', b'b', 0, b'x', b'x', b'x']);
            assert_eq!(cedm_last_error(buf.as_mut_ptr(), 5), 6);
            assert_eq!(buf.map(|c| c as u8), [b'a', b'b', 0xc3, 0xa9, 0, b'x']);
        }
    })
    .join()
    .expect("thread ran");
}

#[test]
fn reset_with_return_conditions_return_policies_and_refuses_histogram_ones() {
    let (obs, _, rew, _) = trajectory();
    let p = demo();
    let mut default = [0.0f32; 3];
    assert_eq!(step(&p, &obs[..11], 0.0, &mut default), CEDM_OK);
    // SAFETY: live policy.
    assert_eq!(
        unsafe { cedm_policy_reset_with_return(p.0, 100.0) },
        CEDM_OK
    );
    let mut low = [0.0f32; 3];
    assert_eq!(step(&p, &obs[..11], 0.0, &mut low), CEDM_OK);
    assert_ne!(
        low, default,
        "R_0 = 0.1 instead of 3.6 changes the first action"
    );
    // the new target holds across reset
    // SAFETY: live policy.
    assert_eq!(unsafe { cedm_policy_reset(p.0) }, CEDM_OK);
    let mut again = [0.0f32; 3];
    assert_eq!(step(&p, &obs[..11], 0.0, &mut again), CEDM_OK);
    assert_eq!(again, low);
    // and the file's own target gives the default again
    // SAFETY: live policy.
    assert_eq!(
        unsafe { cedm_policy_reset_with_return(p.0, 3600.0) },
        CEDM_OK
    );
    assert_eq!(step(&p, &obs[..11], 0.0, &mut again), CEDM_OK);
    assert_eq!(again, default);

    let hist = histogram_policy_bytes();
    let h = Owned(load(&hist).unwrap_or_else(|rc| panic!("{rc}: {}", last_error())));
    let mut out = [0.0f32; 3];
    assert_eq!(step(&h, &obs[..11], 0.0, &mut out), CEDM_OK);
    // SAFETY: live policy.
    let rc = unsafe { cedm_policy_reset_with_return(h.0, 3600.0) };
    assert_eq!(rc, CEDM_ERR_CONDITIONING);
    assert!(
        last_error().contains("this policy is histogram-conditioned"),
        "{}",
        last_error()
    );
    // nothing changed: the episode goes on to the end of its 2-row target
    assert_eq!(step(&h, &obs[11..22], rew[0] as f64, &mut out), CEDM_OK);
    assert_eq!(
        step(&h, &obs[22..33], rew[1] as f64, &mut out),
        CEDM_ERR_EPISODE_END
    );
    assert!(last_error().contains("target trajectory has 2 conditioning rows"));
}
