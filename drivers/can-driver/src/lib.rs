//! CANopen CiA 402 master for the ELMO joint drives over SocketCAN, with simulated drives.
//!
//! Not built yet: this crate is a placeholder in the workspace layout.
