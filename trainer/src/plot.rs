//! Learning curves: `curves.png` from a run's `metrics.csv` — the mean return (thick) and
//! every task's return (thin) against env steps. Written atomically (temp file + rename).

use anyhow::{anyhow, Context, Result};
use plotters::prelude::*;
use std::path::Path;

/// Curves parsed from `metrics.csv`: env steps, mean return, and per task (name, returns).
pub struct Curves {
    /// Env steps per row.
    pub steps: Vec<f64>,
    /// Mean return per row.
    pub mean: Vec<f64>,
    /// Per task: its name and return per row.
    pub tasks: Vec<(String, Vec<f64>)>,
}

/// Reads a run's `metrics.csv`.
pub fn read_metrics(path: &Path) -> Result<Curves> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .context("empty metrics.csv")?
        .split(',')
        .collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .ok_or_else(|| anyhow!("{}: no column `{name}`", path.display()))
    };
    let (si, mi) = (col("env_steps")?, col("mean_return")?);
    let task_cols: Vec<(usize, String)> = header
        .iter()
        .enumerate()
        .filter_map(|(i, h)| h.strip_prefix("return:").map(|t| (i, t.to_owned())))
        .collect();
    let mut c = Curves {
        steps: vec![],
        mean: vec![],
        tasks: task_cols.iter().map(|(_, n)| (n.clone(), vec![])).collect(),
    };
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        let num = |i: usize| {
            f.get(i)
                .and_then(|v| v.parse::<f64>().ok())
                .unwrap_or(f64::NAN)
        };
        c.steps.push(num(si));
        c.mean.push(num(mi));
        for (k, (i, _)) in task_cols.iter().enumerate() {
            c.tasks[k].1.push(num(*i));
        }
    }
    Ok(c)
}

/// Draws `curves.png` for the run in `dir`.
pub fn write_curves(dir: &Path, title: &str) -> Result<()> {
    let c = read_metrics(&dir.join("metrics.csv"))?;
    let out = dir.join("curves.png");
    let tmp = dir.join(format!(".curves.png.{}.tmp.png", std::process::id()));
    draw(&c, title, &tmp)?;
    std::fs::rename(&tmp, &out).with_context(|| format!("renaming into {}", out.display()))?;
    Ok(())
}

fn draw(c: &Curves, title: &str, path: &Path) -> Result<()> {
    let finite = |v: &&f64| v.is_finite();
    let max_x = c.steps.iter().filter(finite).cloned().fold(1.0, f64::max);
    let all = c
        .mean
        .iter()
        .chain(c.tasks.iter().flat_map(|t| t.1.iter()))
        .filter(finite);
    let (lo, hi) = all.fold((0.0f64, 1.0f64), |(a, b), &v| (a.min(v), b.max(v)));
    let root = BitMapBackend::new(path, (960, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("plot: {e}"))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..max_x, lo..hi * 1.05)
        .map_err(|e| anyhow!("plot: {e}"))?;
    chart
        .configure_mesh()
        .x_desc("env steps")
        .y_desc("episode return")
        .draw()
        .map_err(|e| anyhow!("plot: {e}"))?;
    let series = |v: &[f64]| -> Vec<(f64, f64)> {
        c.steps
            .iter()
            .zip(v)
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|(x, y)| (*x, *y))
            .collect()
    };
    for (i, (_, v)) in c.tasks.iter().enumerate() {
        let color = Palette99::pick(i).mix(0.45);
        chart
            .draw_series(LineSeries::new(series(v), color.stroke_width(1)))
            .map_err(|e| anyhow!("plot: {e}"))?;
    }
    chart
        .draw_series(LineSeries::new(series(&c.mean), BLACK.stroke_width(3)))
        .map_err(|e| anyhow!("plot: {e}"))?
        .label("mean over tasks")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(3)));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| anyhow!("plot: {e}"))?;
    root.present().map_err(|e| anyhow!("plot: {e}"))?;
    Ok(())
}

/// One named line: (x, y) points.
pub type Line = (String, Vec<(f64, f64)>);

/// Writes a PNG with one chart per panel (`cols` across), each panel a title and lines;
/// lines with the same index share a colour across panels and the first panel carries the
/// legend. Written atomically.
pub fn write_panels(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    panels: &[(String, Vec<Line>)],
    cols: usize,
    panel_size: (u32, u32),
) -> Result<()> {
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols).max(1);
    let size = (panel_size.0 * cols as u32, panel_size.1 * rows as u32 + 40);
    let tmp = path.with_extension(format!("{}.tmp.png", std::process::id()));
    {
        let root = BitMapBackend::new(&tmp, size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("plot: {e}"))?;
        let root = root
            .titled(title, ("sans-serif", 24))
            .map_err(|e| anyhow!("plot: {e}"))?;
        let areas = root.split_evenly((rows, cols));
        for (k, ((name, lines), area)) in panels.iter().zip(areas.iter()).enumerate() {
            let pts = || lines.iter().flat_map(|l| l.1.iter());
            let max_x = pts()
                .map(|p| p.0)
                .filter(|v| v.is_finite())
                .fold(1.0, f64::max);
            let (lo, hi) = pts()
                .map(|p| p.1)
                .filter(|v| v.is_finite())
                .fold((0.0f64, 1.0f64), |(a, b), v| (a.min(v), b.max(v)));
            let small = panels.len() > 1;
            let mut chart = ChartBuilder::on(area)
                .caption(name, ("sans-serif", if small { 14 } else { 20 }))
                .margin(6)
                .x_label_area_size(if small { 22 } else { 40 })
                .y_label_area_size(if small { 40 } else { 60 })
                .build_cartesian_2d(0.0..max_x, lo..hi * 1.05)
                .map_err(|e| anyhow!("plot: {e}"))?;
            chart
                .configure_mesh()
                .x_desc(if small { "" } else { x_desc })
                .y_desc(if small { "" } else { y_desc })
                .x_labels(4)
                .y_labels(4)
                .label_style(("sans-serif", if small { 10 } else { 14 }))
                .draw()
                .map_err(|e| anyhow!("plot: {e}"))?;
            for (i, (label, points)) in lines.iter().enumerate() {
                let color = Palette99::pick(i);
                let pts: Vec<(f64, f64)> = points
                    .iter()
                    .copied()
                    .filter(|(x, y)| x.is_finite() && y.is_finite())
                    .collect();
                let s = chart
                    .draw_series(LineSeries::new(pts, color.stroke_width(2)))
                    .map_err(|e| anyhow!("plot: {e}"))?;
                if k == 0 {
                    s.label(label.as_str()).legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2))
                    });
                }
            }
            if k == 0 {
                chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::UpperLeft)
                    .label_font(("sans-serif", if small { 10 } else { 14 }))
                    .background_style(WHITE.mix(0.8))
                    .border_style(BLACK)
                    .draw()
                    .map_err(|e| anyhow!("plot: {e}"))?;
            }
        }
        root.present().map_err(|e| anyhow!("plot: {e}"))?;
    }
    std::fs::rename(&tmp, path).with_context(|| format!("renaming into {}", path.display()))?;
    Ok(())
}
