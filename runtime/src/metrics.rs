//! The paper's behaviour metrics between a rollout's feature histogram `p` and a target's `q`
//! (both over the same bins, each summing to 1), and its Expected Agent Calibration Error.
//!
//! * W1 on bin centres, as CDT computes it: `w * sum_{k<B-1} |sum_{i<=k} (p_i - q_i)|`, equal to
//!   `scipy.stats.wasserstein_distance(c, c, p, q)` for bin centres `c` and width `w`.
//! * TV: `0.5 * sum |p_i - q_i|`.
//! * KL: the paper gives neither direction nor smoothing. Here `KL(p || q)` (rollout against
//!   target), natural log, with [`KL_EPS`] added to every bin of both before renormalising.
//! * EACE (appendix D.1): per step, error `e = |a_pred - a_gt|_2`, confidence `exp(-alpha e^2)`,
//!   accuracy `e < delta`; `M` equal confidence bins over [0, 1] (the last closed);
//!   `sum_k |B_k| / N * |mean confidence_k - accuracy_k|`.
//!
//! Needs `std` (for `ln`/`exp`); the step path never calls it.

/// Smoothing added to every bin before KL.
pub const KL_EPS: f64 = 1e-6;

/// Counts divided by their sum (all zeros stay zeros).
pub fn normalise(counts: &[u64]) -> Vec<f64> {
    let sum: u64 = counts.iter().sum();
    counts
        .iter()
        .map(|&c| if sum == 0 { 0.0 } else { c as f64 / sum as f64 })
        .collect()
}

/// Wasserstein-1 between two histograms on equal bins of width `width`.
pub fn w1(p: &[f64], q: &[f64], width: f64) -> f64 {
    assert_eq!(p.len(), q.len(), "histograms over different bins");
    let mut cum = 0.0;
    let mut total = 0.0;
    for (a, b) in p.iter().zip(q).take(p.len().saturating_sub(1)) {
        cum += a - b;
        total += cum.abs();
    }
    width * total
}

/// Total variation distance.
pub fn tv(p: &[f64], q: &[f64]) -> f64 {
    assert_eq!(p.len(), q.len(), "histograms over different bins");
    0.5 * p.iter().zip(q).map(|(a, b)| (a - b).abs()).sum::<f64>()
}

/// `KL(p || q)` with `eps` added to every bin of both, then each renormalised.
pub fn kl(p: &[f64], q: &[f64], eps: f64) -> f64 {
    assert_eq!(p.len(), q.len(), "histograms over different bins");
    let sp: f64 = p.iter().map(|v| v + eps).sum();
    let sq: f64 = q.iter().map(|v| v + eps).sum();
    p.iter()
        .zip(q)
        .map(|(a, b)| {
            let (a, b) = ((a + eps) / sp, (b + eps) / sq);
            a * (a / b).ln()
        })
        .sum()
}

/// The three distances of one rollout against one target.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Distances {
    pub w1: f64,
    pub kl: f64,
    pub tv: f64,
}

impl Distances {
    pub fn between(p: &[f64], q: &[f64], width: f64) -> Self {
        Distances {
            w1: w1(p, q, width),
            kl: kl(p, q, KL_EPS),
            tv: tv(p, q),
        }
    }
}

/// EACE's constants (the paper: alpha 10, delta 0.1, 10 confidence bins).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EaceParams {
    pub alpha: f64,
    pub delta: f64,
    pub bins: usize,
}

impl Default for EaceParams {
    fn default() -> Self {
        EaceParams {
            alpha: 10.0,
            delta: 0.1,
            bins: 10,
        }
    }
}

/// Expected Agent Calibration Error, accumulated one step at a time.
#[derive(Clone, Debug)]
pub struct Eace {
    params: EaceParams,
    count: Vec<u64>,
    conf: Vec<f64>,
    acc: Vec<f64>,
    errors: f64,
}

impl Eace {
    pub fn new(params: EaceParams) -> Self {
        let m = params.bins.max(1);
        Eace {
            params,
            count: vec![0; m],
            conf: vec![0.0; m],
            acc: vec![0.0; m],
            errors: 0.0,
        }
    }

    /// Add one step: the predicted and the reference action.
    pub fn add(&mut self, predicted: &[f32], reference: &[f32]) {
        let e2: f64 = predicted
            .iter()
            .zip(reference)
            .map(|(a, b)| (*a as f64 - *b as f64).powi(2))
            .sum();
        let e = e2.sqrt();
        let confidence = (-self.params.alpha * e2).exp();
        let m = self.count.len();
        let k = ((confidence * m as f64) as usize).min(m - 1);
        self.count[k] += 1;
        self.conf[k] += confidence;
        self.acc[k] += if e < self.params.delta { 1.0 } else { 0.0 };
        self.errors += e;
    }

    /// Steps added.
    pub fn steps(&self) -> u64 {
        self.count.iter().sum()
    }

    /// The mean action error `|a_pred - a_gt|_2`.
    pub fn mean_error(&self) -> f64 {
        self.errors / self.steps().max(1) as f64
    }

    /// EACE over every step added (0 with no step).
    pub fn value(&self) -> f64 {
        let n = self.steps();
        if n == 0 {
            return 0.0;
        }
        self.count
            .iter()
            .zip(self.conf.iter().zip(&self.acc))
            .filter(|(c, _)| **c > 0)
            .map(|(&c, (conf, acc))| c as f64 / n as f64 * (conf / c as f64 - acc / c as f64).abs())
            .sum()
    }

    /// Per confidence bin: steps, mean confidence, accuracy (for a reliability diagram).
    pub fn bins(&self) -> Vec<(u64, f64, f64)> {
        self.count
            .iter()
            .zip(self.conf.iter().zip(&self.acc))
            .map(|(&c, (conf, acc))| {
                let d = c.max(1) as f64;
                (c, conf / d, acc / d)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn w1_moves_mass_by_bin_widths() {
        // all mass one bin over: W1 = one width; three bins over: three widths
        assert_eq!(w1(&[1.0, 0.0, 0.0, 0.0], &[0.0, 1.0, 0.0, 0.0], 0.5), 0.5);
        assert_eq!(w1(&[1.0, 0.0, 0.0, 0.0], &[0.0, 0.0, 0.0, 1.0], 0.5), 1.5);
        // half the mass moved two bins: 0.5 * 2 widths
        assert!((w1(&[0.5, 0.0, 0.5], &[0.0, 0.0, 1.0], 2.0) - 2.0).abs() < 1e-15);
        assert_eq!(w1(&[0.2, 0.3, 0.5], &[0.2, 0.3, 0.5], 1.0), 0.0);
    }

    #[test]
    fn tv_and_kl_by_hand() {
        assert!((tv(&[0.5, 0.5, 0.0], &[0.0, 0.5, 0.5]) - 0.5).abs() < 1e-15);
        // KL(p||q) for p = (0.5, 0.5), q = (0.25, 0.75): 0.5 ln 2 + 0.5 ln(2/3)
        let want = 0.5 * 2f64.ln() + 0.5 * (0.5f64 / 0.75).ln();
        assert!((kl(&[0.5, 0.5], &[0.25, 0.75], 0.0) - want).abs() < 1e-15);
        assert!(kl(&[0.3, 0.7], &[0.3, 0.7], KL_EPS).abs() < 1e-15);
        // an empty target bin: finite thanks to eps, and large
        let k = kl(&[0.5, 0.5], &[1.0, 0.0], KL_EPS);
        assert!(k.is_finite() && k > 5.0, "{k}");
    }

    /// The smoothing is 1e-6, by value (docs/training.md and the zoo's cards say so): the KL
    /// of two disjoint one-bin histograms depends on it alone, about 13.8 nats at 1e-6 (20.7
    /// at 1e-9).
    #[test]
    fn kl_smoothing_is_one_in_a_million() {
        let e = 1e-6f64;
        let (big, small): (f64, f64) = ((1.0 + e) / (1.0 + 2.0 * e), e / (1.0 + 2.0 * e));
        let want = big * (big / small).ln() + small * (small / big).ln();
        let d = Distances::between(&[1.0, 0.0], &[0.0, 1.0], 1.0);
        assert!((d.kl - want).abs() < 1e-9, "{} vs {want}", d.kl);
        assert!((13.8..13.9).contains(&want));
    }

    #[test]
    fn eace_by_hand() {
        let mut e = Eace::new(EaceParams::default());
        // error 0: confidence 1 (last bin, closed), accurate -> contributes 0
        e.add(&[0.0, 0.0], &[0.0, 0.0]);
        // error 0.3: confidence exp(-0.9) = 0.4066 (bin 4), inaccurate
        e.add(&[0.3, 0.0], &[0.0, 0.0]);
        let conf = |a: f32| (-10.0 * (a as f64).powi(2)).exp(); // actions are f32
        let c = conf(0.3);
        assert!((e.value() - 0.5 * c).abs() < 1e-12, "{}", e.value());
        assert_eq!(e.bins()[4].0, 1);
        assert_eq!(e.bins()[9].0, 1);
        // error 0.05 < delta: confidence exp(-0.025) = 0.975 (bin 9), accurate
        e.add(&[0.05, 0.0], &[0.0, 0.0]);
        let c9 = (1.0 + conf(0.05)) / 2.0;
        let want = (1.0 / 3.0) * c + (2.0 / 3.0) * (c9 - 1.0).abs();
        assert!((e.value() - want).abs() < 1e-12);
    }
}
