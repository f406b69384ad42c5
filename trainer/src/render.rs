//! Rendering: draws a policy's episode — the robot's links and joints over the
//! ground, coloured per terrain segment, with a time overlay. A `.gif` is the animation
//! (every 5th control step, 25 frames/s = 1.6× slower than real time… at 8 ms per step, 40 ms
//! per frame: real time); an `.svg` is a stroboscopic still (a pose every 25 steps, fading
//! from early to late).
//!
//! The geoms of a robot description are given at its reference pose; each frame places them
//! with the body poses the simulator reports (`World::body_poses`).

use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use strider_runtime::blob::Policy;
use strider_runtime::model::{forward, Workspace};
use strider_sim::env::{Env, EnvConfig};
use strider_sim::family::Task;
use strider_sim::world::World;

/// One recorded step: time, body poses, torso x.
struct Frame {
    t: f64,
    poses: Vec<[f64; 3]>,
}

/// What a rendered episode came to.
pub struct Rendered {
    /// Return of the episode.
    pub ret: f64,
    /// Control steps.
    pub steps: usize,
    /// Frames written.
    pub frames: usize,
}

/// Renders one episode of `policy` on `task` into `out` (`.gif` or `.svg`), atomically.
pub fn render(
    policy: &Policy<'_>,
    task: &Task,
    seed: u64,
    max_steps: usize,
    out: &Path,
) -> Result<Rendered> {
    let ext = out.extension().and_then(|e| e.to_str()).unwrap_or("");
    if ext != "gif" && ext != "svg" {
        bail!("--out must end in .gif or .svg, got {}", out.display());
    }
    let (robot, ground) = crate::tasks::task_ids(policy, task)?;
    let mut env = Env::new(&task.robot, &task.ground, EnvConfig::of(&task.robot), seed);
    // Body poses at the reference configuration: the frame the geoms are given in.
    let mut reference = World::new(&task.robot, &task.ground);
    reference.reset_to(env.init_qpos(), &vec![0.0; env.init_qpos().len()]);
    let ref_poses = reference.body_poses();
    let dt = 0.008;
    let mut obs = env.reset();
    let mut frames = vec![Frame {
        t: 0.0,
        poses: env.world().body_poses(),
    }];
    let mut ws = Box::new(Workspace::new());
    let mut act = vec![0.0f32; env.action_dim()];
    let mut ret = 0.0;
    for k in 0..max_steps {
        let o: Vec<f32> = obs.iter().map(|&v| v as f32).collect();
        forward(policy, &mut ws, &o, robot, ground, &mut act)
            .map_err(|e| anyhow!("runtime forward: {e}"))?;
        let info = env.step(&act.iter().map(|&v| v as f64).collect::<Vec<_>>())?;
        ret += info.reward;
        obs = env.observation();
        frames.push(Frame {
            t: (k + 1) as f64 * dt,
            poses: env.world().body_poses(),
        });
        if info.end.is_some() {
            break;
        }
    }
    let steps = frames.len() - 1;
    let scene = Scene {
        task,
        ref_poses,
        title: format!("{} — return {ret:.0}", task.name),
    };
    let tmp = out.with_extension(format!("{}.tmp.{ext}", std::process::id()));
    // The drawing backends report a failed file as a debug dump: try the file first, for an
    // error that names it.
    std::fs::File::create(&tmp).with_context(|| format!("cannot write {}", out.display()))?;
    let drawn = draw(&scene, &frames, steps, dt, ext, &tmp);
    if drawn.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    let written = drawn.with_context(|| format!("cannot draw {}", out.display()))?;
    std::fs::rename(&tmp, out).with_context(|| format!("renaming into {}", out.display()))?;
    Ok(Rendered {
        ret,
        steps,
        frames: written,
    })
}

/// Draws `frames` into `path`: every 5th as a `.gif` animation, or every 25th as an `.svg`
/// still; returns how many were drawn.
fn draw(
    scene: &Scene<'_>,
    frames: &[Frame],
    steps: usize,
    dt: f64,
    ext: &str,
    tmp: &Path,
) -> Result<usize> {
    let written = if ext == "gif" {
        let every = 5;
        let picked: Vec<&Frame> = frames.iter().step_by(every).collect();
        // One zoom for the whole animation: the highest the robot gets, with room for the
        // title line above it.
        let z_top = picked.iter().map(|f| scene.top(f)).fold(0.0f64, f64::max) + 0.35;
        let root = BitMapBackend::gif(tmp, (640, 360), (every as f64 * dt * 1000.0) as u32)
            .map_err(|e| anyhow!("gif: {e}"))?
            .into_drawing_area();
        for f in &picked {
            scene.draw(&root, &[(f, 1.0)], f.poses[0][0], z_top, Some(f.t))?;
            root.present().map_err(|e| anyhow!("gif: {e}"))?;
        }
        picked.len()
    } else {
        let picked: Vec<&Frame> = frames.iter().step_by(25).collect();
        let last_x = frames.last().map_or(0.0, |f| f.poses[0][0]);
        let first_x = frames[0].poses[0][0];
        let width = ((last_x - first_x).abs() * 160.0 + 480.0).clamp(640.0, 4000.0) as u32;
        let root = SVGBackend::new(tmp, (width, 360)).into_drawing_area();
        let n = picked.len().max(1) as f64;
        let layers: Vec<(&Frame, f64)> = picked
            .iter()
            .enumerate()
            .map(|(i, f)| (*f, 0.25 + 0.75 * (i + 1) as f64 / n))
            .collect();
        scene.draw_span(&root, &layers, first_x, last_x, steps as f64 * dt)?;
        root.present().map_err(|e| anyhow!("svg: {e}"))?;
        picked.len()
    };
    Ok(written)
}

/// Where a point given at the reference pose (`q`, body `r` there) is with the body at `p`.
fn place(q: [f64; 2], r: [f64; 3], p: [f64; 3]) -> (f64, f64) {
    let (dx, dz) = (q[0] - r[0], q[1] - r[1]);
    // MuJoCo's angle: positive pitches the +x axis down (about −y).
    let th = -(p[2] - r[2]);
    let (s, c) = th.sin_cos();
    (p[0] + c * dx - s * dz, p[1] + s * dx + c * dz)
}

/// The colour of a ground by its name.
fn ground_colour(name: &str) -> RGBColor {
    let n = name.to_ascii_lowercase();
    if n.contains("ice") {
        RGBColor(150, 200, 235)
    } else if n.contains("snow") {
        RGBColor(225, 228, 240)
    } else if n.contains("grass") {
        RGBColor(90, 165, 70)
    } else if n.contains("concrete") {
        RGBColor(150, 150, 150)
    } else {
        RGBColor(160, 120, 80)
    }
}

struct Scene<'a> {
    task: &'a Task,
    ref_poses: Vec<[f64; 3]>,
    title: String,
}

impl Scene<'_> {
    /// One view following the torso at `cx`: 4 m wide, or wider so that the view (of the
    /// area's aspect) reaches `z_top` — the whole body stays in frame when it is airborne.
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        layers: &[(&Frame, f64)],
        cx: f64,
        z_top: f64,
        t: Option<f64>,
    ) -> Result<()> {
        let (w, h) = root.dim_in_pixel();
        let width = 4.0f64.max((z_top + 0.3) * w as f64 / h as f64);
        self.draw_range(root, layers, cx - 0.375 * width, cx + 0.625 * width, t)
    }

    /// The highest point of the robot's capsules in `frame`, m.
    fn top(&self, frame: &Frame) -> f64 {
        let mut top = f64::NEG_INFINITY;
        for (b, body) in self.task.robot.bodies.iter().enumerate() {
            let (Some(p), Some(r)) = (frame.poses.get(b), self.ref_poses.get(b)) else {
                continue;
            };
            for g in &body.geoms {
                for q in [g.from, g.to] {
                    top = top.max(place(q, *r, *p).1 + g.radius);
                }
            }
        }
        top
    }

    /// A view spanning the whole run.
    fn draw_span<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        layers: &[(&Frame, f64)],
        x0: f64,
        x1: f64,
        duration: f64,
    ) -> Result<()> {
        self.draw_range(
            root,
            layers,
            x0.min(x1) - 1.0,
            x0.max(x1) + 1.0,
            Some(duration),
        )
    }

    fn draw_range<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        layers: &[(&Frame, f64)],
        x_lo: f64,
        x_hi: f64,
        t: Option<f64>,
    ) -> Result<()> {
        let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("render: {e}");
        root.fill(&RGBColor(250, 250, 252)).map_err(e)?;
        let (w, h) = root.dim_in_pixel();
        let z_hi = (x_hi - x_lo) * h as f64 / w as f64 - 0.3;
        let mut chart = ChartBuilder::on(root)
            .margin(4)
            .build_cartesian_2d(x_lo..x_hi, -0.3..z_hi)
            .map_err(e)?;
        // Ground: one band per segment.
        let g = &self.task.ground;
        let mut cuts: Vec<(f64, String)> = vec![(f64::NEG_INFINITY, g.name.clone())];
        for s in &g.segments {
            cuts.push((s.x_start, s.ground.clone()));
        }
        for (i, (start, name)) in cuts.iter().enumerate() {
            let end = cuts.get(i + 1).map_or(f64::INFINITY, |c| c.0);
            let (a, b) = (start.max(x_lo), end.min(x_hi));
            if a < b {
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(a, -0.3), (b, 0.0)],
                        ground_colour(name).filled(),
                    )))
                    .map_err(e)?;
            }
        }
        // Distance marks every half metre, so the motion shows.
        let first = (x_lo * 2.0).ceil() as i64;
        let last = (x_hi * 2.0).floor() as i64;
        for k in first..=last {
            let x = k as f64 * 0.5;
            let depth = if k % 2 == 0 { -0.12 } else { -0.06 };
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(x, 0.0), (x, depth)],
                    RGBColor(60, 60, 60).stroke_width(1),
                )))
                .map_err(e)?;
        }
        // The robot: capsules as thick segments, hinges as dots.
        for (frame, alpha) in layers {
            let body_colour = RGBColor(40, 60, 120).mix(*alpha);
            for (b, body) in self.task.robot.bodies.iter().enumerate() {
                let (Some(p), Some(r)) = (frame.poses.get(b), self.ref_poses.get(b)) else {
                    continue;
                };
                let place = |q: [f64; 2]| place(q, *r, *p);
                for geom in &body.geoms {
                    let px = (geom.radius * 2.0 * w as f64 / (x_hi - x_lo)).max(2.0) as u32;
                    chart
                        .draw_series(std::iter::once(PathElement::new(
                            vec![place(geom.from), place(geom.to)],
                            body_colour.stroke_width(px),
                        )))
                        .map_err(e)?;
                }
                if let Some(j) = &body.joint {
                    let at = place(j.anchor);
                    chart
                        .draw_series(std::iter::once(Circle::new(
                            at,
                            4,
                            RGBColor(230, 120, 30).mix(*alpha).filled(),
                        )))
                        .map_err(e)?;
                }
            }
        }
        let label = match t {
            Some(t) => format!("{}   t = {t:.2} s", self.title),
            None => self.title.clone(),
        };
        root.draw(&Text::new(label, (10, 10), ("sans-serif", 18).into_font()))
            .map_err(e)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The drawn robot touches the drawn ground exactly when the simulator has contacts: the
    /// lowest capsule point is at the surface then (soft contacts sink a little), and never
    /// below it without contact. (The opposite rotation sign fails this within 5 steps.)
    #[test]
    fn drawn_geoms_sit_on_the_ground_in_contact() {
        let pool = strider_sim::family::Pool::load_default().expect("pool");
        let task = pool.task("hopper-03:concrete").expect("task");
        let mut env = Env::new(&task.robot, &task.ground, EnvConfig::of(&task.robot), 5);
        let mut reference = World::new(&task.robot, &task.ground);
        reference.reset_to(env.init_qpos(), &vec![0.0; env.init_qpos().len()]);
        let refs = reference.body_poses();
        env.reset();
        let mut checked = 0;
        let mut depth = 0.0;
        for t in 0..120 {
            let a: Vec<f64> = (0..3)
                .map(|k| 0.8 * ((t as f64) * 0.15 + k as f64).sin())
                .collect();
            if env.step(&a).expect("step").end.is_some() {
                break;
            }
            let poses = env.world().body_poses();
            let mut lowest = f64::INFINITY;
            for (b, body) in task.robot.bodies.iter().enumerate() {
                for g in &body.geoms {
                    for q in [g.from, g.to] {
                        lowest = lowest.min(place(q, refs[b], poses[b]).1 - g.radius);
                    }
                }
            }
            if env.world().num_contacts() > 0 {
                // Soft contacts sink at impact: a few centimetres at most.
                assert!(
                    lowest.abs() < 0.05,
                    "step {t}: lowest point {lowest} in contact"
                );
                depth += lowest.abs();
                checked += 1;
            } else {
                assert!(
                    lowest > -0.005,
                    "step {t}: {lowest} below ground without contact"
                );
            }
        }
        assert!(checked > 5, "contacts seen: {checked}");
        assert!(
            depth / (checked as f64) < 0.025,
            "mean depth {}",
            depth / checked as f64
        );
    }
}
