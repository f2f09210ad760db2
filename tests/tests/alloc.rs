//! Zero heap allocations per step after construction, counted by a global allocator.

use cedm_count_alloc::{Counting, allocations};
use cedm_models::{Model, StepMode};
use cedm_runtime::{Policy, SequenceModel};
use cedm_tests::Golden;

// the allocator `cedm bench` counts with (count-alloc/), so the two measure the same thing; it
// counts per thread, so the tests here run side by side without disturbing each other
#[global_allocator]
static GLOBAL: Counting = Counting;

const KINDS: [&str; 6] = [
    "dt_hopper",
    "cedt_walker2d",
    "dc_hopper",
    "cedc_walker2d",
    "dmamba_hopper",
    "cedmamba_halfcheetah",
];

#[test]
fn steps_allocate_nothing_after_construction() {
    for stem in KINDS {
        let g = Golden::load(stem, "f32");
        for mode in [StepMode::Stream, StepMode::Window] {
            let (model, (obs, act, rew)) = (&g.model, g.episode());
            let spec = model.spec();
            let (s, a) = (spec.state_dim, spec.act_dim);
            let mut policy = model.policy_with(mode);
            let mut checksum = 0.0f32;
            let before = allocations();
            for episode in 0..2 {
                policy.reset();
                for t in 0..rew.len() {
                    let r = if t == 0 { 0.0 } else { rew[t - 1] as f64 };
                    let out = policy.step(&obs[t * s..(t + 1) * s], r).expect("step");
                    checksum += out[0];
                    if episode == 0 {
                        policy.feed_action(&act[t * a..(t + 1) * a]).expect("feed");
                    }
                }
            }
            let during = allocations() - before;
            assert!(checksum.is_finite());
            assert_eq!(
                during,
                0,
                "{stem} {mode:?}: {during} heap allocations in {} steps",
                2 * rew.len()
            );
        }
    }
}

/// What one episode costs besides the shared weights, at the paper's size (K = 20, C = 128,
/// 3 layers): the policy (context ring, conditioning, last action) plus the model's scratch.
/// Issue #12 asks for under 256 KiB per kind; the figures are in docs/deploy.md.
#[test]
fn per_episode_state_fits_in_256_kib() {
    for stem in KINDS {
        let g = Golden::load(stem, "f32");
        let cfg = g.model.config();
        assert_eq!(
            (cfg.context_len, cfg.hidden_size, cfg.n_layer),
            (20, 128, 3)
        );
        for mode in [StepMode::Stream, StepMode::Window] {
            let bytes = size_of::<Policy<'_, Model>>() + g.model.scratch_with(mode).heap_bytes();
            println!("{stem} {mode:?}: {bytes} B");
            assert!(bytes < 256 * 1024, "{stem} {mode:?}: {bytes} B per episode");
        }
    }
}

/// The per-episode memory table of docs/deploy.md, computed: each golden kind's scratch, its
/// episode state (`Policy` + scratch) in each step mode, and its weights (the heap the load
/// holds, measured with the counting allocator as `cedm run` measures `weight_bytes`). The
/// figures depend on the target (struct packing, the SIMD panels a layer packs), so the table
/// holds for x86-64 and is checked only there. The text between the markers in the doc must be
/// what this writes: on a difference the test fails printing the block to paste, or, with
/// `CEDM_UPDATE_DOCS=1`, rewrites the doc itself (#29 item 14).
#[test]
fn the_memory_table_in_docs_deploy_md_is_current() {
    const BEGIN: &str = "<!-- memory table: written by tests/tests/alloc.rs";
    const END: &str = "<!-- end of the memory table -->";
    if !cfg!(target_arch = "x86_64") {
        eprintln!("skipped: docs/deploy.md's memory table holds for x86-64, not this target");
        return;
    }
    let block = memory_table();
    let doc_path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/deploy.md");
    let doc = std::fs::read_to_string(&doc_path).expect("docs/deploy.md");
    let (Some(b), Some(e)) = (doc.find(BEGIN), doc.find(END)) else {
        panic!("docs/deploy.md has no memory table markers ({BEGIN} ... {END})");
    };
    let e = e + END.len();
    if doc[b..e] == block {
        return;
    }
    if std::env::var_os("CEDM_UPDATE_DOCS").is_some() {
        let updated = format!("{}{block}{}", &doc[..b], &doc[e..]);
        std::fs::write(&doc_path, updated).expect("rewrite docs/deploy.md");
        eprintln!("rewrote the memory table of {}", doc_path.display());
        return;
    }
    panic!(
        "docs/deploy.md's memory table is stale; replace it with this (or rerun with \
         CEDM_UPDATE_DOCS=1 to rewrite it):\n\n{block}\n"
    );
}

/// The golden policies of the table: Hopper's where the golden set has one of the kind.
const TABLE: [&str; 6] = [
    "dt_hopper",
    "cedt_hopper",
    "dc_hopper",
    "cedc_walker2d",
    "dmamba_hopper",
    "cedmamba_halfcheetah",
];

/// The block [`the_memory_table_in_docs_deploy_md_is_current`] holds docs/deploy.md to.
fn memory_table() -> String {
    let policy = size_of::<Policy<'_, Model>>();
    let mut out = format!(
        "<!-- memory table: written by tests/tests/alloc.rs \
         (the_memory_table_in_docs_deploy_md_is_current) for x86-64; CEDM_UPDATE_DOCS=1 \
         rewrites it -->\n\
         The `Policy` struct is {} bytes for every kind (x86-64).\n\n\
         | kind | golden (S, A) | step mode | scratch (heap) | episode state (Policy + scratch) | weights (heap: f32 tensors and their packed panels) |\n\
         |---|---|---|---|---|---|\n",
        commas(policy)
    );
    for stem in TABLE {
        let bytes = cedm_tests::golden_bytes(&format!("{stem}.f32.policy.safetensors"));
        let before = cedm_count_alloc::live_bytes();
        let model = Model::from_bytes(&bytes).unwrap_or_else(|e| panic!("{stem}: {e}"));
        let weights =
            (cedm_count_alloc::live_bytes() - before).max(0) as usize + size_of::<Model>();
        let cfg = model.config();
        let (kind, modes): (&str, &[(StepMode, &str)]) = match cfg.arch.name() {
            "dt" => (
                "DT",
                &[
                    (StepMode::Stream, "stream (default)"),
                    (StepMode::Window, "window"),
                ],
            ),
            "cedt" => (
                "CEDT",
                &[
                    (StepMode::Stream, "stream (default)"),
                    (StepMode::Window, "window"),
                ],
            ),
            "dc" => (
                "DC",
                &[
                    (StepMode::Stream, "stream (default)"),
                    (StepMode::Window, "window"),
                ],
            ),
            "cedc" => (
                "CEDC",
                &[
                    (StepMode::Stream, "stream (default)"),
                    (StepMode::Window, "window"),
                ],
            ),
            "dmamba" => ("DMamba", &[(StepMode::Window, "window (its only mode)")]),
            _ => ("CEDMamba", &[(StepMode::Window, "window (its only mode)")]),
        };
        for (i, (mode, mode_name)) in modes.iter().enumerate() {
            let scratch = model.scratch_with(*mode).heap_bytes();
            let state = policy + scratch;
            let w = if i == 0 {
                format!("{} B", commas(weights))
            } else {
                String::new()
            };
            out += &format!(
                "| {kind} | {stem} ({}, {}) | {mode_name} | {} B | {} B ({:.1} KiB) | {w} |\n",
                cfg.state_dim,
                cfg.act_dim,
                commas(scratch),
                commas(state),
                state as f64 / 1024.0
            );
        }
    }
    out + "<!-- end of the memory table -->"
}

/// `n` with thousands separated by commas, as the docs write figures.
fn commas(n: usize) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}
