//! cedm-capi: the C ABI of the cedm runtime.
//!
//! A C program loads a policy file from bytes, steps one episode at a time and reads why a call
//! failed. The header `include/cedm.h` is generated from this file by cbindgen (`build.rs`);
//! `examples/c/replay.c` is a complete program.
//!
//! Rules every function keeps:
//! - it returns an `int` status: [`CEDM_OK`] or a negative `CEDM_ERR_*` code
//!   ([`cedm_last_error`] returns a length instead);
//! - nothing unwinds into C: each body runs under [`std::panic::catch_unwind`], and a panic (a
//!   bug) becomes [`CEDM_ERR_PANIC`];
//! - a null or misaligned pointer, or a length that is not the policy's dimension, is an error
//!   code, not a crash (a pointer to a buffer shorter than the length given cannot be detected);
//! - on an error nothing is written to the outputs (except that `cedm_policy_new` sets
//!   `*out = NULL`), the episode is unchanged, and the message of the runtime's
//!   `LoadError` / `StepError` is kept, per thread, for [`cedm_last_error`].
//!
//! The opaque `cedm_policy` owns a loaded [`Model`] and one episode's [`Policy`] of it. A
//! `cedm_policy` may move between threads but serves one call at a time.

use std::cell::RefCell;
use std::ffi::{c_char, c_int};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::ptr;

use cedm_models::{LoadError, Model};
use cedm_runtime::{Conditioning, Policy, SequenceModel, StepError};

/// Success.
pub const CEDM_OK: c_int = 0;
/// A required pointer is NULL, or not aligned for its type.
pub const CEDM_ERR_POINTER: c_int = -1;
/// A length does not match the policy: `obs_len` is not `state_dim`, or `action_len` /
/// `len` is not `act_dim`; or input and output buffers overlap.
pub const CEDM_ERR_LENGTH: c_int = -2;
/// The bytes are not a policy file this runtime can load (the message says what is wrong).
pub const CEDM_ERR_LOAD: c_int = -3;
/// An observation, reward or action holds NaN or an infinity, or a finite value more than 1e4
/// standard deviations of the training data from its mean once normalised (the runtime's
/// `INPUT_BOUND`: a sensor's 3e38); nothing changed, and the next good observation gets its
/// action.
pub const CEDM_ERR_NON_FINITE: c_int = -4;
/// The episode is over: `max_ep_len` steps, or every row of a histogram policy's target, were
/// used. Call `cedm_policy_reset`. Until then `cedm_policy_feed_action` is refused with it too
/// (the rule of the runtime's `feed_action`, which `cedm serve` answers `no_episode`).
pub const CEDM_ERR_EPISODE_END: c_int = -5;
/// `cedm_policy_feed_action` was called before any step of the episode.
pub const CEDM_ERR_NO_PENDING_STEP: c_int = -6;
/// The model produced NaN or an infinity from inputs within bounds (a broken policy file); no
/// action is given and the episode is over: every step is refused with it until
/// `cedm_policy_reset`. Check the file if it happens again.
pub const CEDM_ERR_MODEL_OUTPUT: c_int = -7;
/// `cedm_policy_reset_with_return` on a histogram-conditioned policy, or a target return that
/// is not finite.
pub const CEDM_ERR_CONDITIONING: c_int = -8;
/// An internal panic was caught (a bug in cedm); free the policy it happened in.
pub const CEDM_ERR_PANIC: c_int = -9;
/// An action given to `cedm_policy_feed_action` is outside `[-1, 1]`, the range of the
/// policy's (tanh) actions; the message names the first such value. Nothing changed.
pub const CEDM_ERR_ACTION_RANGE: c_int = -10;

/// A loaded policy and one episode of it. Opaque to C: made by `cedm_policy_new`, freed by
/// `cedm_policy_free`.
///
/// The episode owns its model (`Policy<_, Model, Model>`, the model held through `Borrow`), so
/// the handle is one plain value: no self-borrow, no unsafe code, and freeing it drops both.
/// `'static`: the policy borrows nothing (its conditioning is the file's own target or a
/// return, both owned).
#[derive(Debug)]
pub struct CedmPolicy {
    policy: Policy<'static, Model, Model>,
}

impl CedmPolicy {
    fn new(model: Model) -> CedmPolicy {
        CedmPolicy {
            policy: model.into_policy(),
        }
    }

    fn model(&self) -> &Model {
        self.policy.model()
    }
}

/// Why a call failed: its status code and message.
#[derive(Debug)]
struct Failure {
    code: c_int,
    message: String,
}

impl Failure {
    fn new(code: c_int, message: impl Into<String>) -> Failure {
        Failure {
            code,
            message: message.into(),
        }
    }

    fn pointer(what: &str) -> Failure {
        Failure::new(
            CEDM_ERR_POINTER,
            format!("{what} is NULL or not aligned for its type"),
        )
    }

    fn length(what: &str, expected: usize, found: usize) -> Failure {
        Failure::new(
            CEDM_ERR_LENGTH,
            format!("{what} has length {found} but the policy needs {expected}"),
        )
    }

    fn load(e: LoadError) -> Failure {
        Failure::new(CEDM_ERR_LOAD, e.to_string())
    }

    fn step(e: StepError) -> Failure {
        let code = match e {
            StepError::ObservationLength { .. } | StepError::ActionLength { .. } => CEDM_ERR_LENGTH,
            StepError::NonFinite { .. } | StepError::OutOfRange { .. } => CEDM_ERR_NON_FINITE,
            StepError::EpisodeOver { .. }
            | StepError::TargetExhausted { .. }
            | StepError::EpisodeEnded => CEDM_ERR_EPISODE_END,
            StepError::ActionOutOfRange { .. } => CEDM_ERR_ACTION_RANGE,
            StepError::NoPendingStep => CEDM_ERR_NO_PENDING_STEP,
            StepError::ModelOutput { .. } | StepError::AfterModelFault => CEDM_ERR_MODEL_OUTPUT,
            StepError::Conditioning { .. } => CEDM_ERR_CONDITIONING,
        };
        Failure::new(code, e.to_string())
    }

    fn panic(payload: &(dyn std::any::Any + Send)) -> Failure {
        let what = payload
            .downcast_ref::<&str>()
            .copied()
            .or_else(|| payload.downcast_ref::<String>().map(String::as_str))
            .unwrap_or("(no message)");
        Failure::new(
            CEDM_ERR_PANIC,
            format!("internal error (a bug in cedm, please report it): panicked: {what}"),
        )
    }
}

thread_local! {
    static LAST_ERROR: RefCell<String> = const { RefCell::new(String::new()) };
}

fn set_last_error(message: String) {
    // never panics: during thread teardown or a (impossible) reentrant borrow it keeps nothing
    let _ = LAST_ERROR.try_with(|e| {
        if let Ok(mut e) = e.try_borrow_mut() {
            *e = message;
        }
    });
}

/// Run the body of an exported function: a panic becomes [`CEDM_ERR_PANIC`], a failure's message
/// becomes the thread's last error, prefixed with the function's name.
fn guard(function: &str, body: impl FnOnce() -> Result<(), Failure>) -> c_int {
    let result = match catch_unwind(AssertUnwindSafe(body)) {
        Ok(r) => r,
        Err(payload) => {
            let f = Failure::panic(&*payload);
            // a payload whose drop panics again must not unwind out of here either
            let _ = catch_unwind(AssertUnwindSafe(move || drop(payload)));
            Err(f)
        }
    };
    match result {
        Ok(()) => CEDM_OK,
        Err(f) => {
            set_last_error(format!("{function}: {}", f.message));
            f.code
        }
    }
}

/// `ptr` as a slice of `len` elements, after checking it is non-null and aligned.
///
/// # Safety
/// If `ptr` is non-null and aligned, it must point to `len` initialised `T`s that are not
/// written during `'a`.
unsafe fn slice<'a, T>(ptr: *const T, len: usize, what: &str) -> Result<&'a [T], Failure> {
    check_raw(ptr, len, what)?;
    // SAFETY: non-null and aligned (checked above), the size fits `isize` (checked above), and
    // the caller promises `len` readable, initialised elements not written during `'a`.
    Ok(unsafe { std::slice::from_raw_parts(ptr, len) })
}

/// `ptr` as a mutable slice of `len` elements, after checking it is non-null and aligned.
///
/// # Safety
/// If `ptr` is non-null and aligned, it must point to `len` writable `T`s (any bits valid for
/// `T`) that nothing else reads or writes during `'a`.
unsafe fn slice_mut<'a, T>(ptr: *mut T, len: usize, what: &str) -> Result<&'a mut [T], Failure> {
    check_raw(ptr.cast_const(), len, what)?;
    // SAFETY: non-null and aligned (checked above), the size fits `isize` (checked above), and
    // the caller promises `len` writable elements that nothing else touches during `'a`.
    Ok(unsafe { std::slice::from_raw_parts_mut(ptr, len) })
}

/// What `slice` and `slice_mut` check before making a slice: a non-null, aligned pointer and a
/// length whose byte size fits `isize`.
fn check_raw<T>(ptr: *const T, len: usize, what: &str) -> Result<(), Failure> {
    if ptr.is_null() || !ptr.is_aligned() {
        return Err(Failure::pointer(what));
    }
    if len > isize::MAX as usize / size_of::<T>().max(1) {
        return Err(Failure::new(
            CEDM_ERR_LENGTH,
            format!("{what}: length {len} is too large"),
        ));
    }
    Ok(())
}

/// A checked output pointer for one value.
fn out_ptr<T>(ptr: *mut T, what: &str) -> Result<*mut T, Failure> {
    if ptr.is_null() || !ptr.is_aligned() {
        return Err(Failure::pointer(what));
    }
    Ok(ptr)
}

/// # Safety
/// A non-null, aligned `p` must come from `cedm_policy_new`, not yet freed, and not be in use by
/// another call.
unsafe fn policy_ref<'a>(p: *const CedmPolicy) -> Result<&'a CedmPolicy, Failure> {
    if p.is_null() || !p.is_aligned() {
        return Err(Failure::pointer("policy"));
    }
    // SAFETY: non-null and aligned (checked above); the caller promises it is a live
    // `CedmPolicy` from `cedm_policy_new` that no other call is changing.
    Ok(unsafe { &*p })
}

/// # Safety
/// As [`policy_ref`], and no other reference to it may exist during `'a`.
unsafe fn policy_mut<'a>(p: *mut CedmPolicy) -> Result<&'a mut CedmPolicy, Failure> {
    if p.is_null() || !p.is_aligned() {
        return Err(Failure::pointer("policy"));
    }
    // SAFETY: non-null and aligned (checked above); the caller promises it is a live
    // `CedmPolicy` from `cedm_policy_new` that no other call is using.
    Ok(unsafe { &mut *p })
}

/// Whether two buffers share any byte.
fn overlap<A, B>(a: &[A], b: &[B]) -> bool {
    let (a0, a1) = (a.as_ptr() as usize, a.as_ptr() as usize + size_of_val(a));
    let (b0, b1) = (b.as_ptr() as usize, b.as_ptr() as usize + size_of_val(b));
    a0 < b1 && b0 < a1
}

/// Load a policy file held in memory and start its first episode.
///
/// `bytes[0..len]` is the whole `.safetensors` policy file; it is copied, so the caller may free
/// it when this returns. On success `*out` is the new policy (free it with `cedm_policy_free`);
/// on any error `*out` is set to NULL (when `out` itself is usable) and `CEDM_ERR_LOAD` says the
/// file was refused.
///
/// # Safety
/// `bytes` must point to `len` readable bytes; `out` must be writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn cedm_policy_new(
    bytes: *const u8,
    len: usize,
    out: *mut *mut CedmPolicy,
) -> c_int {
    guard("cedm_policy_new", || {
        let out = out_ptr(out, "out")?;
        // SAFETY: `out` is non-null and aligned (checked), and the caller promises it is writable.
        unsafe { out.write(ptr::null_mut()) };
        // SAFETY: the caller promises `len` readable bytes at `bytes`.
        let bytes = unsafe { slice(bytes, len, "bytes") }?;
        let model = Model::from_bytes(bytes).map_err(Failure::load)?;
        let policy = Box::into_raw(Box::new(CedmPolicy::new(model)));
        // SAFETY: as above.
        unsafe { out.write(policy) };
        Ok(())
    })
}

/// Free a policy made by `cedm_policy_new`. NULL is accepted and does nothing.
///
/// # Safety
/// A non-null `policy` must come from `cedm_policy_new`, not be freed already, and not be used
/// afterwards.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn cedm_policy_free(policy: *mut CedmPolicy) -> c_int {
    guard("cedm_policy_free", || {
        if policy.is_null() {
            return Ok(());
        }
        if !policy.is_aligned() {
            return Err(Failure::pointer("policy"));
        }
        // SAFETY: non-null; the caller promises it came from `Box::into_raw` in
        // `cedm_policy_new` and is freed once, here.
        drop(unsafe { Box::from_raw(policy) });
        Ok(())
    })
}

/// The policy's dimensions: observation length, action length and context length `K`.
///
/// # Safety
/// `policy` must be a live policy; the three outputs must be writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn cedm_policy_dims(
    policy: *const CedmPolicy,
    state_dim: *mut usize,
    act_dim: *mut usize,
    context_len: *mut usize,
) -> c_int {
    guard("cedm_policy_dims", || {
        // SAFETY: the caller promises a live policy.
        let p = unsafe { policy_ref(policy) }?;
        let outs = [
            out_ptr(state_dim, "state_dim")?,
            out_ptr(act_dim, "act_dim")?,
            out_ptr(context_len, "context_len")?,
        ];
        let spec = p.policy.spec();
        for (o, v) in outs
            .into_iter()
            .zip([spec.state_dim, spec.act_dim, spec.context_len])
        {
            // SAFETY: non-null and aligned (checked), and the caller promises it is writable.
            unsafe { o.write(v) };
        }
        Ok(())
    })
}

/// Start a new episode: the next step is step 0. The target stays the one last set by
/// `cedm_policy_reset_with_return` (the policy file's own target until then).
///
/// # Safety
/// `policy` must be a live policy not used by another call.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn cedm_policy_reset(policy: *mut CedmPolicy) -> c_int {
    guard("cedm_policy_reset", || {
        // SAFETY: the caller promises a live policy that no other call uses.
        let p = unsafe { policy_mut(policy) }?;
        p.policy.reset();
        Ok(())
    })
}

/// Start a new episode conditioned on `target_return` instead of the file's target return
/// (return-conditioned policies: DT, DC, DMamba; the file's return scale is kept). It stays in
/// force across later `cedm_policy_reset` calls. A histogram-conditioned policy, or a target that
/// is not finite, gives `CEDM_ERR_CONDITIONING` and changes nothing.
///
/// # Safety
/// `policy` must be a live policy not used by another call.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn cedm_policy_reset_with_return(
    policy: *mut CedmPolicy,
    target_return: f64,
) -> c_int {
    guard("cedm_policy_reset_with_return", || {
        // SAFETY: the caller promises a live policy that no other call uses.
        let p = unsafe { policy_mut(policy) }?;
        // a histogram policy refuses any return, whatever its scale; 1.0 is only a placeholder
        let scale = match p.model().conditioning() {
            Conditioning::ReturnToGo { scale, .. } => scale,
            Conditioning::Histogram { .. } => 1.0,
        };
        p.policy
            .set_conditioning(Conditioning::ReturnToGo {
                target: target_return,
                scale,
            })
            .map_err(Failure::step)
    })
}

/// Take one control step: `obs[0..obs_len]` is the observation `s_t` (`obs_len` must be
/// `state_dim`), `last_reward` is `r_{t-1}` (ignored at step 0). The action `a_t` (tanh output,
/// not clipped) goes to `action_out[0..action_len]` (`action_len` must be `act_dim`; the buffers
/// must not overlap). On an error nothing is written and the episode is unchanged, except
/// `CEDM_ERR_MODEL_OUTPUT` (the episode is over: reset then).
///
/// # Safety
/// `policy` must be a live policy not used by another call; `obs` must point to `obs_len`
/// readable floats and `action_out` to `action_len` writable ones.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn cedm_policy_step(
    policy: *mut CedmPolicy,
    obs: *const f32,
    obs_len: usize,
    last_reward: f64,
    action_out: *mut f32,
    action_len: usize,
) -> c_int {
    guard("cedm_policy_step", || {
        // SAFETY: the caller promises a live policy that no other call uses.
        let p = unsafe { policy_mut(policy) }?;
        // SAFETY: the caller promises `obs_len` readable floats at `obs`.
        let obs = unsafe { slice(obs, obs_len, "obs") }?;
        // SAFETY: the caller promises `action_len` writable floats at `action_out`; whether
        // they overlap `obs` is checked before either is used.
        let out = unsafe { slice_mut(action_out, action_len, "action_out") }?;
        if overlap(obs, out) {
            return Err(Failure::new(
                CEDM_ERR_LENGTH,
                "obs and action_out overlap; pass separate buffers",
            ));
        }
        let act_dim = p.policy.spec().act_dim;
        if action_len != act_dim {
            return Err(Failure::length("action_out", act_dim, action_len));
        }
        let action = p.policy.step(obs, last_reward).map_err(Failure::step)?;
        out.copy_from_slice(action);
        Ok(())
    })
}

/// Replace the action of the newest step in the context with the one actually taken: a
/// recorded action (teacher forcing) or a clipped or filtered one. `len` must be `act_dim`, every
/// value within `[-1, 1]` (`CEDM_ERR_ACTION_RANGE`). Before the episode's first step it is
/// `CEDM_ERR_NO_PENDING_STEP`; after a step returned `CEDM_ERR_EPISODE_END`, that again until
/// `cedm_policy_reset`.
///
/// # Safety
/// `policy` must be a live policy not used by another call; `action` must point to `len`
/// readable floats.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn cedm_policy_feed_action(
    policy: *mut CedmPolicy,
    action: *const f32,
    len: usize,
) -> c_int {
    guard("cedm_policy_feed_action", || {
        // SAFETY: the caller promises a live policy that no other call uses.
        let p = unsafe { policy_mut(policy) }?;
        // SAFETY: the caller promises `len` readable floats at `action`.
        let action = unsafe { slice(action, len, "action") }?;
        p.policy.feed_action(action).map_err(Failure::step)
    })
}

/// The message of the last failed call on this thread (empty if none failed): copied into
/// `buf[0..len]`, truncated at a UTF-8 character boundary to at most `len - 1` bytes and
/// NUL-terminated. Returns the message's full length in bytes without the NUL (a return
/// `>= len` means it was truncated), or `CEDM_ERR_POINTER` if `buf` is NULL while `len > 0`.
/// `cedm_last_error(NULL, 0)` returns the length only. Successful calls, and this one, leave
/// the message as it is.
///
/// # Safety
/// `buf` must point to `len` writable bytes.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn cedm_last_error(buf: *mut c_char, len: usize) -> c_int {
    let body = || -> c_int {
        LAST_ERROR
            .try_with(|e| {
                let e = match e.try_borrow() {
                    Ok(e) => e,
                    Err(_) => return 0,
                };
                let full = c_int::try_from(e.len()).unwrap_or(c_int::MAX);
                if len == 0 {
                    return full;
                }
                if buf.is_null() {
                    return CEDM_ERR_POINTER;
                }
                // SAFETY: non-null (checked; `c_char` needs no alignment), and the caller
                // promises `len` writable bytes.
                let out = match unsafe { slice_mut(buf.cast::<u8>(), len, "buf") } {
                    Ok(o) => o,
                    Err(f) => return f.code,
                };
                let mut n = e.len().min(len - 1);
                while !e.is_char_boundary(n) {
                    n -= 1;
                }
                out[..n].copy_from_slice(&e.as_bytes()[..n]);
                out[n] = 0;
                full
            })
            .unwrap_or(0)
    };
    catch_unwind(AssertUnwindSafe(body)).unwrap_or(CEDM_ERR_PANIC)
}

#[cfg(test)]
mod tests;
