//! This project's episodes -> RLBench's pickles (`bridgevla export rlbench`), written
//! beside each episode's PNGs (which already are RLBench's), so that an episode folder
//! becomes one of PerAct's `all_variations/episodes/episode<N>/` folders and the
//! reference's own PyTorch loaders read the benchmark's demos.
//!
//! What RLBench records and the benchmark does not is written as RLBench writes a field
//! its observation config leaves out: `None` (joint positions and forces, touch forces,
//! the task's low-dimensional state, the random state). `gripper_joint_positions` is
//! derived from the gripper state (0.04 m per finger open, 0 closed).

use crate::demo::{DEMO_CLASS, OBSERVATION_CLASS};
use crate::layout;
use crate::pickle::{Dtype, NdArray, PyValue};
use crate::pickler::to_bytes;
use crate::{Result, RlbenchError};
use bridgevla_data::{Episode, Frame, LazyEpisode};
use bridgevla_geom::WithPath;
use bridgevla_geom::{Camera, atomic};
use std::path::Path;

fn f64_array(shape: Vec<usize>, values: impl IntoIterator<Item = f64>) -> PyValue {
    PyValue::Array(NdArray {
        dtype: Dtype::F64,
        shape,
        data: values.into_iter().flat_map(f64::to_le_bytes).collect(),
    })
}

fn key(s: &str) -> PyValue {
    PyValue::Str(s.into())
}

/// PyRep's camera for ours: negative focal lengths, the rotation's first two columns
/// negated (the inverse of [`crate::demo::CameraParams::to_camera`]).
fn pyrep_camera(name: &str, c: &Camera) -> Vec<(PyValue, PyValue)> {
    let k = c.intrinsics;
    let m = c.extrinsics.to_matrix();
    let cols = [m.x_axis * -1.0, m.y_axis * -1.0, m.z_axis, m.w_axis];
    let extrinsics = (0..4).flat_map(|r| cols.iter().map(move |col| col[r] as f64));
    let intrinsics = [
        -(k.fx as f64),
        0.0,
        k.cx as f64,
        0.0,
        -(k.fy as f64),
        k.cy as f64,
        0.0,
        0.0,
        1.0,
    ];
    vec![
        (
            key(&format!("{name}_camera_extrinsics")),
            f64_array(vec![4, 4], extrinsics),
        ),
        (
            key(&format!("{name}_camera_intrinsics")),
            f64_array(vec![3, 3], intrinsics),
        ),
        (
            key(&format!("{name}_camera_near")),
            PyValue::Float(c.near as f64),
        ),
        (
            key(&format!("{name}_camera_far")),
            PyValue::Float(c.far as f64),
        ),
    ]
}

fn observation(frame: &Frame, names: &[String], cameras: &[Camera], variation: usize) -> PyValue {
    let mut state: Vec<(String, PyValue)> = crate::demo::CAMERAS
        .iter()
        .flat_map(|c| {
            ["rgb", "depth", "mask", "point_cloud"].map(|k| (format!("{c}_{k}"), PyValue::None))
        })
        .collect();
    let pose = frame.gripper_pose.to_xyz_quat().map(|x| x as f64);
    let matrix = frame
        .gripper_pose
        .to_matrix()
        .transpose()
        .to_cols_array()
        .map(|x| x as f64);
    let finger = if frame.gripper_open { 0.04 } else { 0.0 };
    let mut misc: Vec<(PyValue, PyValue)> = names
        .iter()
        .zip(cameras)
        .flat_map(|(n, c)| pyrep_camera(n, c))
        .collect();
    misc.push((key("variation_index"), PyValue::Int(variation as i64)));
    state.extend([
        (
            "joint_velocities".into(),
            f64_array(
                vec![frame.joint_velocities.len()],
                frame.joint_velocities.iter().map(|&v| v as f64),
            ),
        ),
        ("joint_positions".into(), PyValue::None),
        ("joint_forces".into(), PyValue::None),
        (
            "gripper_open".into(),
            PyValue::Float(if frame.gripper_open { 1.0 } else { 0.0 }),
        ),
        ("gripper_pose".into(), f64_array(vec![7], pose)),
        ("gripper_matrix".into(), f64_array(vec![4, 4], matrix)),
        (
            "gripper_joint_positions".into(),
            f64_array(vec![2], [finger, finger]),
        ),
        ("gripper_touch_forces".into(), PyValue::None),
        ("task_low_dim_state".into(), PyValue::None),
        (
            "ignore_collisions".into(),
            f64_array(vec![], [if frame.ignore_collisions { 1.0 } else { 0.0 }]),
        ),
        ("misc".into(), PyValue::Dict(misc)),
    ]);
    PyValue::Object {
        class: OBSERVATION_CLASS.into(),
        state,
    }
}

/// The `rlbench.demo.Demo` of an episode, as PerAct's generator pickles it.
pub fn demo_of(episode: &LazyEpisode) -> Result<PyValue> {
    let ep: &Episode = &episode.episode;
    let observations = ep
        .frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let cams = episode.camera_models(i).ok_or_else(|| {
                RlbenchError::invalid(&episode.dir, format!("no cameras for frame {i}"))
            })?;
            Ok(observation(f, &ep.camera_names, cams, ep.variation))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(PyValue::Object {
        class: DEMO_CLASS.into(),
        state: vec![
            ("_observations".into(), PyValue::List(observations)),
            ("random_seed".into(), PyValue::None),
            ("variation_number".into(), PyValue::Int(ep.variation as i64)),
        ],
    })
}

/// Writes `low_dim_obs.pkl`, `variation_number.pkl` and `variation_descriptions.pkl`
/// into the episode folder `dir`, each crash-safely.
pub fn export_episode(dir: &Path) -> Result<()> {
    let episode = LazyEpisode::open(dir)?;
    let instructions = PyValue::List(
        episode
            .episode
            .instructions
            .iter()
            .map(|s| key(s))
            .collect(),
    );
    for (name, value) in [
        (layout::LOW_DIM_PICKLE, demo_of(&episode)?),
        (
            layout::VARIATION_NUMBER,
            PyValue::Int(episode.episode.variation as i64),
        ),
        (layout::VARIATION_DESCRIPTIONS, instructions),
    ] {
        let path = dir.join(name);
        atomic::write(&path, &to_bytes(&value)).with_path(&path)?;
    }
    Ok(())
}
