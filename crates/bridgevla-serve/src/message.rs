//! An observation map off the wire -> what the policy acts on; a prediction -> the reply.
//!
//! Observation keys: `instruction` (str); then `point_cloud` (N x 3, metres, base frame)
//! with `colors` (N x 3 |u1), or `cameras`: camera name -> `{rgb: H x W x 3 |u1, depth:
//! H x W metres, intrinsics: 3 x 3, extrinsics: 4 x 4 camera-to-base}` (x right, y down,
//! z forward); optional `gripper_open` (bool, default true), `actions_taken` (the
//! keyframe actions already taken this episode, 0 for the first; required by a policy
//! trained with the step in its prompt) and `return_heatmaps` (bool).
//! A depth pixel that is 0, negative or not finite has no return and gives no point.

use crate::codec::{ErrorKind, NdArray, WireError, decode_array, get, key_text};
use bridgevla_data::CameraFrame;
use bridgevla_geom::{Camera, DepthImage, Intrinsics, PointCloud, Pose, RgbImage, World, limits};
use bridgevla_policy::{Request, RobotState};
use rmpv::Value;

/// Nesting a message may have (an observation needs 4 levels).
const MAX_DEPTH: usize = 32;

/// What the robot sees.
#[derive(Debug, Clone)]
pub enum Input {
    /// A coloured point cloud in the base frame.
    Cloud(PointCloud<World>),
    /// RGB-D cameras, by name.
    Cameras(Vec<(String, CameraFrame)>),
}

/// A decoded, checked observation.
#[derive(Debug, Clone)]
pub struct ObservationMessage {
    pub instruction: String,
    pub input: Input,
    pub gripper_open: bool,
    /// Keyframe actions already taken in the episode, when the client counts them.
    pub actions_taken: Option<usize>,
    pub return_heatmaps: bool,
}

impl ObservationMessage {
    /// What the policy acts on: the cloud as sent, or the cameras fused into one
    /// base-frame cloud (read in place, not copied). The one way from a message to a
    /// [`Request`], for the server's queue and for [`crate::answer`].
    pub fn into_request(self) -> Result<Request, WireError> {
        let cloud = match self.input {
            Input::Cloud(cloud) => cloud,
            Input::Cameras(cameras) => {
                let views = cameras.iter().map(|(_, c)| (&c.camera, &c.depth, &c.rgb));
                bridgevla_geom::camera::fuse(views)
                    .map_err(|e| WireError::new(ErrorKind::BadShape, e.to_string()))?
            }
        };
        Ok(Request {
            cloud,
            instruction: self.instruction,
            state: RobotState {
                gripper_open: self.gripper_open,
                actions_taken: self.actions_taken,
            },
        })
    }
}

fn wrong(message: String) -> WireError {
    WireError::new(ErrorKind::WrongType, message)
}

/// Decodes one binary frame (at most `max_bytes`) into an observation.
pub fn decode_observation(bytes: &[u8], max_bytes: usize) -> Result<ObservationMessage, WireError> {
    check_size(bytes.len(), max_bytes)?;
    let value = rmpv::decode::read_value_with_max_depth(&mut &bytes[..], MAX_DEPTH)
        .map_err(|e| WireError::new(ErrorKind::NotMsgpack, format!("not msgpack: {e}")))?;
    decode_observation_value(&value, max_bytes)
}

/// Refuses a message (or body) of `len` bytes over `max_bytes`.
pub fn check_size(len: usize, max_bytes: usize) -> Result<(), WireError> {
    if len > max_bytes {
        return Err(WireError::new(
            ErrorKind::TooLarge,
            format!("the message is {len} bytes, over the {max_bytes}-byte limit"),
        ));
    }
    Ok(())
}

/// An observation already parsed (from msgpack, or from a JSON body whose arrays are
/// nested lists).
pub fn decode_observation_value(
    value: &Value,
    max_bytes: usize,
) -> Result<ObservationMessage, WireError> {
    let Value::Map(map) = value else {
        return Err(WireError::new(
            ErrorKind::NotMsgpack,
            "the message must be a msgpack map of observation keys",
        ));
    };
    let instruction = match get(map, "instruction") {
        None => {
            return Err(WireError::new(ErrorKind::MissingKey, "no \"instruction\""));
        }
        Some(v) => v
            .as_str()
            .filter(|s| !s.trim().is_empty())
            .ok_or_else(|| wrong("\"instruction\" must be a non-empty string".into()))?
            .to_string(),
    };
    let flag = |key: &str, default: bool| match get(map, key) {
        None | Some(Value::Nil) => Ok(default),
        Some(Value::Boolean(b)) => Ok(*b),
        Some(_) => Err(wrong(format!("\"{key}\" must be true or false"))),
    };
    let input = match (get(map, "point_cloud"), get(map, "cameras")) {
        (Some(cloud), None) => Input::Cloud(decode_cloud(cloud, get(map, "colors"), max_bytes)?),
        (None, Some(cameras)) => Input::Cameras(decode_cameras(cameras, max_bytes)?),
        (Some(_), Some(_)) => {
            return Err(wrong(
                "give \"point_cloud\" or \"cameras\", not both".into(),
            ));
        }
        (None, None) => {
            return Err(WireError::new(
                ErrorKind::MissingKey,
                "no \"point_cloud\" and no \"cameras\"",
            ));
        }
    };
    Ok(ObservationMessage {
        instruction,
        input,
        gripper_open: flag("gripper_open", true)?,
        actions_taken: actions_taken(get(map, "actions_taken"))?,
        return_heatmaps: flag("return_heatmaps", false)?,
    })
}

/// The optional `actions_taken`: a non-negative integer under [`limits::MAX_EPISODES`]
/// (an episode of more keyframe actions than that is no episode).
fn actions_taken(value: Option<&Value>) -> Result<Option<usize>, WireError> {
    let Some(value) = value.filter(|v| !v.is_nil()) else {
        return Ok(None);
    };
    let n = value
        .as_u64()
        .and_then(|n| usize::try_from(n).ok())
        .filter(|&n| n < limits::MAX_EPISODES)
        .ok_or_else(|| {
            wrong(format!(
                "\"actions_taken\" must be an integer from 0 to {}, got {value}",
                limits::MAX_EPISODES - 1
            ))
        })?;
    Ok(Some(n))
}

fn shape_error(key: &str, want: &str, shape: &[usize]) -> WireError {
    WireError::new(
        ErrorKind::BadShape,
        format!("{key} must be {want}, got {shape:?}"),
    )
}

fn finite(key: &str, values: &[f32]) -> Result<(), WireError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(WireError::new(
            ErrorKind::NotFinite,
            format!("{key} has {} at index {i}", values[i]),
        )),
        None => Ok(()),
    }
}

fn decode_cloud(
    points: &Value,
    colors: Option<&Value>,
    max_bytes: usize,
) -> Result<PointCloud<World>, WireError> {
    let points = decode_array(points, "point_cloud", max_bytes)?;
    let [n, 3] = points.shape[..] else {
        return Err(shape_error("point_cloud", "N x 3", &points.shape));
    };
    let xyz = points.to_f32("point_cloud")?;
    finite("point_cloud", &xyz)?;
    if n == 0 {
        return Err(WireError::new(
            ErrorKind::EmptyCloud,
            "point_cloud has no point",
        ));
    }
    limits::check("point_cloud's point count", n, limits::MAX_POINTS)
        .map_err(|m| WireError::new(ErrorKind::TooLarge, m))?;
    let colors = colors.ok_or_else(|| {
        WireError::new(
            ErrorKind::MissingKey,
            "point_cloud comes with \"colors\" (N x 3 |u1)",
        )
    })?;
    let colors = decode_array(colors, "colors", max_bytes)?;
    if colors.shape[..] != [n, 3] {
        return Err(shape_error(
            "colors",
            &format!("{n} x 3 (one per point)"),
            &colors.shape,
        ));
    }
    let rgb = colors.to_u8("colors")?;
    let mut cloud = PointCloud::with_capacity(n);
    for (p, c) in xyz.chunks_exact(3).zip(rgb.chunks_exact(3)) {
        cloud.push(
            bridgevla_geom::Vec3::new(p[0], p[1], p[2]),
            [c[0], c[1], c[2]],
        );
    }
    Ok(cloud)
}

fn decode_cameras(
    cameras: &Value,
    max_bytes: usize,
) -> Result<Vec<(String, CameraFrame)>, WireError> {
    let Value::Map(entries) = cameras else {
        return Err(wrong(
            "\"cameras\" must be a map from camera name to camera".into(),
        ));
    };
    if entries.is_empty() {
        return Err(WireError::new(
            ErrorKind::MissingKey,
            "\"cameras\" names no camera",
        ));
    }
    entries
        .iter()
        .map(|(name, camera)| {
            let name = key_text(name)
                .ok_or_else(|| wrong("camera names must be strings".into()))?
                .to_string();
            let frame = decode_camera(&name, camera, max_bytes)?;
            Ok((name, frame))
        })
        .collect()
}

fn decode_camera(name: &str, camera: &Value, max_bytes: usize) -> Result<CameraFrame, WireError> {
    let Value::Map(map) = camera else {
        return Err(wrong(format!(
            "camera {name} must be a map (rgb, depth, intrinsics, extrinsics)"
        )));
    };
    let field = |key: &str| -> Result<NdArray, WireError> {
        let value = get(map, key).ok_or_else(|| {
            WireError::new(
                ErrorKind::MissingKey,
                format!("camera {name} has no \"{key}\""),
            )
        })?;
        decode_array(value, &format!("cameras.{name}.{key}"), max_bytes)
    };
    let (rgb, depth) = (field("rgb")?, field("depth")?);
    let [h, w, 3] = rgb.shape[..] else {
        return Err(shape_error(
            &format!("cameras.{name}.rgb"),
            "H x W x 3",
            &rgb.shape,
        ));
    };
    if depth.shape[..] != [h, w] {
        return Err(shape_error(
            &format!("cameras.{name}.depth"),
            &format!("{h} x {w} like its rgb"),
            &depth.shape,
        ));
    }
    if h == 0 || w == 0 || h.max(w) > limits::MAX_IMAGE_SIDE {
        return Err(shape_error(
            &format!("cameras.{name}.rgb"),
            "1 to 8192 pixels a side",
            &rgb.shape,
        ));
    }
    let k = matrix::<3>(&field("intrinsics")?, &format!("cameras.{name}.intrinsics"))?;
    let e = matrix::<4>(&field("extrinsics")?, &format!("cameras.{name}.extrinsics"))?;
    let bad = |what: &str, e: &dyn std::fmt::Display| {
        WireError::new(ErrorKind::WrongType, format!("cameras.{name}.{what}: {e}"))
    };
    let intrinsics = Intrinsics::from_matrix(k).map_err(|e| bad("intrinsics", &e))?;
    // Row-major on the wire, column-major in glam.
    let m = glam::Mat4::from_cols_array_2d(&e).transpose();
    let extrinsics = Pose::from_matrix(&m).map_err(|e| bad("extrinsics", &e))?;
    // A pixel without a return (0, negative, NaN, inf) gives no point when fused.
    let depth_data = depth.to_f32(&format!("cameras.{name}.depth"))?;
    let pixels = rgb.to_u8(&format!("cameras.{name}.rgb"))?;
    Ok(CameraFrame {
        camera: Camera {
            width: w,
            height: h,
            intrinsics,
            extrinsics,
            near: 0.0,
            far: f32::MAX,
        },
        rgb: RgbImage {
            width: w,
            height: h,
            data: pixels.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        },
        depth: DepthImage {
            width: w,
            height: h,
            data: depth_data,
        },
        mask: vec![0; w * h],
    })
}

/// A row-major N x N matrix of finite numbers.
fn matrix<const N: usize>(a: &NdArray, key: &str) -> Result<[[f32; N]; N], WireError> {
    if a.shape[..] != [N, N] {
        return Err(shape_error(key, &format!("{N} x {N}"), &a.shape));
    }
    let values = a.to_f32(key)?;
    finite(key, &values)?;
    let mut m = [[0.0; N]; N];
    for (i, v) in values.into_iter().enumerate() {
        m[i / N][i % N] = v;
    }
    Ok(m)
}

/// The reply to an observation: the action and both passes' points (base frame), the
/// heatmaps when asked (`[pass, view, H, W]`), and the server's timings.
pub struct Reply<'a> {
    pub action: [f32; 9],
    pub coarse_point: [f32; 3],
    pub fine_point: [f32; 3],
    /// Pass-major, then view: six maps of `size` x `size`.
    pub heatmaps: Option<(&'a [Vec<f32>], usize)>,
    pub infer_ms: f64,
    pub queue_ms: f64,
}

/// The reply's msgpack bytes (str keys, arrays in openpi's encoding).
pub fn encode_reply(reply: &Reply) -> Vec<u8> {
    let mut map = vec![
        (
            Value::from("action"),
            NdArray::from_f32(vec![9], &reply.action).to_value(),
        ),
        (
            Value::from("coarse_point"),
            NdArray::from_f32(vec![3], &reply.coarse_point).to_value(),
        ),
        (
            Value::from("fine_point"),
            NdArray::from_f32(vec![3], &reply.fine_point).to_value(),
        ),
        (
            Value::from("server_timing"),
            Value::Map(vec![
                (Value::from("infer_ms"), Value::F64(reply.infer_ms)),
                (Value::from("queue_ms"), Value::F64(reply.queue_ms)),
            ]),
        ),
    ];
    if let Some((maps, size)) = reply.heatmaps {
        let values: Vec<f32> = maps.iter().flatten().copied().collect();
        let shape = vec![2, maps.len() / 2, size, size];
        map.push((
            Value::from("heatmaps"),
            NdArray::from_f32(shape, &values).to_value(),
        ));
    }
    to_bytes(&Value::Map(map))
}

/// `{"error": {"kind", "message"}}`.
pub fn encode_error(e: &WireError) -> Vec<u8> {
    to_bytes(&Value::Map(vec![(
        Value::from("error"),
        Value::Map(vec![
            (Value::from("kind"), Value::from(e.kind.name())),
            (Value::from("message"), Value::from(e.message.as_str())),
        ]),
    )]))
}

fn to_bytes(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, value);
    out
}

/// A JSON value as msgpack (str keys): the metadata, and a JSON body's observation.
pub fn json_to_value(v: &serde_json::Value) -> Value {
    match v {
        serde_json::Value::Null => Value::Nil,
        serde_json::Value::Bool(b) => Value::Boolean(*b),
        serde_json::Value::Number(n) => match (n.as_u64(), n.as_i64(), n.as_f64()) {
            (Some(u), _, _) => Value::from(u),
            (_, Some(i), _) => Value::from(i),
            (_, _, f) => Value::F64(f.unwrap_or(f64::NAN)),
        },
        serde_json::Value::String(s) => Value::from(s.as_str()),
        serde_json::Value::Array(items) => Value::Array(items.iter().map(json_to_value).collect()),
        serde_json::Value::Object(map) => Value::Map(
            map.iter()
                .map(|(k, v)| (Value::from(k.as_str()), json_to_value(v)))
                .collect(),
        ),
    }
}

/// A JSON value as msgpack bytes.
pub fn json_to_msgpack(value: &serde_json::Value) -> Vec<u8> {
    to_bytes(&json_to_value(value))
}

/// A reply (msgpack bytes) as JSON for a JSON request: arrays become nested lists.
pub fn reply_to_json(reply: &[u8]) -> serde_json::Value {
    fn convert(v: &Value) -> serde_json::Value {
        if let Value::Map(_) = v
            && let Ok(array) = decode_array(v, "reply", usize::MAX)
            && let Ok(values) = array.to_f32("reply")
        {
            return nest(&values, &array.shape);
        }
        match v {
            Value::Map(map) => serde_json::Value::Object(
                map.iter()
                    .map(|(k, v)| (key_text(k).unwrap_or_default().to_string(), convert(v)))
                    .collect(),
            ),
            Value::Array(items) => serde_json::Value::Array(items.iter().map(convert).collect()),
            Value::String(s) => serde_json::Value::from(s.as_str().unwrap_or_default()),
            Value::Boolean(b) => serde_json::Value::from(*b),
            Value::F64(f) => serde_json::Value::from(*f),
            Value::F32(f) => serde_json::Value::from(f64::from(*f)),
            Value::Integer(i) => i
                .as_i64()
                .map_or(serde_json::Value::Null, serde_json::Value::from),
            _ => serde_json::Value::Null,
        }
    }
    fn nest(values: &[f32], shape: &[usize]) -> serde_json::Value {
        match shape.split_first() {
            None => values.first().map_or(serde_json::Value::Null, |&v| {
                serde_json::Value::from(f64::from(v))
            }),
            Some((&n, rest)) => {
                let step = rest.iter().product::<usize>().max(1);
                serde_json::Value::Array(
                    (0..n)
                        .map(|i| nest(&values[i * step..(i + 1) * step], rest))
                        .collect(),
                )
            }
        }
    }
    rmpv::decode::read_value(&mut &reply[..]).map_or(serde_json::Value::Null, |v| convert(&v))
}

/// An observation as a client sends it: `instruction`, `point_cloud` + `colors` or
/// `cameras`, `gripper_open`, `actions_taken` (when known), `return_heatmaps` (str keys;
/// arrays with bin keys).
pub fn encode_observation(obs: &ObservationMessage) -> Vec<u8> {
    let u8s = |shape: Vec<usize>, data: Vec<u8>| NdArray::from_u8(shape, data).to_value();
    let mut map = vec![(
        Value::from("instruction"),
        Value::from(obs.instruction.as_str()),
    )];
    match &obs.input {
        Input::Cloud(cloud) => {
            let xyz: Vec<f32> = cloud.points().iter().flat_map(|p| p.to_array()).collect();
            let rgb: Vec<u8> = cloud.colors().iter().flatten().copied().collect();
            let n = cloud.len();
            map.push((
                Value::from("point_cloud"),
                NdArray::from_f32(vec![n, 3], &xyz).to_value(),
            ));
            map.push((Value::from("colors"), u8s(vec![n, 3], rgb)));
        }
        Input::Cameras(cameras) => {
            let entries = cameras
                .iter()
                .map(|(name, c)| {
                    let (w, h) = (c.camera.width, c.camera.height);
                    let k: Vec<f32> = c
                        .camera
                        .intrinsics
                        .to_matrix()
                        .into_iter()
                        .flatten()
                        .collect();
                    let e = c.camera.extrinsics.to_matrix().transpose().to_cols_array();
                    let rgb: Vec<u8> = c.rgb.data.iter().flatten().copied().collect();
                    let camera = Value::Map(vec![
                        (Value::from("rgb"), u8s(vec![h, w, 3], rgb)),
                        (
                            Value::from("depth"),
                            NdArray::from_f32(vec![h, w], &c.depth.data).to_value(),
                        ),
                        (
                            Value::from("intrinsics"),
                            NdArray::from_f32(vec![3, 3], &k).to_value(),
                        ),
                        (
                            Value::from("extrinsics"),
                            NdArray::from_f32(vec![4, 4], &e).to_value(),
                        ),
                    ]);
                    (Value::from(name.as_str()), camera)
                })
                .collect();
            map.push((Value::from("cameras"), Value::Map(entries)));
        }
    }
    map.push((
        Value::from("gripper_open"),
        Value::Boolean(obs.gripper_open),
    ));
    if let Some(n) = obs.actions_taken {
        map.push((Value::from("actions_taken"), Value::from(n as u64)));
    }
    map.push((
        Value::from("return_heatmaps"),
        Value::Boolean(obs.return_heatmaps),
    ));
    to_bytes(&Value::Map(map))
}
