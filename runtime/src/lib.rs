//! strider's `no_std` runtime: what runs on the robot's controller.
//!
//! This crate is the single source of truth for what the trainer, the simulator and the
//! firmware share, and it allocates nothing:
//! - [`graph`]: the robot graph and the per-node observation layout;
//! - [`blob`]: the policy blob (format in `runtime/FORMAT.md`): encoder and in-place decoder;
//! - [`model`]: the forward pass of GNN-embedding and the MLP baselines;
//! - [`estimator`]: the ground estimator a blob may carry (which ground is under the robot);
//! - [`math`]: its scalar functions (tanh), shared with the trainer;
//! - [`protocol`]: the bus messages, as CAN frames and as serial frames (`runtime/PROTOCOL.md`);
//! - [`controller`]: the sans-IO control loop with its fault handling.
#![no_std]
// No unsafe code, but for the one assembly kernel on hard-float ARM (`kernel.rs`).
#![deny(unsafe_code)]
#![deny(missing_docs)]
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing
    )
)]

pub mod blob;
pub mod controller;
pub mod estimator;
pub mod graph;
mod kernel;
mod le;
pub mod math;
pub mod model;
pub mod protocol;
