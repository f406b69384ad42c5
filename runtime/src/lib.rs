//! strider's `no_std` runtime: what runs on the robot's controller.
//!
//! This crate is the single source of truth for the formats and layouts that the trainer,
//! the simulator and the firmware share. So far it holds:
//! - [`graph`]: the robot graph and the per-node observation layout.
#![no_std]
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod graph;
