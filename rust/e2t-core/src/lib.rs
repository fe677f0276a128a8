//! e2t-core: the numeric inner loops of e2t, in plain Rust (no Python).
//!
//! - [`condition`]: outlier rejection and zero-phase low-pass of a measured reference, per run.
//! - [`resample`]: anti-aliased, linear-phase rational resampling, streaming in blocks.
//! - [`muscle`]: MuJoCo's muscle gain, bias and activation dynamics, vectorised.
//! - [`boxqp`]: projected-Newton box-constrained QP (Tassa, Mansard, Todorov 2014).
//! - [`tendon`]: the per-frame tendon QP of the emg2tendon paper.
//! - [`track`]: e2t's tracking step: next-step activations as the QP variable.
//! - [`window`]: the window index of the training loaders.
//! - [`blosc`]: decoding parts of Blosc-compressed chunks (the loaders' read path).
//! - [`checksum`]: the CRC32C checksums of Zarr v3 chunks and shard indexes.
//!
//! Argument checks fail with [`Error`] (one message), except where an error carries
//! more: [`resample::ResampleError`], [`blosc::BloscError`], [`checksum::ChecksumError`].

pub mod blosc;
pub mod boxqp;
pub mod checksum;
pub mod condition;
pub mod error;
pub mod muscle;
pub mod resample;
pub mod tendon;
pub mod track;
pub mod window;

pub use error::Error;
