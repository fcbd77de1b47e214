//! The library half of the `husky` binary: what its subcommands share and what the tests drive
//! directly (the in-process scenario runner, the summary).

#![warn(missing_docs)]

pub mod hil_sim;
pub mod introspect;
pub mod latency;
pub mod node;
pub mod ops;
pub mod out;
pub mod plot;
pub mod procs;
pub mod record;
pub mod robot_sim;
pub mod run;
pub mod scenario;
pub mod startcheck;
pub mod summary;
pub mod swap;
