//! D4RL-normalised score on the 0-100 scale, with the reference scores of `d4rl/infos.py`
//! (the v2 entries copy v0's).

/// `(random, expert)` returns D4RL normalises with.
pub fn reference_scores(env: &str) -> Option<(f64, f64)> {
    match env {
        "halfcheetah" => Some((-280.178953, 12135.0)),
        "hopper" => Some((-20.272305, 3234.3)),
        "walker2d" => Some((1.629008, 4592.3)),
        _ => None,
    }
}

/// `100 * (return - random) / (expert - random)`.
pub fn normalized_score(env: &str, episode_return: f64) -> Option<f64> {
    reference_scores(env).map(|(lo, hi)| 100.0 * (episode_return - lo) / (hi - lo))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_points_map_to_0_and_100() {
        for env in ["halfcheetah", "hopper", "walker2d"] {
            let (lo, hi) = reference_scores(env).unwrap();
            assert_eq!(normalized_score(env, lo), Some(0.0));
            assert!((normalized_score(env, hi).unwrap() - 100.0).abs() < 1e-12);
        }
        assert!((normalized_score("hopper", 1607.01).unwrap() - 50.0).abs() < 1e-3);
        assert_eq!(normalized_score("ant", 1.0), None);
    }
}
