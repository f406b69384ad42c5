//! `strider inspect FILE.blob`: what a policy blob holds, what it needs, and whether it is
//! intact. On an invalid blob it prints the typed error and exits non-zero.

use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;
use std::path::PathBuf;
use strider_runtime::blob::{self, Policy};
use strider_runtime::controller::Controller;
use strider_runtime::model::{macs, macs_of_graph, Workspace};

/// Options of `inspect`.
#[derive(Args)]
pub struct InspectArgs {
    /// The blob.
    file: PathBuf,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Bytes of RAM the runtime needs to run this policy: the controller (which holds the
/// workspace, sized by the runtime's capacities), and what of the workspace this
/// architecture actually touches.
fn ram(p: &Policy<'_>) -> (usize, usize) {
    let m = &p.manifest;
    let a = &m.arch;
    // The largest graph's: the workspace is sized for the runtime's capacities, and a step
    // of a multi-graph blob touches what its robot's graph needs.
    let views = (0..m.graph_count()).filter_map(|g| m.graph_view(g));
    let (nodes, obs_dim) = views.fold((0, 0), |(n, o), v| {
        (n.max(v.graph.kinds.len()), o.max(v.obs_dim))
    });
    let widest = a.layers.iter().copied().max().unwrap_or(0).max(a.hidden) as usize;
    // The workspace's parts this architecture touches: the normalised observation, two
    // rounds of node features, the neighbour mean, the embedding rows (copied only from an
    // unaligned blob, counted anyway) and the MLP's two layers.
    let used = 4
        * (obs_dim
            + 2 * nodes * (a.hidden as usize).max(strider_runtime::graph::NODE_OBS_DIM)
            + a.hidden as usize
            + a.robot_embed as usize
            + a.env_embed as usize
            + 2 * widest);
    (std::mem::size_of::<Controller<'static>>(), used)
}

/// Runs `inspect`.
pub fn run(a: InspectArgs) -> Result<()> {
    let bytes =
        std::fs::read(&a.file).with_context(|| format!("cannot read {}", a.file.display()))?;
    let p = match Policy::from_bytes(&bytes) {
        Ok(p) => p,
        Err(e) => {
            if a.json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(
                        &json!({"file": a.file.display().to_string(), "valid": false, "error": e.to_string(), "error_kind": format!("{e:?}")})
                    )?
                );
            }
            bail!("{}: invalid policy blob: {e}", a.file.display());
        }
    };
    let m = &p.manifest;
    let (controller_ram, used_ram) = ram(&p);
    let graphs: Vec<_> = (0..m.graph_count())
        .filter_map(|g| m.graph_view(g))
        .map(|v| {
            let robots: Vec<&str> = m
                .robots
                .iter()
                .filter(|r| m.graph_of_robot(r.id).map(|x| x.index) == Some(v.index))
                .map(|r| r.name)
                .collect();
            json!({
                "index": v.index,
                "nodes": v.graph.kinds.len(),
                "joints": v.action_dim,
                "edges": v.graph.edges.chunks(2).map(|e| e.to_vec()).collect::<Vec<_>>(),
                "obs_dim": v.obs_dim,
                "action_dim": v.action_dim,
                "control_period_us": v.control_period_us,
                "macs_per_step": macs_of_graph(&p, v.index),
                "robots": robots,
            })
        })
        .collect();
    let tensors: Vec<_> = m.tensors.iter().map(|t| json!({"role": format!("{:?}", t.role), "offset": t.offset, "rows": t.rows, "cols": t.cols, "bytes": 4 * t.stored_len()})).collect();
    let capacities = json!({
        "max_nodes": strider_runtime::graph::MAX_NODES, "max_hidden": blob::MAX_HIDDEN,
        "max_rounds": blob::MAX_ROUNDS, "max_embed": blob::MAX_EMBED, "max_robots": blob::MAX_ROBOTS,
        "max_grounds": blob::MAX_GROUNDS, "max_layers": blob::MAX_LAYERS, "max_obs": blob::MAX_OBS,
        "max_actions": blob::MAX_ACTIONS, "max_update_layers": blob::MAX_UPDATE_LAYERS,
        "max_graphs": blob::MAX_GRAPHS, "max_estimator_window": blob::MAX_ESTIMATOR_WINDOW,
        "max_estimator_layers": blob::MAX_ESTIMATOR_LAYERS,
    });
    let estimator = m.estimator.as_ref().map(|e| {
        json!({
            "window": e.window, "hidden": e.hidden.iter().collect::<Vec<_>>(),
            "inputs": m.estimator_input_len(),
            "macs_per_estimate": strider_runtime::estimator::estimator_macs(&p),
        })
    });
    let out = json!({
        "file": a.file.display().to_string(),
        "valid": true,
        "format_version": p.format_version(),
        "crc32": format!("0x{:08x}", p.crc()),
        "crc_ok": true,
        "size_bytes": p.size(),
        "tensor_bytes": p.tensor_bytes(),
        "model": format!("{:?}", m.arch.model),
        "method": strider::train::Method::of_kind(m.arch.model).name(),
        "obs_dim": m.arch.obs_dim,
        "action_dim": m.arch.action_dim,
        "hidden": m.arch.hidden,
        "rounds": m.arch.rounds,
        "update_layers": m.arch.update_layers,
        "node_embed": m.arch.node_embed,
        "robot_embed": m.arch.robot_embed,
        "env_embed": m.arch.env_embed,
        "layers": m.arch.layers.iter().collect::<Vec<_>>(),
        "graph": {"nodes": m.graph.kinds.len(), "edges": m.graph.edges.chunks(2).map(|e| e.to_vec()).collect::<Vec<_>>()},
        "graphs": graphs,
        "robots": m.robots.iter().map(|r| r.name).collect::<Vec<_>>(),
        "grounds": m.grounds.iter().map(|g| g.name).collect::<Vec<_>>(),
        "obs_clip": m.obs_clip,
        "control_period_us": m.control_period_us,
        "macs_per_step": macs(&p),
        "ground_estimator": estimator,
        "ram_bytes_controller": controller_ram,
        "ram_bytes_workspace": std::mem::size_of::<Workspace>(),
        "ram_bytes_used_by_this_architecture": used_ram,
        "flash_bytes": p.size(),
        "note": m.note,
        "tensors": tensors,
        "capacities": capacities,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{}: valid strider policy blob, format v{}, CRC-32 {} OK",
            a.file.display(),
            p.format_version(),
            out["crc32"].as_str().unwrap_or("")
        );
        println!(
            "  model      {}: obs {} → actions {}, H {}, T {} (feature update: {} layer(s)), embeddings {} + {} (nodes {}), layers {:?}",
            strider::train::Method::of_kind(m.arch.model).name(),
            m.arch.obs_dim,
            m.arch.action_dim,
            m.arch.hidden,
            m.arch.rounds,
            m.arch.update_layers,
            m.arch.robot_embed,
            m.arch.env_embed,
            m.arch.node_embed,
            m.arch.layers
        );
        for g in graphs.iter() {
            println!(
                "  graph {}    {} nodes, edges {}; every {} µs, {} MACs per step; {} robot(s)",
                g["index"],
                g["nodes"],
                g["edges"],
                g["control_period_us"],
                g["macs_per_step"],
                g["robots"].as_array().map_or(0, |r| r.len())
            );
        }
        println!(
            "  robots     {} ({})",
            m.robots.len(),
            m.robots
                .iter()
                .map(|r| r.name)
                .collect::<Vec<_>>()
                .join(" ")
        );
        println!(
            "  grounds    {} ({})",
            m.grounds.len(),
            m.grounds
                .iter()
                .map(|g| g.name)
                .collect::<Vec<_>>()
                .join(" ")
        );
        println!(
            "  control    every {} µs; observation clip ±{}",
            m.control_period_us, m.obs_clip
        );
        println!(
            "  size       {} bytes in flash ({} of tensors); {} MACs per step",
            p.size(),
            p.tensor_bytes(),
            macs(&p)
        );
        if let Some(e) = &estimator {
            println!(
                "  estimator  names the ground from the last {} steps ({} inputs, hidden {}): {} MACs per estimate",
                e["window"], e["inputs"], e["hidden"], e["macs_per_estimate"]
            );
        }
        println!("  RAM        {} bytes for the controller (workspace {} at capacity; this architecture uses {})", controller_ram, std::mem::size_of::<Workspace>(), used_ram);
        if !m.note.is_empty() {
            println!("  note       {}", m.note);
        }
    }
    Ok(())
}
