//! The bf16 products (`cpu::Path::Avx512Bf16` on x86-64, `cpu::Path::NeonBf16` on aarch64,
//! chosen only on request) against PyTorch:
//! a bf16-stored policy whose activations are rounded to bf16 as well. Its own test binary,
//! because the kernel path is process-wide and the other parity tests run the default one.

use cedm_models::cpu::{self, Path};
use cedm_runtime::{Feed, SequenceModel};
use cedm_tests::{Golden, half_stems};

/// Golden stems with their bounds: about three times the difference measured on a Sapphire
/// Rapids Xeon (2026-12-14; 1.2e-2 to 2.3e-2 over both feeds, against 8.4e-3 to 1.9e-2 for
/// bf16 storage with f32 products in tests/tests/parity.rs).
const KINDS: &[(&str, f32)] = &[
    ("dt_hopper", 7e-2),
    ("cedt_hopper", 4e-2),
    ("dt_halfcheetah", 5e-2),
    ("cedt_walker2d", 5e-2),
    ("cedt_hopper_normalized", 4e-2),
    ("dc_hopper", 6e-2),
    ("cedc_walker2d", 4e-2),
    ("dmamba_hopper", 6e-2),
    ("cedmamba_halfcheetah", 6e-2),
];

#[test]
fn bf16_products_stay_within_measured_tolerance() {
    let Some(path) = Path::ALL
        .into_iter()
        .find(|p| p.has_bf16_products() && p.is_available())
    else {
        eprintln!("skipped: this CPU has no AVX512-BF16 and no NEON bf16");
        return;
    };
    // a model loaded before the path is chosen keeps the f32 products, bit for bit
    let before = Golden::load("dt_hopper", "bf16");
    cpu::set_path(path.f32_products()).expect("available");
    let default = before.against_torch(Feed::Own);
    cpu::set_path(path).expect("available");
    assert_eq!(before.model.kernels(), path.f32_products());
    assert_eq!(before.against_torch(Feed::Own), default);
    // f32- and f16-stored weights loaded on the bf16 path keep the f32 products, bit for bit:
    // only bf16-stored layers get bf16 pairs (a load that chose them by the path alone rounded
    // these weights to bf16 and passed every other test)
    for (stem, dtype) in [
        ("dt_hopper", "f32"),
        ("dmamba_hopper", "f16"),
        ("dc_hopper", "f32"),
    ] {
        cpu::set_path(path.f32_products()).expect("available");
        let want = Golden::load(stem, dtype).against_torch(Feed::Own);
        cpu::set_path(path).expect("available");
        let g = Golden::load(stem, dtype);
        assert_eq!(g.model.kernels(), path.f32_products(), "{stem} {dtype}");
        assert_eq!(g.against_torch(Feed::Own), want, "{stem} {dtype}");
    }
    for &(stem, tol) in half_stems(KINDS) {
        let g = Golden::load(stem, "bf16");
        assert_eq!(g.model.kernels(), path, "{stem}");
        let a = g.model.spec().act_dim;
        for feed in [Feed::Recorded, Feed::Own] {
            let (worst, i, x, y) = g.against_torch(feed);
            println!(
                "{stem} {} products {feed:?}: max |rust - torch| = {worst:.3e}",
                path.name()
            );
            assert!(
                worst <= tol,
                "{stem} {feed:?}: step {} dim {}: rust {x} torch {y} (diff {worst:e} > {tol:e})",
                i / a,
                i % a
            );
        }
    }
}
