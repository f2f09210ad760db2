//! MuJoCo's warnings: counted by kind from each episode's data (`mjData.warning`), their text
//! captured by a log handler installed once per process ([`capture`]) in place of MuJoCo's
//! default, which prints them and appends them to `MUJOCO_LOG.TXT` in the current folder, and
//! an unstable simulation told from the rest: a bad `qpos`, `qvel` or `qacc` (NaN, infinite, or
//! beyond 1e10), after which MuJoCo resets the state to the model's reference pose by itself
//! ([`WarningKind::unstable`]).

use std::cell::RefCell;

use mujoco_rs::prelude::{MjLogMessage, MjtLogLevel, MjtLogTopic, log_config};

/// The warning kinds MuJoCo 3.17 counts (`mjNWARNING`).
pub const WARNING_KINDS: usize = 7;

/// Each kind's count since the last reset, in [`WarningKind::ALL`]'s order.
pub type WarningCounts = [u64; WARNING_KINDS];

/// Which warning (`mjtWarning`, in its order).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WarningKind {
    /// `mjWARN_INERTIA`: a body's inertia is not positive-definite.
    Inertia,
    /// `mjWARN_CONTACTFULL`: the contact buffer is full.
    ContactFull,
    /// `mjWARN_CNSTRFULL`: the constraint buffer is full.
    ConstraintFull,
    /// `mjWARN_BADQPOS`: a NaN, infinite or huge `qpos`; MuJoCo resets the state.
    BadQpos,
    /// `mjWARN_BADQVEL`: the same in `qvel`.
    BadQvel,
    /// `mjWARN_BADQACC`: the same in `qacc`, "the simulation is unstable".
    BadQacc,
    /// `mjWARN_BADCTRL`: a NaN, infinite or huge `ctrl` (MuJoCo zeroes it).
    BadCtrl,
}

impl WarningKind {
    pub const ALL: [WarningKind; WARNING_KINDS] = [
        WarningKind::Inertia,
        WarningKind::ContactFull,
        WarningKind::ConstraintFull,
        WarningKind::BadQpos,
        WarningKind::BadQvel,
        WarningKind::BadQacc,
        WarningKind::BadCtrl,
    ];

    /// The name in every output: `inertia`, `contact_full`, ..., `bad_qacc`, `bad_ctrl`.
    pub fn name(self) -> &'static str {
        match self {
            WarningKind::Inertia => "inertia",
            WarningKind::ContactFull => "contact_full",
            WarningKind::ConstraintFull => "constraint_full",
            WarningKind::BadQpos => "bad_qpos",
            WarningKind::BadQvel => "bad_qvel",
            WarningKind::BadQacc => "bad_qacc",
            WarningKind::BadCtrl => "bad_ctrl",
        }
    }

    /// Whether the simulation is lost: MuJoCo has reset the state itself, so what follows
    /// starts from the reference pose, not from where the episode was.
    pub fn unstable(self) -> bool {
        matches!(
            self,
            WarningKind::BadQpos | WarningKind::BadQvel | WarningKind::BadQacc
        )
    }
}

/// One kind's warnings in an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Warned {
    pub kind: WarningKind,
    pub count: u64,
    /// The step (0-based, since the reset) it was first raised in.
    pub first_step: usize,
}

/// An episode's warnings since its reset: each kind raised, and MuJoCo's own text of them
/// (MuJoCo words a kind once per reset; at most [`MESSAGES`] kept).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WarningLog {
    pub kinds: Vec<Warned>,
    pub messages: Vec<String>,
}

/// The most messages a log (and a thread's capture) keeps.
pub const MESSAGES: usize = 16;

impl WarningLog {
    /// Every warning, all kinds together.
    pub fn total(&self) -> u64 {
        self.kinds.iter().map(|w| w.count).sum()
    }

    /// Count what step `step` raised: `after` against the counts read before it, `before`. A
    /// count below its old value was zeroed by MuJoCo's own reset and counts from 0. The text
    /// captured on this thread since the last note is taken into the log. Returns the kinds
    /// the step raised.
    pub(crate) fn note(
        &mut self,
        step: usize,
        before: &WarningCounts,
        after: &WarningCounts,
    ) -> Vec<WarningKind> {
        let mut raised = Vec::new();
        for (i, kind) in WarningKind::ALL.into_iter().enumerate() {
            let new = if after[i] >= before[i] {
                after[i] - before[i]
            } else {
                after[i]
            };
            if new == 0 {
                continue;
            }
            raised.push(kind);
            match self.kinds.iter_mut().find(|w| w.kind == kind) {
                Some(w) => w.count += new,
                None => self.kinds.push(Warned {
                    kind,
                    count: new,
                    first_step: step,
                }),
            }
        }
        for m in take_messages() {
            if self.messages.len() < MESSAGES {
                self.messages.push(m);
            }
        }
        raised
    }
}

thread_local! {
    /// The warnings MuJoCo worded on this thread (it steps on the caller's thread) since they
    /// were last taken.
    static CAPTURED: RefCell<Vec<String>> = const { RefCell::new(Vec::new()) };
}

/// The text of the warnings MuJoCo raised on this thread since the last call.
pub(crate) fn take_messages() -> Vec<String> {
    CAPTURED.with(|c| std::mem::take(&mut *c.borrow_mut()))
}

/// MuJoCo's log handler: a warning is kept for the episode that raised it; an error (after
/// which mujoco-rs ends the process, as MuJoCo requires) goes to stderr, and so does other
/// news where MuJoCo's default handler would print it (no topic, or a topic turned on with
/// `MUJOCO_LOG_TOPICS`; its timings, such as "compile time", are dropped). Nothing is written
/// to `MUJOCO_LOG.TXT`.
fn handler(message: &MjLogMessage) {
    let text = message.subject();
    match message.level() {
        MjtLogLevel::mjLOG_WARNING => CAPTURED.with(|c| {
            let mut c = c.borrow_mut();
            if c.len() < MESSAGES {
                c.push(text.to_string());
            }
        }),
        MjtLogLevel::mjLOG_ERROR => eprintln!("MuJoCo error: {text}"),
        MjtLogLevel::mjLOG_INFO | MjtLogLevel::mjLOG_DEBUG => {
            let topic = message.topic() as i32;
            if topic == MjtLogTopic::mjTOPIC_NONE as i32
                || log_config().topics() & (1 << (topic - 1)) != 0
            {
                eprintln!("MuJoCo: {text}");
            }
        }
    }
}

/// Install [`handler`] as MuJoCo 3.17's log handler, once per process, before the first model
/// is compiled ([`crate::check_mujoco`], which every 3.17 model goes through, calls it).
#[allow(unsafe_code)]
pub(crate) fn capture() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        use mujoco_rs::prelude::{set_log_config, set_log_handler};
        let topics = log_config().topics();
        // SAFETY: no thread uses MuJoCo before this runs: every 3.17 model is compiled after
        // `check_mujoco`, whose first call runs this while any other caller waits on the
        // `Once`. mujoco-rs turns every info topic on when it installs its hook; they are set
        // back, so MuJoCo produces no more messages than before.
        unsafe {
            set_log_handler(handler);
            set_log_config(log_config().with_topics(topics));
        }
    });
}
