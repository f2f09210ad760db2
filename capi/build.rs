//! Writes `include/cedm.h` from `src/lib.rs` with cbindgen.
//!
//! The header is generated here, at build time, rather than by a separate `make` target so that
//! it cannot drift from the code: any build of this crate rewrites it, and the committed copy is
//! what that build produced. Only `src/lib.rs` is parsed (no `cargo metadata` inside the build),
//! and the file is written only when its text changes, so its timestamp stays put otherwise.

use std::path::PathBuf;

fn main() {
    let dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it"));
    let src = dir.join("src/lib.rs");
    let cfg_path = dir.join("cbindgen.toml");
    let out = dir.join("include/cedm.h");
    println!("cargo::rerun-if-changed={}", src.display());
    println!("cargo::rerun-if-changed={}", cfg_path.display());

    let config = cbindgen::Config::from_file(&cfg_path).expect("capi/cbindgen.toml parses");
    let bindings = cbindgen::Builder::new()
        .with_config(config)
        .with_src(&src)
        .generate()
        .expect("cbindgen generates the header from capi/src/lib.rs");
    let mut text = Vec::new();
    bindings.write(&mut text);
    if std::fs::read(&out).ok().as_deref() != Some(text.as_slice()) {
        // a read-only checkout still builds the library; only its header copy is then stale
        if let Err(e) =
            std::fs::create_dir_all(dir.join("include")).and_then(|()| std::fs::write(&out, &text))
        {
            println!(
                "cargo::warning=could not write {}: {e}; the header there is out of date",
                out.display()
            );
        }
    }
}
