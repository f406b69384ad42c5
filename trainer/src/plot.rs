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
