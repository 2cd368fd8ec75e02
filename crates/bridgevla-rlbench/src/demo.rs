//! RLBench's `low_dim_obs.pkl`: a pickled `rlbench.demo.Demo` whose `_observations` are
//! `rlbench.backend.observation.Observation`s with their image fields set to `None`
//! (the images are the PNGs beside it), and its cameras.
//!
//! Cameras: `misc["<camera>_camera_extrinsics"]` is the camera's pose in the world
//! (CoppeliaSim's sensor frame) and `misc["<camera>_camera_intrinsics"]` PyRep's matrix,
//! whose focal lengths are negative: PyRep's `pointcloud_from_depth_and_camera_params`
//! maps pixel `(u, v)` at depth `d` to `R K^-1 (u d, v d, d) + C`. This project's cameras
//! have positive focal lengths (x right, y down); the same world points come out when the
//! sign of each focal length moves into the rotation's matching column:
//! `R' = R diag(sign fx, sign fy, 1)`, `K' = K with |fx|, |fy|`.

use crate::pickle::PyValue;
use bridgevla_geom::{Camera, Intrinsics, Pose};
use glam::{Mat3, Mat4, Vec3};

pub const DEMO_CLASS: &str = "rlbench.demo.Demo";
pub const OBSERVATION_CLASS: &str = "rlbench.backend.observation.Observation";
/// The classes a `low_dim_obs.pkl` may instantiate.
pub const CLASSES: &[&str] = &[DEMO_CLASS, OBSERVATION_CLASS];

/// RLBench's cameras, in the order its `Observation` lists them.
pub const CAMERAS: [&str; 5] = [
    "left_shoulder",
    "right_shoulder",
    "overhead",
    "wrist",
    "front",
];

/// A camera as RLBench records it, per frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraParams {
    /// Row-major 4x4 camera-to-world matrix (CoppeliaSim's sensor frame).
    pub extrinsics: [[f64; 4]; 4],
    /// Row-major 3x3 PyRep intrinsics (negative focal lengths).
    pub intrinsics: [[f64; 3]; 3],
    pub near: f64,
    pub far: f64,
}

/// One recorded time step.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// `[x, y, z, qx, qy, qz, qw]`, the gripper tip in the world.
    pub gripper_pose: [f64; 7],
    pub gripper_open: bool,
    pub joint_velocities: Vec<f64>,
    /// PerAct's fork records it; upstream RLBench does not.
    pub ignore_collisions: Option<bool>,
    /// Each camera `misc` describes, by name (`front`, `wrist`, ...).
    pub cameras: Vec<(String, CameraParams)>,
}

/// A demonstration's low-dimensional stream.
#[derive(Debug, Clone, PartialEq)]
pub struct Demo {
    pub observations: Vec<Observation>,
    /// PerAct's fork sets it (also written to `variation_number.pkl`).
    pub variation_number: Option<usize>,
}

/// Reads `low_dim_obs.pkl`'s bytes.
pub fn read_demo(bytes: &[u8]) -> Result<Demo, String> {
    let demo = crate::pickle::from_bytes(bytes, CLASSES)?;
    match &demo {
        PyValue::Object { class, .. } if class == DEMO_CLASS => {}
        other => return Err(format!("expected a {DEMO_CLASS}, found {}", other.kind())),
    }
    let observations = match demo.attr("_observations") {
        Some(PyValue::List(obs)) => obs,
        Some(other) => return Err(format!("Demo._observations is {}", other.kind())),
        None => return Err("the Demo has no _observations".into()),
    };
    if observations.is_empty() {
        return Err("the Demo has no observations".into());
    }
    let observations = observations
        .iter()
        .enumerate()
        .map(|(i, o)| observation(o).map_err(|e| format!("observation {i}: {e}")))
        .collect::<Result<Vec<_>, _>>()?;
    let variation_number = match demo.attr("variation_number") {
        None | Some(PyValue::None) => None,
        Some(v) => Some(index(v).ok_or_else(|| format!("Demo.variation_number is {}", v.kind()))?),
    };
    Ok(Demo {
        observations,
        variation_number,
    })
}

/// A non-negative integer (`variation_number.pkl`, `Demo.variation_number`).
pub fn index(v: &PyValue) -> Option<usize> {
    v.as_f64()
        .filter(|x| *x >= 0.0 && x.fract() == 0.0 && *x < 1e9)
        .map(|x| x as usize)
}

/// The instruction phrasings of `variation_descriptions.pkl`: a list of str.
pub fn descriptions(v: &PyValue) -> Result<Vec<String>, String> {
    let PyValue::List(items) = v else {
        return Err(format!("expected a list of str, found {}", v.kind()));
    };
    let out = items
        .iter()
        .map(|i| match i {
            PyValue::Str(s) => Ok(s.clone()),
            other => Err(format!(
                "expected a list of str, found {} in it",
                other.kind()
            )),
        })
        .collect::<Result<Vec<_>, _>>()?;
    if out.iter().all(|s| s.trim().is_empty()) {
        return Err("no instruction in it".into());
    }
    Ok(out)
}

fn numbers<const N: usize>(o: &PyValue, name: &str) -> Result<[f64; N], String> {
    let v = o.attr(name).ok_or_else(|| format!("no {name}"))?;
    let values = v
        .as_f64s()
        .ok_or_else(|| format!("{name} is {}, expected {N} numbers", v.kind()))?;
    let array: [f64; N] = values
        .try_into()
        .map_err(|v: Vec<f64>| format!("{name} has {} numbers, expected {N}", v.len()))?;
    if let Some(x) = array.iter().find(|x| !x.is_finite()) {
        return Err(format!("{name} holds {x}"));
    }
    Ok(array)
}

fn flag(v: &PyValue, name: &str) -> Result<bool, String> {
    v.as_f64()
        .filter(|x| x.is_finite())
        .map(|x| x > 0.5)
        .ok_or_else(|| format!("{name} is {}, expected a number", v.kind()))
}

fn observation(o: &PyValue) -> Result<Observation, String> {
    match o {
        PyValue::Object { class, .. } if class == OBSERVATION_CLASS => {}
        other => {
            return Err(format!(
                "expected an {OBSERVATION_CLASS}, found {}",
                other.kind()
            ));
        }
    }
    let gripper_pose = numbers::<7>(o, "gripper_pose")?;
    let gripper_open = flag(
        o.attr("gripper_open").ok_or("no gripper_open")?,
        "gripper_open",
    )?;
    let joint_velocities = match o.attr("joint_velocities") {
        Some(v) => v
            .as_f64s()
            .ok_or_else(|| format!("joint_velocities is {}", v.kind()))?,
        None => return Err("no joint_velocities (the keyframe heuristic needs them)".into()),
    };
    let ignore_collisions = match o.attr("ignore_collisions") {
        None | Some(PyValue::None) => None,
        Some(v) => Some(flag(v, "ignore_collisions")?),
    };
    let misc = o.attr("misc").ok_or("no misc (it holds the cameras)")?;
    let cameras = CAMERAS
        .iter()
        .filter(|c| misc.item(&format!("{c}_camera_extrinsics")).is_some())
        .map(|c| camera_params(misc, c).map(|p| (c.to_string(), p)))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Observation {
        gripper_pose,
        gripper_open,
        joint_velocities,
        ignore_collisions,
        cameras,
    })
}

fn matrix<const R: usize, const C: usize>(
    misc: &PyValue,
    key: &str,
) -> Result<[[f64; C]; R], String> {
    let v = misc.item(key).ok_or_else(|| format!("misc has no {key}"))?;
    let values = match v {
        PyValue::Array(a) if a.shape == [R, C] => a.to_f64(),
        other => {
            return Err(format!(
                "misc[{key:?}] is {}, expected {R}x{C}",
                other.kind()
            ));
        }
    };
    if let Some(x) = values.iter().find(|x| !x.is_finite()) {
        return Err(format!("misc[{key:?}] holds {x}"));
    }
    let mut m = [[0.0; C]; R];
    for (i, x) in values.into_iter().enumerate() {
        m[i / C][i % C] = x;
    }
    Ok(m)
}

fn camera_params(misc: &PyValue, camera: &str) -> Result<CameraParams, String> {
    let scalar = |key: String| {
        misc.item(&key)
            .and_then(PyValue::as_f64)
            .filter(|x| x.is_finite())
            .ok_or_else(|| format!("misc has no number {key}"))
    };
    Ok(CameraParams {
        extrinsics: matrix::<4, 4>(misc, &format!("{camera}_camera_extrinsics"))?,
        intrinsics: matrix::<3, 3>(misc, &format!("{camera}_camera_intrinsics"))?,
        near: scalar(format!("{camera}_camera_near"))?,
        far: scalar(format!("{camera}_camera_far"))?,
    })
}

impl CameraParams {
    /// This project's camera for `width` x `height` images: positive focal lengths,
    /// their signs moved into the extrinsics (see the module's documentation).
    pub fn to_camera(&self, width: usize, height: usize) -> Result<Camera, String> {
        let k = self.intrinsics;
        let (sx, sy) = (k[0][0].signum(), k[1][1].signum());
        if k[0][0] == 0.0 || k[1][1] == 0.0 {
            return Err(format!("intrinsics with a zero focal length: {k:?}"));
        }
        if sx != sy {
            return Err(format!(
                "intrinsics with one negative focal length mirror the image: {k:?}"
            ));
        }
        let intrinsics = Intrinsics::from_matrix([
            [k[0][0].abs() as f32, 0.0, k[0][2] as f32],
            [0.0, k[1][1].abs() as f32, k[1][2] as f32],
            [0.0, 0.0, 1.0],
        ])
        .map_err(|e| e.to_string())?;
        let e = self.extrinsics;
        let col = |j: usize, s: f64| {
            Vec3::new(
                (e[0][j] * s) as f32,
                (e[1][j] * s) as f32,
                (e[2][j] * s) as f32,
            )
        };
        let rotation = Mat3::from_cols(col(0, sx), col(1, sy), col(2, 1.0));
        let translation = Vec3::new(e[0][3] as f32, e[1][3] as f32, e[2][3] as f32);
        let m = Mat4::from_cols(
            rotation.x_axis.extend(0.0),
            rotation.y_axis.extend(0.0),
            rotation.z_axis.extend(0.0),
            translation.extend(1.0),
        );
        let extrinsics = Pose::from_matrix(&m).map_err(|e| format!("camera extrinsics: {e}"))?;
        if !(self.near >= 0.0 && self.near < self.far) {
            return Err(format!(
                "clip planes near {} far {} (need 0 <= near < far)",
                self.near, self.far
            ));
        }
        Ok(Camera {
            width,
            height,
            intrinsics,
            extrinsics,
            near: self.near as f32,
            far: self.far as f32,
        })
    }
}
