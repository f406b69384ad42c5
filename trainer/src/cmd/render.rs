//! `strider render`: a policy's episode as a `.gif` animation or an `.svg` still.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use strider::render::render;

/// Options of `render`.
#[derive(Args)]
pub struct RenderArgs {
    /// The policy blob.
    #[arg(long)]
    policy: PathBuf,
    /// The task, `ROBOT:GROUND`.
    #[arg(long)]
    task: String,
    /// Output: `.gif` (animation) or `.svg` (stroboscopic still).
    #[arg(long)]
    out: PathBuf,
    /// Episode seed (as `strider eval`'s first episode).
    #[arg(long, default_value_t = strider::eval::EVAL_SEED)]
    seed: u64,
    /// At most this many control steps.
    #[arg(long, value_parser = crate::cmd::positive::<usize>, default_value_t = 1000)]
    steps: usize,
    /// Pool file (default: the shipped pool).
    #[arg(long)]
    pool: Option<PathBuf>,
}

/// Runs `render`.
pub fn run(a: RenderArgs) -> Result<()> {
    let bytes = strider::files::read_blob(&a.policy)?;
    let policy = strider::files::policy_of(&a.policy, &bytes)?;
    let pool = strider::tasks::load_pool(a.pool.as_deref())?;
    let task = pool.task(&a.task).map_err(anyhow::Error::msg)?;
    let r = render(&policy, &task, a.seed, a.steps, &a.out)?;
    eprintln!(
        "wrote {} ({} frames of a {}-step episode, return {:.1})",
        a.out.display(),
        r.frames,
        r.steps,
        r.ret
    );
    Ok(())
}
