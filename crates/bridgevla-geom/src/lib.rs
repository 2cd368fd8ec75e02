//! The 3D geometry of BridgeVLA, free of any neural-network code.
//!
//! Data flows through this crate in one direction:
//! cameras ([`camera`]) turn depth images into a fused world-frame [`cloud`], the
//! [`workspace`] bounds map it into the cube `[-1, 1]^3`, the orthographic
//! [`render`]er draws the three views the model sees, [`heatmap`]s encode targets
//! and decode predictions back to 3D, [`rotation`] discretises orientations into
//! the bins the rotation head predicts, and [`augment`] perturbs clouds and actions
//! jointly for training. [`pose`] holds rigid transforms, [`ply`] reads and writes
//! point-cloud files, [`example`] builds a small tabletop scene,
//! [`limits`] bounds every size a user controls, [`atomic`] replaces files and folders so that a kill never loses the last whole one, and [`cpu`] picks the instruction set of every stage's CPU kernels.

pub mod atomic;
pub mod augment;
pub mod camera;
pub mod cloud;
pub mod cpu;
mod error;
pub mod example;
pub mod heatmap;
pub mod limits;
pub mod ply;
pub mod pose;
pub mod render;
pub mod rotation;
pub mod workspace;

pub use augment::RigidAugmentation;
pub use camera::{Camera, DepthImage, Intrinsics, RgbImage};
pub use cloud::{Cube, Frame, PointCloud, World};
pub use error::{FileError, GeomError, WithPath, choice_by_name};
pub use heatmap::{Decoded, Heatmap, ViewFusion};
pub use pose::Pose;
pub use render::{PixelCoord, Renderer, View, ViewImage};
pub use rotation::{EulerXyz, RotationBins};
pub use workspace::{Bounds, CubePoint, WorldPoint, Zoom};

/// Re-exported so that users of this crate name the same vector types.
pub use glam::{DQuat, DVec3, Quat, Vec3};

/// Result type of this crate.
pub type Result<T, E = GeomError> = std::result::Result<T, E>;
