//! `bridgevla-record`: evaluation episodes as rerun recordings (`bridgevla eval --record
//! DIR`). [`RerunRecorder`] writes one `.rrd` file per episode,
//! `DIR/<setting>/<task>/seed<S>_episode<EEE>.rrd`, holding on the `action` timeline (one
//! tick per keyframe action):
//!
//! - `world/cameras/<name>`: each camera's pose, intrinsics, RGB and depth (metres);
//! - `world/cloud`: the cameras' fused cloud before the action (base frame, the whole
//!   scene: a policy acts on the part inside its workspace bounds);
//! - `world/action`, `world/expert`: the keyframe pose taken and the expert's of the same
//!   index (axes and a labelled point), `world/coarse`: pass 1's point;
//! - `views/pass<1|2>/<top|front|right>`: the rendered view with the predicted heatmap
//!   over it (red, opacity by probability relative to the map's peak);
//! - `errors/position_m`, `errors/rotation_deg`: the distance from the expert's keyframe;
//! - `log`: the instruction, each action, a motion failure, and the success check, which
//!   is also the scalar `success` (1 or 0) after the last action.
//!
//! Open one in the rerun viewer: `pip install rerun-sdk`, then `rerun FILE.rrd`.

mod views;

use bridgevla_data::{Action, CameraFrame};
use bridgevla_geom::{Pose, WithPath};
use bridgevla_train::TrainError;
use bridgevla_train::eval::ExpertStep;
use bridgevla_train::record::{EpisodeId, EpisodeLog, Recorder, StepSeen};
use re_sdk::{AsComponents, RecordingStream, RecordingStreamBuilder};
use re_sdk_types::archetypes as rr;
use re_sdk_types::components::TextLogLevel;
use re_sdk_types::datatypes::{ChannelDatatype, Quaternion};
use std::path::{Path, PathBuf};

type Result<T> = bridgevla_train::Result<T>;

/// The recordings' timeline: keyframe actions, 0 for the first.
pub const TIMELINE: &str = "action";

/// Writes each episode of an evaluation to its own `.rrd` file under a folder.
#[derive(Debug, Clone)]
pub struct RerunRecorder {
    dir: PathBuf,
}

impl RerunRecorder {
    /// Records under `dir` (its subfolders are made as episodes open).
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self { dir: dir.into() }
    }

    /// Where the recording of `episode` goes.
    pub fn path(&self, episode: &EpisodeId<'_>) -> PathBuf {
        let file = format!("seed{}_episode{:03}.rrd", episode.seed, episode.episode);
        self.dir.join(episode.setting).join(episode.task).join(file)
    }
}

impl Recorder for RerunRecorder {
    fn open(&self, episode: &EpisodeId<'_>) -> Result<Box<dyn EpisodeLog>> {
        let path = self.path(episode);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).with_path(parent)?;
        }
        let name = format!(
            "{} ({}), seed {} episode {}, variation {}",
            episode.task, episode.setting, episode.seed, episode.episode, episode.variation
        );
        let stream = RecordingStreamBuilder::new("bridgevla")
            .recording_name(name)
            .save(&path)
            .map_err(|e| failed(&path, e))?;
        let log = RrdLog {
            stream,
            path,
            steps: 0,
        };
        log.put_static("world", &rr::ViewCoordinates::RIGHT_HAND_Z_UP())?;
        Ok(Box::new(log))
    }
}

fn failed(path: &Path, source: impl std::error::Error + Send + Sync + 'static) -> TrainError {
    TrainError::Record {
        path: path.to_path_buf(),
        source: Box::new(source),
    }
}

/// One episode's open recording.
struct RrdLog {
    stream: RecordingStream,
    path: PathBuf,
    steps: usize,
}

impl RrdLog {
    fn put(&self, entity: &str, what: &impl AsComponents) -> Result<()> {
        (self.stream.log(entity, what)).map_err(|e| failed(&self.path, e))
    }

    fn put_static(&self, entity: &str, what: &impl AsComponents) -> Result<()> {
        (self.stream.log_static(entity, what)).map_err(|e| failed(&self.path, e))
    }

    fn text(&self, text: String, level: &str) -> Result<()> {
        self.put("log", &rr::TextLog::new(text).with_level(level))
    }

    fn cameras(&self, cameras: &[CameraFrame]) -> Result<()> {
        for (i, frame) in cameras.iter().enumerate() {
            let name = bridgevla_sim::CAMERA_NAMES
                .get(i)
                .map_or_else(|| format!("camera{i}"), |n| n.to_string());
            let entity = format!("world/cameras/{name}");
            let camera = &frame.camera;
            self.put(&entity, &transform(&camera.extrinsics))?;
            let k = &camera.intrinsics;
            let (w, h) = (camera.width as u32, camera.height as u32);
            let pinhole =
                rr::Pinhole::from_focal_length_and_resolution([k.fx, k.fy], [w as f32, h as f32])
                    .with_principal_point([k.cx, k.cy]);
            self.put(&format!("{entity}/image"), &pinhole)?;
            let rgb: Vec<u8> = frame.rgb.data.iter().flatten().copied().collect();
            self.put(
                &format!("{entity}/image/rgb"),
                &rr::Image::from_rgb24(rgb, [w, h]),
            )?;
            // The far plane is where nothing was hit: 0, the viewer's "no depth".
            let depth: Vec<u8> = (frame.depth.data.iter())
                .map(|&d| if d >= camera.far { 0.0f32 } else { d })
                .flat_map(f32::to_le_bytes)
                .collect();
            let depth =
                rr::DepthImage::from_data_type_and_bytes(depth, [w, h], ChannelDatatype::F32)
                    .with_meter(1.0);
            self.put(&format!("{entity}/image/depth"), &depth)?;
        }
        Ok(())
    }

    fn cloud(&self, cameras: &[CameraFrame]) -> Result<()> {
        let cloud = bridgevla_data::fused_cloud(cameras)?;
        let points = cloud.points().iter().map(|p| p.to_array());
        let colors = cloud.colors().iter().map(|&[r, g, b]| [r, g, b, 255]);
        let points = rr::Points3D::new(points)
            .with_colors(colors)
            .with_radii([0.003]);
        self.put("world/cloud", &points)
    }

    /// A keyframe pose: axes, and a point labelled with the gripper's state.
    fn keyframe(&self, entity: &str, label: &str, action: &Action) -> Result<()> {
        self.put(entity, &transform(&action.pose))?;
        self.put(entity, &rr::TransformAxes3D::new(0.08))?;
        let gripper = if action.gripper_open {
            "open"
        } else {
            "closed"
        };
        let avoid = if action.ignore_collisions {
            ", ignoring collisions"
        } else {
            ""
        };
        let point = rr::Points3D::new([[0.0f32; 3]])
            .with_radii([0.008])
            .with_labels([format!("{label}: gripper {gripper}{avoid}")]);
        self.put(&format!("{entity}/point"), &point)
    }

    fn errors(&self, beside: &ExpertStep) -> Result<()> {
        let metres = rr::Scalars::new([beside.position_error_m]);
        self.put("errors/position_m", &metres)?;
        let degrees = rr::Scalars::new([beside.rotation_error_deg]);
        self.put("errors/rotation_deg", &degrees)
    }
}

fn transform(pose: &Pose) -> rr::Transform3D {
    let rotation = Quaternion::from_xyzw(pose.rotation.to_array());
    rr::Transform3D::from_translation_rotation(pose.translation.to_array(), rotation)
}

impl EpisodeLog for RrdLog {
    fn step(&mut self, step: &StepSeen<'_>) -> Result<()> {
        self.stream.set_time_sequence(TIMELINE, step.index as i64);
        self.steps = step.index + 1;
        if step.index == 0 {
            self.text(
                format!("instruction: \"{}\"", step.instruction),
                TextLogLevel::INFO,
            )?;
        }
        self.cameras(step.cameras)?;
        self.cloud(step.cameras)?;
        let n = step.index + 1;
        self.keyframe("world/action", &format!("action {n}"), step.action)?;
        if let Some(expert) = step.expert {
            self.keyframe("world/expert", &format!("expert {n}"), expert)?;
        }
        if let Some(beside) = step.beside_expert {
            self.errors(beside)?;
        }
        if let Some(prediction) = step.prediction {
            let coarse = rr::Points3D::new([prediction.coarse.0.to_array()])
                .with_radii([0.01])
                .with_labels(["pass 1"]);
            self.put("world/coarse", &coarse)?;
            views::log_passes(self, prediction)?;
        }
        let v = step.action.to_vector();
        self.text(format!("action {n}: {v:.3?}"), TextLogLevel::INFO)?;
        match step.failure {
            Some(why) => self.text(format!("failed at action {n}: {why}"), TextLogLevel::ERROR),
            None => Ok(()),
        }
    }

    fn finish(self: Box<Self>, success: bool) -> Result<()> {
        self.stream.set_time_sequence(TIMELINE, self.steps as i64);
        self.put("success", &rr::Scalars::new([f64::from(u8::from(success))]))?;
        match success {
            true => self.text("success: the task's check holds".into(), TextLogLevel::INFO)?,
            false => self.text(
                "failure: the task's check does not hold".into(),
                TextLogLevel::WARN,
            )?,
        }
        (self.stream.flush_blocking()).map_err(|e| failed(&self.path, e))
    }
}
