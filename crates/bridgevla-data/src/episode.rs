//! Episodes on disk in the PerAct/RLBench layout:
//!
//! ```text
//! <root>/<task>/all_variations/episodes/episode<N>/
//!     <camera>_rgb/<i>.png      8-bit RGB
//!     <camera>_depth/<i>.png    RLBench's 24-bit depth: d = (R * 65536 + G * 256 + B) / (2^24 - 1),
//!                               metres = near + d * (far - near)
//!     <camera>_mask/<i>.png     object handle = R + 256 G + 65536 B
//!     episode.json              everything else (below)
//! ```
//!
//! `episode.json` holds the task, variation, instructions, seed, the camera names, and per
//! frame the gripper pose `[x, y, z, qx, qy, qz, qw]`, gripper state, joint velocities,
//! the collision flag and each camera's intrinsics, extrinsics (camera to world,
//! row-major 4x4) and near/far planes. Reading gives back exactly what was written
//! (depth at the precision of the 24-bit encoding).

use crate::keyframes::Motion;
use crate::{DataError, Result};
use bridgevla_geom::WithPath;
use bridgevla_geom::camera::fuse;
use bridgevla_geom::{Bounds, Camera, DepthImage, Intrinsics, PointCloud, Pose, RgbImage, World};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// One camera's images at one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    pub camera: Camera,
    pub rgb: RgbImage,
    /// Metres along the optical axis.
    pub depth: DepthImage,
    /// Object handle per pixel (0 = background).
    pub mask: Vec<u32>,
}

/// The world-frame cloud of several cameras' images, fused, uncropped.
pub fn fused_cloud(cameras: &[CameraFrame]) -> bridgevla_geom::Result<PointCloud<World>> {
    fuse(cameras.iter().map(|c| (&c.camera, &c.depth, &c.rgb)))
}

/// One recorded time step.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub gripper_pose: Pose,
    pub gripper_open: bool,
    pub joint_velocities: Vec<f32>,
    pub ignore_collisions: bool,
    /// In the order of [`Episode::camera_names`].
    pub cameras: Vec<CameraFrame>,
}

/// A demonstration.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub task: String,
    pub variation: usize,
    /// The instruction phrasings of the variation.
    pub instructions: Vec<String>,
    pub seed: u64,
    pub camera_names: Vec<String>,
    pub frames: Vec<Frame>,
}

impl Episode {
    /// The folder of episode `index` of `task` under `root`.
    pub fn dir(root: &Path, task: &str, index: usize) -> PathBuf {
        root.join(task)
            .join("all_variations")
            .join("episodes")
            .join(format!("episode{index}"))
    }

    /// The fused world-frame point cloud of all cameras at `frame`, uncropped.
    pub fn fused_cloud(&self, frame: usize) -> Result<PointCloud<World>> {
        let f = self.frames.get(frame).ok_or_else(|| {
            DataError::Invalid(format!(
                "frame {frame} of an episode with {} frames",
                self.frames.len()
            ))
        })?;
        fused_cloud(&f.cameras).map_err(|e| DataError::Invalid(format!("frame {frame}: {e}")))
    }

    /// The model's input cloud at `frame`: all cameras fused, non-finite and
    /// out-of-workspace points dropped.
    pub fn cloud(&self, frame: usize, bounds: &Bounds) -> Result<PointCloud<World>> {
        let mut cloud = self.fused_cloud(frame)?;
        cloud.crop(bounds);
        Ok(cloud)
    }

    /// The motion stream the keyframe heuristic reads.
    pub fn motion(&self) -> Vec<Motion> {
        self.frames
            .iter()
            .map(|f| Motion {
                gripper_open: f.gripper_open,
                joint_velocities: f.joint_velocities.clone(),
            })
            .collect()
    }
}

#[derive(Serialize, Deserialize)]
struct CameraMeta {
    width: usize,
    height: usize,
    intrinsics: [[f32; 3]; 3],
    extrinsics: [[f32; 4]; 4],
    near: f32,
    far: f32,
}

#[derive(Serialize, Deserialize)]
struct FrameMeta {
    gripper_pose: [f32; 7],
    gripper_open: bool,
    joint_velocities: Vec<f32>,
    ignore_collisions: bool,
    cameras: Vec<CameraMeta>,
}

#[derive(Serialize, Deserialize)]
struct EpisodeMeta {
    format: String,
    task: String,
    variation: usize,
    instructions: Vec<String>,
    seed: u64,
    cameras: Vec<String>,
    frames: Vec<FrameMeta>,
    /// Where an imported episode came from (absent for generated ones).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    source: Option<String>,
}

const FORMAT: &str = "bridgevla-episode-1";
const DEPTH_SCALE: f64 = 16_777_215.0; // 2^24 - 1

/// Depth in metres -> RLBench's 24-bit PNG code.
pub fn encode_depth(metres: f32, near: f32, far: f32) -> [u8; 3] {
    let d = ((metres - near) / (far - near)).clamp(0.0, 1.0) as f64;
    let v = (d * DEPTH_SCALE).round() as u32;
    [(v >> 16) as u8, (v >> 8) as u8, v as u8]
}

/// RLBench's 24-bit PNG code -> depth in metres.
pub fn decode_depth(rgb: [u8; 3], near: f32, far: f32) -> f32 {
    let v = rgb[0] as u32 * 65536 + rgb[1] as u32 * 256 + rgb[2] as u32;
    (near as f64 + v as f64 / DEPTH_SCALE * (far - near) as f64) as f32
}

fn save_png(path: &Path, w: usize, h: usize, bytes: Vec<u8>) -> Result<()> {
    let len = bytes.len();
    let img = image::RgbImage::from_raw(w as u32, h as u32, bytes).ok_or_else(|| {
        DataError::Inconsistent {
            path: path.to_path_buf(),
            message: format!("{len} bytes are not a {w}x{h} RGB image"),
        }
    })?;
    Ok(crate::picture::save_rgb(path, &img)
        .map_err(Box::new)
        .with_path(path)?)
}

fn load_png(path: &Path, w: usize, h: usize) -> Result<Vec<[u8; 3]>> {
    let img = image::open(path)
        .map_err(Box::new)
        .with_path(path)?
        .to_rgb8();
    if img.dimensions() != (w as u32, h as u32) {
        return Err(DataError::Inconsistent {
            path: path.to_path_buf(),
            message: format!(
                "image is {}x{}, episode.json says {w}x{h}",
                img.width(),
                img.height()
            ),
        });
    }
    Ok(img.pixels().map(|p| p.0).collect())
}

/// Writes frame `i` of camera `name` (RGB, 24-bit depth and mask PNGs, each in its
/// `<name>_<kind>/` folder).
fn write_camera_frame(dir: &Path, i: usize, name: &str, c: &CameraFrame) -> Result<()> {
    let (w, h) = (c.camera.width, c.camera.height);
    let n = w * h;
    if c.rgb.data.len() != n || c.depth.data.len() != n || c.mask.len() != n {
        return Err(DataError::Invalid(format!(
            "frame {i} camera {name}: images must have {w}x{h} pixels"
        )));
    }
    let rgb = c.rgb.data.iter().flatten().copied().collect::<Vec<u8>>();
    let depth = c
        .depth
        .data
        .iter()
        .flat_map(|&d| encode_depth(d, c.camera.near, c.camera.far))
        .collect();
    let mask = c
        .mask
        .iter()
        .flat_map(|&m| [m as u8, (m >> 8) as u8, (m >> 16) as u8])
        .collect();
    for (kind, bytes) in [("rgb", rgb), ("depth", depth), ("mask", mask)] {
        let folder = dir.join(format!("{name}_{kind}"));
        std::fs::create_dir_all(&folder).with_path(&folder)?;
        save_png(&folder.join(format!("{i}.png")), w, h, bytes)?;
    }
    Ok(())
}

/// What `episode.json` records of a camera.
fn camera_meta(c: &Camera) -> CameraMeta {
    CameraMeta {
        width: c.width,
        height: c.height,
        intrinsics: c.intrinsics.to_matrix(),
        extrinsics: c.extrinsics.to_matrix().transpose().to_cols_array_2d(),
        near: c.near,
        far: c.far,
    }
}

/// Writes an episode into `dir` (created if missing).
pub fn write_episode(dir: &Path, episode: &Episode) -> Result<()> {
    let mut cameras = Vec::with_capacity(episode.frames.len());
    for (i, f) in episode.frames.iter().enumerate() {
        if f.cameras.len() != episode.camera_names.len() {
            return Err(DataError::Invalid(format!(
                "frame {i} has {} cameras, the episode names {}",
                f.cameras.len(),
                episode.camera_names.len()
            )));
        }
        for (name, c) in episode.camera_names.iter().zip(&f.cameras) {
            write_camera_frame(dir, i, name, c)?;
        }
        cameras.push(f.cameras.iter().map(|c| c.camera.clone()).collect());
    }
    write_episode_json(dir, episode, &cameras, None)
}

/// Writes `episode.json` for an episode whose images are already in `dir` (as an
/// importer that copies them does): `cameras[i]` are frame `i`'s camera models, in the
/// order of [`Episode::camera_names`]; the frames' own `cameras` are not read; `source`
/// says where an imported episode came from. Written last and atomically: an episode
/// folder with an `episode.json` is complete.
pub fn write_episode_json(
    dir: &Path,
    episode: &Episode,
    cameras: &[Vec<Camera>],
    source: Option<&str>,
) -> Result<()> {
    if cameras.len() != episode.frames.len() {
        return Err(DataError::Invalid(format!(
            "{} frames but camera models for {}",
            episode.frames.len(),
            cameras.len()
        )));
    }
    let mut frames = Vec::with_capacity(episode.frames.len());
    for (i, (f, cams)) in episode.frames.iter().zip(cameras).enumerate() {
        if cams.len() != episode.camera_names.len() {
            return Err(DataError::Invalid(format!(
                "frame {i} has {} cameras, the episode names {}",
                cams.len(),
                episode.camera_names.len()
            )));
        }
        frames.push(FrameMeta {
            gripper_pose: f.gripper_pose.to_xyz_quat(),
            gripper_open: f.gripper_open,
            joint_velocities: f.joint_velocities.clone(),
            ignore_collisions: f.ignore_collisions,
            cameras: cams.iter().map(camera_meta).collect(),
        });
    }
    let meta = EpisodeMeta {
        format: FORMAT.into(),
        task: episode.task.clone(),
        variation: episode.variation,
        instructions: episode.instructions.clone(),
        seed: episode.seed,
        cameras: episode.camera_names.clone(),
        frames,
        source: source.map(String::from),
    };
    let path = dir.join("episode.json");
    let text = serde_json::to_string(&meta).with_path(&path)?;
    Ok(bridgevla_geom::atomic::write(&path, text.as_bytes()).with_path(&path)?)
}

/// Reads an episode folder written by [`write_episode`].
pub fn read_episode(dir: &Path) -> Result<Episode> {
    let lazy = LazyEpisode::open(dir)?;
    let mut episode = lazy.episode.clone();
    for (i, frame) in episode.frames.iter_mut().enumerate() {
        frame.cameras = lazy.cameras(i)?;
    }
    Ok(episode)
}

/// An episode whose low-dimensional stream is in memory and whose images stay on
/// disk until a frame is asked for (a trainer touches a few frames of many episodes).
#[derive(Debug, Clone)]
pub struct LazyEpisode {
    pub dir: PathBuf,
    /// Every frame, with empty `cameras`.
    pub episode: Episode,
    /// Where an imported episode came from.
    pub source: Option<String>,
    cameras: Vec<Vec<Camera>>,
}

/// What an episode must have before any frame is read: frames (and not too many),
/// cameras, instructions, and sane image sizes and depth ranges.
fn check_meta(meta: &EpisodeMeta) -> std::result::Result<(), String> {
    use bridgevla_geom::limits;
    if meta.frames.is_empty() {
        return Err("the episode has no frames".into());
    }
    limits::check(
        "the number of frames",
        meta.frames.len(),
        limits::MAX_FRAMES,
    )?;
    if meta.cameras.is_empty() {
        return Err("the episode names no cameras".into());
    }
    if meta.instructions.iter().all(|i| i.trim().is_empty()) {
        return Err("the episode has no instructions".into());
    }
    for (i, f) in meta.frames.iter().enumerate() {
        for (name, c) in meta.cameras.iter().zip(&f.cameras) {
            let side = c.width.max(c.height);
            if c.width == 0 || c.height == 0 || side > limits::MAX_IMAGE_SIDE {
                return Err(format!(
                    "frame {i} camera {name}: {}x{} images (each side must be 1 to {})",
                    c.width,
                    c.height,
                    limits::MAX_IMAGE_SIDE
                ));
            }
            if !(c.near.is_finite() && c.far.is_finite() && 0.0 <= c.near && c.near < c.far) {
                return Err(format!(
                    "frame {i} camera {name}: depth range near {} far {} (need 0 <= near < far)",
                    c.near, c.far
                ));
            }
        }
    }
    Ok(())
}

/// Checks that a PNG exists with the size `episode.json` gives, reading its header only.
fn check_png(path: &Path, w: usize, h: usize) -> Result<()> {
    let reader = image::ImageReader::open(path)
        .with_path(path)?
        .with_guessed_format()
        .with_path(path)?;
    let (pw, ph) = reader.into_dimensions().map_err(Box::new).with_path(path)?;
    if (pw as usize, ph as usize) != (w, h) {
        return Err(DataError::Inconsistent {
            path: path.to_path_buf(),
            message: format!("image is {pw}x{ph}, episode.json says {w}x{h}"),
        });
    }
    Ok(())
}

impl LazyEpisode {
    /// The cameras of frame `i` (size, intrinsics, extrinsics), without reading an image.
    pub fn camera_models(&self, i: usize) -> Option<&[Camera]> {
        self.cameras.get(i).map(Vec::as_slice)
    }

    /// Images on disk: three per camera and frame (RGB, depth, mask).
    pub fn image_count(&self) -> usize {
        3 * self.len() * self.episode.camera_names.len()
    }

    /// Checks every image of every frame (that it exists and its header gives the
    /// recorded size) without decoding it: a corrupt or missing frame is found before
    /// training starts, not hours in.
    pub fn verify(&self) -> Result<()> {
        for (i, cams) in self.cameras.iter().enumerate() {
            for (name, camera) in self.episode.camera_names.iter().zip(cams) {
                for kind in ["rgb", "depth", "mask"] {
                    let path = self.dir.join(format!("{name}_{kind}/{i}.png"));
                    check_png(&path, camera.width, camera.height)?;
                }
            }
        }
        Ok(())
    }

    /// Reads and checks `episode.json` in `dir`.
    pub fn open(dir: &Path) -> Result<Self> {
        let path = dir.join("episode.json");
        let text = std::fs::read_to_string(&path).with_path(&path)?;
        let meta: EpisodeMeta =
            serde_json::from_str(&text).map_err(|e| DataError::Inconsistent {
                path: path.clone(),
                message: format!("episode.json is malformed or truncated: {e}"),
            })?;
        if meta.format != FORMAT {
            return Err(DataError::Inconsistent {
                path,
                message: format!("unknown format '{}' (expected {FORMAT})", meta.format),
            });
        }
        let bad = |message: String| DataError::Inconsistent {
            path: path.clone(),
            message,
        };
        check_meta(&meta).map_err(bad)?;
        let mut frames = Vec::with_capacity(meta.frames.len());
        let mut cameras = Vec::with_capacity(meta.frames.len());
        for (i, f) in meta.frames.iter().enumerate() {
            if f.cameras.len() != meta.cameras.len() {
                return Err(bad(format!(
                    "frame {i} lists {} cameras, the episode {}",
                    f.cameras.len(),
                    meta.cameras.len()
                )));
            }
            let mut cams = Vec::with_capacity(f.cameras.len());
            for (name, c) in meta.cameras.iter().zip(&f.cameras) {
                let m = glam::Mat4::from_cols_array_2d(&c.extrinsics).transpose();
                cams.push(Camera {
                    width: c.width,
                    height: c.height,
                    intrinsics: Intrinsics::from_matrix(c.intrinsics)
                        .map_err(|e| bad(format!("frame {i} camera {name}: {e}")))?,
                    extrinsics: Pose::from_matrix(&m)
                        .map_err(|e| bad(format!("frame {i} camera {name} extrinsics: {e}")))?,
                    near: c.near,
                    far: c.far,
                });
            }
            cameras.push(cams);
            frames.push(Frame {
                gripper_pose: Pose::from_xyz_quat(f.gripper_pose)
                    .map_err(|e| bad(format!("frame {i} gripper pose: {e}")))?,
                gripper_open: f.gripper_open,
                joint_velocities: f.joint_velocities.clone(),
                ignore_collisions: f.ignore_collisions,
                cameras: Vec::new(),
            });
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            source: meta.source,
            episode: Episode {
                task: meta.task,
                variation: meta.variation,
                instructions: meta.instructions,
                seed: meta.seed,
                camera_names: meta.cameras,
                frames,
            },
            cameras,
        })
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.episode.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episode.frames.is_empty()
    }

    /// Reads every camera's images of frame `i`.
    pub fn cameras(&self, i: usize) -> Result<Vec<CameraFrame>> {
        let cams = self.cameras.get(i).ok_or_else(|| {
            DataError::Invalid(format!(
                "{}: frame {i} of an episode with {} frames",
                self.dir.display(),
                self.len()
            ))
        })?;
        let dir = &self.dir;
        let mut out = Vec::with_capacity(cams.len());
        for (name, camera) in self.episode.camera_names.iter().zip(cams) {
            let (w, h) = (camera.width, camera.height);
            let rgb = load_png(&dir.join(format!("{name}_rgb/{i}.png")), w, h)?;
            let depth = load_png(&dir.join(format!("{name}_depth/{i}.png")), w, h)?
                .into_iter()
                .map(|p| decode_depth(p, camera.near, camera.far))
                .collect();
            let mask = load_png(&dir.join(format!("{name}_mask/{i}.png")), w, h)?
                .into_iter()
                .map(|p| p[0] as u32 + 256 * p[1] as u32 + 65536 * p[2] as u32)
                .collect();
            out.push(CameraFrame {
                camera: camera.clone(),
                rgb: RgbImage {
                    width: w,
                    height: h,
                    data: rgb,
                },
                depth: DepthImage {
                    width: w,
                    height: h,
                    data: depth,
                },
                mask,
            });
        }
        Ok(out)
    }

    /// The model's input cloud at frame `i` (all cameras fused, cropped to `bounds`).
    pub fn cloud(&self, i: usize, bounds: &Bounds) -> Result<PointCloud<World>> {
        let mut cloud = fused_cloud(&self.cameras(i)?)
            .map_err(|e| DataError::Invalid(format!("{} frame {i}: {e}", self.dir.display())))?;
        cloud.crop(bounds);
        Ok(cloud)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bridgevla_geom::{Quat, Vec3};

    fn episode() -> Episode {
        let (w, h) = (8, 6);
        let camera = Camera {
            width: w,
            height: h,
            intrinsics: Intrinsics::from_fov(w, h, 60.0),
            extrinsics: Camera::look_at(
                Vec3::new(1.0, 0.0, 1.5),
                Vec3::new(0.2, 0.0, 0.8),
                Vec3::Z,
            )
            .unwrap(),
            near: 0.01,
            far: 4.5,
        };
        let frames = (0..3)
            .map(|t| {
                let depth: Vec<f32> = (0..w * h)
                    .map(|i| 0.5 + i as f32 * 0.01 + t as f32 * 0.1)
                    .collect();
                // Store depth at the precision the format keeps.
                let depth = depth
                    .into_iter()
                    .map(|d| decode_depth(encode_depth(d, 0.01, 4.5), 0.01, 4.5))
                    .collect();
                Frame {
                    gripper_pose: Pose::new(
                        Quat::from_rotation_z(0.3 * t as f32),
                        Vec3::new(0.1, 0.2, 0.9),
                    ),
                    gripper_open: t != 1,
                    joint_velocities: vec![0.5, -0.25, t as f32],
                    ignore_collisions: t == 2,
                    cameras: vec![CameraFrame {
                        camera: camera.clone(),
                        rgb: RgbImage {
                            width: w,
                            height: h,
                            data: (0..w * h).map(|i| [i as u8, t as u8, 7]).collect(),
                        },
                        depth: DepthImage {
                            width: w,
                            height: h,
                            data: depth,
                        },
                        mask: (0..w * h)
                            .map(|i| (i as u32) * 40_000 % 16_000_000)
                            .collect(),
                    }],
                }
            })
            .collect();
        Episode {
            task: "open_drawer".into(),
            variation: 2,
            instructions: vec![
                "open the top drawer".into(),
                "grip the top handle and pull".into(),
            ],
            seed: 99,
            camera_names: vec!["front".into()],
            frames,
        }
    }

    #[test]
    fn depth_code_matches_rlbench_formula() {
        let c = encode_depth(1.0, 0.0, 2.0);
        assert_eq!(
            c[0] as u32 * 65536 + c[1] as u32 * 256 + c[2] as u32,
            8_388_608
        );
        assert!((decode_depth(c, 0.0, 2.0) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn round_trip_is_exact() {
        let ep = episode();
        let tmp = tempfile::tempdir().unwrap();
        let dir = Episode::dir(tmp.path(), &ep.task, 0);
        std::fs::create_dir_all(&dir).unwrap();
        write_episode(&dir, &ep).unwrap();
        assert!(dir.join("front_depth/2.png").exists());
        let back = read_episode(&dir).unwrap();
        assert_eq!(back.task, ep.task);
        assert_eq!(back.instructions, ep.instructions);
        for (a, b) in back.frames.iter().zip(&ep.frames) {
            assert_eq!(a.cameras[0].rgb, b.cameras[0].rgb);
            assert_eq!(a.cameras[0].mask, b.cameras[0].mask);
            assert_eq!(a.cameras[0].depth, b.cameras[0].depth);
            assert_eq!(a.gripper_open, b.gripper_open);
            assert_eq!(a.joint_velocities, b.joint_velocities);
            assert!(
                a.gripper_pose
                    .translation
                    .abs_diff_eq(b.gripper_pose.translation, 1e-6)
            );
            let e = &a.cameras[0].camera.extrinsics;
            assert!(
                e.translation
                    .abs_diff_eq(b.cameras[0].camera.extrinsics.translation, 1e-5)
            );
        }
    }

    #[test]
    fn fused_cloud_is_cropped_to_the_workspace() {
        let ep = episode();
        let cloud = ep.cloud(0, &Bounds::RLBENCH).unwrap();
        assert!(!cloud.is_empty());
        assert!(cloud.points().iter().all(|p| Bounds::RLBENCH.contains(*p)));
        assert!(ep.cloud(0, &Bounds::RLBENCH).unwrap().len() <= 48);
        assert!(
            ep.cloud(7, &Bounds::RLBENCH)
                .unwrap_err()
                .to_string()
                .contains("frame 7")
        );
    }

    #[test]
    fn truncated_and_inconsistent_episodes_name_the_problem() {
        let ep = episode();
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("bad");
        std::fs::create_dir_all(&dir).unwrap();
        write_episode(&dir, &ep).unwrap();
        let json = std::fs::read_to_string(dir.join("episode.json")).unwrap();
        std::fs::write(dir.join("episode.json"), &json[..json.len() / 2]).unwrap();
        let e = read_episode(&dir).unwrap_err().to_string();
        assert!(e.contains("episode.json") && e.contains("truncated"), "{e}");
        std::fs::write(dir.join("episode.json"), &json).unwrap();
        std::fs::remove_file(dir.join("front_rgb/1.png")).unwrap();
        let e = read_episode(&dir).unwrap_err().to_string();
        assert!(e.contains("front_rgb/1.png"), "{e}");
        image::RgbImage::new(3, 3)
            .save(dir.join("front_rgb/1.png"))
            .unwrap();
        let e = read_episode(&dir).unwrap_err().to_string();
        assert!(e.contains("3x3") && e.contains("8x6"), "{e}");
    }

    #[test]
    fn episodes_missing_what_every_reader_needs_are_refused_naming_the_file() {
        let ep = episode();
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("empty");
        std::fs::create_dir_all(&dir).unwrap();
        write_episode(&dir, &ep).unwrap();
        let json = std::fs::read_to_string(dir.join("episode.json")).unwrap();
        let good: serde_json::Value = serde_json::from_str(&json).unwrap();
        type Edit = fn(&mut serde_json::Value);
        let edits: [(Edit, &str); 5] = [
            (|v| v["frames"] = serde_json::json!([]), "no frames"),
            (|v| v["cameras"] = serde_json::json!([]), "names no cameras"),
            (
                |v| v["instructions"] = serde_json::json!([]),
                "no instructions",
            ),
            (
                |v| v["frames"][0]["cameras"][0]["width"] = 0.into(),
                "0x6 images",
            ),
            (
                |v| v["frames"][1]["cameras"][0]["far"] = (-1.0).into(),
                "near < far",
            ),
        ];
        for (edit, expect) in edits {
            let mut bad = good.clone();
            edit(&mut bad);
            std::fs::write(dir.join("episode.json"), bad.to_string()).unwrap();
            let e = LazyEpisode::open(&dir).unwrap_err().to_string();
            assert!(
                e.contains(expect) && e.contains("episode.json"),
                "{expect}: {e}"
            );
        }
        // More frames than images: open reads no image, verify finds the missing one.
        let mut more = good.clone();
        let frame = more["frames"][0].clone();
        more["frames"].as_array_mut().unwrap().push(frame);
        std::fs::write(dir.join("episode.json"), more.to_string()).unwrap();
        let lazy = LazyEpisode::open(&dir).unwrap();
        let e = lazy.verify().unwrap_err().to_string();
        assert!(e.contains("front_rgb/3.png"), "{e}");
        std::fs::write(dir.join("episode.json"), &json).unwrap();
        assert!(LazyEpisode::open(&dir).unwrap().verify().is_ok());
        std::fs::write(dir.join("front_mask/2.png"), b"not a png").unwrap();
        let e = LazyEpisode::open(&dir)
            .unwrap()
            .verify()
            .unwrap_err()
            .to_string();
        assert!(e.contains("front_mask/2.png"), "{e}");
    }
}
