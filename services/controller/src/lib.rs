//! The 2 kHz optimisation-free controller of Husky Carbon: gait, ERG, attitude PD, thrust allocation, momentum observer.
//!
//! Not built yet: this crate is a placeholder in the workspace layout.
