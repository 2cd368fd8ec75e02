//! RLBench episodes -> this project's episodes (`bridgevla import rlbench`).
//!
//! The PNGs are RLBench's own encodings, the same as this project's (8-bit RGB; depth as
//! 24-bit `R * 65536 + G * 256 + B` over `2^24 - 1` between the clip planes; masks as
//! RGB-coded object handles), so they are checked (count, size, 8-bit RGB) and copied;
//! `low_dim_obs.pkl` becomes `episode.json`. Each episode is written as a whole folder,
//! crash-safely; one that is already there from the same source is kept, so a rerun
//! resumes. A broken episode is skipped and reported with its reason.

use crate::demo::{self, CameraParams, Demo};
use crate::layout::{self, SourceEpisode};
use crate::pickle::{self, PyValue};
use crate::{Result, RlbenchError};
use bridgevla_data::{Episode, Frame, LazyEpisode};
use bridgevla_geom::WithPath;
use bridgevla_geom::{Camera, Pose, atomic};
use std::path::{Path, PathBuf};

/// The cameras of PerAct, RVT and BridgeVLA: the default selection.
pub const REFERENCE_CAMERAS: [&str; 4] = ["front", "left_shoulder", "right_shoulder", "wrist"];

/// The largest pickle read (real `low_dim_obs.pkl` files are a few MB).
pub const MAX_PICKLE_BYTES: u64 = 1 << 30;

/// What to import.
#[derive(Debug, Clone, Default)]
pub struct ImportOptions {
    /// Task folders to read (all when `None`).
    pub tasks: Option<Vec<String>>,
    /// Cameras to keep; every one must be in every episode. `None`: those of
    /// [`REFERENCE_CAMERAS`] each episode has.
    pub cameras: Option<Vec<String>>,
}

/// What happened to one source episode.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Imported {
        out: PathBuf,
        frames: usize,
    },
    /// Already imported from the same source by an earlier run.
    Kept {
        out: PathBuf,
    },
    Skipped {
        reason: String,
    },
}

/// Every source episode and its outcome, in order.
#[derive(Debug, Clone, Default)]
pub struct ImportReport {
    pub episodes: Vec<(SourceEpisode, Outcome)>,
}

impl ImportReport {
    fn count(&self, f: impl Fn(&Outcome) -> bool) -> usize {
        self.episodes.iter().filter(|(_, o)| f(o)).count()
    }
    pub fn imported(&self) -> usize {
        self.count(|o| matches!(o, Outcome::Imported { .. }))
    }
    pub fn kept(&self) -> usize {
        self.count(|o| matches!(o, Outcome::Kept { .. }))
    }
    pub fn skipped(&self) -> usize {
        self.count(|o| matches!(o, Outcome::Skipped { .. }))
    }
}

/// Imports every episode under `src` into `out` (`<out>/<task>/all_variations/episodes/
/// episode<N>`, numbered per task in the order of [`layout::find_episodes`]), calling
/// `progress(done, total, episode, outcome)` after each. Fails only when nothing can be read at all, or when `out`
/// already holds a different source's episode where one of these would go.
pub fn import_rlbench(
    src: &Path,
    out: &Path,
    options: &ImportOptions,
    mut progress: impl FnMut(usize, usize, &SourceEpisode, &Outcome),
) -> Result<ImportReport> {
    let sources = layout::find_episodes(src, options.tasks.as_deref())?;
    // Provenance names the dataset itself: another dataset with the same layout is
    // another source.
    let root = std::fs::canonicalize(src).with_path(src)?;
    let mut report = ImportReport::default();
    let mut task = String::new();
    let mut index = 0;
    let total = sources.len();
    for source in sources {
        if source.task != task {
            task = source.task.clone();
            index = 0;
        }
        let out_dir = Episode::dir(out, &source.task, index);
        index += 1;
        let origin = format!("rlbench:{}", root.join(source.relative(src)).display());
        let outcome = match existing(&out_dir, &origin)? {
            true => Outcome::Kept { out: out_dir },
            false => match import_episode(&source, &out_dir, &origin, options) {
                Ok(frames) => Outcome::Imported {
                    out: out_dir,
                    frames,
                },
                Err(e) => Outcome::Skipped {
                    reason: e.to_string(),
                },
            },
        };
        progress(report.episodes.len() + 1, total, &source, &outcome);
        report.episodes.push((source, outcome));
    }
    if report.imported() + report.kept() == 0 {
        let (first, why) = report
            .episodes
            .iter()
            .find_map(|(s, o)| match o {
                Outcome::Skipped { reason } => Some((s.dir.clone(), reason.clone())),
                _ => None,
            })
            .unwrap_or_default();
        return Err(RlbenchError::invalid(
            src,
            format!(
                "no episode could be imported ({} tried; the first, {}: {why})",
                report.episodes.len(),
                first.display()
            ),
        ));
    }
    Ok(report)
}

/// Whether `out_dir` already holds this source's episode; an error if it holds another's.
fn existing(out_dir: &Path, origin: &str) -> Result<bool> {
    if !atomic::recover_dir(out_dir).with_path(out_dir)? {
        return Ok(false);
    }
    match LazyEpisode::open(out_dir) {
        Ok(e) if e.source.as_deref() == Some(origin) => Ok(true),
        Ok(e) => Err(RlbenchError::invalid(
            out_dir,
            format!(
                "already holds an episode from {}, not {origin}: import into a new folder",
                e.source.as_deref().unwrap_or("`bridgevla gen`")
            ),
        )),
        // An unreadable leftover is replaced.
        Err(_) => Ok(false),
    }
}

/// A pickle file's bytes, refusing one larger than [`MAX_PICKLE_BYTES`].
fn pickle_bytes(path: &Path) -> Result<Vec<u8>> {
    let size = std::fs::metadata(path).with_path(path)?.len();
    if size > MAX_PICKLE_BYTES {
        return Err(RlbenchError::invalid(
            path,
            format!("{size} bytes, more than the {MAX_PICKLE_BYTES} read"),
        ));
    }
    Ok(std::fs::read(path).with_path(path)?)
}

fn read_pickle(path: &Path, classes: &[&str]) -> Result<PyValue> {
    pickle::from_bytes(&pickle_bytes(path)?, classes).map_err(|m| RlbenchError::invalid(path, m))
}

fn read_demo(dir: &Path) -> Result<Demo> {
    let path = dir.join(layout::LOW_DIM_PICKLE);
    demo::read_demo(&pickle_bytes(&path)?).map_err(|m| RlbenchError::invalid(&path, m))
}

/// The variation: upstream's folder name, else PerAct's `variation_number.pkl`, else
/// the `Demo`'s own field.
fn variation(source: &SourceEpisode, demo: &Demo) -> Result<usize> {
    if let Some(v) = source.variation {
        return Ok(v);
    }
    let path = source.dir.join(layout::VARIATION_NUMBER);
    if path.exists() {
        let v = read_pickle(&path, &[])?;
        return demo::index(&v).ok_or_else(|| {
            RlbenchError::invalid(&path, format!("expected an int, found {}", v.kind()))
        });
    }
    demo.variation_number.ok_or_else(|| {
        RlbenchError::invalid(
            &path,
            "missing, and the Demo records no variation_number either",
        )
    })
}

fn instructions(source: &SourceEpisode) -> Result<Vec<String>> {
    let v = read_pickle(&source.descriptions, &[])?;
    demo::descriptions(&v).map_err(|m| RlbenchError::invalid(&source.descriptions, m))
}

/// The cameras to import from this episode.
fn camera_names(
    source: &SourceEpisode,
    demo: &Demo,
    options: &ImportOptions,
) -> Result<Vec<String>> {
    let first = &demo.observations[0];
    let described = |c: &str| first.cameras.iter().any(|(n, _)| n == c);
    let has_folders = |c: &str| source.dir.join(format!("{c}_rgb")).is_dir();
    match &options.cameras {
        Some(names) => {
            for c in names {
                if !has_folders(c) {
                    return Err(RlbenchError::invalid(
                        source.dir.join(format!("{c}_rgb")),
                        format!("camera {c:?} was asked for, but its images are missing"),
                    ));
                }
                if !described(c) {
                    return Err(RlbenchError::invalid(
                        source.dir.join(layout::LOW_DIM_PICKLE),
                        format!("misc does not describe camera {c:?}"),
                    ));
                }
            }
            Ok(names.clone())
        }
        None => {
            let names: Vec<String> = REFERENCE_CAMERAS
                .iter()
                .filter(|c| has_folders(c) && described(c))
                .map(|c| c.to_string())
                .collect();
            if names.is_empty() {
                return Err(RlbenchError::invalid(
                    &source.dir,
                    format!(
                        "none of the cameras {REFERENCE_CAMERAS:?} has images and a description"
                    ),
                ));
            }
            Ok(names)
        }
    }
}

/// The size of a PNG, from its header, which must say 8-bit RGB.
fn png_size(path: &Path) -> Result<(usize, usize)> {
    let reader = image::ImageReader::open(path)
        .with_path(path)?
        .with_guessed_format()
        .with_path(path)?;
    use image::ImageDecoder;
    let decoder = reader
        .into_decoder()
        .map_err(|e| RlbenchError::invalid(path, format!("unreadable image: {e}")))?;
    if decoder.color_type() != image::ColorType::Rgb8 {
        return Err(RlbenchError::invalid(
            path,
            format!(
                "a {:?} image; RLBench writes 8-bit RGB (depth as 24 bits in R, G, B)",
                decoder.color_type()
            ),
        ));
    }
    let (w, h) = decoder.dimensions();
    Ok((w as usize, h as usize))
}

/// Checks one camera's three folders: exactly `frames` PNGs each (`0.png`...), all
/// 8-bit RGB of one size, which it returns.
fn check_camera_images(dir: &Path, camera: &str, frames: usize) -> Result<(usize, usize)> {
    let mut size = None;
    for kind in ["rgb", "depth", "mask"] {
        let folder = dir.join(format!("{camera}_{kind}"));
        let count = std::fs::read_dir(&folder)
            .with_path(&folder)?
            .filter_map(|e| e.ok())
            .filter(|e| e.path().extension().is_some_and(|x| x == "png"))
            .count();
        if count != frames {
            return Err(RlbenchError::invalid(
                &folder,
                format!("{count} images, but low_dim_obs.pkl has {frames} frames"),
            ));
        }
        for i in 0..frames {
            let path = folder.join(format!("{i}.png"));
            let this = png_size(&path)?;
            match size {
                None => size = Some(this),
                Some(s) if s != this => {
                    return Err(RlbenchError::invalid(
                        &path,
                        format!(
                            "{}x{}, the camera's other images {}x{}",
                            this.0, this.1, s.0, s.1
                        ),
                    ));
                }
                _ => {}
            }
        }
    }
    size.ok_or_else(|| RlbenchError::invalid(dir, "no frames"))
}

fn camera_of(
    params: Option<&CameraParams>,
    size: (usize, usize),
    name: &str,
    i: usize,
) -> std::result::Result<Camera, String> {
    params
        .ok_or_else(|| format!("frame {i}: misc does not describe camera {name:?}"))?
        .to_camera(size.0, size.1)
        .map_err(|e| format!("frame {i} camera {name}: {e}"))
}

/// One frame's record (without images) and its cameras' models, in the order of `names`
/// (whose images are `sizes`).
fn frame_of(
    o: &demo::Observation,
    i: usize,
    names: &[String],
    sizes: &[(usize, usize)],
) -> std::result::Result<(Frame, Vec<Camera>), String> {
    let cameras = names
        .iter()
        .zip(sizes)
        .map(|(name, &size)| {
            let params = o.cameras.iter().find(|(c, _)| c == name).map(|(_, p)| p);
            camera_of(params, size, name, i)
        })
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let frame = Frame {
        gripper_pose: Pose::from_xyz_quat(o.gripper_pose.map(|x| x as f32))
            .map_err(|e| format!("frame {i} gripper_pose: {e}"))?,
        gripper_open: o.gripper_open,
        joint_velocities: o.joint_velocities.iter().map(|&v| v as f32).collect(),
        ignore_collisions: o.ignore_collisions.unwrap_or(false),
        cameras: vec![],
    };
    Ok((frame, cameras))
}

/// Copies the `frames` PNGs of each camera's three folders from `from` into `to`.
fn copy_images(from: &Path, to: &Path, names: &[String], frames: usize) -> Result<()> {
    for name in names {
        for kind in ["rgb", "depth", "mask"] {
            let (src, dst) = (
                from.join(format!("{name}_{kind}")),
                to.join(format!("{name}_{kind}")),
            );
            std::fs::create_dir_all(&dst).with_path(&dst)?;
            for i in 0..frames {
                let file = format!("{i}.png");
                std::fs::copy(src.join(&file), dst.join(&file)).with_path(src.join(&file))?;
            }
        }
    }
    Ok(())
}

/// Imports one episode into `out_dir`; returns its frame count.
fn import_episode(
    source: &SourceEpisode,
    out_dir: &Path,
    origin: &str,
    options: &ImportOptions,
) -> Result<usize> {
    let demo = read_demo(&source.dir)?;
    let names = camera_names(source, &demo, options)?;
    let n = demo.observations.len();
    let sizes = names
        .iter()
        .map(|c| check_camera_images(&source.dir, c, n))
        .collect::<Result<Vec<_>>>()?;
    let (frames, cameras): (Vec<Frame>, Vec<Vec<Camera>>) = demo
        .observations
        .iter()
        .enumerate()
        .map(|(i, o)| frame_of(o, i, &names, &sizes))
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|m| RlbenchError::invalid(source.dir.join(layout::LOW_DIM_PICKLE), m))?
        .into_iter()
        .unzip();
    let episode = Episode {
        task: source.task.clone(),
        variation: variation(source, &demo)?,
        instructions: instructions(source)?,
        // RLBench keeps numpy's random state, not a seed; imported episodes record 0.
        seed: 0,
        camera_names: names.clone(),
        frames,
    };
    atomic::replace_dir(out_dir, |tmp: &Path| -> Result<()> {
        copy_images(&source.dir, tmp, &names, n)?;
        bridgevla_data::write_episode_json(tmp, &episode, &cameras, Some(origin))?;
        Ok(())
    })?;
    Ok(n)
}
