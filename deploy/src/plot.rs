//! `cedm eval --plot FILE.svg`: the paper's Figure 2 for one run, the rollout's and the target's
//! x-velocity histograms side by side, and each episode's return.

use std::path::Path;

use anyhow::{Result, bail};
use plotters::prelude::*;

use crate::files::write_atomic;

/// What Figure 2 draws: the rollout's and the target's histograms on the same bins, the
/// distances between them, and each episode's return.
#[derive(Debug)]
pub struct Figure2<'a> {
    pub arch: &'a str,
    pub env: &'a str,
    /// The bins' edges (one more than bins).
    pub edges: &'a [f64],
    /// The rollout's feature counts, pooled over the episodes.
    pub rollout: &'a [u64],
    /// The target's feature histogram, summing to 1.
    pub target: &'a [f64],
    pub w1: f64,
    pub kl: f64,
    pub tv: f64,
    pub returns: Vec<f64>,
    pub return_mean: f64,
    pub return_std: f64,
}

/// Refuse a --plot path that is no `.svg` (checked before the episodes run).
pub fn check_path(path: &Path) -> Result<()> {
    match path.extension().and_then(|e| e.to_str()) {
        Some(e) if e.eq_ignore_ascii_case("svg") => Ok(()),
        _ => bail!(
            "--plot {}: write an .svg file (the plot is drawn as SVG)",
            path.display()
        ),
    }
}

impl Figure2<'_> {
    /// Draw the figure into the .svg at `path` (written whole or not at all).
    pub fn write(&self, path: &Path) -> Result<()> {
        check_path(path)?;
        let (edges, rollout, target) = (self.edges, self.rollout, self.target);
        let total = rollout.iter().sum::<u64>().max(1) as f64;
        let p: Vec<f64> = rollout.iter().map(|&c| c as f64 / total).collect();
        let n = p.len();
        let width = edges[1] - edges[0];
        let ymax = p
            .iter()
            .chain(target)
            .cloned()
            .fold(0.0, f64::max)
            .max(1e-3)
            * 1.1;

        let mut svg = String::new();
        {
            let root = SVGBackend::with_string(&mut svg, (1100, 420)).into_drawing_area();
            root.fill(&WHITE)?;
            let (left, right) = root.split_horizontally(700);
            let title = format!(
                "{} {}: x-velocity, W1 {:.3}  KL {:.3}  TV {:.3}",
                self.arch, self.env, self.w1, self.kl, self.tv
            );
            let mut c = ChartBuilder::on(&left)
                .caption(title, ("sans-serif", 18))
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(50)
                .build_cartesian_2d(edges[0]..edges[n], 0.0..ymax)?;
            c.configure_mesh()
                .x_desc("x-velocity (m/s)")
                .y_desc("fraction of steps")
                .disable_x_mesh()
                .draw()?;
            let half = width * 0.45;
            c.draw_series((0..n).map(|i| {
                let x0 = edges[i] + width * 0.05;
                Rectangle::new([(x0, 0.0), (x0 + half, p[i])], BLUE.mix(0.7).filled())
            }))?
            .label("rollout (pooled)")
            .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], BLUE.mix(0.7).filled()));
            c.draw_series((0..n).map(|i| {
                let x0 = edges[i] + width * 0.5;
                Rectangle::new([(x0, 0.0), (x0 + half, target[i])], RED.mix(0.6).filled())
            }))?
            .label("target")
            .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], RED.mix(0.6).filled()));
            c.configure_series_labels()
                .border_style(BLACK)
                .background_style(WHITE.mix(0.8))
                .draw()?;

            let rets = &self.returns;
            let (lo, hi) = rets
                .iter()
                .fold((0.0f64, 1.0f64), |(l, h), &r| (l.min(r), h.max(r)));
            let mut c2 = ChartBuilder::on(&right)
                .caption(
                    format!(
                        "return per episode, mean {:.0} ± {:.0}",
                        self.return_mean, self.return_std
                    ),
                    ("sans-serif", 16),
                )
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(56)
                .build_cartesian_2d(0.0..rets.len() as f64, lo..hi * 1.05)?;
            c2.configure_mesh()
                .x_desc("episode")
                .y_desc("return")
                .draw()?;
            c2.draw_series(rets.iter().enumerate().map(|(i, &r)| {
                let x = i as f64;
                Rectangle::new([(x + 0.15, lo), (x + 0.85, r)], GREEN.mix(0.6).filled())
            }))?;
            root.present()?;
        }
        write_atomic(path, svg.as_bytes())
    }
}
