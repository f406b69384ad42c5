//! `strider experiment terrain`: ground that changes under the robot. Each course is a row
//! of ground segments (a pool ground with segments, or `A-B-C`: pool grounds `A`, `B`, `C`
//! in turn, each `--segment-m` long); on it every policy blob (one per training seed) runs
//! in-process HIL with the ground embedding switched by the task-select message at each
//! boundary, against the same blob with each single pool ground's embedding held
//! throughout (the best of them is `best_fixed`), and against a ground-blind baseline blob
//! of the same seed (`--ppo`). A blob that carries a ground estimator (`strider estimator`)
//! also runs `estimated`: the robot stand-in sends no ground label and the controller picks
//! the embedding itself; its return, the share of cycles it named the ground under the
//! torso and the cycles it took to name a new ground after each boundary are reported.
//! `strider experiment terrain-paired` pairs two sets of such outputs row by row.

use super::EVAL_SEED;
use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;
use std::collections::BTreeMap;
use std::path::PathBuf;
use strider::files::write_atomic;
use strider::tasks::load_pool;
use strider_runtime::blob::Policy;
use strider_sim::family::{Pool, Task};
use strider_sim::ground::GroundDesc;
use strider_sim::hil::EstimateScore;

/// Options of `experiment terrain`.
#[derive(Args)]
pub struct TerrainArgs {
    /// Policy blobs with ground embeddings, one per training seed (several after the flag,
    /// or the flag repeated).
    #[arg(long, required = true, num_args = 1..)]
    policy: Vec<PathBuf>,
    /// Ground-blind baseline blobs (e.g. plain PPO), one per `--policy`, in the same order.
    #[arg(long, num_args = 1..)]
    ppo: Vec<PathBuf>,
    /// The robots (comma-separated): each runs every course; rows name their robot.
    #[arg(long, value_delimiter = ',', default_value = "hopper-00")]
    robot: Vec<String>,
    /// Courses (comma-separated): a pool ground with segments, or pool grounds joined by
    /// `-` (`concrete-grass-ice`: concrete, grass from one segment length on, then ice).
    #[arg(long, value_delimiter = ',', default_value = "ice-grass-concrete")]
    course: Vec<String>,
    /// Length of each segment of an `A-B-C` course, metres.
    #[arg(long, default_value_t = 2.0, value_parser = crate::cmd::positive_number)]
    segment_m: f64,
    /// How far past a boundary the torso is when the embedding switches, metres (the foot
    /// trails the torso onto the new ground).
    #[arg(long, default_value_t = 0.0, value_parser = crate::cmd::non_negative)]
    switch_lag_m: f64,
    /// Ease each change of ground embedding over this many control cycles (0: switch at
    /// once; `strider controller --ground-blend-cycles`).
    #[arg(long, default_value_t = strider_runtime::controller::DEFAULT_GROUND_BLEND_CYCLES)]
    ground_blend_cycles: u16,
    /// Episodes per condition.
    #[arg(long, value_parser = crate::cmd::positive::<usize>, default_value_t = 5)]
    episodes: usize,
    /// Where `terrain.md` and `terrain.json` go.
    #[arg(long)]
    out: PathBuf,
    /// Pool file (default: the shipped pool).
    #[arg(long)]
    pool: Option<PathBuf>,
}

/// The course `name` on `pool`'s grounds: a pool ground with segments, or `A-B-C`.
fn course(pool: &Pool, name: &str, segment_m: f64) -> Result<GroundDesc> {
    if let Some(g) = pool.grounds.iter().find(|g| g.name == name) {
        if g.segments.is_empty() {
            bail!("`{name}` is a ground without segments, not a course");
        }
        return Ok(g.clone());
    }
    pool.course(name, segment_m).map_err(anyhow::Error::msg)
}

/// How the ground embedding is chosen in a run.
#[derive(Clone, Copy)]
enum Choice {
    /// One row throughout.
    Fixed(u16),
    /// Switched by TaskSelect at each boundary.
    Switched,
    /// Picked by the controller's estimator (no label sent).
    Estimated,
}

/// Mean return of `episodes` in-process HIL episodes of `policy` on `task` with the ground
/// row chosen by `choice` (`schedule`: the course's rows), the task switches sent and the
/// estimates' score.
fn run(
    policy: &Policy<'_>,
    task: &Task,
    choice: Choice,
    schedule: &[(f64, u16)],
    a: &TerrainArgs,
) -> Result<(f64, u64, EstimateScore)> {
    let robot = policy
        .robot_id(&task.robot.name)
        .with_context(|| format!("the blob has no robot `{}`", task.robot.name))?;
    let mut config = strider::hil::hil_config_ids(policy, robot, 0, a.episodes, EVAL_SEED);
    match choice {
        Choice::Fixed(id) => config.ground_id = id,
        Choice::Switched | Choice::Estimated => {
            config.ground_schedule = schedule.to_vec();
            config.switch_lag_m = a.switch_lag_m;
            config.estimate_ground = matches!(choice, Choice::Estimated);
        }
    }
    let mut env = strider_sim::env::Env::new(
        &task.robot,
        &task.ground,
        strider_sim::env::EnvConfig::of(&task.robot),
        EVAL_SEED,
    );
    let (report, _) = strider::hil::run_inproc(
        policy.clone(),
        strider::hil::ControllerSetup {
            ground_blend_cycles: a.ground_blend_cycles,
            ..strider_runtime::controller::TickMode::SensorSet.into()
        },
        &mut env,
        &config,
        None,
        |_, _| {},
    );
    let r = report.map_err(|e| anyhow::anyhow!("{}: {e}", task.name))?;
    let n = r.episodes.len().max(1) as f64;
    Ok((
        r.episodes.iter().map(|e| e.ret).sum::<f64>() / n,
        r.task_switches,
        r.estimates,
    ))
}

/// `x`, or `None` (JSON null) if it is not finite.
fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

/// The training seed a blob's note names (`… seed N …`), else its place in the list.
fn seed_of(policy: &Policy<'_>, index: usize) -> u64 {
    let words: Vec<&str> = policy.manifest.note.split_whitespace().collect();
    words
        .windows(2)
        .find(|w| w[0] == "seed")
        .and_then(|w| w[1].parse().ok())
        .unwrap_or(index as u64 + 1)
}

/// One seed's blobs: the policy, its position among `--policy` and its baseline.
struct Compared<'p, 'b> {
    policy: &'p Policy<'b>,
    index: usize,
    ppo: Option<&'p Policy<'b>>,
}

/// One (robot, course, seed) row: every condition of `c` on `task` (the course `name`),
/// as a `terrain.md` line and a `terrain.json` row.
fn course_row(
    c: &Compared<'_, '_>,
    task: &Task,
    name: &str,
    fixed_grounds: &[&GroundDesc],
    pool: &Pool,
    a: &TerrainArgs,
) -> Result<(String, serde_json::Value)> {
    let policy = c.policy;
    let seed = seed_of(policy, c.index);
    let schedule = strider::hil::env_schedule(policy, pool, &task.ground)?;
    let (switched, switches, _) = run(policy, task, Choice::Switched, &schedule, a)?;
    let mut fixed = serde_json::Map::new();
    let mut best = (f64::NEG_INFINITY, String::new());
    for g in fixed_grounds {
        let id = policy
            .ground_id(&g.name)
            .with_context(|| format!("the blob has no ground `{}`", g.name))?;
        let (r, ..) = run(policy, task, Choice::Fixed(id), &schedule, a)?;
        fixed.insert(g.name.clone(), json!(r));
        if r > best.0 {
            best = (r, g.name.clone());
        }
    }
    let ppo = match c.ppo {
        Some(p) => Some(run(p, task, Choice::Fixed(0), &[], a)?.0),
        None => None,
    };
    let estimated = match policy.manifest.estimator {
        Some(_) => {
            let (r, _, score) = run(policy, task, Choice::Estimated, &schedule, a)?;
            Some((r, score))
        }
        None => None,
    };
    let robot = &task.robot.name;
    let line = format!(
        "| {robot} | {name} | {seed} | {switched:.1} | {:.1} ({}) | {} | {:+.1} | {} |\n",
        best.0,
        best.1,
        ppo.map_or("—".into(), |r| format!("{r:.1}")),
        switched - best.0,
        estimated.as_ref().map_or("—".into(), |(r, s)| format!(
            "{r:.1} ({:.2}, {})",
            s.accuracy(),
            // No crossing named in any episode: no delay to average.
            Some(s.mean_delay())
                .filter(|d| d.is_finite())
                .map_or("—".into(), |d| format!("{d:.1}"))
        )),
    );
    let estimated = estimated.map(|(r, s)| {
        json!({
            "return": r, "accuracy": finite(s.accuracy()),
            "delay_steps": finite(s.mean_delay()), "score": s,
            "estimator_macs": strider_runtime::estimator::estimator_macs(policy),
        })
    });
    let row = json!({
        "robot": robot, "course": name, "seed": seed, "policy": a.policy[c.index],
        "switched": switched, "task_switches": switches,
        "best_fixed": best.0, "best_fixed_ground": best.1, "fixed": fixed,
        "ppo": ppo, "estimated": estimated,
    });
    Ok((line, row))
}

/// Runs `experiment terrain`.
pub fn run_terrain(a: TerrainArgs) -> Result<()> {
    if !a.ppo.is_empty() && a.ppo.len() != a.policy.len() {
        bail!(
            "--ppo: give one baseline blob per --policy ({} for {})",
            a.ppo.len(),
            a.policy.len()
        );
    }
    let pool = load_pool(a.pool.as_deref())?;
    let blobs: Vec<Vec<u8>> = a
        .policy
        .iter()
        .map(|p| strider::files::read_blob(p))
        .collect::<Result<_>>()?;
    let baselines: Vec<Vec<u8>> = a
        .ppo
        .iter()
        .map(|p| strider::files::read_blob(p))
        .collect::<Result<_>>()?;
    let fixed_grounds: Vec<&GroundDesc> = pool
        .grounds
        .iter()
        .filter(|g| g.segments.is_empty())
        .collect();
    let mut md = format!(
        "Terrain transitions — `{}`, {} episode(s) per condition, in-process HIL (episode k seeded {} + k); \
         the embedding switches {} m past each boundary{}. switched: the ground embedding switched at each \
         boundary; best fixed: the best single pool ground's embedding held throughout; ppo: the \
         ground-blind baseline of the same seed; estimated (a blob with a ground estimator): the controller \
         picks the embedding itself — return (share of cycles naming the ground under the torso, mean \
         cycles to name a new ground after a boundary).\n\n\
         | robot | course | seed | switched | best fixed (ground) | ppo | switched − best fixed | estimated |\n|---|---|---|---|---|---|---|---|\n",
        a.robot.join("`, `"),
        a.episodes,
        EVAL_SEED,
        a.switch_lag_m,
        match a.ground_blend_cycles {
            0 => String::new(),
            k => format!(", eased in over {k} control cycles"),
        }
    );
    let mut rows = Vec::new();
    for robot_name in &a.robot {
        let robot = pool
            .task(&format!("{robot_name}:{}", fixed_grounds[0].name))
            .map_err(anyhow::Error::msg)?
            .robot;
        for name in &a.course {
            let ground = course(&pool, name, a.segment_m)?;
            let task = Task {
                name: format!("{robot_name}:{name}"),
                robot_id: 0,
                ground_id: ground.id,
                robot: robot.clone(),
                course: pool.course_of(&ground),
                ground,
            };
            for (k, bytes) in blobs.iter().enumerate() {
                let policy = strider::files::policy_of(&a.policy[k], bytes)?;
                let ppo = match baselines.get(k) {
                    Some(b) => Some(strider::files::policy_of(&a.ppo[k], b)?),
                    None => None,
                };
                let run = Compared {
                    policy: &policy,
                    index: k,
                    ppo: ppo.as_ref(),
                };
                let (line, row) = course_row(&run, &task, name, &fixed_grounds, &pool, &a)?;
                md.push_str(&line);
                rows.push(row);
            }
        }
    }
    let held = rows
        .iter()
        .filter(|r| r["switched"].as_f64() >= r["best_fixed"].as_f64())
        .count();
    md.push_str(&format!(
        "\nswitched ≥ best fixed on {held} of {} (robot, course, seed).\n",
        rows.len()
    ));
    let estimated: Vec<(f64, f64, f64)> = rows
        .iter()
        .filter_map(|r| {
            let e = r["estimated"]["return"].as_f64()?;
            Some((e, r["switched"].as_f64()?, r["best_fixed"].as_f64()?))
        })
        .collect();
    if !estimated.is_empty() {
        let n = estimated.len() as f64;
        md.push_str(&format!(
            "estimated ≥ best fixed on {} of {}; estimated − switched {:+.1} on average (≥ 0 on {}).\n",
            estimated.iter().filter(|(e, _, b)| e >= b).count(),
            estimated.len(),
            estimated.iter().map(|(e, s, _)| e - s).sum::<f64>() / n,
            estimated.iter().filter(|(e, s, _)| e >= s).count(),
        ));
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let v = json!({
        "robot": a.robot.join(","), "robots": a.robot, "episodes": a.episodes, "segment_m": a.segment_m,
        "switch_lag_m": a.switch_lag_m, "ground_blend_cycles": a.ground_blend_cycles, "courses": rows,
    });
    write_atomic(&a.out.join("terrain.json"), &serde_json::to_vec_pretty(&v)?)?;
    write_atomic(&a.out.join("terrain.md"), md.as_bytes())?;
    println!("{md}");
    Ok(())
}

/// Options of `experiment terrain-paired`.
#[derive(Args)]
pub struct TerrainPairedArgs {
    /// `experiment terrain` output directories of the policies compared (their rows are
    /// pooled: one robot each, or several).
    #[arg(long, required = true, num_args = 1..)]
    this: Vec<PathBuf>,
    /// The directories they are compared with, holding the same (robot, course, seed) rows
    /// (default: the `--this` directories, to compare two conditions of the same runs).
    #[arg(long, num_args = 1..)]
    that: Vec<PathBuf>,
    /// Which return of `--this` is compared.
    #[arg(long, value_enum, default_value_t = Condition::Switched)]
    this_condition: Condition,
    /// Which return of `--that` it is compared with.
    #[arg(long, value_enum, default_value_t = Condition::Switched)]
    that_condition: Condition,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// A return of a terrain row.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Condition {
    /// The ground embedding switched at each boundary by TaskSelect.
    Switched,
    /// The controller's ground estimator picking the embedding (a blob with one).
    Estimated,
}

/// The part of a `terrain.json` the pairing reads.
#[derive(serde::Deserialize)]
struct TerrainFile {
    /// The robot of rows that do not name theirs.
    robot: String,
    courses: Vec<CourseRow>,
}

/// One (robot, course, seed) row of it.
#[derive(serde::Deserialize)]
struct CourseRow {
    robot: Option<String>,
    course: String,
    seed: u64,
    switched: f64,
    best_fixed: f64,
    ppo: Option<f64>,
    estimated: Option<EstimatedRow>,
}

/// The estimated condition of a row.
#[derive(serde::Deserialize)]
struct EstimatedRow {
    #[serde(rename = "return")]
    ret: f64,
}

impl Condition {
    fn name(self) -> &'static str {
        match self {
            Condition::Switched => "switched",
            Condition::Estimated => "estimated",
        }
    }
}

impl CourseRow {
    fn of(&self, c: Condition) -> Option<f64> {
        match c {
            Condition::Switched => Some(self.switched),
            Condition::Estimated => self.estimated.as_ref().map(|e| e.ret),
        }
    }
}

/// Rows by (robot, course) and seed.
type Rows = BTreeMap<(String, String), BTreeMap<u64, CourseRow>>;

/// The rows of `dirs`' `terrain.json`, pooled.
fn pooled(dirs: &[PathBuf]) -> Result<Rows> {
    let mut rows = Rows::new();
    for d in dirs {
        let path = d.join("terrain.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let f: TerrainFile = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a terrain.json", path.display()))?;
        for r in f.courses {
            let robot = r.robot.clone().unwrap_or_else(|| f.robot.clone());
            let unit = rows.entry((robot, r.course.clone())).or_default();
            if unit.insert(r.seed, r).is_some() {
                bail!("{}: a (robot, course, seed) row twice", path.display());
            }
        }
    }
    Ok(rows)
}

/// One condition's return per (robot, course, seed), beside its row.
type Returns<'a> = BTreeMap<(String, String, u64), (f64, &'a CourseRow)>;

/// `c`'s return per (robot, course) and seed, or an error naming a row without it.
fn returns_of(rows: &Rows, c: Condition) -> Result<Returns<'_>> {
    let mut out = BTreeMap::new();
    for ((robot, course), seeds) in rows {
        for (&seed, r) in seeds {
            let v = r.of(c).with_context(|| {
                format!(
                    "{robot} on {course}, seed {seed}: no {} return (a blob without a ground estimator)",
                    c.name()
                )
            })?;
            out.insert((robot.clone(), course.clone(), seed), (v, r));
        }
    }
    Ok(out)
}

/// What one side's returns show: how often they reach the best fixed row, by how much on
/// average, how often they beat the ground-blind baseline, and their mean.
fn side(c: Condition, v: &Returns<'_>) -> serde_json::Value {
    let n = v.len().max(1) as f64;
    json!({
        "condition": c,
        "at_least_best_fixed": v.values().filter(|(x, r)| *x >= r.best_fixed).count(),
        "mean_minus_best_fixed": v.values().map(|(x, r)| x - r.best_fixed).sum::<f64>() / n,
        "above_ppo": v.values().filter(|(x, r)| r.ppo.is_some_and(|p| *x > p)).count(),
        "mean_return": v.values().map(|(x, _)| x).sum::<f64>() / n,
    })
}

/// Runs `experiment terrain-paired`: this − that over the (robot, course, seed) rows both
/// have, in return − best fixed and in the return, with the two-level bootstrap of the
/// other paired comparisons ((robot, course) units, then seeds).
pub fn run_terrain_paired(a: TerrainPairedArgs) -> Result<()> {
    let that_dirs = if a.that.is_empty() { &a.this } else { &a.that };
    let (this_rows, that_rows) = (pooled(&a.this)?, pooled(that_dirs)?);
    let this = returns_of(&this_rows, a.this_condition)?;
    let that = returns_of(&that_rows, a.that_condition)?;
    if !this.keys().eq(that.keys()) {
        bail!("--this and --that hold different (robot, course, seed) rows: pair runs of the same robots, courses and seeds");
    }
    let seeds: Vec<u64> = this_rows
        .values()
        .next()
        .map_or(Vec::new(), |s| s.keys().copied().collect());
    if seeds.is_empty() || this_rows.values().any(|s| !s.keys().eq(seeds.iter())) {
        bail!("every (robot, course) needs the same seeds for the paired interval");
    }
    let diff = |f: fn(f64, &CourseRow) -> f64| -> (f64, [f64; 2]) {
        let d: Vec<Vec<f64>> = seeds
            .iter()
            .map(|&s| {
                this_rows
                    .keys()
                    .map(|(robot, course)| {
                        let k = (robot.clone(), course.clone(), s);
                        let ((x, r), (y, q)) = (this[&k], that[&k]);
                        f(x, r) - f(y, q)
                    })
                    .collect()
            })
            .collect();
        strider::score::paired_diffs(&d)
    };
    let (gap, gap_ci) = diff(|x, r| x - r.best_fixed);
    let (ret, ret_ci) = diff(|x, _| x);
    let rows = this.len();
    let v = json!({
        "rows": rows, "seeds": seeds,
        "this": side(a.this_condition, &this), "that": side(a.that_condition, &that),
        "minus_best_fixed_diff": {"mean": gap, "ci95": gap_ci},
        "return_diff": {"mean": ret, "ci95": ret_ci},
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    for name in ["this", "that"] {
        let s = &v[name];
        println!(
            "{name} ({}): ≥ best fixed on {} of {rows}, − best fixed {:+.0} on average, above ppo on {}, mean {:.0}",
            s["condition"].as_str().unwrap_or("?"),
            s["at_least_best_fixed"],
            s["mean_minus_best_fixed"].as_f64().unwrap_or(f64::NAN),
            s["above_ppo"],
            s["mean_return"].as_f64().unwrap_or(f64::NAN),
        );
    }
    println!("this − that, paired over the {rows} (robot, course, seed) rows [95 % CI, two-level bootstrap]:");
    println!(
        "  return − best fixed {gap:+.0} [{:+.0}, {:+.0}]",
        gap_ci[0], gap_ci[1]
    );
    println!("  return {ret:+.0} [{:+.0}, {:+.0}]", ret_ci[0], ret_ci[1]);
    Ok(())
}
