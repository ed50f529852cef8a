//! The one-command demo: the paper's experiment end to end on a generated environment.
//!
//! [`scene`] writes a deterministic, textured atrium (OBJ + MTL + PNG, about the paper's 39 × 36 × 18 m);
//! [`flights`] lays out the camera flights of the experiment (a ground-level training flight, a
//! medium-coverage test flight near it, and a low-coverage flight high above).

pub mod capture;
pub mod experiment;
pub mod flights;
pub mod protocol;
pub mod puzzle;
pub mod scene;
