//! Whole sessions against the embedded virtual controller: `toolcal demo`
//! (one session of the thesis-like cell, [`demo`]) and `toolcal soak`
//! (thousands of sessions under seeded faults, [`soak`]). Test and
//! demonstration harnesses: they depend on [`crate::virtual_controller`]
//! and on [`crate::service`], and nothing in the production layers
//! (`service`, `serve`, `rws`, `audit`) depends on them.

pub mod demo;
pub mod soak;
