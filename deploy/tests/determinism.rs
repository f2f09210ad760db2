//! Across processes: the same seed gives byte-identical `cedm rollout --json` output for every
//! kind and byte-identical `cedm datagen` datasets (issue #10). The in-process, bit-for-bit
//! comparison of every action is tests/tests/determinism.rs.

use std::path::PathBuf;

use cedm_tests::golden_dir;

fn cedm(args: &[&str]) -> String {
    let (ok, out, err) = cedm_tests::run(env!("CARGO_BIN_EXE_cedm"), args);
    assert!(ok, "cedm {}: {err}", args.join(" "));
    out
}

#[test]
fn rollouts_print_the_same_bytes_for_the_same_seed() {
    for stem in [
        "dt_hopper",
        "cedt_hopper",
        "dc_hopper",
        "cedc_walker2d",
        "dmamba_hopper",
        "cedmamba_halfcheetah",
    ] {
        let p = golden_dir()
            .join(format!("{stem}.f32.policy.safetensors"))
            .display()
            .to_string();
        let args = [
            "rollout",
            "--policy",
            &p,
            "--episodes",
            "2",
            "--seed",
            "21",
            "--json",
        ];
        let (a, b) = (cedm(&args), cedm(&args));
        assert!(a.len() > 20, "{stem}: {}", a);
        assert!(a == b, "{stem}: two runs differ:\n{}\n{}", a, b);
    }
}

#[test]
fn datagen_writes_the_same_bytes_for_the_same_seed() {
    let dir: PathBuf =
        std::env::temp_dir().join(format!("cedm-determinism-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let make = |name: &str, seed: &str| {
        let out = dir.join(name);
        let (o, c) = (
            out.display().to_string(),
            dir.join("ars").display().to_string(),
        );
        cedm(&[
            "datagen",
            "--env",
            "hopper",
            "--level",
            "random",
            "--transitions",
            "3000",
            "--seed",
            seed,
            "--cache",
            &c,
            "--out",
            &o,
        ]);
        std::fs::read(&out).expect("dataset")
    };
    let (a, b) = (make("a.safetensors", "4"), make("b.safetensors", "4"));
    assert!(a.len() > 10_000);
    assert!(a == b, "two datasets of seed 4 differ");
    assert!(a != make("c.safetensors", "5"), "the seed is ignored");
    let _ = std::fs::remove_dir_all(&dir);
}
