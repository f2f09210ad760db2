//! MuJoCo 2.2.2, opened at run time (cargo feature `mujoco22`).
//!
//! Both MuJoCo libraries export the same names (`mj_step`, ...), so 2.2.2 is not linked: it is
//! opened with `dlopen(RTLD_NOW | RTLD_LOCAL | RTLD_DEEPBIND)` through libloading, and its
//! functions are looked up by name. `RTLD_DEEPBIND` is what makes this work with 3.17 linked into
//! the same binary (as mujoco-rs links it): without it, 2.2.2's own internal calls to its exported
//! functions bind to 3.17's definitions, which come first in the global scope, and its first
//! `mj_step` crashes. The struct layouts differ between 2.2 and 3.x, so `mjModel` and `mjData`
//! are only ever read through `mj22_fields.c`, compiled against 2.2.2's own headers by
//! `sim/build.rs`; this file declares the functions it calls with the signatures of
//! `/usr/include/mujoco/mujoco.h` (2.2.2), and nothing else of MuJoCo's.
#![allow(unsafe_code)]

use std::ffi::{CStr, c_char, c_int, c_void};
use std::sync::{Mutex, OnceLock};

use libloading::os::unix::{Library, Symbol};

use super::{Mujoco, Physics};
use crate::env::SimError;
use crate::warnings::{WARNING_KINDS, WarningCounts};

/// Where Debian's `libmujoco2.2.2` puts the library; `CEDM_MUJOCO22_LIB` overrides it.
pub(crate) const DEFAULT_LIB: &str = "/usr/lib/x86_64-linux-gnu/libmujoco.so.2.2.2";

// the accessors of mj22_fields.c (fields only: none of them calls MuJoCo)
unsafe extern "C" {
    fn cedm22_header_version() -> c_int;
    fn cedm22_sizeof_vfs() -> usize;
    fn cedm22_vfs_filedata(vfs: *mut c_void, i: c_int) -> *mut c_void;
    fn cedm22_vfs_filesize(vfs: *const c_void, i: c_int) -> c_int;
    fn cedm22_nq(m: *const c_void) -> c_int;
    fn cedm22_nv(m: *const c_void) -> c_int;
    fn cedm22_nu(m: *const c_void) -> c_int;
    fn cedm22_nbody(m: *const c_void) -> c_int;
    fn cedm22_timestep(m: *const c_void) -> f64;
    fn cedm22_body_mass(m: *mut c_void) -> *mut f64;
    fn cedm22_dof_M0(m: *mut c_void) -> *mut f64;
    #[cfg(test)]
    fn cedm22_qpos0(m: *mut c_void) -> *mut f64;
    fn cedm22_set_stat(m: *mut c_void, meanmass: f64, meaninertia: f64);
    #[cfg(test)]
    fn cedm22_stat_meanmass(m: *const c_void) -> f64;
    #[cfg(test)]
    fn cedm22_stat_meaninertia(m: *const c_void) -> f64;
    fn cedm22_qpos(d: *mut c_void) -> *mut f64;
    fn cedm22_qvel(d: *mut c_void) -> *mut f64;
    fn cedm22_ctrl(d: *mut c_void) -> *mut f64;
    fn cedm22_warning_counts(d: *const c_void, out: *mut i64);
}

type ModelFn = unsafe extern "C" fn(*const c_void, *mut c_void);

/// The functions of libmujoco.so.2.2.2 the tasks call, looked up once per process.
struct Api {
    version: unsafe extern "C" fn() -> c_int,
    default_vfs: unsafe extern "C" fn(*mut c_void),
    make_empty_file_vfs: unsafe extern "C" fn(*mut c_void, *const c_char, c_int) -> c_int,
    find_file_vfs: unsafe extern "C" fn(*const c_void, *const c_char) -> c_int,
    delete_vfs: unsafe extern "C" fn(*mut c_void),
    load_xml: unsafe extern "C" fn(*const c_char, *const c_void, *mut c_char, c_int) -> *mut c_void,
    make_data: unsafe extern "C" fn(*const c_void) -> *mut c_void,
    delete_model: unsafe extern "C" fn(*mut c_void),
    delete_data: unsafe extern "C" fn(*mut c_void),
    reset_data: ModelFn,
    forward: ModelFn,
    step: ModelFn,
    rne_post_constraint: ModelFn,
    set_const: unsafe extern "C" fn(*mut c_void, *mut c_void),
    set_totalmass: unsafe extern "C" fn(*mut c_void, f64),
    /// kept open for the process's life: the function pointers above point into it
    _lib: Library,
}

impl std::fmt::Debug for Api {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("libmujoco.so.2.2.2")
    }
}

/// The library's path: `CEDM_MUJOCO22_LIB`, or Debian's.
pub(crate) fn library_path() -> String {
    std::env::var("CEDM_MUJOCO22_LIB").unwrap_or_else(|_| DEFAULT_LIB.to_string())
}

fn api() -> Result<&'static Api, SimError> {
    static API: OnceLock<Result<Api, SimError>> = OnceLock::new();
    API.get_or_init(|| Api::open(&library_path()))
        .as_ref()
        .map_err(Clone::clone)
}

impl Api {
    fn open(path: &str) -> Result<Api, SimError> {
        let fail = |message: String| SimError::MujocoLoad {
            path: path.to_string(),
            message,
        };
        // SAFETY: opening runs the library's initialisers, which for MuJoCo only set up its
        // defaults; RTLD_DEEPBIND keeps its symbols its own (see the module's header)
        let lib = unsafe {
            Library::open(
                Some(path),
                libc::RTLD_NOW | libc::RTLD_LOCAL | libc::RTLD_DEEPBIND,
            )
        }
        .map_err(|e| fail(e.to_string()))?;
        macro_rules! get {
            ($name:literal) => {{
                // SAFETY: the type is the function's in mujoco.h 2.2.2, written at its use
                let s: Symbol<_> = unsafe { lib.get(concat!($name, "\0").as_bytes()) }
                    .map_err(|e| fail(format!("no function {}: {e}", $name)))?;
                *s
            }};
        }
        let api = Api {
            version: get!("mj_version"),
            default_vfs: get!("mj_defaultVFS"),
            make_empty_file_vfs: get!("mj_makeEmptyFileVFS"),
            find_file_vfs: get!("mj_findFileVFS"),
            delete_vfs: get!("mj_deleteVFS"),
            load_xml: get!("mj_loadXML"),
            make_data: get!("mj_makeData"),
            delete_model: get!("mj_deleteModel"),
            delete_data: get!("mj_deleteData"),
            reset_data: get!("mj_resetData"),
            forward: get!("mj_forward"),
            step: get!("mj_step"),
            rne_post_constraint: get!("mj_rnePostConstraint"),
            set_const: get!("mj_setConst"),
            set_totalmass: get!("mj_setTotalmass"),
            _lib: lib,
        };
        // SAFETY: mj_version reads a constant
        let found = unsafe { (api.version)() };
        // SAFETY: a constant of mj22_fields.c
        let headers = unsafe { cedm22_header_version() };
        if found != headers {
            return Err(fail(format!(
                "the library reports version {found}, and this cedm was built against the headers of {headers} \
                 (the struct layouts differ between versions)"
            )));
        }
        Ok(api)
    }

    /// `mj_loadXML` of `xml`, from a virtual file: the MJCF never touches the disk.
    fn load(&self, xml: &str) -> Result<*mut c_void, SimError> {
        // MuJoCo 2.2's XML parser keeps global state; one compile at a time
        static COMPILER: Mutex<()> = Mutex::new(());
        let _one = COMPILER.lock().unwrap_or_else(|e| e.into_inner());
        let mjcf = |message: String| SimError::Mjcf {
            message: format!("MuJoCo 2.2.2: {message}"),
        };
        let size = c_int::try_from(xml.len()).map_err(|_| mjcf("the MJCF is over 2 GiB".into()))?;
        let name = c"task.xml";
        // SAFETY: mjVFS is a plain struct of sizeof_vfs bytes (8-aligned here); mj_defaultVFS
        // initialises it, mj_makeEmptyFileVFS allocates `size` bytes for the file, which are
        // filled below, and mj_deleteVFS frees them after the compile
        unsafe {
            let mut vfs = vec![0u64; cedm22_sizeof_vfs().div_ceil(8)];
            let v = vfs.as_mut_ptr().cast::<c_void>();
            (self.default_vfs)(v);
            if (self.make_empty_file_vfs)(v, name.as_ptr(), size) != 0 {
                return Err(mjcf("mj_makeEmptyFileVFS refused the file".into()));
            }
            let i = (self.find_file_vfs)(v, name.as_ptr());
            if i < 0 || cedm22_vfs_filesize(v, i) != size {
                (self.delete_vfs)(v);
                return Err(mjcf("the virtual file was not made".into()));
            }
            std::ptr::copy_nonoverlapping(
                xml.as_ptr(),
                cedm22_vfs_filedata(v, i).cast::<u8>(),
                xml.len(),
            );
            let mut err = [0 as c_char; 1000];
            let m = (self.load_xml)(name.as_ptr(), v, err.as_mut_ptr(), err.len() as c_int);
            (self.delete_vfs)(v);
            if m.is_null() {
                let text = CStr::from_ptr(err.as_ptr()).to_string_lossy().into_owned();
                return Err(mjcf(text));
            }
            Ok(m)
        }
    }
}

/// A compiled 2.2.2 model and its data, both owned by this value alone.
#[derive(Debug)]
pub(crate) struct Mj22 {
    api: &'static Api,
    model: *mut c_void,
    data: *mut c_void,
    qpos: *mut f64,
    qvel: *mut f64,
    ctrl: *mut f64,
    nq: usize,
    nv: usize,
    nu: usize,
    timestep: f64,
}

// SAFETY: the model and data are allocated for this value and reached only through it; MuJoCo
// keeps no thread-local state for a model or its data
unsafe impl Send for Mj22 {}

impl Mj22 {
    /// Compile `mjcf` on 2.2.2 and scale it to `total_mass` where given, as the 3.17 backend does.
    pub(crate) fn new(mjcf: &str, total_mass: Option<f64>) -> Result<Mj22, SimError> {
        let api = api()?;
        let model = api.load(mjcf)?;
        // SAFETY: `model` is a valid mjModel from mj_loadXML; the accessors read its fields;
        // mj_makeData allocates its data, which Drop frees with the model
        unsafe {
            if let Some(total) = total_mass {
                set_total_mass(api, model, total);
            }
            let data = (api.make_data)(model);
            if data.is_null() {
                (api.delete_model)(model);
                return Err(SimError::Mjcf {
                    message: "MuJoCo 2.2.2: mj_makeData could not allocate the data".into(),
                });
            }
            let (nq, nv, nu) = (cedm22_nq(model), cedm22_nv(model), cedm22_nu(model));
            Ok(Mj22 {
                api,
                model,
                data,
                qpos: cedm22_qpos(data),
                qvel: cedm22_qvel(data),
                ctrl: cedm22_ctrl(data),
                nq: nq as usize,
                nv: nv as usize,
                nu: nu as usize,
                timestep: cedm22_timestep(model),
            })
        }
    }

    /// The compiled constants the tests compare between the backends: `body_mass`, `dof_M0`,
    /// `qpos0`, `stat.meanmass`, `stat.meaninertia`.
    #[cfg(test)]
    pub(crate) fn constants(&self) -> (Vec<f64>, Vec<f64>, Vec<f64>, f64, f64) {
        // SAFETY: the arrays have nbody, nv and nq entries
        unsafe {
            let nbody = cedm22_nbody(self.model) as usize;
            (
                std::slice::from_raw_parts(cedm22_body_mass(self.model), nbody).to_vec(),
                std::slice::from_raw_parts(cedm22_dof_M0(self.model), self.nv).to_vec(),
                std::slice::from_raw_parts(cedm22_qpos0(self.model), self.nq).to_vec(),
                cedm22_stat_meanmass(self.model),
                cedm22_stat_meaninertia(self.model),
            )
        }
    }
}

/// The 3.17 backend's `set_total_mass`, on 2.2.2: `mj_setTotalmass`, `mj_setConst` in a scratch
/// `mjData`, then the statistics as the compiler computes them.
///
/// # Safety
/// `model` is a valid 2.2.2 mjModel.
unsafe fn set_total_mass(api: &Api, model: *mut c_void, total: f64) {
    // SAFETY: the caller's; the scratch data is freed before returning
    unsafe {
        (api.set_totalmass)(model, total);
        let scratch = (api.make_data)(model);
        (api.set_const)(model, scratch);
        (api.delete_data)(scratch);
        let nbody = cedm22_nbody(model) as usize;
        let mass = std::slice::from_raw_parts(cedm22_body_mass(model), nbody);
        let m0 = std::slice::from_raw_parts(cedm22_dof_M0(model), cedm22_nv(model) as usize);
        let (meanmass, meaninertia) = super::mean_stats(mass, m0);
        cedm22_set_stat(model, meanmass, meaninertia);
    }
}

impl Drop for Mj22 {
    fn drop(&mut self) {
        let api = self.api;
        // SAFETY: both were allocated by this library for this value and are freed once
        unsafe {
            (api.delete_data)(self.data);
            (api.delete_model)(self.model);
        }
    }
}

impl Physics for Mj22 {
    fn library(&self) -> Mujoco {
        Mujoco::V22
    }

    fn dims(&self) -> (usize, usize, usize) {
        (self.nq, self.nv, self.nu)
    }

    fn timestep(&self) -> f64 {
        self.timestep
    }

    fn reset(&mut self) {
        // SAFETY: model and data are valid and this value's alone (&mut self)
        unsafe { (self.api.reset_data)(self.model, self.data) }
    }

    fn forward(&mut self) {
        // SAFETY: as in reset
        unsafe { (self.api.forward)(self.model, self.data) }
    }

    fn step(&mut self) {
        // SAFETY: as in reset
        unsafe { (self.api.step)(self.model, self.data) }
    }

    fn rne_post_constraint(&mut self) {
        // SAFETY: as in reset
        unsafe { (self.api.rne_post_constraint)(self.model, self.data) }
    }

    fn qpos(&self) -> &[f64] {
        // SAFETY: mjData's qpos has nq entries for the data's life, which borrows self
        unsafe { std::slice::from_raw_parts(self.qpos, self.nq) }
    }

    fn qvel(&self) -> &[f64] {
        // SAFETY: as qpos, nv entries
        unsafe { std::slice::from_raw_parts(self.qvel, self.nv) }
    }

    fn qpos_mut(&mut self) -> &mut [f64] {
        // SAFETY: as qpos; &mut self makes it the only reference
        unsafe { std::slice::from_raw_parts_mut(self.qpos, self.nq) }
    }

    fn qvel_mut(&mut self) -> &mut [f64] {
        // SAFETY: as qpos_mut, nv entries
        unsafe { std::slice::from_raw_parts_mut(self.qvel, self.nv) }
    }

    fn ctrl_mut(&mut self) -> &mut [f64] {
        // SAFETY: as qpos_mut, nu entries
        unsafe { std::slice::from_raw_parts_mut(self.ctrl, self.nu) }
    }

    fn warning_counts(&self) -> WarningCounts {
        let mut raw = [0i64; WARNING_KINDS];
        // SAFETY: reads the data's warning counters into the WARNING_KINDS entries of `raw`
        unsafe { cedm22_warning_counts(self.data, raw.as_mut_ptr()) };
        raw.map(|n| n.max(0) as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::mj317;
    use crate::{Locomotion, Task};

    /// The tests need the library at run time; without it they say so and pass.
    fn have_library() -> bool {
        match api() {
            Ok(_) => true,
            Err(e) => {
                eprintln!("skipped: {e}");
                false
            }
        }
    }

    #[test]
    fn the_headers_and_the_library_are_2_2_2() {
        // SAFETY: a constant of mj22_fields.c
        assert_eq!(unsafe { cedm22_header_version() }, 222);
        if have_library() {
            // SAFETY: mj_version reads a constant
            assert_eq!(unsafe { (api().expect("api").version)() }, 222);
        }
    }

    #[test]
    fn every_task_compiles_on_2_2_2_with_the_dims_and_timestep_of_3_17() {
        if !have_library() {
            return;
        }
        for task in Task::ALL {
            let on22 = Mj22::new(task.mjcf(), task.total_mass()).expect("2.2.2 compiles the MJCF");
            let on317 = mj317::Mj317::new(Locomotion::compile(task).expect("3.17"));
            assert_eq!(on22.dims(), on317.dims(), "{task:?}");
            assert_eq!(on22.timestep(), on317.timestep(), "{task:?}");
            assert_eq!(on22.qpos().len(), on22.dims().0);
        }
    }

    /// HalfCheetah's `settotalmass`, done after compiling (as on 3.17, where the attribute is
    /// gone), gives bit for bit the model 2.2.2's own compiler makes from Gymnasium's
    /// `<compiler settotalmass="14">`: masses, `dof_M0`, `qpos0` and the statistics.
    #[test]
    fn total_mass_after_compiling_equals_2_2_2_compiling_settotalmass() {
        if !have_library() {
            return;
        }
        let task = Task::HalfCheetah;
        let ours = Mj22::new(task.mjcf(), task.total_mass())
            .expect("ours")
            .constants();
        let gym_xml = task.mjcf().replace(
            r#"<compiler angle="radian" inertiafromgeom="true"/>"#,
            r#"<compiler angle="radian" inertiafromgeom="true" settotalmass="14"/>"#,
        );
        assert_ne!(gym_xml, task.mjcf(), "the compiler line moved");
        let gym = Mj22::new(&gym_xml, None).expect("gym's").constants();
        assert_eq!(ours.0, gym.0, "body_mass");
        assert_eq!(ours.1, gym.1, "dof_M0");
        assert_eq!(ours.2, gym.2, "qpos0");
        assert_eq!(
            (ours.3, ours.4),
            (gym.3, gym.4),
            "stat.meanmass, stat.meaninertia"
        );
        let total: f64 = ours.0.iter().sum();
        assert!((total - 14.0).abs() < 1e-12, "total mass {total}");
    }
}
