//! strider's planar simulator: Hopper-family robots on a family of grounds, on rapier2d,
//! with Gymnasium Hopper-v5 episode semantics.
//!
//! - [`robot`]: what a robot is (plain data) and what follows from it (masses, graph);
//! - [`ground`]: what a ground is (friction and its combine rule, softness, slope, terrain);
//! - [`data`]: the shipped data files, built into the binary;
//! - [`mjcf`]: importing planar MuJoCo models into a robot description;
//! - [`soft`]: MuJoCo's soft-constraint model (joint limits and ground contacts);
//! - [`world`]: the physics of one robot on one ground (rapier multibody + soft constraints);
//! - [`env`](mod@env): Hopper-v5 episodes — reset noise, observation, reward, termination;
//! - [`family`]: robot families, ground families and the task pool (TOML files);
//! - [`rollout`]: the reference rollouts and their CSV layout;
//! - [`batch`]: many environments stepped in parallel (rayon), deterministic per seed;
//! - [`hil`]: the simulator as the robot on the bus, for hardware-in-the-loop runs.
pub mod batch;
pub mod data;
pub mod env;
pub mod family;
pub mod ground;
pub mod hil;
pub mod mjcf;
pub mod robot;
pub mod rollout;
pub mod soft;
pub mod world;
