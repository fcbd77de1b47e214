//! Pure physics of Husky Carbon: parameters, leg kinematics, HROM dynamics, thrusters, ground contact, integrators.
//!
//! Not built yet: this crate is a placeholder in the workspace layout.
