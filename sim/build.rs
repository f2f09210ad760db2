//! Says what to do when the MuJoCo library that `make setup` installs is missing.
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
}
