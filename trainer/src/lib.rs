//! strider's trainer as a library: PPO over a pool of robot × ground tasks for the
//! GNN-embedding policy and its MLP baselines, evaluation and hardware-in-the-loop runs of
//! exported blobs. The `strider` command line (`src/main.rs`, `src/cmd/`) is a thin layer
//! over it.
//!
//! The layers, each importing only from those above it:
//!
//! 1. [`kernels`] — the `Real` scalar trait, the matrix product, the element and graph-row
//!    loops and their AVX-512F compilations (the same bits as the portable loops).
//! 2. [`nn`] — the layers with their backward passes (dense, tanh, mean aggregation, L2
//!    normalisation, the diagonal Gaussian).
//! 3. [`model`] — the GNN-embedding network and the MLPs (policy and value), their
//!    parameter layout, initialisation, and export into the runtime's blob
//!    ([`blob_writer`] builds the manifest).
//! 4. [`ppo`] — the hyper-parameters, rollout, GAE, the minibatch update and Adam, and the
//!    update's two-thread lockstep; [`td3`] — off-policy fine-tuning of the same network.
//! 5. [`train`], [`checkpoint`], [`distill`], [`eval`], [`hil`], [`estimator`] — a training
//!    run in a directory, its checkpoints, its teachers, deterministic evaluation with the
//!    runtime's forward pass, hardware-in-the-loop runs, and fitting a ground estimator to a
//!    frozen policy; [`tasks`] and [`files`] serve them.
//! 6. [`score`] — the specialist-normalised score and its intervals; [`plot`] and
//!    [`render`] — learning curves and drawings of episodes.
//!
//! The blob format, the observation layout and the deployed forward pass are the
//! runtime's (`strider_runtime`); the simulator is `strider_sim`.

#![deny(unsafe_op_in_unsafe_fn)]
#![deny(clippy::undocumented_unsafe_blocks)]

pub mod blob_writer;
pub mod checkpoint;
pub mod distill;
pub mod estimator;
pub mod eval;
pub mod files;
pub mod hil;
pub mod init;
pub mod kernels;
pub mod model;
pub mod nn;
pub mod plot;
pub mod ppo;
pub mod render;
pub mod score;
pub mod select;
pub mod tasks;
pub mod td3;
pub mod train;
