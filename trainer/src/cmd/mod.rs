//! The subcommands, one file each: arguments, then a call into the `strider` library, then
//! what is printed.

pub mod adapt;
pub mod bench;
pub mod controller;
pub mod demo;
pub mod eval;
pub mod experiment;
pub mod export;
pub mod hil;
pub mod inspect;
pub mod render;
pub mod sim;
pub mod train;
