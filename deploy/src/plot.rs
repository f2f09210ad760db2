//! `cedm eval --plot FILE.svg`: the paper's Figure 2 for one run, the rollout's and the target's
//! feature (x-velocity) histograms side by side, and each episode's return.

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
    /// The feature binned: "x-velocity", or "obs[I]" for another observation.
    pub feature: &'a str,
    /// The target's name, as the report gives it ("best (training episode 223)").
    pub target_name: &'a str,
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
            // headroom above the tallest bar for the legend, drawn in the upper right
            * 1.35;

        let mut svg = String::new();
        {
            let root = SVGBackend::with_string(&mut svg, (1100, 420)).into_drawing_area();
            root.fill(&WHITE)?;
            let (top, body) = root.split_vertically(28);
            top.titled(
                &format!("{} in {}, target {}", self.arch, self.env, self.target_name),
                ("sans-serif", 18),
            )?;
            let (left, right) = body.split_horizontally(700);
            let title = format!(
                "{}: W1 {:.3}  KL {:.3}  TV {:.3}",
                self.feature, self.w1, self.kl, self.tv
            );
            let mut c = ChartBuilder::on(&left)
                .caption(title, ("sans-serif", 16))
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(50)
                .build_cartesian_2d(edges[0]..edges[n], 0.0..ymax)?;
            let x_desc = match self.feature {
                "x-velocity" => "x-velocity (m/s)".to_string(),
                f => f.to_string(),
            };
            c.configure_mesh()
                .x_desc(x_desc)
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
                .position(SeriesLabelPosition::UpperRight)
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
                // one segment per episode, labelled by its index at its centre (a segmented
                // 0..n holds n + 1 segments)
                .build_cartesian_2d(
                    (0..rets.len().saturating_sub(1)).into_segmented(),
                    lo..hi * 1.05,
                )?;
            c2.configure_mesh()
                .x_desc("episode")
                .y_desc("return")
                .x_labels(rets.len().min(20))
                .disable_x_mesh()
                .draw()?;
            c2.draw_series(
                Histogram::vertical(&c2)
                    .style(GREEN.mix(0.6).filled())
                    .margin(3)
                    .data(rets.iter().enumerate().map(|(i, &r)| (i, r))),
            )?;
            root.present()?;
        }
        write_atomic(path, svg.as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::Figure2;

    /// The texts of an SVG's `<text>` elements.
    fn texts(svg: &str) -> Vec<String> {
        svg.split("<text")
            .skip(1)
            .filter_map(|t| {
                let t = &t[t.find('>')? + 1..];
                Some(t[..t.find("</text>")?].trim().to_string())
            })
            .collect()
    }

    /// `(x, y, width, height, fill, opacity)` of an SVG's `<rect>` elements.
    fn rects(svg: &str) -> Vec<(i64, i64, i64, i64, String, String)> {
        svg.split("<rect")
            .skip(1)
            .map(|r| {
                let r = &r[..r.find('>').unwrap_or(r.len())];
                let attr = |name: &str| {
                    let k = format!(" {name}=\"");
                    r.find(&k)
                        .map(|i| &r[i + k.len()..])
                        .and_then(|v| v.split('"').next())
                        .unwrap_or_default()
                        .to_string()
                };
                let n = |name: &str| attr(name).parse::<i64>().unwrap_or(-1);
                (
                    n("x"),
                    n("y"),
                    n("width"),
                    n("height"),
                    attr("fill"),
                    attr("opacity"),
                )
            })
            .collect()
    }

    /// The legend (upper right) covers no bar, even where the tallest bars are in the last bins,
    /// under it (with 10% headroom they reached into it).
    #[test]
    fn the_legend_covers_no_bar() {
        let edges: Vec<f64> = (0..=4).map(|i| -1.0 + 0.5 * i as f64).collect();
        let f = Figure2 {
            arch: "cedt",
            env: "hopper",
            feature: "x-velocity",
            target_name: "best",
            edges: &edges,
            rollout: &[0, 0, 1, 9],
            target: &[0.0, 0.0, 0.1, 0.9],
            w1: 0.0,
            kl: 0.0,
            tv: 0.0,
            returns: vec![100.0],
            return_mean: 100.0,
            return_std: 0.0,
        };
        let dir = std::env::temp_dir().join(format!("cedm-plot-legend-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("fig2.svg");
        f.write(&path).expect("written");
        let r = rects(&std::fs::read_to_string(&path).expect("read"));
        std::fs::remove_dir_all(&dir).ok();
        let legend = r
            .iter()
            .find(|q| q.4 == "#FFFFFF" && q.5 == "0.8")
            .expect("the legend's box");
        let (lx0, ly0, lx1, ly1) = (legend.0, legend.1, legend.0 + legend.2, legend.1 + legend.3);
        let bars: Vec<_> = r
            .iter()
            .filter(|q| q.4 == "#0000FF" || q.4 == "#FF0000")
            // the legend's own two swatches lie inside its box
            .filter(|q| !(q.0 >= lx0 && q.0 + q.2 <= lx1 && q.1 >= ly0 && q.1 + q.3 <= ly1))
            .collect();
        assert_eq!(bars.len(), 8, "{r:?}");
        for b in bars {
            let apart = b.0 + b.2 <= lx0 || b.0 >= lx1 || b.1 >= ly1 || b.1 + b.3 <= ly0;
            assert!(apart, "bar {b:?} under the legend {legend:?}");
        }
    }

    /// The title names the target, and the episode axis is labelled by whole episodes (it had
    /// ticks at 0.5, 1.5, ...).
    #[test]
    fn the_title_names_the_target_and_episodes_are_whole() {
        let edges: Vec<f64> = (0..=4).map(|i| -1.0 + 0.5 * i as f64).collect();
        let f = Figure2 {
            arch: "cedt",
            env: "hopper",
            feature: "x-velocity",
            target_name: "heldout:3 (best 3, episode 41)",
            edges: &edges,
            rollout: &[1, 2, 3, 4],
            target: &[0.1, 0.2, 0.3, 0.4],
            w1: 0.1,
            kl: 0.2,
            tv: 0.3,
            returns: vec![100.0, 300.0, 200.0],
            return_mean: 200.0,
            return_std: 81.6,
        };
        let dir = std::env::temp_dir().join(format!("cedm-plot-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("fig2.svg");
        f.write(&path).expect("written");
        let t = texts(&std::fs::read_to_string(&path).expect("read"));
        std::fs::remove_dir_all(&dir).ok();
        assert!(
            t.iter()
                .any(|s| s.contains("target heldout:3 (best 3, episode 41)")),
            "{t:?}"
        );
        for whole in ["0", "1", "2"] {
            assert!(t.iter().any(|s| s == whole), "no tick {whole}: {t:?}");
        }
        for half in ["1.5", "2.5", "3"] {
            assert!(!t.iter().any(|s| s == half), "a tick {half}: {t:?}");
        }
    }
}
