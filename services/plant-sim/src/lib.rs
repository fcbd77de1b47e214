//! The simulated Husky Carbon plant: the HROM with compliant ground and Stribeck friction, RK4.
//!
//! Not built yet: this crate is a placeholder in the workspace layout.
