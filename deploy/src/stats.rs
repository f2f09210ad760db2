//! The statistics the reports share: mean and standard deviation over episodes, and the
//! percentiles of step latencies.

use serde::Serialize;

/// Mean and population standard deviation (numpy's `std`, ddof 0), as D4RL reports returns.
pub fn mean_std(v: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = v.clone().count().max(1) as f64;
    let m = v.clone().sum::<f64>() / n;
    let var = v.map(|x| (x - m).powi(2)).sum::<f64>() / n;
    (m, var.sqrt())
}

/// The `q` quantile (0 < q <= 1) of `sorted` (ascending), by nearest rank: the smallest value
/// with at least a fraction `q` of the samples at or below it, always one of the samples (no
/// interpolation). The one estimator of every percentile `cedm` reports (`eval`, `run`,
/// `bench`). `None` for no samples.
pub fn percentile<T: Copy>(sorted: &[T], q: f64) -> Option<T> {
    let n = sorted.len();
    let rank = (q * n as f64).ceil() as usize;
    sorted.get(rank.clamp(1, n.max(1)) - 1).copied()
}

/// What a reported p99.9 of `n` samples needs said: below 1000 samples the nearest rank is the
/// last one, so the p99.9 is the maximum.
pub fn p999_note(n: usize) -> &'static str {
    if n < 1000 {
        " (the max: under 1000 samples)"
    } else {
        ""
    }
}

/// Percentiles of a set of durations, in microseconds (all 0 for none).
#[derive(Serialize, Default, Debug, Clone, Copy, PartialEq)]
pub struct Latency {
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    pub mean_us: f64,
}

/// `us` rounded to the nanosecond: no clock here resolves finer, and durations measured as
/// f32 (eval's) widen to f64 as float noise (326.607 read as `326.60699462890625` in JSON).
fn to_ns(us: f64) -> f64 {
    (us * 1e3).round() / 1e3
}

impl Latency {
    /// From durations in microseconds (sorted here); each figure rounded to the nanosecond.
    pub fn of_us(us: &mut [f64]) -> Latency {
        if us.is_empty() {
            return Latency::default();
        }
        // summed in the order measured, before the sort
        let mean_us = us.iter().sum::<f64>() / us.len() as f64;
        us.sort_by(f64::total_cmp);
        let q = |p: f64| to_ns(percentile(us, p).unwrap_or(0.0));
        Latency {
            p50_us: q(0.5),
            p99_us: q(0.99),
            p999_us: q(0.999),
            max_us: to_ns(us[us.len() - 1]),
            mean_us: to_ns(mean_us),
        }
    }

    /// From durations in nanoseconds (sorted here).
    pub fn of_ns(ns: &mut [u64]) -> Latency {
        if ns.is_empty() {
            return Latency::default();
        }
        ns.sort_unstable();
        let q = |p: f64| percentile(ns, p).unwrap_or(0) as f64 / 1e3;
        Latency {
            p50_us: q(0.5),
            p99_us: q(0.99),
            p999_us: q(0.999),
            max_us: ns[ns.len() - 1] as f64 / 1e3,
            mean_us: ns.iter().sum::<u64>() as f64 / ns.len() as f64 / 1e3,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{Latency, mean_std, p999_note, percentile};

    /// Nearest rank: of 1..=100 the p50 is 50 and the p99 is 99 (round((n-1)q), the estimator
    /// `eval` used to have, gives 51 and 99; interpolation 50.5 and 99.01); of 1..=1000 the
    /// p99.9 is 999, not the maximum.
    #[test]
    fn percentiles_are_nearest_rank() {
        let v: Vec<u32> = (1..=100).collect();
        assert_eq!(percentile(&v, 0.5), Some(50));
        assert_eq!(percentile(&v, 0.99), Some(99));
        assert_eq!(percentile(&v, 0.01), Some(1));
        assert_eq!(percentile(&v, 1.0), Some(100));
        let w: Vec<u32> = (1..=1000).collect();
        assert_eq!(percentile(&w, 0.999), Some(999));
        assert_eq!(percentile(&[7u8], 0.5), Some(7));
        assert_eq!(percentile::<u8>(&[], 0.5), None);
        // two samples: the median is the lower one
        assert_eq!(percentile(&[1.0f64, 3.0], 0.5), Some(1.0));
    }

    /// Nanoseconds and microseconds give the same figures, and no samples give zeros.
    #[test]
    fn latency_in_either_unit() {
        let mut ns: Vec<u64> = (1..=1000).rev().map(|i| i * 1000).collect();
        let mut us: Vec<f64> = (1..=1000).map(|i| i as f64).collect();
        let (a, b) = (Latency::of_ns(&mut ns), Latency::of_us(&mut us));
        assert_eq!(a, b);
        assert_eq!(
            (a.p50_us, a.p99_us, a.p999_us, a.max_us),
            (500.0, 990.0, 999.0, 1000.0)
        );
        assert_eq!(a.mean_us, 500.5);
        assert_eq!(Latency::of_ns(&mut []), Latency::default());
    }

    /// Durations measured as f32 print as the microseconds they were, not as the f32's
    /// widened noise (#29 item 12h).
    #[test]
    fn latencies_from_f32_print_without_float_noise() {
        let mut us: Vec<f64> = [326.607f32, 12.5f32, 1000.001f32]
            .iter()
            .map(|&x| x as f64)
            .collect();
        let l = Latency::of_us(&mut us);
        let json = serde_json::to_string(&l).expect("json");
        assert!(json.contains("\"max_us\":1000.001"), "{json}");
        assert!(json.contains("\"p99_us\":1000.001"), "{json}");
        assert!(json.contains("\"p50_us\":326.607"), "{json}");
        assert!(json.contains("\"mean_us\":446.369"), "{json}");
    }

    /// The p99.9 note is said exactly where the nearest-rank p99.9 is the maximum.
    #[test]
    fn the_p999_note_is_said_where_p999_is_the_max() {
        for n in [1usize, 200, 999, 1000, 1001, 5000] {
            let v: Vec<usize> = (1..=n).collect();
            let is_max = percentile(&v, 0.999) == Some(n);
            assert_eq!(!p999_note(n).is_empty(), is_max, "{n} samples");
        }
    }

    #[test]
    fn mean_and_population_std() {
        let (m, s) = mean_std([1.0, 3.0].into_iter());
        assert_eq!((m, s), (2.0, 1.0));
    }
}
