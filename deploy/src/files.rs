//! The files given on the command line: loading a policy (and saying what a file given in its
//! place is instead), reading trajectories, states and datasets, and writing outputs
//! (`check_writable` before the work, `write_atomic` after it).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context as _, Result, bail};
use cedm_models::Model;
use cedm_tensorfile::File;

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
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let st = File::parse(&bytes)
        .with_context(|| format!("{} is not a readable safetensors file", path.display()))?;
    Ok(st
        .tensors()
        .into_iter()
        .filter_map(|(name, t)| {
            let data = t.to_f64()?;
            let shape = t.shape().to_vec();
            Some((name, Array { data, shape }))
        })
        .collect())
}

/// The `__metadata__` entry `key` of a safetensors file (`None` when the file or key is absent).
/// Only the header is read (`cedm_tensorfile::header` says when a prefix holds it all): a
/// dataset is hundreds of MB, and commands ask for its env before they load it.
pub fn metadata(path: &Path, key: &str) -> Option<String> {
    use std::io::Read as _;
    // safetensors' own limit on a header (its MAX_HEADER_SIZE), and the length prefix
    const MAX: usize = 8 + 100_000_000;
    let mut f = std::fs::File::open(path).ok()?;
    let mut bytes = Vec::new();
    let mut want = 64 * 1024;
    loop {
        let have = bytes.len();
        (&mut f)
            .take((want - have) as u64)
            .read_to_end(&mut bytes)
            .ok()?;
        if cedm_tensorfile::header(&bytes).is_some() {
            break;
        }
        // the file ended inside its header, or the header is beyond the limit
        if bytes.len() < want || want == MAX {
            return None;
        }
        want = (want * 4).min(MAX);
    }
    cedm_tensorfile::header_metadata(&bytes)?.remove(key)
}

/// Write `bytes` to `path` whole or not at all: into a uniquely named temporary file in the same
/// folder (created new, so no other file is touched), renamed over `path` when complete; on any
/// failure the temporary is removed and `path` is as it was.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write as _;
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

/// A recorded episode for `cedm replay`.
pub struct Trajectory {
    pub observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub steps: usize,
}

impl Trajectory {
    pub fn read(path: &Path, state_dim: usize, act_dim: usize) -> Result<Trajectory> {
        let mut a = read_arrays(path)?;
        let obs = take(
            &mut a,
            path,
            "observations",
            Some(state_dim),
            &format!("the policy expects {state_dim}-dim observations"),
        )?;
        let act = take(
            &mut a,
            path,
            "actions",
            Some(act_dim),
            &format!("the policy expects {act_dim}-dim actions"),
        )?;
        let rew = take(&mut a, path, "rewards", None, "")?;
        let steps = rew.shape[0];
        if obs.shape[0] != steps || act.shape[0] != steps {
            bail!(
                "{}: observations, actions and rewards have {}, {} and {steps} rows; they must agree",
                path.display(),
                obs.shape[0],
                act.shape[0]
            );
        }
        if steps == 0 {
            bail!("{} holds an empty trajectory", path.display());
        }
        // a dataset (several episodes) is not a trajectory: replaying it would run across
        // episode boundaries as if they were one episode
        let ends = |k: &str| {
            a.get(k).map(|v| {
                v.data
                    .iter()
                    .take(steps.saturating_sub(1))
                    .filter(|&&x| x > 0.0)
                    .count()
            })
        };
        let inner = ends("terminals").unwrap_or(0) + ends("timeouts").unwrap_or(0);
        if inner > 0 {
            bail!(
                "{} holds {} episodes (terminals/timeouts end some before its last row): it is a \
                 dataset, not one recorded episode; cut one episode out, or use `cedm eace --dataset` \
                 for every episode",
                path.display(),
                inner + 1
            );
        }
        let f = |v: Array| v.data.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
        Ok(Trajectory {
            observations: f(obs),
            actions: f(act),
            rewards: f(rew),
            steps,
        })
    }
}

/// Refuse an output path that exists (unless `force`) or whose folder cannot be written, before
/// any long work starts.
pub fn check_writable(path: &Path, force: bool) -> Result<()> {
    if path.is_dir() {
        bail!(
            "{} is a folder; give a file path (e.g. {})",
            path.display(),
            path.join("out").display()
        );
    }
    if path.exists() && !force {
        bail!(
            "{} exists; pass --force to overwrite it or choose another path",
            path.display()
        );
    }
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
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
    use super::{metadata, write_atomic};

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

    /// `metadata` reads the header alone: a file cut after it still gives its entries.
    #[test]
    fn metadata_comes_from_the_header_alone() {
        let dir = std::env::temp_dir().join(format!("cedm-meta-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let mut w = cedm_tensorfile::Writer::new();
        w.f32("rewards", &[1000], &vec![1.0; 1000])
            .meta("dataset", r#"{"env": "hopper", "level": "heldout"}"#);
        let bytes = w.to_bytes().expect("bytes");
        let whole = dir.join("whole.safetensors");
        std::fs::write(&whole, &bytes).expect("write");
        let header_len = 8 + u64::from_le_bytes(bytes[..8].try_into().expect("8")) as usize;
        let cut = dir.join("cut.safetensors");
        std::fs::write(&cut, &bytes[..header_len]).expect("write");
        for f in [&whole, &cut] {
            assert_eq!(
                metadata(f, "dataset").as_deref(),
                Some(r#"{"env": "hopper", "level": "heldout"}"#),
                "{}",
                f.display()
            );
            assert_eq!(metadata(f, "other"), None);
        }
        assert_eq!(metadata(&dir.join("absent.safetensors"), "dataset"), None);
        // a header longer than the first read (64 KiB), whole and cut inside it
        let long = "x".repeat(300_000);
        let mut w = cedm_tensorfile::Writer::new();
        w.f32("rewards", &[4], &[1.0; 4]).meta("dataset", &long);
        let bytes = w.to_bytes().expect("bytes");
        let big = dir.join("big.safetensors");
        std::fs::write(&big, &bytes).expect("write");
        assert_eq!(metadata(&big, "dataset").as_deref(), Some(long.as_str()));
        std::fs::write(&big, &bytes[..200_000]).expect("write");
        assert_eq!(metadata(&big, "dataset"), None);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
