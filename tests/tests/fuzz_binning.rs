//! Properties of the binning executor (`cedm_runtime::binning`) and the behaviour metrics
//! (`cedm_runtime::metrics`), over arbitrary inputs: finite, huge, subnormal, NaN and Inf.
//!
//! What holds, as documented in those files:
//! * `Bins::from_range` / `from_edges` never panic; they return bins whose edges are finite and
//!   strictly increasing, from `lo` to `hi` exactly, or a typed `BinsError` (a NaN or Inf edge, a
//!   range too narrow for `n` bins, zero or more than `BINS_MAX` bins).
//! * `bin_of` gives a bin in `0..B` for every `f32`: finite values are clipped to the end bins,
//!   NaN goes to bin 0 (callers refuse NaN before this), +-Inf to the end bins; the bin is the one
//!   whose edges hold the value (`edges[i] <= x < edges[i+1]`, the last bin closed), and it is
//!   monotone in `x`.
//! * `dist_to_go` rows: CDT mode row 0 sums to 1 and row `t` to the count `T - t`; normalized
//!   rows each sum to 1; a wrong output length is refused.
//! * `FeatureHistogram`: the counts sum to the values added; its probabilities sum to 1.
//! * Metrics on probability vectors: W1, TV >= 0 and 0 on equal inputs; W1 and TV symmetric, bit
//!   for bit; TV <= 1; `w * TV <= W1 <= w * (B - 1) * TV`; smoothed KL >= 0 and finite, not
//!   symmetric (`KL(p || q)` is documented), and Pinsker's `TV <= sqrt(KL / 2)` on the smoothed
//!   vectors. `normalise` sums to 1, or gives zeros for an all-zero histogram.

use cedm_runtime::metrics::{KL_EPS, kl, normalise, tv, w1};
use cedm_runtime::{Bins, FeatureHistogram, HistMode, binning::BinsError};
use cedm_tests::fuzz;
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;

const BINS_MAX: usize = 64;

/// Any f32, with the awkward ones often.
fn any_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        3 => -1e3f32..1e3,
        1 => any::<f32>(),
        1 => prop_oneof![
            Just(f32::NAN),
            Just(f32::INFINITY),
            Just(f32::NEG_INFINITY),
            Just(f32::MAX),
            Just(f32::MIN),
            Just(f32::MIN_POSITIVE),
            Just(1e-45),
            Just(-0.0),
            Just(0.0),
        ],
    ]
}

fn finite_f32() -> impl Strategy<Value = f32> {
    use proptest::num::f32::{NEGATIVE, NORMAL, POSITIVE, SUBNORMAL, ZERO};
    prop_oneof![
        3 => -1e3f32..1e3,
        1 => POSITIVE | NEGATIVE | NORMAL | SUBNORMAL | ZERO,
        1 => prop_oneof![Just(f32::MAX), Just(f32::MIN), Just(1e-45), Just(-0.0)],
    ]
}

/// Bins from a finite range (`lo < hi`, widths from one ulp to the whole f32 range).
fn bins() -> impl Strategy<Value = Bins> {
    (finite_f32(), finite_f32(), 1usize..=BINS_MAX).prop_filter_map(
        "a range that bins",
        |(a, b, n)| {
            let (lo, hi) = if a < b { (a, b) } else { (b, a) };
            Bins::from_range(lo, hi, n).ok()
        },
    )
}

/// A probability vector of `n` bins (some empty), as `normalise` makes them.
fn probs(n: usize) -> impl Strategy<Value = Vec<f64>> {
    prop::collection::vec(
        prop_oneof![Just(0u64), 0u64..1000, any::<u64>().prop_map(|v| v >> 12)],
        n,
    )
    .prop_filter_map("some mass", |c| {
        (c.iter().any(|&v| v > 0)).then(|| normalise(&c))
    })
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
}

#[test]
fn fuzz_bins_from_range() {
    fuzz::run(
        "bins_from_range",
        1,
        (any_f32(), any_f32(), 0usize..=BINS_MAX + 2),
        |(lo, hi, n)| {
            fuzz::no_panic(|| {
                match Bins::from_range(lo, hi, n) {
                    Ok(b) => {
                        prop_assert!(lo.is_finite() && hi.is_finite() && lo < hi);
                        prop_assert_eq!(b.len(), n);
                        let e = b.edges();
                        prop_assert_eq!(e.len(), n + 1);
                        prop_assert_eq!(e[0], lo as f64);
                        prop_assert_eq!(e[n], hi as f64);
                        prop_assert!(e.windows(2).all(|w| w[0] < w[1]), "{e:?}");
                        prop_assert!(b.width() > 0.0 && b.width().is_finite());
                    }
                    Err(BinsError::Count { n: m }) => {
                        prop_assert!(n == 0 || n > BINS_MAX);
                        prop_assert_eq!(m, n);
                    }
                    Err(BinsError::NonFinite { .. }) => {
                        prop_assert!(!(lo.is_finite() && hi.is_finite()))
                    }
                    // a reversed or empty range, or one too narrow for n bins in float64
                    Err(BinsError::NotIncreasing { .. }) => {
                        prop_assert!(lo.is_nan() || hi.is_nan() || lo >= hi || n > 1)
                    }
                    Err(e) => prop_assert!(false, "unexpected {e:?}"),
                }
                Ok(())
            })
        },
    );
}

#[test]
fn fuzz_bins_from_edges() {
    let edge = prop_oneof![
        4 => -1e6f64..1e6,
        1 => any::<f64>(),
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
    ];
    let sorted = prop::collection::vec(-1e6f64..1e6, 0..BINS_MAX + 3).prop_map(|mut v| {
        v.sort_by(f64::total_cmp);
        v
    });
    let edges = prop_oneof![prop::collection::vec(edge, 0..BINS_MAX + 3), sorted];
    fuzz::run("bins_from_edges", 1, edges, |edges| {
        fuzz::no_panic(|| {
            let valid = (2..=BINS_MAX + 1).contains(&edges.len())
                && edges.iter().all(|e| e.is_finite())
                && edges.windows(2).all(|w| w[0] < w[1]);
            match Bins::from_edges(&edges) {
                Ok(b) => {
                    prop_assert!(valid, "accepted {edges:?}");
                    prop_assert_eq!(b.edges(), &edges[..]);
                }
                Err(e) => {
                    prop_assert!(!valid, "refused {edges:?}: {e}");
                    prop_assert!(!e.to_string().is_empty());
                }
            }
            Ok(())
        })
    });
}

/// The bin that holds `x` by the documented rule (float32 clip, float64 compare).
fn bin_by_rule(b: &Bins, x: f32) -> usize {
    let e = b.edges();
    let n = b.len();
    if x.is_nan() {
        return 0;
    }
    let x = x.clamp(e[0] as f32, e[n] as f32) as f64;
    (0..n)
        .find(|&i| e[i] <= x && (x < e[i + 1] || i == n - 1))
        .unwrap_or(0)
}

#[test]
fn fuzz_bin_of() {
    fuzz::run("bin_of", 1, (bins(), any_f32(), any_f32()), |(b, x, y)| {
        fuzz::no_panic(|| {
            let n = b.len();
            let (bx, by) = (b.bin_of(x), b.bin_of(y));
            prop_assert!(bx < n && by < n, "bin {bx} or {by} of {n}");
            prop_assert_eq!(bx, bin_by_rule(&b, x), "x {} edges {:?}", x, b.edges());
            if x.is_nan() {
                prop_assert_eq!(bx, 0);
            }
            if x == f32::INFINITY {
                prop_assert_eq!(bx, n - 1);
            }
            if !x.is_nan() && !y.is_nan() && x <= y {
                prop_assert!(bx <= by, "not monotone: {x} -> {bx}, {y} -> {by}");
            }
            Ok(())
        })
    });
}

#[test]
fn fuzz_dist_to_go_and_histogram() {
    let features = prop::collection::vec(finite_f32(), 0..200);
    fuzz::run(
        "dist_to_go_and_histogram",
        1,
        (bins(), features, any::<bool>(), 0usize..3),
        |(b, f, normalized, wrong)| {
            fuzz::no_panic(|| {
                let (t, n) = (f.len(), b.len());
                let mode = if normalized {
                    HistMode::Normalized
                } else {
                    HistMode::Cdt
                };
                // a wrong output length is refused, not written past
                let len = match wrong {
                    1 => t * n + 1,
                    2 if t * n > 0 => t * n - 1,
                    _ => t * n,
                };
                let mut out = vec![f32::NAN; len];
                let r = b.dist_to_go(&f, mode, &mut out);
                if len != t * n {
                    prop_assert!(matches!(r, Err(BinsError::OutputLength { .. })), "{r:?}");
                    return Ok(());
                }
                prop_assert!(r.is_ok(), "{r:?}");
                prop_assert!(out.iter().all(|v| v.is_finite() && *v >= 0.0));
                for (i, row) in out.chunks(n.max(1)).enumerate().take(t) {
                    let s: f64 = row.iter().map(|&v| v as f64).sum();
                    let want = if normalized || i == 0 {
                        1.0
                    } else {
                        (t - i) as f64
                    };
                    prop_assert!(close(s, want, 1e-5), "row {i} sums to {s}, not {want}");
                }
                let mut h = FeatureHistogram::new(b);
                f.iter().for_each(|&x| h.add(x));
                prop_assert_eq!(h.total(), t as u64);
                prop_assert_eq!(h.counts().len(), n);
                for (i, &c) in h.counts().iter().enumerate() {
                    let want = f.iter().filter(|&&x| b.bin_of(x) == i).count() as u64;
                    prop_assert_eq!(c, want);
                }
                let mut p = vec![0.0; n];
                h.probabilities(&mut p)
                    .map_err(|e| TestCaseError::fail(e.to_string()))?;
                let s: f64 = p.iter().sum();
                prop_assert!(p.iter().all(|v| (0.0..=1.0).contains(v)));
                prop_assert!(
                    if t == 0 {
                        s == 0.0
                    } else {
                        close(s, 1.0, 1e-9)
                    },
                    "{s}"
                );
                prop_assert!(h.probabilities(&mut vec![0.0; n + 1]).is_err());
                Ok(())
            })
        },
    );
}

#[test]
fn fuzz_metrics() {
    let case = (1usize..=BINS_MAX).prop_flat_map(|n| (probs(n), probs(n), 1e-3f64..1e3));
    fuzz::run("metrics", 1, case, |(p, q, w)| {
        fuzz::no_panic(|| {
            let n = p.len();
            prop_assert!(close(p.iter().sum::<f64>(), 1.0, 1e-12));
            let (d_pq, d_qp) = (w1(&p, &q, w), w1(&q, &p, w));
            let (t_pq, t_qp) = (tv(&p, &q), tv(&q, &p));
            prop_assert_eq!(d_pq.to_bits(), d_qp.to_bits(), "W1 not symmetric");
            prop_assert_eq!(t_pq.to_bits(), t_qp.to_bits(), "TV not symmetric");
            prop_assert!(d_pq >= 0.0 && d_pq.is_finite());
            prop_assert!((0.0..=1.0 + 1e-12).contains(&t_pq), "TV {t_pq}");
            prop_assert_eq!(w1(&p, &p, w), 0.0);
            prop_assert_eq!(tv(&p, &p), 0.0);
            let slack = 1e-9 * w * n as f64;
            prop_assert!(w * t_pq <= d_pq + slack, "W1 {d_pq} < w TV {}", w * t_pq);
            prop_assert!(
                d_pq <= w * (n.saturating_sub(1)) as f64 * t_pq + slack,
                "W1 {d_pq} > w (B-1) TV"
            );
            let k = kl(&p, &q, KL_EPS);
            prop_assert!(k.is_finite() && k >= -1e-12, "KL {k}");
            prop_assert!(kl(&p, &p, KL_EPS).abs() <= 1e-12);
            // Pinsker on the smoothed vectors KL compares
            let smooth = |v: &[f64]| {
                let s: f64 = v.iter().map(|x| x + KL_EPS).sum();
                v.iter().map(|x| (x + KL_EPS) / s).collect::<Vec<f64>>()
            };
            let t_s = tv(&smooth(&p), &smooth(&q));
            prop_assert!(
                t_s <= (k.max(0.0) / 2.0).sqrt() + 1e-9,
                "Pinsker: TV {t_s} KL {k}"
            );
            Ok(())
        })
    });
}

#[test]
fn fuzz_normalise() {
    let counts = prop::collection::vec(
        prop_oneof![Just(0u64), any::<u64>().prop_map(|v| v >> 8)],
        0..80,
    );
    fuzz::run("normalise", 1, counts, |c| {
        fuzz::no_panic(|| {
            let p = normalise(&c);
            prop_assert_eq!(p.len(), c.len());
            prop_assert!(p.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)));
            let s: f64 = p.iter().sum();
            if c.iter().all(|&v| v == 0) {
                prop_assert_eq!(s, 0.0);
            } else {
                prop_assert!(close(s, 1.0, 1e-12), "{s}");
            }
            Ok(())
        })
    });
}

/// Non-finite inputs are documented, not refused, by `bin_of` (NaN to bin 0, +-Inf clipped);
/// `Bins` refuses them as edges.
#[test]
fn non_finite_inputs_as_documented() {
    let b = Bins::from_range(-1.0, 1.0, 4).expect("bins");
    assert_eq!(b.bin_of(f32::NAN), 0);
    assert_eq!(b.bin_of(f32::NEG_INFINITY), 0);
    assert_eq!(b.bin_of(f32::INFINITY), 3);
    assert!(matches!(
        Bins::from_range(f32::NAN, 1.0, 4),
        Err(BinsError::NonFinite { .. } | BinsError::NotIncreasing { .. })
    ));
    assert!(matches!(
        Bins::from_range(0.0, f32::INFINITY, 4),
        Err(BinsError::NonFinite { .. })
    ));
    assert!(matches!(
        Bins::from_edges(&[0.0, f64::INFINITY]),
        Err(BinsError::NonFinite { index: 1 })
    ));
}
