//! The files given on the command line: loading a policy (and saying what a file given in its
//! place is instead), reading recorded steps (`Dataset`, the one reader of D4RL-layout files)
//! and other tensors, and writing outputs (`check_writable` before the work, `write_atomic`
//! after it).

use std::collections::{BTreeMap, HashMap};
use std::ops::Range;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, Result, bail};
use cedm_models::Model;
use cedm_runtime::SequenceModel;
use cedm_sim::{Env, Locomotion, Task};
use cedm_tensorfile::File;

use crate::args::EnvArg;
use crate::out::count;

/// Load the policy at `path`, its error saying what the file is when it is no policy.
pub fn load_model(path: &Path) -> Result<Model> {
    Model::from_path(path).with_context(|| policy_error(path))
}

/// The context of a policy that failed to load: what the file is instead, when it is another
/// of the project's kinds (a dataset, a trajectory, ...).
pub fn policy_error(path: &Path) -> String {
    match kind_of(path) {
        Some((kind, hint)) if kind != "a policy file" => format!(
            "loading policy {}: it is {kind}, not a policy; {hint}, and give --policy a file of \
             python -m cedm_export export or train",
            path.display()
        ),
        _ => format!("loading policy {}", path.display()),
    }
}

/// A float tensor of any float dtype, widened to f64, with its shape.
pub struct Array {
    pub data: Vec<f64>,
    pub shape: Vec<usize>,
}

/// Every numeric tensor of a safetensors file as f64 (floats, u8 and bool; others are skipped).
pub fn read_arrays(path: &Path) -> Result<HashMap<String, Array>> {
    Ok(read_file(path)?.0)
}

/// The numeric tensors of a safetensors file as f64, and its `__metadata__`, from one read.
fn read_file(path: &Path) -> Result<(HashMap<String, Array>, BTreeMap<String, String>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let st = File::parse(&bytes)
        .with_context(|| format!("{} is not a readable safetensors file", path.display()))?;
    let arrays = st
        .tensors()
        .into_iter()
        .filter_map(|(name, t)| {
            let data = t.to_f64()?;
            let shape = t.shape().to_vec();
            Some((name, Array { data, shape }))
        })
        .collect();
    Ok((arrays, st.metadata().clone()))
}

/// Write `bytes` to `path` whole or not at all: into a uniquely named temporary file in the same
/// folder (created new, so no other file is touched), renamed over `path` when complete; on any
/// failure the temporary is removed and `path` is as it was. Only a regular file is ever
/// replaced ([`replaceable`]): a device, fifo, socket or folder at `path` is refused.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write as _;
    let path = &replaceable(path)?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .map_or_else(|| std::ffi::OsString::from("out"), |n| n.to_os_string());
    // 0644 less the umask, as File::create gives (tempfile's own default is 0600)
    use std::os::unix::fs::PermissionsExt as _;
    let mut tmp = tempfile::Builder::new()
        .prefix(&name)
        .suffix(".partial")
        .permissions(std::fs::Permissions::from_mode(0o644))
        .tempfile_in(dir)
        .with_context(|| {
            format!(
                "creating a temporary file for {} in {}",
                path.display(),
                dir.display()
            )
        })?;
    tmp.write_all(bytes)
        .with_context(|| format!("writing {}", path.display()))?;
    tmp.persist(path)
        .map_err(|e| e.error)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// What a safetensors file is, told by its keys, for messages about a file given in the wrong
/// place: `(what it is, where it goes)`. `None` for a file that is none of the project's kinds.
pub fn kind_of(path: &Path) -> Option<(&'static str, &'static str)> {
    let bytes = std::fs::read(path).ok()?;
    let meta = cedm_tensorfile::read_metadata(&bytes).ok()?;
    if meta.contains_key("format_version") && meta.contains_key("config") {
        return Some(("a policy file", "pass it as --policy"));
    }
    let st = File::parse(&bytes).ok()?;
    let names: Vec<String> = st.tensors().into_iter().map(|(n, _)| n).collect();
    let has = |k: &str| names.iter().any(|n| n == k);
    if has("w") && has("mu") && has("sigma") {
        return Some((
            "an ARS behaviour-policy cache (cedm datagen --cache)",
            "use the dataset datagen wrote with it",
        ));
    }
    if has("expected_recorded") {
        return Some((
            "a golden reference file (python -m cedm_export golden)",
            "use its .trajectory.safetensors or .dataset.safetensors beside it",
        ));
    }
    if has("observations") && has("terminals") && has("timeouts") {
        return Some((
            "a dataset (D4RL keys)",
            "pass it as --dataset (cedm eace, cedm data info)",
        ));
    }
    if has("observations") && has("actions") && has("rewards") {
        return Some((
            "a recorded trajectory",
            "pass it as --trajectory (cedm replay)",
        ));
    }
    None
}

/// For a file given as a dataset: `": it is <kind>; <where it goes>"` when it is another of the
/// project's kinds, else "" (appended to the message about what the file lacks).
pub fn unless_dataset(path: &Path) -> String {
    match kind_of(path) {
        Some((kind, hint)) if kind != "a dataset (D4RL keys)" => format!(": it is {kind}; {hint}"),
        _ => String::new(),
    }
}

/// Take `name` with `cols` columns (or a vector when `cols` is None) from a file's arrays.
/// `why` (or "") says what needs the tensor or its shape ("the policy expects 11-dim
/// observations"); it is said where the file's layout is at fault (the tensor missing, or of
/// another shape), never before a fault in its values (NaN or Inf), which the message leads with.
pub fn take(
    arrays: &mut HashMap<String, Array>,
    path: &Path,
    name: &str,
    cols: Option<usize>,
    why: &str,
) -> Result<Array> {
    let why = if why.is_empty() {
        String::new()
    } else {
        format!(" ({why})")
    };
    let a = arrays.remove(name).with_context(|| {
        let what = kind_of(path).map_or(String::new(), |(kind, hint)| {
            format!(": it is {kind}; {hint}")
        });
        format!("{} has no float tensor '{name}'{why}{what}", path.display())
    })?;
    match (cols, a.shape.as_slice()) {
        (Some(c), [_, n]) if *n == c => {}
        (None, [_]) => {}
        (Some(c), s) => bail!(
            "{}: '{name}' has shape {s:?}, expected [T, {c}]{why}",
            path.display()
        ),
        (None, s) => bail!(
            "{}: '{name}' has shape {s:?}, expected [T]{why}",
            path.display()
        ),
    }
    if let Some(i) = a.data.iter().position(|v| !v.is_finite()) {
        bail!(
            "{}: '{name}' holds NaN or Inf at flat index {i} (row {}); the file is broken",
            path.display(),
            i / a.shape.get(1).copied().unwrap_or(1).max(1)
        );
    }
    Ok(a)
}

/// Whose widths the columns of a file of recorded steps must have, and which env it must be of.
#[derive(Clone, Copy)]
pub enum For<'a> {
    /// A task's (`sim --dataset`, `data info`): `--env` where given, else the env the file's
    /// metadata names; the two must agree.
    Env(Option<EnvArg>),
    /// A policy's (`eace`, `eval --target FILE`, `replay`): a file whose metadata names another
    /// env than the policy's is refused, unless `force_env`.
    Policy { model: &'a Model, force_env: bool },
}

/// Which columns a command reads besides the observations; each is checked for its width, its
/// rows and NaN.
#[derive(Clone, Copy, Debug, Default)]
pub struct Want {
    /// Actions `[T, A]`.
    pub actions: bool,
    /// Rewards `[T]`; without, they are read where present.
    pub rewards: bool,
    /// Terminals and timeouts `[T]` (a dataset); without, they are read where present (one
    /// recorded episode may have neither).
    pub episodes: bool,
    /// `infos/qpos` and `infos/qvel` (the env's `nq` and `nv`; `For::Env` only), and
    /// `next_observations` where present: the states `sim --dataset` starts from and compares.
    pub states: bool,
}

/// The widths a file must have, and who sets them, as the errors say it.
struct Widths {
    /// The env whose widths they are (`None`: the policy's).
    env: Option<Task>,
    obs: usize,
    act: usize,
    /// `nq` and `nv`, for an env's.
    state: Option<(usize, usize)>,
}

impl Widths {
    fn of_task(task: Task) -> Result<Widths> {
        let sp = Locomotion::new(task)?.spec();
        Ok(Widths {
            env: Some(task),
            obs: sp.obs_dim,
            act: sp.act_dim,
            state: Some((sp.nq, sp.nv)),
        })
    }

    fn of_policy(model: &Model) -> Widths {
        let spec = model.spec();
        Widths {
            env: None,
            obs: spec.state_dim,
            act: spec.act_dim,
            state: None,
        }
    }

    /// Who sets the widths: the env's name, or "the policy".
    fn who(&self) -> &'static str {
        self.env.map_or("the policy", Task::name)
    }

    /// What needs a column of `n`-dim `what` ("hopper has 11-dim observations", "the policy
    /// expects 3-dim actions").
    fn needs(&self, n: usize, what: &str) -> String {
        match self.env {
            Some(t) => format!("{} has {n}-dim {what}", t.name()),
            None => format!("the policy expects {n}-dim {what}"),
        }
    }

    /// What to do about a file of `s`-dim observations: for an env's widths, the envs they fit.
    fn fix(&self, s: usize) -> String {
        if self.env.is_none() {
            return "pass a file recorded in the policy's env".to_string();
        }
        let fits: Vec<&str> = Task::ALL
            .iter()
            .filter(|t| Locomotion::new(**t).is_ok_and(|e| e.spec().obs_dim == s))
            .map(|t| t.name())
            .collect();
        if fits.is_empty() {
            "it is no dataset of these envs".to_string()
        } else {
            format!("pass --env {}", fits.join(" or "))
        }
    }
}

/// A file of recorded steps in D4RL's layout (a dataset, a held-out file, one recorded
/// episode), read once and checked once: its columns (as f64, each its tensor's values
/// widened), its complete episodes, and what its cedm metadata says. The one reader of such
/// files: `sim --dataset`, `data info`, `eace`, `eval --target FILE` and `replay` all read
/// through it, so each fault has one wording.
#[derive(Debug)]
pub struct Dataset {
    pub path: PathBuf,
    /// The task its widths were checked against, for [`For::Env`] (`None` for a policy's).
    pub task: Option<Task>,
    /// Its `dataset` metadata (`null` for a file without cedm metadata, such as an imported
    /// D4RL file).
    pub meta: serde_json::Value,
    /// `T`, and `S`.
    pub rows: usize,
    pub obs_dim: usize,
    /// `(T, S)`.
    pub observations: Vec<f64>,
    /// `(T, A)`; empty unless [`Want::actions`].
    pub actions: Vec<f64>,
    /// `(T)`, where the file has them.
    pub rewards: Option<Vec<f64>>,
    /// `(T)`: whether the env terminated at each row (all false for a file without terminals).
    pub terminals: Vec<bool>,
    /// `(T)`: whether an episode ends at each row, at a terminal or a timeout.
    pub ends: Vec<bool>,
    /// `(T, S)`, where the file has them ([`Want::states`] only).
    pub next_observations: Option<Vec<f64>>,
    /// `(T, nq)` and `(T, nv)`; empty unless [`Want::states`].
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    /// The file's episodes, `start..end`: its complete ones, each ended by a terminal or a
    /// timeout. The one definition every command counts by (docs/datasets.md).
    pub episodes: Vec<Range<usize>>,
    /// The rows after the last terminal or timeout, where there are any: a trailing partial
    /// episode (a file cut to a size, as D4RL's are), never counted among `episodes`. A file
    /// without a terminal or timeout is one partial episode.
    pub partial: Option<Range<usize>>,
}

impl Dataset {
    /// Read the file at `path` for `of` (whose widths, which env) with the columns `want`
    /// names, and check it: the env, and every column's width, rows and values.
    pub fn read(path: &Path, of: For<'_>, want: Want) -> Result<Dataset> {
        let (mut a, header) = read_file(path)?;
        let meta: serde_json::Value = header
            .get("dataset")
            .and_then(|m| serde_json::from_str(m).ok())
            .unwrap_or_default();
        let recorded = meta["env"].as_str();
        let w = match of {
            For::Env(given) => {
                let task = match (given, recorded) {
                    (Some(e), Some(r)) if e.name() != r => bail!(
                        "{} was made for {r}, not --env {}; drop --env or pass the right file",
                        path.display(),
                        e.name()
                    ),
                    (Some(e), _) => e.task(),
                    (None, Some(r)) => Task::from_name(r)?,
                    (None, None) => match unless_dataset(path) {
                        other if !other.is_empty() => {
                            bail!("{} is no dataset{other}", path.display())
                        }
                        _ => bail!(
                            "{} does not say its env (no cedm metadata); pass --env \
                             halfcheetah|hopper|walker2d",
                            path.display()
                        ),
                    },
                };
                Widths::of_task(task)?
            }
            For::Policy { model, force_env } => {
                let own = &model.config().env;
                if let Some(env) = recorded
                    && env != own
                {
                    // --force-env only lifts the name check: where the widths differ too, the
                    // file is for another env's policy and no flag makes it fit
                    let spec = model.spec();
                    let width = |k: &str| match a.get(k).map(|t| &t.shape[..]) {
                        Some([_, n]) => Some(*n),
                        _ => None,
                    };
                    let (obs, act) = (width("observations"), width("actions"));
                    if obs.is_some_and(|s| s != spec.state_dim)
                        || act.is_some_and(|n| n != spec.act_dim)
                    {
                        bail!(
                            "{} was recorded in {env} ({}-dim observations), but the policy was \
                             made for {own} ({}-dim observations, {} actions): it is a dataset \
                             of another env, and no flag makes it fit; pass a {own} dataset",
                            path.display(),
                            obs.map_or("unknown".to_string(), |s| s.to_string()),
                            spec.state_dim,
                            spec.act_dim
                        );
                    }
                    if !force_env {
                        bail!(
                            "{} was recorded in {env}, but the policy was made for {own}; pass \
                             a {own} dataset, or --force-env to measure it there anyway",
                            path.display()
                        );
                    }
                }
                Widths::of_policy(model)
            }
        };
        // the observations' width tells which env a file is of: said first, with the fix
        if let Some(o) = a.get("observations")
            && let [_, s] = o.shape[..]
            && s != w.obs
        {
            bail!(
                "{} holds {s}-dim observations, but {} has {}; {}",
                path.display(),
                w.who(),
                w.obs,
                w.fix(s)
            );
        }
        let why = w.needs(w.obs, "observations");
        let obs = take(&mut a, path, "observations", Some(w.obs), &why)?;
        let rows = obs.shape[0];
        if rows == 0 {
            bail!(
                "{} holds no steps (its tensors have 0 rows)",
                path.display()
            );
        }
        // every column read, by name, for the one check of their rows
        let mut lens: Vec<(&str, usize)> = Vec::new();
        let mut column = |a: Array, name: &'static str| {
            lens.push((name, a.shape[0]));
            a.data
        };
        let actions = match want.actions {
            true => {
                let why = match w.env {
                    Some(t) => format!("{} has {} actuators", t.name(), w.act),
                    None => w.needs(w.act, "actions"),
                };
                column(take(&mut a, path, "actions", Some(w.act), &why)?, "actions")
            }
            false => Vec::new(),
        };
        let (mut qpos, mut qvel, mut next_observations) = (Vec::new(), Vec::new(), None);
        if let (true, Some((nq, nv))) = (want.states, w.state) {
            for k in ["infos/qpos", "infos/qvel"] {
                if !a.contains_key(k) {
                    bail!(
                        "{} has no '{k}': cedm sim --dataset starts from a row's recorded state \
                         (infos/qpos and infos/qvel); the files of cedm datagen hold them, and so \
                         do D4RL's v2 .hdf5 files (import one with python -m cedm_export dataset \
                         --d4rl)",
                        path.display()
                    );
                }
            }
            let why = format!("{} has nq = {nq}", w.who());
            qpos = column(
                take(&mut a, path, "infos/qpos", Some(nq), &why)?,
                "infos/qpos",
            );
            let why = format!("{} has nv = {nv}", w.who());
            qvel = column(
                take(&mut a, path, "infos/qvel", Some(nv), &why)?,
                "infos/qvel",
            );
            if a.contains_key("next_observations") {
                let n = take(&mut a, path, "next_observations", Some(w.obs), "")?;
                next_observations = Some(column(n, "next_observations"));
            }
        }
        let rewards = match want.rewards || a.contains_key("rewards") {
            true => Some(column(take(&mut a, path, "rewards", None, "")?, "rewards")),
            false => None,
        };
        let d4rl = "a dataset needs terminals and timeouts (D4RL keys)";
        let mut flags = |name: &'static str| -> Result<Vec<bool>> {
            Ok(match want.episodes || a.contains_key(name) {
                true => column(take(&mut a, path, name, None, d4rl)?, name)
                    .iter()
                    .map(|&v| v != 0.0)
                    .collect(),
                false => vec![false; rows],
            })
        };
        let terminals = flags("terminals")?;
        let timeouts = flags("timeouts")?;
        if let Some((k, n)) = lens.iter().find(|(_, n)| *n != rows) {
            bail!(
                "{}: '{k}' has {n} rows and 'observations' {rows}; every key needs one row per step",
                path.display()
            );
        }
        let ends: Vec<bool> = (0..rows).map(|i| terminals[i] || timeouts[i]).collect();
        let mut episodes = Vec::new();
        let mut start = 0;
        for (i, _) in ends.iter().enumerate().filter(|(_, e)| **e) {
            episodes.push(start..i + 1);
            start = i + 1;
        }
        let partial = (start < rows).then_some(start..rows);
        Ok(Dataset {
            path: path.to_path_buf(),
            task: w.env,
            meta,
            rows,
            obs_dim: w.obs,
            observations: obs.data,
            actions,
            rewards,
            terminals,
            ends,
            next_observations,
            qpos,
            qvel,
            episodes,
            partial,
        })
    }

    /// The episodes, refused if there are none (`data info`, `eace`; `sim` replays a partial
    /// one too).
    pub fn complete_episodes(&self) -> Result<&[Range<usize>]> {
        if self.episodes.is_empty() {
            bail!(
                "{} holds no complete episode: no terminal or timeout is set, so its {} are one \
                 partial episode; give a dataset whose episodes end at a terminal or a timeout",
                self.path.display(),
                count(self.rows, "row")
            );
        }
        Ok(&self.episodes)
    }

    /// Its episodes as every command words them: "158 episodes (and a trailing partial episode
    /// of 40 steps, not counted)", or "158 episodes".
    pub fn episodes_said(&self) -> String {
        let n = count(self.episodes.len(), "episode");
        match &self.partial {
            Some(rows) => format!(
                "{n} (and a trailing partial episode of {}, not counted)",
                count(rows.len(), "step")
            ),
            None => n,
        }
    }

    /// Observation row `t`.
    pub fn observation(&self, t: usize) -> &[f64] {
        &self.observations[t * self.obs_dim..(t + 1) * self.obs_dim]
    }

    /// The sum of the rewards of `rows` (0 for a file without rewards).
    pub fn ret(&self, rows: Range<usize>) -> f64 {
        self.rewards.as_ref().map_or(0.0, |r| r[rows].iter().sum())
    }

    /// Refuse a file of more than one recorded episode (complete, or one partial one: a file
    /// without a terminal or timeout) where one is wanted; `fix` says what to give instead.
    pub fn one_episode(&self, fix: &str) -> Result<()> {
        if self.episodes.len() + usize::from(self.partial.is_some()) > 1 {
            bail!(
                "{} is not one recorded episode: it holds {}; {fix}",
                self.path.display(),
                self.episodes_said()
            );
        }
        Ok(())
    }

    /// For a held-out file (`level: heldout`, written by `train`): the training dataset's
    /// indices of its episodes, in its order.
    pub fn heldout_of(&self) -> Option<Vec<usize>> {
        (self.meta["level"] == "heldout").then(|| {
            self.meta["episodes"]
                .as_array()
                .map(|v| {
                    v.iter()
                        .filter_map(|e| e.as_u64())
                        .map(|e| e as usize)
                        .collect()
                })
                .unwrap_or_default()
        })
    }
}

/// The file an output written to `path` replaces: `path` itself when it is absent or a regular
/// file; where `path` is a symlink, the file it points to, when that is a regular file (the
/// link is kept and its file replaced, as `cp` writes through a link; the rename happens in the
/// target's folder, so the link never becomes a file of its own). Anything else is refused,
/// with or without `--force`: a folder, a device (`/dev/null`, `/dev/full`), a fifo or a socket,
/// or a link to one (or to nothing). Writing an output is a rename over the path, which would
/// put a regular file where the device or fifo was; `--force` means "replace my old output",
/// never "replace a node of the system".
pub fn replaceable(path: &Path) -> Result<PathBuf> {
    use std::os::unix::fs::FileTypeExt as _;
    let kind = |t: std::fs::FileType| {
        if t.is_dir() {
            "a folder"
        } else if t.is_char_device() {
            "a character device"
        } else if t.is_block_device() {
            "a block device"
        } else if t.is_fifo() {
            "a fifo (named pipe)"
        } else if t.is_socket() {
            "a socket"
        } else {
            "not a regular file"
        }
    };
    let meta = match std::fs::symlink_metadata(path) {
        // nothing there; nor where a part of the folder is a file (ENOTDIR), which the
        // caller's folder check then names ("cannot create the folder ...")
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::NotFound | std::io::ErrorKind::NotADirectory
            ) =>
        {
            return Ok(path.to_path_buf());
        }
        Err(e) => return Err(e).with_context(|| format!("cannot look at {}", path.display())),
        Ok(m) => m,
    };
    let fix = "cedm writes its outputs as regular files and replaces only a regular file, \
               even with --force; give the path of a file (new, or an old output)";
    if meta.is_file() {
        return Ok(path.to_path_buf());
    }
    if !meta.file_type().is_symlink() {
        bail!("{} is {}; {fix}", path.display(), kind(meta.file_type()));
    }
    let target = std::fs::canonicalize(path).with_context(|| {
        format!(
            "{} is a symlink to nothing (its target does not exist); {fix}",
            path.display()
        )
    })?;
    let t = std::fs::metadata(&target)
        .with_context(|| format!("cannot look at {}", target.display()))?;
    if !t.is_file() {
        bail!(
            "{} is a symlink to {}, which is {}; {fix}",
            path.display(),
            target.display(),
            kind(t.file_type())
        );
    }
    Ok(target)
}

/// Refuse an output path that exists (unless `force`), that is not a regular file (even with
/// `force`: [`replaceable`]) or whose folder cannot be written, before any long work starts.
pub fn check_writable(path: &Path, force: bool) -> Result<()> {
    if path.is_dir() {
        bail!(
            "{} is a folder; give a file path (e.g. {})",
            path.display(),
            path.join("out").display()
        );
    }
    let target = replaceable(path)?;
    if target.exists() && !force {
        bail!(
            "{} exists; pass --force to overwrite it or choose another path",
            path.display()
        );
    }
    let dir = match target.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    if let Some(file) = dir.ancestors().find(|a| a.is_file()) {
        bail!(
            "{}: cannot create the folder {}: {} is a file, not a folder; give a path inside a \
             folder",
            path.display(),
            dir.display(),
            file.display()
        );
    }
    std::fs::create_dir_all(&dir).with_context(|| {
        format!(
            "{}: cannot create the folder {}",
            path.display(),
            dir.display()
        )
    })?;
    let probe = dir.join(format!(".cedm-write-check-{}", std::process::id()));
    std::fs::write(&probe, b"")
        .with_context(|| format!("cannot write into {}; choose another path", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::write_atomic;

    /// An atomic write touches no other file (the old fixed `.tmp` / `.partial` names clobbered
    /// a user's file of that name), and a failed one leaves no temporary behind.
    #[test]
    fn atomic_writes_touch_nothing_else() {
        let dir = std::env::temp_dir().join(format!("cedm-atomic-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("a-folder.svg")).expect("dir");
        for name in ["y.svg.tmp", "y.svg.partial", "y.partial"] {
            std::fs::write(dir.join(name), "precious").expect("write");
        }
        write_atomic(&dir.join("y.svg"), b"<svg/>").expect("write");
        assert_eq!(std::fs::read(dir.join("y.svg")).expect("read"), b"<svg/>");
        assert!(write_atomic(&dir.join("a-folder.svg"), b"<svg/>").is_err());
        let mut names: Vec<String> = std::fs::read_dir(&dir)
            .expect("list")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(
            names,
            [
                "a-folder.svg",
                "y.partial",
                "y.svg",
                "y.svg.partial",
                "y.svg.tmp"
            ]
        );
        for name in ["y.svg.tmp", "y.svg.partial", "y.partial"] {
            assert_eq!(std::fs::read(dir.join(name)).expect("read"), b"precious");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
