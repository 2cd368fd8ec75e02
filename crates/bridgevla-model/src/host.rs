//! In-place access to f32 tensors on the CPU, for code outside this crate that updates
//! tensors where they lie (the optimiser writes each parameter's storage on candle's
//! thread pool). The kernels themselves are private to the crate; this is the small part
//! of their machinery that others may use.
//!
//! - [`with_data`]: read a tensor's values as one contiguous `&[f32]`.
//! - [`cpu_slice`] / [`cpu_slice_mut`]: the contiguous f32 part of a CPU storage, inside a
//!   custom op (`candle_core::InplaceOp2` and friends).
//! - [`for_each_chunk`]: run a closure over disjoint chunks of several output slices on
//!   candle's thread pool (inline when they are small); [`chunk`] cuts the matching input
//!   chunk, [`GRAIN`] is the chunk size that keeps a thread busy enough to pay for it.
//!
//! Each fails with an error naming the op when a tensor is not f32, not contiguous or not
//! on the CPU.

pub use crate::kernels::{cpu_slice, cpu_slice_mut, with_data};
pub use crate::parallel::{GRAIN, chunk, for_each_chunk};
