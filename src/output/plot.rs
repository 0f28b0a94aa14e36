//! Drift plot of a run: d(t), the distance of the simulated ego from the log, per planner row.
//!
//! [`plot_drift`] draws, for every row of a [`RunReport`]:
//! - the mean closed-loop d(t) over episodes (`aggregate.d_curve`), solid, 2 px;
//! - the mean open-loop d(t) of the same episodes (`aggregate.ol_d_curve`), dashed, same colour;
//! - when the row has at least two episodes, a translucent band between the 10th and 90th
//!   percentiles (linear interpolation, [`crate::util::stats::percentile`]) of the closed-loop
//!   `episodes[*].d_at_s` at each second.
//!
//! All curves start at d(0) = 0 and are sampled at t = 1, 2, …, H s (`d_at_s[k]` is d(k + 1 s)).
//! Non-finite values (NaN from a broken metric, ±∞) are not drawn: the line breaks there.
//!
//! Colours are fixed by row index (Tableau 10, cycling after ten rows): 0 blue `#1f77b4`,
//! 1 orange `#ff7f0e`, 2 green `#2ca02c`, 3 red `#d62728`, 4 purple `#9467bd`, 5 brown
//! `#8c564b`, 6 pink `#e377c2`, 7 grey `#7f7f7f`, 8 olive `#bcbd22`, 9 cyan `#17becf`.
//!
//! The image is always a 900×560 PNG, whatever the target's extension; it carries no timestamp.
//! It is written atomically: rendered to a hidden `.png` sibling of the target, then renamed.
//!
//! [`plot_split`] draws the drift split beside d(t), one panel each, the rows' mean
//! closed-loop curves in the same colours: d(t), |d_lat|(t) (cross-track) and the signed
//! d_lon(t) (along-track; negative: behind the reference). 1500×480, written the same way.

use anyhow::{Context, Result, anyhow};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

use crate::data::types::NUSCENES_ATTRIBUTION;
use crate::output::report::RunReport;
use crate::util::io::{commit_temp, temp_for};
use crate::util::stats::percentile;

/// Image size in pixels.
pub const PLOT_SIZE: (u32, u32) = (900, 560);

/// Row colours (Tableau 10), indexed by planner row modulo 10.
pub const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Colour of planner row `i`.
pub fn row_colour(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// Write the drift plot of `report` to `path` (a PNG, see the module docs). Parent directories
/// are created. On any error the target is untouched, no temporary file is left behind, and the
/// error names `path`.
/// ` — privileged route = logged path (rows …)` when some row reads a privileged input.
fn privileged_suffix(report: &RunReport) -> String {
    report
        .privileged
        .iter()
        .map(|p| format!(" — {} ({})", p.short, p.rows.join(", ")))
        .collect()
}

pub fn plot_drift(report: &RunReport, path: &Path) -> Result<()> {
    let tmp = png_temp_for(path)
        .with_context(|| format!("cannot write drift plot {}", path.display()))?;
    let result = render(report, &tmp)
        .with_context(|| format!("cannot write drift plot {}", path.display()))
        .and_then(|()| commit_temp(&tmp, path));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Size of the split plot in pixels.
pub const SPLIT_PLOT_SIZE: (u32, u32) = (1500, 480);

/// Whether any row of `report` measured the drift split (so [`plot_split`] has something to
/// draw).
pub fn has_split(report: &RunReport) -> bool {
    report
        .planners
        .iter()
        .any(|p| !p.aggregate.d_lat_curve.is_empty())
}

/// Write the split plot of `report` to `path` (see the module docs), atomically like
/// [`plot_drift`].
pub fn plot_split(report: &RunReport, path: &Path) -> Result<()> {
    let tmp = png_temp_for(path)
        .with_context(|| format!("cannot write drift-split plot {}", path.display()))?;
    let result = render_split(report, &tmp)
        .with_context(|| format!("cannot write drift-split plot {}", path.display()))
        .and_then(|()| commit_temp(&tmp, path));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

fn render_split(report: &RunReport, file: &Path) -> Result<()> {
    let root = BitMapBackend::new(file, SPLIT_PLOT_SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (main, footer) = root.split_vertically(SPLIT_PLOT_SIZE.1 - 24);
    let attribution = if report.attribution.is_empty() {
        NUSCENES_ATTRIBUTION
    } else {
        report.attribution.as_str()
    };
    footer
        .draw_text(
            attribution,
            &("sans-serif", 13).into_font().color(&RGBColor(90, 90, 90)),
            (12, 4),
        )
        .map_err(draw_err)?;
    let (title, panels) = main.split_vertically(30);
    title
        .draw_text(
            &format!(
                "{} — drift and its split, mean over episodes{}",
                report.scenario,
                privileged_suffix(report)
            ),
            &("sans-serif", 18).into_font().color(&BLACK),
            (12, 6),
        )
        .map_err(draw_err)?;
    let areas = panels.split_evenly((1, 3));
    type Pick = fn(&crate::metrics::Aggregate) -> &Vec<f64>;
    let picks: [(&str, Pick); 3] = [
        ("d(t) to the reference (m)", |a| &a.d_curve),
        ("|d_lat|(t) cross-track (m)", |a| &a.d_lat_curve),
        ("d_lon(t) along-track (m)", |a| &a.d_lon_curve),
    ];
    for (area, (label, pick)) in areas.iter().zip(picks) {
        let curves: Vec<Vec<(f64, f64)>> = report
            .planners
            .iter()
            .map(|p| curve_points(pick(&p.aggregate)))
            .collect();
        let ys = || {
            curves
                .iter()
                .flatten()
                .map(|p| p.1)
                .filter(|y| y.is_finite())
        };
        let (lo, hi) = (ys().fold(0.0_f64, f64::min), ys().fold(0.0_f64, f64::max));
        let pad = ((hi - lo) * 0.1).max(0.1);
        let x_max = report.horizon_s.max(1.0);
        let mut chart = ChartBuilder::on(area)
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(50)
            .build_cartesian_2d(
                0.0..x_max,
                (lo - if lo < 0.0 { pad } else { 0.0 })..hi + pad,
            )
            .map_err(draw_err)?;
        let digits = if hi - lo < 2.0 { 2 } else { 1 };
        chart
            .configure_mesh()
            .x_desc("time since start (s)")
            .y_desc(label)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.digits$}"))
            .axis_desc_style(("sans-serif", 14))
            .label_style(("sans-serif", 12))
            .light_line_style(RGBColor(244, 244, 244))
            .bold_line_style(RGBColor(215, 215, 215))
            .draw()
            .map_err(draw_err)?;
        for (i, (p, c)) in report.planners.iter().zip(&curves).enumerate() {
            let style = row_colour(i).stroke_width(2);
            for run in finite_runs(c) {
                chart
                    .draw_series(LineSeries::new(run, style))
                    .map_err(draw_err)?;
            }
            chart
                .draw_series(std::iter::empty::<PathElement<(f64, f64)>>())
                .map_err(draw_err)?
                .label(p.name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], style));
        }
        if !report.planners.is_empty() {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperLeft)
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(190, 190, 190))
                .label_font(("sans-serif", 12))
                .draw()
                .map_err(draw_err)?;
        }
    }
    root.present().map_err(draw_err)?;
    Ok(())
}

/// [`temp_for`] with `.png` appended, since the bitmap backend picks the format from the name.
fn png_temp_for(path: &Path) -> Result<PathBuf> {
    let tmp = temp_for(path)?;
    let mut name = tmp
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".png");
    Ok(tmp.with_file_name(name))
}

/// One series of a row: points (t, d) at t = 0, 1, …, with d(0) = 0.
fn curve_points(curve: &[f64]) -> Vec<(f64, f64)> {
    std::iter::once((0.0, 0.0))
        .chain(curve.iter().enumerate().map(|(k, &d)| ((k + 1) as f64, d)))
        .collect()
}

/// Maximal runs of consecutive points whose coordinates are all finite.
fn finite_runs(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut runs: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut cur = Vec::new();
    for &(x, y) in points {
        if x.is_finite() && y.is_finite() {
            cur.push((x, y));
        } else if !cur.is_empty() {
            runs.push(std::mem::take(&mut cur));
        }
    }
    if !cur.is_empty() {
        runs.push(cur);
    }
    runs
}

/// Closed-loop p10 and p90 across episodes at each second (over the episodes that reach it),
/// starting with (0, 0, 0). Empty for fewer than two episodes.
fn band(eps: &[crate::metrics::EpisodeMean]) -> Vec<(f64, f64, f64)> {
    if eps.len() < 2 {
        return Vec::new();
    }
    let len = eps.iter().map(|e| e.d_at_s.len()).max().unwrap_or(0);
    let mut out = vec![(0.0, 0.0, 0.0)];
    for k in 0..len {
        let xs: Vec<f64> = eps
            .iter()
            .filter_map(|e| e.d_at_s.get(k).copied())
            .collect();
        out.push(((k + 1) as f64, percentile(&xs, 10.0), percentile(&xs, 90.0)));
    }
    out
}

fn draw_err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow!("drawing the plot: {e}")
}

/// The chart type every drawing helper takes.
type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Axis maxima `(x, y)` from everything drawn (finite values only).
fn axis_ranges(
    report: &RunReport,
    cl: &[Vec<(f64, f64)>],
    ol: &[Vec<(f64, f64)>],
    bands: &[Vec<(f64, f64, f64)>],
) -> (f64, f64) {
    let longest = cl
        .iter()
        .chain(ol)
        .map(|c| c.len().saturating_sub(1))
        .max()
        .unwrap_or(0);
    let horizon = if report.horizon_s.is_finite() && report.horizon_s > 0.0 {
        report.horizon_s
    } else {
        0.0
    };
    let x_max = horizon.max(longest as f64).max(1.0);
    let y_data = cl
        .iter()
        .chain(ol)
        .flatten()
        .map(|p| p.1)
        .chain(bands.iter().flatten().flat_map(|b| [b.1, b.2]))
        .filter(|y| y.is_finite())
        .fold(0.0_f64, f64::max);
    let y_max = if y_data > 0.0 { y_data * 1.1 } else { 1.0 };

    (x_max, y_max)
}

/// The p10–p90 bands of every row (drawn first, so the lines sit on top); whether any was drawn.
fn draw_bands<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    bands: &[Vec<(f64, f64, f64)>],
) -> Result<bool> {
    let mut any_band = false;
    for (i, b) in bands.iter().enumerate() {
        let colour = row_colour(i);
        let lo: Vec<(f64, f64)> = b
            .iter()
            .map(|&(t, lo, hi)| (t, if hi.is_finite() { lo } else { f64::NAN }))
            .collect();
        let hi: Vec<(f64, f64)> = b
            .iter()
            .map(|&(t, lo, hi)| (t, if lo.is_finite() { hi } else { f64::NAN }))
            .collect();
        for (lo_run, hi_run) in finite_runs(&lo).into_iter().zip(finite_runs(&hi)) {
            if lo_run.len() < 2 {
                continue;
            }
            any_band = true;
            let poly: Vec<(f64, f64)> = hi_run
                .iter()
                .copied()
                .chain(lo_run.iter().rev().copied())
                .collect();
            chart
                .draw_series(std::iter::once(Polygon::new(
                    poly,
                    colour.mix(0.13).filled(),
                )))
                .map_err(draw_err)?;
            for run in [&lo_run, &hi_run] {
                chart
                    .draw_series(LineSeries::new(
                        run.iter().copied(),
                        colour.mix(0.35).stroke_width(1),
                    ))
                    .map_err(draw_err)?;
            }
        }
    }

    Ok(any_band)
}

/// Each row's closed-loop (solid) and open-loop (dashed) mean d(t), with legend entries.
fn draw_lines<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    report: &RunReport,
    cl: &[Vec<(f64, f64)>],
    ol: &[Vec<(f64, f64)>],
) -> Result<()> {
    for (i, p) in report.planners.iter().enumerate() {
        let colour = row_colour(i);
        let solid = colour.stroke_width(2);
        for run in finite_runs(&cl[i]) {
            chart
                .draw_series(LineSeries::new(run, solid))
                .map_err(draw_err)?;
        }
        for run in finite_runs(&ol[i]) {
            chart
                .draw_series(DashedLineSeries::new(run, 9, 6, solid))
                .map_err(draw_err)?;
        }
        // Legend entries on empty series, so a row appears even when nothing of it is finite.
        chart
            .draw_series(std::iter::empty::<PathElement<(f64, f64)>>())
            .map_err(draw_err)?
            .label(format!("{} closed loop", p.name))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], solid));
        chart
            .draw_series(std::iter::empty::<PathElement<(f64, f64)>>())
            .map_err(draw_err)?
            .label(format!("{} open loop", p.name))
            .legend(move |(x, y)| {
                EmptyElement::at((x, y))
                    + PathElement::new(vec![(0, 0), (7, 0)], solid)
                    + PathElement::new(vec![(11, 0), (18, 0)], solid)
                    + PathElement::new(vec![(22, 0), (22, 0)], solid)
            });
    }
    Ok(())
}

fn render(report: &RunReport, file: &Path) -> Result<()> {
    let bands: Vec<Vec<(f64, f64, f64)>> =
        report.planners.iter().map(|p| band(&p.episodes)).collect();
    let cl: Vec<Vec<(f64, f64)>> = report
        .planners
        .iter()
        .map(|p| curve_points(&p.aggregate.d_curve))
        .collect();
    let ol: Vec<Vec<(f64, f64)>> = report
        .planners
        .iter()
        .map(|p| curve_points(&p.aggregate.ol_d_curve))
        .collect();
    let (x_max, y_max) = axis_ranges(report, &cl, &ol, &bands);
    let root = BitMapBackend::new(file, PLOT_SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (main, footer) = root.split_vertically(PLOT_SIZE.1 - 24);

    let attribution = if report.attribution.is_empty() {
        NUSCENES_ATTRIBUTION
    } else {
        report.attribution.as_str()
    };
    footer
        .draw_text(
            attribution,
            &("sans-serif", 13).into_font().color(&RGBColor(90, 90, 90)),
            (12, 4),
        )
        .map_err(draw_err)?;

    let n_eps = report.episodes_per_planner;
    let title = format!(
        "{} — {} dynamics, {} episode{}{}",
        report.scenario,
        report.dynamics,
        n_eps,
        if n_eps == 1 { "" } else { "s" },
        privileged_suffix(report)
    );
    let mut chart = ChartBuilder::on(&main)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..x_max, 0.0..y_max)
        .map_err(draw_err)?;
    let x_ticks = if x_max <= 20.0 {
        x_max.ceil() as usize + 1
    } else {
        11
    };
    chart
        .configure_mesh()
        .x_desc("time since start (s)")
        .y_desc("distance from log d(t) (m)")
        .x_labels(x_ticks)
        .y_labels(8)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| format!("{y:.1}"))
        .axis_desc_style(("sans-serif", 15))
        .label_style(("sans-serif", 13))
        .light_line_style(RGBColor(244, 244, 244))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()
        .map_err(draw_err)?;

    let any_band = draw_bands(&mut chart, &bands)?;
    draw_lines(&mut chart, report, &cl, &ol)?;
    if any_band {
        let grey = RGBColor(120, 120, 120);
        chart
            .draw_series(std::iter::empty::<PathElement<(f64, f64)>>())
            .map_err(draw_err)?
            .label("closed loop p10–p90 over episodes")
            .legend(move |(x, y)| {
                Rectangle::new([(x, y - 5), (x + 22, y + 5)], grey.mix(0.25).filled())
            });
    }
    if !report.planners.is_empty() {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(190, 190, 190))
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(draw_err)?;
    }

    root.present().map_err(draw_err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::{Comfort, Drift, Progress, Safety};
    use crate::metrics::{EpisodeMetrics, aggregate};
    use crate::output::report::{PlannerResult, REPORT_FORMAT};

    fn episode(scene: &str, d: Vec<f64>, ol: Vec<f64>) -> EpisodeMetrics {
        let gap: Vec<f64> = d.iter().zip(&ol).map(|(a, b)| a - b).collect();
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        EpisodeMetrics {
            scene: scene.into(),
            t0_us: 0,
            mirrored: false,
            drift: Drift {
                d_mean: mean(&d),
                d_final: *d.last().unwrap_or(&0.0),
                d_max: d.iter().copied().fold(0.0, f64::max),
                heading_err_mean: 0.01,
                heading_err_final: 0.02,
                heading_err_max: 0.03,
                time_to_divergence_s: 4.0,
                ol_d_mean: mean(&ol),
                ol_d_final: *ol.last().unwrap_or(&0.0),
                ol_d_at_s: ol,
                ol_plan_err_at_s: Vec::new(),
                d_profile: d.clone(),
                d_at_s: d,
                gap_at_s: gap,
                ..Default::default()
            },
            safety: Safety {
                collision: false,
                first_collision_s: None,
                offroad: None,
            },
            progress: Progress {
                progress_ratio: 0.9,
                route_progress: 0.9,
                stalled: false,
                speed_err_mean: 0.3,
            },
            comfort: Comfort {
                comfortable: true,
                comfort_violations: Vec::new(),
                infeasible: false,
            },
            lane_offset_mean: None,
            lane_heading_err_mean: None,
        }
    }

    fn row(name: &str, scale: f64, n: usize) -> PlannerResult {
        let episodes: Vec<EpisodeMetrics> = (0..n)
            .map(|e| {
                let f = scale * (0.6 + 0.2 * e as f64);
                let d = (1..=8).map(|t| f * (t as f64).powf(1.6) * 0.25).collect();
                let ol = (1..=8).map(|t| f * t as f64 * 0.3).collect();
                episode(&format!("scene-{e:04}"), d, ol)
            })
            .collect();
        let agg = aggregate(&episodes);
        // Sanity: the summaries come from stats::summarize.
        assert_eq!(
            agg.d_mean,
            crate::util::stats::summarize(
                &episodes.iter().map(|e| e.drift.d_mean).collect::<Vec<_>>()
            )
        );
        PlannerResult {
            name: name.into(),
            kind: crate::output::report::RowKind::Baseline,
            encoding: None,
            origin: "synthetic".into(),
            seeds: Vec::new(),
            training: None,
            aggregate: agg,
            per_seed: Vec::new(),
            episodes: crate::metrics::episode_means(&[episodes]),
        }
    }

    fn report(planners: Vec<PlannerResult>) -> RunReport {
        RunReport {
            format: REPORT_FORMAT.into(),
            scenario: "mini-drift".into(),
            scenario_hash: "0".repeat(64),
            attribution: NUSCENES_ATTRIBUTION.into(),
            data: "nuScenes v1.0-mini (synthetic)".into(),
            dynamics: "bicycle".into(),
            horizon_s: 8.0,
            episodes_per_planner: planners.first().map_or(0, |p| p.episodes.len()),
            scenes: planners.first().map_or(0, |p| p.episodes.len()),
            privileged: Vec::new(),
            planners,
            verdicts: crate::output::report::VerdictRules {
                method: String::new(),
                primary: Vec::new(),
                comparisons: Vec::new(),
                replicate_seeds: Vec::new(),
                min_scenes: crate::util::stats::MIN_SCENES_FOR_VERDICT,
            },
            paired: Vec::new(),
        }
    }

    fn entries(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    const PNG_MAGIC: &[u8] = b"\x89PNG\r\n\x1a\n";

    #[test]
    fn plot_drift_writes_png_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let r = report(vec![
            row("rel-pose", 1.0, 5),
            row("abs-pose", 1.8, 5),
            row("expert-log", 0.15, 5),
        ]);
        let path = dir.path().join("plots").join("drift.png");
        plot_drift(&r, &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes.starts_with(PNG_MAGIC), "not a PNG");
        assert!(
            bytes.len() > 10_000,
            "suspiciously small PNG: {} bytes",
            bytes.len()
        );
        assert_eq!(entries(&dir.path().join("plots")), vec!["drift.png"]);
        // Overwriting an existing plot works too.
        plot_drift(&r, &path).unwrap();
        assert_eq!(entries(&dir.path().join("plots")), vec!["drift.png"]);
        if let Ok(keep) = std::env::var("SIM_EVAL_KEEP_PLOT") {
            std::fs::copy(&path, keep).unwrap();
        }
    }

    #[test]
    fn plot_drift_tolerates_odd_data() {
        let dir = tempfile::tempdir().unwrap();
        // NaN in a curve, a single-episode row (no band), and no rows at all.
        let mut a = row("nan-row", 1.0, 3);
        a.aggregate.d_curve[3] = f64::NAN;
        a.aggregate.ol_d_curve = vec![f64::NAN; 8];
        a.episodes[0].d_at_s[2] = f64::NAN;
        let b = row("single", 0.5, 1);
        let path = dir.path().join("odd.png");
        plot_drift(&report(vec![a, b]), &path).unwrap();
        assert!(std::fs::read(&path).unwrap().starts_with(PNG_MAGIC));
        let empty = dir.path().join("empty.png");
        let mut r = report(Vec::new());
        r.horizon_s = f64::NAN;
        plot_drift(&r, &empty).unwrap();
        assert!(std::fs::read(&empty).unwrap().starts_with(PNG_MAGIC));
        assert_eq!(entries(dir.path()), vec!["empty.png", "odd.png"]);
    }

    #[test]
    fn unwritable_target_errors_with_path_and_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let blocker = dir.path().join("blocker");
        std::fs::write(&blocker, b"regular file").unwrap();
        let r = report(vec![row("rel-pose", 1.0, 3)]);

        // Parent is a regular file: the temp file cannot even be created.
        let path = blocker.join("sub").join("drift.png");
        let err = plot_drift(&r, &path).unwrap_err();
        assert!(
            format!("{err:#}").contains(&path.display().to_string()),
            "{err:#}"
        );
        assert_eq!(entries(dir.path()), vec!["blocker"]);
        assert_eq!(std::fs::read(&blocker).unwrap(), b"regular file");

        // Target is a directory: rendering succeeds, the rename fails, the temp file is removed.
        let target = dir.path().join("is-a-dir.png");
        std::fs::create_dir(&target).unwrap();
        std::fs::write(target.join("inside"), b"x").unwrap();
        let err = plot_drift(&r, &target).unwrap_err();
        assert!(
            format!("{err:#}").contains(&target.display().to_string()),
            "{err:#}"
        );
        assert_eq!(entries(dir.path()), vec!["blocker", "is-a-dir.png"]);
        assert_eq!(entries(&target), vec!["inside"]);
    }

    #[test]
    fn png_temp_is_a_hidden_png_sibling() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("drift.png");
        let tmp = png_temp_for(&path).unwrap();
        assert_eq!(tmp.parent(), path.parent());
        let name = tmp.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            name.starts_with(".drift.png.") && name.ends_with(".tmp.png"),
            "{name}"
        );
    }
}
