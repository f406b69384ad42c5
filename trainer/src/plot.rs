//! Learning curves: `curves.png` from a run's `metrics.csv` — the smoothed mean return over
//! tasks with the tasks' interquartile band, and a small panel per task, against env steps;
//! and the experiments' panel figures. Written atomically (temp file + rename).

use anyhow::{anyhow, Context, Result};
use plotters::prelude::*;
use std::path::Path;

/// Curves parsed from `metrics.csv`: env steps, mean return, and per task (name, returns).
pub struct Curves {
    /// Env steps per row.
    pub steps: Vec<f64>,
    /// Mean return per row.
    pub mean: Vec<f64>,
    /// Seconds of training up to each row (NaN where the file has no `wall_s`).
    pub wall_s: Vec<f64>,
    /// Per task: its name and return per row.
    pub tasks: Vec<(String, Vec<f64>)>,
}

/// The compressed copy of a run's `metrics.csv` that experiments keep beside their
/// committed results (the plain file is not committed: its size).
pub const METRICS_GZ: &str = "metrics.csv.gz";

/// Whether the run in `dir` has its metrics, plain or compressed.
pub fn has_run_metrics(dir: &Path) -> bool {
    dir.join("metrics.csv").exists() || dir.join(METRICS_GZ).exists()
}

/// Reads the metrics of the run in `dir`: its `metrics.csv`, else its [`METRICS_GZ`].
pub fn read_run_metrics(dir: &Path) -> Result<Curves> {
    let plain = dir.join("metrics.csv");
    if plain.exists() {
        return read_metrics(&plain);
    }
    let path = dir.join(METRICS_GZ);
    let file =
        std::fs::File::open(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut text = String::new();
    std::io::Read::read_to_string(&mut flate2::read::GzDecoder::new(file), &mut text)
        .with_context(|| format!("cannot decompress {}", path.display()))?;
    parse_metrics(&text, &path)
}

/// Writes `dir`'s [`METRICS_GZ`] from its `metrics.csv` (atomically), unless the copy is
/// already as new as the file.
pub fn keep_compressed_metrics(dir: &Path) -> Result<()> {
    let (plain, gz) = (dir.join("metrics.csv"), dir.join(METRICS_GZ));
    let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    let Some(source) = modified(&plain) else {
        return Ok(());
    };
    if modified(&gz).is_some_and(|t| t >= source) {
        return Ok(());
    }
    let text = std::fs::read(&plain).with_context(|| format!("cannot read {}", plain.display()))?;
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    std::io::Write::write_all(&mut enc, &text)?;
    crate::files::write_atomic(&gz, &enc.finish()?)
}

/// Reads a run's `metrics.csv`.
pub fn read_metrics(path: &Path) -> Result<Curves> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse_metrics(&text, path)
}

/// Parses the text of `path`, a `metrics.csv`.
fn parse_metrics(text: &str, path: &Path) -> Result<Curves> {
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
    let wi = col("wall_s").ok();
    let task_cols: Vec<(usize, String)> = header
        .iter()
        .enumerate()
        .filter_map(|(i, h)| h.strip_prefix("return:").map(|t| (i, t.to_owned())))
        .collect();
    let mut c = Curves {
        steps: vec![],
        mean: vec![],
        wall_s: vec![],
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
        c.wall_s.push(wi.map_or(f64::NAN, num));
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

/// A trailing moving average: each value the mean of the finite ones among the last
/// `window` (NaN where there are none).
pub fn smooth(v: &[f64], window: usize) -> Vec<f64> {
    (0..v.len())
        .map(|i| {
            let from = (i + 1).saturating_sub(window.max(1));
            let vals: Vec<f64> = v[from..=i]
                .iter()
                .copied()
                .filter(|x| x.is_finite())
                .collect();
            if vals.is_empty() {
                f64::NAN
            } else {
                vals.iter().sum::<f64>() / vals.len() as f64
            }
        })
        .collect()
}

/// An axis tick as a reader of an RL paper expects it: `0`, `500k`, `1M`, `2.5M`.
pub fn tick(x: &f64) -> String {
    let a = x.abs();
    let (v, unit) = if a >= 1e6 {
        (x / 1e6, "M")
    } else if a >= 1e3 {
        (x / 1e3, "k")
    } else {
        (*x, "")
    };
    let s = format!("{v:.1}");
    format!("{}{unit}", s.strip_suffix(".0").unwrap_or(&s))
}

/// The `q`-quantile of the finite values (linear between order statistics).
fn quantile(values: &[f64], q: f64) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let at = q * (v.len() - 1) as f64;
    let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
    v[lo] + (v[hi] - v[lo]) * (at - lo as f64)
}

/// `curves.png`: on top, the mean over tasks of each task's smoothed return with the band
/// of the tasks' interquartile range; below, one small panel per task. Every curve is a
/// moving average (a twentieth of the run), the axes span the smoothed data, ticks read
/// `1M`.
fn draw(c: &Curves, title: &str, path: &Path) -> Result<()> {
    let window = (c.steps.len() / 20).max(1);
    let tasks: Vec<(&str, Vec<f64>)> = c
        .tasks
        .iter()
        .map(|(n, v)| (n.as_str(), smooth(v, window)))
        .collect();
    let rows = c.steps.len();
    let at = |k: usize| -> Vec<f64> { tasks.iter().map(|t| t.1[k]).collect() };
    let mean: Vec<f64> = (0..rows)
        .map(|k| {
            let v: Vec<f64> = at(k).into_iter().filter(|x| x.is_finite()).collect();
            if v.is_empty() {
                f64::NAN
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        })
        .collect();
    let band: Vec<(f64, f64)> = (0..rows)
        .map(|k| (quantile(&at(k), 0.25), quantile(&at(k), 0.75)))
        .collect();
    let points = |v: &[f64]| -> Vec<(f64, f64)> {
        c.steps
            .iter()
            .zip(v)
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|(x, y)| (*x, *y))
            .collect()
    };
    let max_x = c
        .steps
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(1.0, f64::max);
    let span = |vals: &mut dyn Iterator<Item = f64>| {
        let (lo, hi) = vals
            .filter(|v| v.is_finite())
            .fold((0.0f64, 1.0f64), |(a, b), v| (a.min(v), b.max(v)));
        lo..hi + 0.05 * (hi - lo)
    };
    let cols = 5;
    let panel_rows = tasks.len().div_ceil(cols);
    let size = (1000, 440 + 150 * panel_rows as u32);
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("plot: {e}"))?;
    let (top, bottom) = root.split_vertically(440);
    let y = span(
        &mut mean
            .iter()
            .copied()
            .chain(band.iter().flat_map(|b| [b.0, b.1])),
    );
    let mut chart = ChartBuilder::on(&top)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..max_x, y)
        .map_err(|e| anyhow!("plot: {e}"))?;
    chart
        .configure_mesh()
        .x_desc("env steps")
        .y_desc("episode return")
        .x_label_formatter(&tick)
        .y_label_formatter(&|v| format!("{v:.0}"))
        .light_line_style(WHITE)
        .draw()
        .map_err(|e| anyhow!("plot: {e}"))?;
    let band_pts: Vec<(f64, f64)> = {
        let lo: Vec<f64> = band.iter().map(|b| b.0).collect();
        let hi: Vec<f64> = band.iter().map(|b| b.1).collect();
        let mut v = points(&hi);
        v.extend(points(&lo).into_iter().rev());
        v
    };
    if tasks.len() > 1 {
        chart
            .draw_series(std::iter::once(Polygon::new(band_pts, BLUE.mix(0.15))))
            .map_err(|e| anyhow!("plot: {e}"))?
            .label("tasks' interquartile range")
            .legend(|(x, y)| {
                Rectangle::new([(x, y - 5), (x + 20, y + 5)], BLUE.mix(0.15).filled())
            });
    }
    chart
        .draw_series(LineSeries::new(points(&mean), BLUE.stroke_width(2)))
        .map_err(|e| anyhow!("plot: {e}"))?
        .label(format!("mean over {} task(s)", tasks.len()))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(2)));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| anyhow!("plot: {e}"))?;
    if panel_rows > 0 {
        let areas = bottom.split_evenly((panel_rows, cols));
        for ((name, v), area) in tasks.iter().zip(areas.iter()) {
            let mut chart = ChartBuilder::on(area)
                .caption(*name, ("sans-serif", 12))
                .margin(4)
                .x_label_area_size(18)
                .y_label_area_size(36)
                .build_cartesian_2d(0.0..max_x, span(&mut v.iter().copied()))
                .map_err(|e| anyhow!("plot: {e}"))?;
            chart
                .configure_mesh()
                .x_labels(3)
                .y_labels(3)
                .x_label_formatter(&tick)
                .y_label_formatter(&|v| format!("{v:.0}"))
                .light_line_style(WHITE)
                .label_style(("sans-serif", 10))
                .draw()
                .map_err(|e| anyhow!("plot: {e}"))?;
            chart
                .draw_series(LineSeries::new(points(v), BLUE.stroke_width(1)))
                .map_err(|e| anyhow!("plot: {e}"))?;
        }
    }
    root.present().map_err(|e| anyhow!("plot: {e}"))?;
    Ok(())
}

/// One named line of a panel: (x, y) points, and optionally a band around it, (x, low,
/// high) per point (empty: none).
pub struct Line {
    /// The legend's label.
    pub label: String,
    /// The points.
    pub points: Vec<(f64, f64)>,
    /// The band (drawn under the line, in its colour, faint).
    pub band: Vec<(f64, f64, f64)>,
}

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
            let pts = || lines.iter().flat_map(|l| l.points.iter());
            let max_x = pts()
                .map(|p| p.0)
                .filter(|v| v.is_finite())
                .fold(1.0, f64::max);
            let bands = lines
                .iter()
                .flat_map(|l| l.band.iter().flat_map(|b| [b.1, b.2]));
            let (lo, hi) = pts()
                .map(|p| p.1)
                .chain(bands)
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
                .x_label_formatter(&tick)
                .y_label_formatter(&tick)
                .light_line_style(WHITE)
                .label_style(("sans-serif", if small { 10 } else { 14 }))
                .draw()
                .map_err(|e| anyhow!("plot: {e}"))?;
            for (i, line) in lines.iter().enumerate() {
                let band: Vec<(f64, f64, f64)> = line
                    .band
                    .iter()
                    .copied()
                    .filter(|b| b.0.is_finite() && b.1.is_finite() && b.2.is_finite())
                    .collect();
                if !band.is_empty() {
                    let mut poly: Vec<(f64, f64)> = band.iter().map(|b| (b.0, b.2)).collect();
                    poly.extend(band.iter().rev().map(|b| (b.0, b.1)));
                    chart
                        .draw_series(std::iter::once(Polygon::new(
                            poly,
                            Palette99::pick(i).mix(0.15),
                        )))
                        .map_err(|e| anyhow!("plot: {e}"))?;
                }
            }
            for (i, line) in lines.iter().enumerate() {
                let (label, points) = (&line.label, &line.points);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_read_as_in_a_paper() {
        let t = |x: f64| tick(&x);
        assert_eq!(
            [t(0.0), t(500.0), t(2_500.0), t(1e6), t(2e6), t(1.5e6)],
            ["0", "500", "2.5k", "1M", "2M", "1.5M"]
        );
    }

    #[test]
    fn metrics_read_their_columns_by_name() {
        let p = Path::new("metrics.csv");
        let text = "iteration,env_steps,wall_s,mean_return,return:a\n1,10,0.5,3,4\n2,20,1.5,x,6\n";
        let c = parse_metrics(text, p).expect("parses");
        assert_eq!(c.steps, [10.0, 20.0]);
        assert_eq!(c.wall_s, [0.5, 1.5]);
        assert!(c.mean[1].is_nan(), "an unreadable cell is NaN");
        assert_eq!(c.tasks, [("a".to_string(), vec![4.0, 6.0])]);
        // A file without `wall_s` still reads; its times are NaN.
        let c = parse_metrics("env_steps,mean_return\n10,3\n", p).expect("parses");
        assert!(c.wall_s[0].is_nan());
        assert!(
            parse_metrics("env_steps\n10\n", p).is_err(),
            "no mean_return"
        );
    }

    #[test]
    fn smoothing_is_a_trailing_mean_of_the_finite_values() {
        let s = smooth(&[f64::NAN, 1.0, 3.0, f64::NAN, 5.0], 2);
        assert!(s[0].is_nan());
        assert_eq!(&s[1..], &[1.0, 2.0, 3.0, 5.0]);
    }
}
