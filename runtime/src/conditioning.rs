//! What the conditioning token of each step holds: a return-to-go scalar (DT, DC, DMamba) or a
//! row of the target trajectory's distribution-to-go (CEDT, CEDC, CEDMamba).

/// The conditioning source of a policy, borrowed from its model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Conditioning<'a> {
    /// `R_0 = target / scale`, then `R_{t+1} = R_t - r_t / scale`.
    ReturnToGo { target: f64, scale: f64 },
    /// Row `t` of `rows` (`(T, B)` row-major) conditions step `t`; open loop, as CDT evaluates.
    Histogram { rows: &'a [f32], n_bins: usize },
}

impl Conditioning<'_> {
    /// Width of the conditioning token.
    pub fn dim(&self) -> usize {
        match self {
            Conditioning::ReturnToGo { .. } => 1,
            Conditioning::Histogram { n_bins, .. } => *n_bins,
        }
    }
}

/// Return-to-go bookkeeping exactly as the references do it in float32.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReturnToGo {
    value: f32,
    r0: f32,
    scale: f64,
}

impl ReturnToGo {
    /// `R_0 = float32(target / scale)`: the division is a Python double, then a float32 tensor.
    pub fn new(target: f64, scale: f64) -> Self {
        let r0 = (target / scale) as f32;
        ReturnToGo {
            value: r0,
            r0,
            scale,
        }
    }

    /// The current return-to-go.
    pub fn value(&self) -> f32 {
        self.value
    }

    /// `R_{t+1} = R_t - r_t / scale`: a float32 tensor minus a Python double, which PyTorch
    /// evaluates as `fl32(R_t - fl32(r_t / scale))`.
    pub fn after_reward(&mut self, reward: f64) {
        self.value -= (reward / self.scale) as f32;
    }

    pub fn reset(&mut self) {
        self.value = self.r0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rtg_updates_in_float32() {
        let mut r = ReturnToGo::new(3600.0, 1000.0);
        assert_eq!(r.value(), 3.6f32);
        r.after_reward(1.234_567_891_234);
        assert_eq!(r.value(), 3.6f32 - (1.234_567_891_234f64 / 1000.0) as f32);
        r.reset();
        assert_eq!(r.value(), 3.6f32);
    }

    /// 1000 steps of rewards in [-1, 1) from a 64-bit LCG, against the bits PyTorch gives for the
    /// references' `rtg = rtg - r / scale` (a float32 tensor minus a Python double), pinned from
    /// torch 2.15: working in f64 and rounding once differs at 877 of these 1000 steps.
    #[test]
    fn rtg_equals_pytorchs_float32_chain_bit_for_bit() {
        let mut s: u64 = 12345;
        let mut r = ReturnToGo::new(3600.0, 1000.0);
        let pinned = [
            (0, 1080455066u32),
            (99, 1080026918),
            (499, 1078412059),
            (999, 1076076208),
        ];
        let mut got = [0u32; 4];
        for i in 0..1000 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            r.after_reward(((s >> 11) as f64 / (1u64 << 53) as f64) * 4.0 - 1.0);
            if let Some(k) = pinned.iter().position(|&(at, _)| at == i) {
                got[k] = r.value().to_bits();
            }
        }
        assert_eq!(got, pinned.map(|(_, bits)| bits));
    }
}
