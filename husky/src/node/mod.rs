//! The process shells of the pure cores: each one wires a core (`husky-controller`,
//! `husky-plant-sim`, the CAN master of `husky-can-driver`, the bridge of
//! `husky-mavlink-bridge`) to its iceoryx2 ports and its devices, and hands its loop to the
//! runtime's node lifecycle ([`husky_runtime::NodeShell`]). The cores themselves depend on no
//! iceoryx2, tracing or runtime.

pub mod can_driver;
pub mod controller;
pub mod mavlink_bridge;
pub mod plant_sim;
