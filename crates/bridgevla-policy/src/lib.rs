//! A trained BridgeVLA acting on plain observations: cameras (RGB, depth in metres,
//! intrinsics, camera-to-base extrinsics) or a coloured point cloud in the base frame,
//! an instruction and the gripper's state, in; a 6-DoF keyframe [`Action`] out. This
//! crate depends on geometry, data and the model only: what serves actions to a robot
//! never links the simulator or the trainer.
//!
//! [`Preparer`] turns a cloud into the model's inputs, the same way for acting and for
//! training (the trainer adds augmentation and targets on top); [`Policy`] runs the two
//! passes, coarse then zoomed.

mod error;
pub mod policy;
pub mod preparer;

pub use bridgevla_data::Action;
pub use bridgevla_model::RobotState;
pub use error::PolicyError;
pub use policy::{Policy, Prediction, Request};
pub use preparer::{Preparer, SIGMA};

/// Result type of this crate.
pub type Result<T, E = PolicyError> = std::result::Result<T, E>;
