//! Says what to do when the MuJoCo library that `make setup` installs is missing, and, with the
//! `mujoco22` feature, compiles the 2.2.2 backend's field accessors against 2.2.2's headers.
fn main() {
    let dir = std::env::var("MUJOCO_DYNAMIC_LINK_DIR").unwrap_or_default();
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    let lib = std::path::Path::new(&dir).join("libmujoco.so.3.17.0");
    if !lib.is_file() {
        println!(
            "cargo::error=MuJoCo 3.17.0 not found at {} : run `make setup`, which copies it from the \
             mujoco==3.17.0 Python wheel into .mujoco-installed-by-make-setup/lib",
            lib.display()
        );
    }
    if std::env::var_os("CARGO_FEATURE_MUJOCO22").is_some() {
        mujoco22();
    }
}

/// `src/physics/mj22_fields.c` against the headers in `MUJOCO22_INCLUDE` (default
/// `/usr/include`, where Debian's libmujoco-dev puts `mujoco/mujoco.h`).
fn mujoco22() {
    println!("cargo::rerun-if-env-changed=MUJOCO22_INCLUDE");
    println!("cargo::rerun-if-changed=src/physics/mj22_fields.c");
    let include = std::env::var("MUJOCO22_INCLUDE").unwrap_or_else(|_| "/usr/include".into());
    let header = std::path::Path::new(&include).join("mujoco/mujoco.h");
    if !header.is_file() {
        println!(
            "cargo::error=the mujoco22 feature needs MuJoCo 2.2.2's headers, and {} does not exist: \
             run `make setup MUJOCO22=1` (installs Debian's libmujoco-dev and libmujoco2.2.2), or set \
             MUJOCO22_INCLUDE to the folder holding mujoco/mujoco.h",
            header.display()
        );
        return;
    }
    println!("cargo::rerun-if-changed={}", header.display());
    cc::Build::new()
        .file("src/physics/mj22_fields.c")
        .include(&include)
        .warnings(true)
        .compile("cedm_mj22_fields");
}
