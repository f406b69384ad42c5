//! A run's `[init]` section: starting a run from an exported policy blob instead of a fresh
//! network — fine-tuning a multitask policy on some of its tasks. The blob's network,
//! embedding tables and observation normaliser are loaded (the normaliser then stays as it
//! is, so the inputs mean what they meant to the blob); the critic, which no blob carries,
//! starts fresh.

use crate::ppo::{Ppo, SharedPpo};
use anyhow::{bail, ensure, Context, Result};
use std::path::PathBuf;
use strider_runtime::blob::{Policy, Role};

/// Where a run starts (a fresh network unless `policy` is set).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InitConfig {
    /// A policy blob of the run's method and network sizes, whose robot and ground tables
    /// are the run's pool's (the same names in the same order).
    pub policy: Option<PathBuf>,
    /// The action noise's log standard deviation at the start (default: the network's
    /// initialisation, 0; a fine-tuned policy explores less, e.g. ln 0.3 ≈ −1.2).
    pub log_std: Option<f64>,
    /// Env steps at the start in which only the critic learns (default none): the blob's
    /// policy acts unchanged while the fresh critic learns its returns, so the first policy
    /// updates follow advantages of a fitted critic rather than of a random one.
    pub critic_warmup: Option<u64>,
    /// During `critic_warmup`, hold the policy in place with its Adam moments learning from
    /// its gradients (`ppo::Held`) instead of freezing it: at the thaw its first updates are
    /// of Adam's steady size, where moments at 0 move every weight by about the learning
    /// rate at once. Default off.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub warm_moments: bool,
}

/// Loads the blob `cfg.policy` into the fresh learner `ppo` of a run over the pool's
/// `robots` and `grounds`.
pub fn start_from_blob(
    ppo: &mut Ppo,
    cfg: &InitConfig,
    (robots, grounds): (&[String], &[String]),
) -> Result<()> {
    let Some(path) = &cfg.policy else {
        return Ok(());
    };
    let bytes = std::fs::read(path)
        .with_context(|| format!("[init] policy: cannot read {}", path.display()))?;
    let policy = Policy::from_bytes(&bytes)
        .map_err(|e| anyhow::anyhow!("[init] policy {}: {e}", path.display()))?;
    let m = &policy.manifest;
    let names = |v: &[String]| v.join(", ");
    let blob_robots: Vec<String> = m.robots.iter().map(|r| r.name.to_string()).collect();
    let blob_grounds: Vec<String> = m.grounds.iter().map(|g| g.name.to_string()).collect();
    ensure!(
        blob_robots == robots && blob_grounds == grounds,
        "[init] policy {}: its robots ({}) and grounds ({}) are not the run's pool's ({}; {})",
        path.display(),
        names(&blob_robots),
        names(&blob_grounds),
        names(robots),
        names(grounds)
    );
    ppo.model
        .import_policy(&mut ppo.learner.params, &policy)
        .with_context(|| format!("[init] policy {}", path.display()))?;
    import_normaliser(ppo, &policy)?;
    if let Some(v) = cfg.log_std {
        let at = ppo.model.layout_log_std();
        let joints = ppo.model.spec.joints;
        ppo.learner.params[at..at + joints].fill(v as f32);
    }
    Ok(())
}

/// Loads the blob's observation normaliser into `ppo` and freezes it there.
pub fn import_normaliser(ppo: &mut Ppo, policy: &Policy<'_>) -> Result<()> {
    let (Some(mean), Some(var)) = (policy.tensor(Role::ObsMean), policy.tensor(Role::ObsVar))
    else {
        bail!("the blob has no observation normaliser");
    };
    let od = ppo.model.spec.obs_dim();
    ppo.learner.obs_stat.mean = (0..od).map(|i| mean.get(i) as f64).collect();
    ppo.learner.obs_stat.var = (0..od).map(|i| var.get(i) as f64).collect();
    ppo.learner.obs_stat.count = 1e6;
    ppo.freeze_obs_norm = true;
    Ok(())
}

/// Checks the settings before a run starts.
pub fn check(cfg: &InitConfig) -> Result<()> {
    if cfg.log_std.is_some_and(|v| !(-5.0..=2.0).contains(&v)) {
        bail!("[init] log_std must lie in [-5, 2]");
    }
    if cfg.log_std.is_some() && cfg.policy.is_none() {
        bail!("[init] log_std needs an [init] policy");
    }
    if cfg.critic_warmup.is_some() && cfg.policy.is_none() {
        bail!("[init] critic_warmup needs an [init] policy");
    }
    if cfg.warm_moments && cfg.critic_warmup.is_none() {
        bail!("[init] warm_moments needs an [init] critic_warmup");
    }
    Ok(())
}

/// Freezes every learner's policy and `log σ` while the run is inside its critic warm-up
/// and thaws them ([`Ppo::thaw`]) at the first iteration after it (with `warm_moments`,
/// holds and releases them: [`Ppo::hold`]); `per_iteration` is the
/// run's env steps per iteration. Decided from the env steps taken, so a resumed run is
/// where an uninterrupted one would be.
pub fn apply_critic_warmup(shared: &mut SharedPpo, cfg: &InitConfig, per_iteration: u64) {
    let Some(warmup) = cfg.critic_warmup else {
        return;
    };
    let steps = shared.env_steps();
    if steps >= warmup + per_iteration {
        return; // past the thaw: a resumed run's checkpoint holds the restarted step count
    }
    for ppo in &mut shared.parts {
        // Held for the warm-up; released at the first iteration after it, also when a run
        // resumes right there (this process has held nothing yet).
        if cfg.warm_moments {
            if steps >= warmup {
                ppo.hold(None);
            } else if ppo.held.is_none() {
                ppo.hold(Some(ppo.model.actor_mask()));
            }
            continue;
        }
        ppo.frozen = Some(ppo.model.actor_mask());
        if steps >= warmup {
            ppo.thaw(None);
        }
    }
}
