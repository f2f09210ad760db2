//! The environment interface shared by the three tasks.

/// Fixed facts of a task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvSpec {
    /// D4RL / Gymnasium name stem: `halfcheetah`, `hopper`, `walker2d`.
    pub name: &'static str,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub nq: usize,
    pub nv: usize,
    /// Control period: model timestep times frame skip.
    pub dt: f64,
    /// Observation index of the root x-velocity (the default binning feature).
    pub x_velocity_index: usize,
    /// Steps after which an episode is truncated.
    pub max_steps: usize,
}

/// What a step reports besides the observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// `(qpos[0] after - qpos[0] before) / dt`, the velocity the reward uses.
    pub x_velocity: f64,
    /// `qpos[0]` after the step.
    pub x_position: f64,
}

/// The result of one step; `obs` borrows the environment's observation buffer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step<'a> {
    pub obs: &'a [f64],
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: StepInfo,
}

/// Why the simulator (or the data generation on top of it) refused a request.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// The linked MuJoCo is not 3.17.0.
    #[error(
        "the linked MuJoCo library reports version {found}, but cedm needs 3.17.0 ({ver}); \
         run `make setup`, which installs it from the mujoco==3.17.0 wheel into \
         .mujoco-installed-by-make-setup/lib",
        ver = crate::MUJOCO_VERSION
    )]
    MujocoVersion { found: i32 },
    /// `--mujoco` named neither library.
    #[error("unknown MuJoCo version '{name}'; choose 3.17 (the default) or 2.2")]
    UnknownMujoco { name: String },
    /// MuJoCo 2.2 was asked of a build without the `mujoco22` feature.
    #[error(
        "this cedm was built without MuJoCo 2.2 support; run `make setup MUJOCO22=1` (installs \
         Debian's libmujoco2.2.2 and libmujoco-dev) and `make build MUJOCO22=1` (cargo build \
         --release --features mujoco22), or use --mujoco 3.17"
    )]
    MujocoNotBuilt,
    /// The MuJoCo 2.2.2 library could not be opened, or lacks a function the tasks call.
    #[error(
        "MuJoCo 2.2.2 could not be loaded from {path}: {message}; install it with `make setup \
         MUJOCO22=1` (Debian's libmujoco2.2.2), or point CEDM_MUJOCO22_LIB at libmujoco.so.2.2.2"
    )]
    MujocoLoad { path: String, message: String },
    /// The bundled MJCF failed to compile (a build defect).
    #[error("the bundled MJCF did not compile: {message}")]
    Mjcf { message: String },
    #[error("action has {found} values, the task has {expected} actuators")]
    ActionLength { expected: usize, found: usize },
    #[error("{what}[{index}] is NaN or infinite; the step was refused and the state is unchanged")]
    NonFinite { what: &'static str, index: usize },
    #[error("{what} has {found} values, the model has {expected}")]
    StateLength {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    /// MuJoCo found a bad `qpos`, `qvel` or `qacc` in a step (NaN, infinite or beyond 1e10)
    /// and reset the state itself; the episode ends with this error, not from the reset pose.
    #[error(
        "the simulation is unstable at step {step}: MuJoCo raised {kind} (\"{message}\") and \
         reset the state to the model's reference pose by itself, so the episode was stopped \
         there rather than continued from that pose; start from a plausible state (qpos and \
         qvel of the task's scale, not values like 1e300) and give finite actions in the \
         task's range"
    )]
    Unstable {
        step: usize,
        kind: &'static str,
        message: String,
    },
    /// A step after termination or truncation.
    #[error("the episode has terminated or been truncated; call reset() before stepping again")]
    EpisodeOver,
    #[error("unknown env '{name}'; choose halfcheetah, hopper or walker2d")]
    UnknownEnv { name: String },
    /// The Gaussian behaviour noise could not be built from its standard deviation.
    #[error("behaviour noise with std {std}: {message}")]
    Noise { std: f64, message: String },
    /// An ARS run to pick levels from or to save holds no snapshot.
    #[error("the ARS run has no snapshots; train it for at least one iteration")]
    NoSnapshots,
    /// A parallel rollout worker ended without its episode.
    #[error("parallel rollout {job} returned no episode")]
    MissingRollout { job: usize },
    /// A dataset or ARS run could not be written as safetensors.
    #[error("writing the {what} as safetensors: {message}")]
    Write { what: &'static str, message: String },
}

/// A task: reset it, then step it until it terminates or is truncated.
pub trait Env {
    fn spec(&self) -> EnvSpec;
    /// `mj_resetData`, the v4 reset noise drawn from a generator seeded with `seed`, then
    /// `mj_forward`. Returns the first observation.
    fn reset(&mut self, seed: u64) -> &[f64];
    /// Start from an exact state (`qpos (nq)`, `qvel (nv)`); the step count restarts at 0.
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<&[f64], SimError>;
    /// Apply `action (A)` for one control period.
    fn step(&mut self, action: &[f64]) -> Result<Step<'_>, SimError>;
    fn observation(&self) -> &[f64];
    fn qpos(&self) -> &[f64];
    fn qvel(&self) -> &[f64];
}
