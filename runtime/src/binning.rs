//! The binning executor: a feature value (x-velocity by default) to one of `B` equal bins, the
//! target trajectory's "distribution-to-go" rows, and a running histogram of what the agent
//! achieved.
//!
//! Rules reproduced from frt03/generalized_dt (CDT), which the CEDM variants build on:
//! * edges are `np.linspace(min, max, B + 1)` as numpy 1.x makes them: float64,
//!   `edges[i] = i * ((max - min) / B) + min` and `edges[B] = max` exactly;
//! * a value is clipped to `[min, max]` in float32, then compared in float64: bin `i` takes
//!   `edges[i] <= x < edges[i+1]`, and the last bin is closed (`np.histogram`).

use crate::BINS_MAX;

/// Equal-width bins over a feature's range.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bins {
    edges: [f64; BINS_MAX + 1],
    n: usize,
    lo: f32,
    hi: f32,
}

/// Why a set of bins was refused.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum BinsError {
    /// Zero bins, or more than [`BINS_MAX`].
    #[error("{n} bins requested; use 1..={BINS_MAX}")]
    Count { n: usize },
    /// An edge is NaN or infinite.
    #[error("bin edge {index} is NaN or infinite")]
    NonFinite { index: usize },
    /// Edges are not strictly increasing (a constant feature gives an empty range).
    #[error(
        "bin edges are not strictly increasing at edge {index}; a feature that is \
         constant over the dataset cannot be binned (choose another --feature-index)"
    )]
    NotIncreasing { index: usize },
    /// The output buffer has the wrong length.
    #[error("output buffer holds {found} values, {expected} needed")]
    OutputLength { expected: usize, found: usize },
}

/// How the target's distribution-to-go rows are formed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HistMode {
    /// Bit for bit as CDT's reference builds them: row 0 is a probability vector, rows
    /// `t >= 1` are the raw counts of the features still to come (an in-place aliasing quirk of
    /// the reference that its models were trained on).
    Cdt,
    /// Every row is a probability vector: counts from step `t` on, divided by their sum.
    Normalized,
}

impl Bins {
    /// `n` equal bins from `lo` to `hi` (the dataset's feature minimum and maximum, float32).
    pub fn from_range(lo: f32, hi: f32, n: usize) -> Result<Bins, BinsError> {
        if n == 0 || n > BINS_MAX {
            return Err(BinsError::Count { n });
        }
        let (a, b) = (lo as f64, hi as f64);
        let step = (b - a) / n as f64;
        let mut edges = [0.0f64; BINS_MAX + 1];
        for (i, e) in edges.iter_mut().enumerate().take(n) {
            *e = i as f64 * step + a;
        }
        edges[n] = b;
        Bins::from_edges(&edges[..=n])
    }

    /// Bins from explicit float64 edges (as stored in a policy file), `n + 1` of them.
    pub fn from_edges(edges: &[f64]) -> Result<Bins, BinsError> {
        let n = edges.len().saturating_sub(1);
        if n == 0 || n > BINS_MAX {
            return Err(BinsError::Count { n });
        }
        if let Some(index) = edges.iter().position(|e| !e.is_finite()) {
            return Err(BinsError::NonFinite { index });
        }
        if let Some(index) = (1..edges.len()).find(|&i| edges[i] <= edges[i - 1]) {
            return Err(BinsError::NotIncreasing { index });
        }
        let mut e = [0.0f64; BINS_MAX + 1];
        e[..=n].copy_from_slice(edges);
        // The reference clips in float32 to the dataset's min and max, which are the end edges.
        Ok(Bins {
            edges: e,
            n,
            lo: edges[0] as f32,
            hi: edges[n] as f32,
        })
    }

    /// Number of bins `B`.
    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The `B + 1` edges.
    pub fn edges(&self) -> &[f64] {
        &self.edges[..=self.n]
    }

    /// Bin width `edges[1] - edges[0]`, as CDT's metric uses it.
    pub fn width(&self) -> f64 {
        self.edges[1] - self.edges[0]
    }

    /// Centre of bin `i`, `(edges[i] + edges[i+1]) / 2`.
    pub fn centre(&self, i: usize) -> f64 {
        (self.edges[i] + self.edges[i + 1]) / 2.0
    }

    /// The bin of one value. NaN is put in bin 0 (callers refuse NaN before this).
    pub fn bin_of(&self, x: f32) -> usize {
        let x = x.clamp(self.lo, self.hi) as f64;
        let edges = &self.edges[..self.n]; // left edges
        // the last left edge <= x; the closed last bin absorbs x == edges[B]
        let idx = edges.partition_point(|&e| e <= x);
        idx.saturating_sub(1)
    }

    /// Distribution-to-go rows for a target trajectory's features: `out` is `(T, B)` row-major.
    ///
    /// Row `t` describes the features of steps `t..T`; see [`HistMode`] for the two forms.
    pub fn dist_to_go(
        &self,
        features: &[f32],
        mode: HistMode,
        out: &mut [f32],
    ) -> Result<(), BinsError> {
        let (t_len, b) = (features.len(), self.n);
        if out.len() != t_len * b {
            return Err(BinsError::OutputLength {
                expected: t_len * b,
                found: out.len(),
            });
        }
        let mut counts = [0u32; BINS_MAX];
        for t in (0..t_len).rev() {
            counts[self.bin_of(features[t])] += 1;
            let remaining = (t_len - t) as f64;
            let row = &mut out[t * b..(t + 1) * b];
            let normalise = t == 0 || mode == HistMode::Normalized;
            for (o, &c) in row.iter_mut().zip(&counts[..b]) {
                *o = if normalise {
                    (c as f64 / remaining) as f32
                } else {
                    c as f32
                };
            }
        }
        Ok(())
    }
}

/// A running histogram of an achieved feature over one or many episodes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FeatureHistogram {
    bins: Bins,
    counts: [u64; BINS_MAX],
}

impl FeatureHistogram {
    pub fn new(bins: Bins) -> Self {
        FeatureHistogram {
            bins,
            counts: [0; BINS_MAX],
        }
    }

    pub fn bins(&self) -> &Bins {
        &self.bins
    }

    /// Count one value (clipped into the end bins like the reference).
    pub fn add(&mut self, x: f32) {
        self.counts[self.bins.bin_of(x)] += 1;
    }

    pub fn counts(&self) -> &[u64] {
        &self.counts[..self.bins.len()]
    }

    pub fn total(&self) -> u64 {
        self.counts().iter().sum()
    }

    pub fn clear(&mut self) {
        self.counts = [0; BINS_MAX];
    }

    /// The histogram divided by `sum + 1e-12`, as CDT normalises its rollout histogram.
    pub fn probabilities(&self, out: &mut [f64]) -> Result<(), BinsError> {
        let n = self.bins.len();
        if out.len() != n {
            return Err(BinsError::OutputLength {
                expected: n,
                found: out.len(),
            });
        }
        let sum = self.total() as f64 + 1e-12;
        for (o, &c) in out.iter_mut().zip(self.counts()) {
            *o = c as f64 / sum;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edges_follow_numpy_1x_linspace() {
        let b = Bins::from_range(-1.0, 2.0, 3).unwrap();
        assert_eq!(b.edges(), &[-1.0, 0.0, 1.0, 2.0]);
        assert_eq!(b.width(), 1.0);
        assert_eq!(b.centre(0), -0.5);
        // float32 ends widen to float64 exactly; the last edge is the max itself
        let b = Bins::from_range(0.1, 0.7, 30).unwrap();
        assert_eq!(b.edges()[0], 0.1f32 as f64);
        assert_eq!(b.edges()[30], 0.7f32 as f64);
        let step = (0.7f32 as f64 - 0.1f32 as f64) / 30.0;
        assert_eq!(b.edges()[7], 7.0 * step + 0.1f32 as f64);
    }

    #[test]
    fn half_open_bins_with_a_closed_last_bin_and_clipping() {
        let b = Bins::from_range(0.0, 3.0, 3).unwrap();
        assert_eq!(b.bin_of(0.0), 0);
        assert_eq!(b.bin_of(0.999), 0);
        assert_eq!(b.bin_of(1.0), 1); // a left edge belongs to its own bin
        assert_eq!(b.bin_of(2.0), 2);
        assert_eq!(b.bin_of(3.0), 2); // closed last bin
        assert_eq!(b.bin_of(-5.0), 0); // clipped
        assert_eq!(b.bin_of(50.0), 2);
    }

    #[test]
    fn cdt_rows_reproduce_the_reference_aliasing() {
        // the reference's own check: modality [0.1,0.5,0.9,0.5,0.2,0.7] gives row sums
        // [1, 5, 4, 3, 2, 1]
        let x = [0.1f32, 0.5, 0.9, 0.5, 0.2, 0.7];
        let b = Bins::from_range(0.1, 0.9, 4).unwrap(); // edges 0.1 0.3 0.5 0.7 0.9
        let mut rows = [0f32; 24];
        b.dist_to_go(&x, HistMode::Cdt, &mut rows).unwrap();
        let sums: heapless::Vec<f32, 6> = rows.chunks(4).map(|r| r.iter().sum()).collect();
        assert_eq!(&sums[..], &[1.0, 5.0, 4.0, 3.0, 2.0, 1.0]);
        // bins: 0.1->0, 0.5->2, 0.9->3, 0.5->2, 0.2->0, 0.7->3
        assert_eq!(&rows[0..4], &[2.0 / 6.0, 0.0, 2.0 / 6.0, 2.0 / 6.0]);
        assert_eq!(&rows[4..8], &[1.0, 0.0, 2.0, 2.0]);
        assert_eq!(&rows[20..24], &[0.0, 0.0, 0.0, 1.0]);

        b.dist_to_go(&x, HistMode::Normalized, &mut rows).unwrap();
        assert_eq!(&rows[4..8], &[0.2, 0.0, 0.4, 0.4]);
        assert!(
            rows.chunks(4)
                .all(|r| (r.iter().sum::<f32>() - 1.0).abs() < 1e-6)
        );
    }

    #[test]
    fn bad_edges_are_refused() {
        assert_eq!(
            Bins::from_range(1.0, 1.0, 30),
            Err(BinsError::NotIncreasing { index: 1 })
        );
        assert_eq!(
            Bins::from_range(0.0, 1.0, 0),
            Err(BinsError::Count { n: 0 })
        );
        assert_eq!(
            Bins::from_edges(&[0.0, f64::NAN]),
            Err(BinsError::NonFinite { index: 1 })
        );
        let b = Bins::from_range(0.0, 1.0, 2).unwrap();
        let mut out = [0f32; 3];
        assert!(b.dist_to_go(&[0.5, 0.5], HistMode::Cdt, &mut out).is_err());
    }

    #[test]
    fn running_histogram_normalises_like_cdt() {
        let mut h = FeatureHistogram::new(Bins::from_range(0.0, 2.0, 2).unwrap());
        for x in [0.1, 0.2, 1.5, 9.0] {
            h.add(x);
        }
        assert_eq!(h.counts(), &[2, 2]);
        let mut p = [0f64; 2];
        h.probabilities(&mut p).unwrap();
        assert_eq!(p, [2.0 / (4.0 + 1e-12), 2.0 / (4.0 + 1e-12)]);
    }
}
