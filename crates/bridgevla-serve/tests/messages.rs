//! Every malformed observation gets an error reply naming the problem, and the next good
//! observation is answered as if nothing had happened.

use bridgevla_geom::{Bounds, example};
use bridgevla_model::{BridgeVla, PromptTokenizer, preset, tokenizer::instruction_tokenizer};
use bridgevla_policy::Policy;
use bridgevla_serve::{NdArray, answer, codec};
use candle_core::Device;
use rmpv::Value;

const LIMIT: usize = 8 << 20;

fn policy() -> Policy {
    policy_of(preset::preset("tiny").unwrap())
}

fn policy_of(config: bridgevla_model::PaliGemmaConfig) -> Policy {
    let (model, _) = BridgeVla::random(&config, 0, &Device::Cpu, false).unwrap();
    let tokenizer = PromptTokenizer::new(instruction_tokenizer().unwrap(), &config);
    Policy::new(model, tokenizer, &Device::Cpu).unwrap()
}

fn bytes(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).unwrap();
    out
}

fn u8_array(shape: Vec<usize>, data: Vec<u8>) -> Value {
    NdArray::from_u8(shape, data).to_value()
}

/// The built-in tabletop as `point_cloud` + `colors` (openpi's bin keys inside arrays).
fn cloud_message(extra: Vec<(Value, Value)>) -> Value {
    let cloud = example::tabletop(0.02);
    let xyz: Vec<f32> = cloud.points().iter().flat_map(|p| p.to_array()).collect();
    let rgb: Vec<u8> = cloud.colors().iter().flatten().copied().collect();
    let n = cloud.len();
    let mut map = vec![
        (
            Value::from("instruction"),
            Value::from("push the red button"),
        ),
        (
            Value::from("point_cloud"),
            NdArray::from_f32(vec![n, 3], &xyz).to_value(),
        ),
        (Value::from("colors"), u8_array(vec![n, 3], rgb)),
    ];
    map.extend(extra);
    Value::Map(map)
}

/// One 16 x 12 camera 1 m above a table inside the workspace, looking down.
fn camera(depth: Option<Vec<f32>>, width: usize) -> Value {
    let (w, h) = (width, 12);
    let depth = depth.unwrap_or_else(|| vec![1.0; w * h]);
    let k = [
        10.0,
        0.0,
        w as f32 / 2.0,
        0.0,
        10.0,
        h as f32 / 2.0,
        0.0,
        0.0,
        1.0,
    ];
    // Camera-to-base: z (optical axis) pointing down -z, placed at z = 2.
    let e = [
        1.0, 0.0, 0.0, 0.2, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 2.0, 0.0, 0.0, 0.0, 1.0,
    ];
    let mut map = vec![
        (
            Value::from("rgb"),
            u8_array(vec![h, w, 3], vec![200; w * h * 3]),
        ),
        (
            Value::from("intrinsics"),
            NdArray::from_f32(vec![3, 3], &k).to_value(),
        ),
        (
            Value::from("extrinsics"),
            NdArray::from_f32(vec![4, 4], &e).to_value(),
        ),
    ];
    if !depth.is_empty() {
        map.push((
            Value::from("depth"),
            NdArray::from_f32(vec![h, 16], &depth).to_value(),
        ));
    }
    Value::Map(map)
}

fn cameras_message(front: Value) -> Value {
    Value::Map(vec![
        (
            Value::from("instruction"),
            Value::from("push the red button"),
        ),
        (
            Value::from("cameras"),
            Value::Map(vec![(Value::from("front"), front)]),
        ),
    ])
}

fn decode(reply: &[u8]) -> Value {
    rmpv::decode::read_value(&mut &reply[..]).unwrap()
}

fn error_kind(reply: &Value) -> Option<(String, String)> {
    let map = reply.as_map()?;
    let error = codec::get(map, "error")?.as_map()?;
    let text = |k| {
        codec::get(error, k)
            .and_then(|v| v.as_str())
            .unwrap_or("")
            .to_string()
    };
    Some((text("kind"), text("message")))
}

fn action(reply: &Value) -> Vec<f32> {
    let map = reply.as_map().expect("a map");
    let a = codec::decode_array(codec::get(map, "action").expect("an action"), "action", 64);
    a.unwrap().to_f32("action").unwrap()
}

fn replace(message: &Value, key: &str, value: Value) -> Value {
    let mut map = message.as_map().unwrap().clone();
    map.retain(|(k, _)| codec::key_text(k) != Some(key));
    map.push((Value::from(key), value));
    Value::Map(map)
}

/// A policy trained with the step in its prompt needs the action count, and acts on the
/// count it is sent: the reply's heatmaps are the local policy's at that count.
#[test]
fn a_step_prompt_policy_asks_for_actions_taken() {
    let mut config = preset::preset("tiny").unwrap();
    config.bridgevla.step_prompt = true;
    let policy = policy_of(config);
    let missing = decode(&answer(&policy, &bytes(&cloud_message(vec![])), LIMIT, 0.0));
    let (kind, message) = error_kind(&missing).expect("an error");
    assert_eq!(kind, "missing_key");
    assert!(message.contains("actions_taken"), "{message}");
    let served = |n: i64| {
        let extra = vec![
            (Value::from("actions_taken"), Value::from(n)),
            (Value::from("return_heatmaps"), Value::Boolean(true)),
        ];
        let reply = decode(&answer(&policy, &bytes(&cloud_message(extra)), LIMIT, 0.0));
        let map = reply.as_map().expect("a reply");
        let maps = codec::get(map, "heatmaps").expect("heatmaps");
        codec::decode_array(maps, "heatmaps", 1 << 20)
            .unwrap()
            .to_f32("heatmaps")
            .unwrap()
    };
    let local = |n: usize| {
        let state = bridgevla_policy::RobotState::at(true, n);
        let cloud = example::tabletop(0.02);
        let p = policy
            .act_on_cloud(cloud, "push the red button", state)
            .unwrap();
        let maps = p.heatmaps.iter().flatten();
        maps.flat_map(|m| m.values().to_vec()).collect::<Vec<f32>>()
    };
    assert_eq!(served(0), local(0));
    assert_eq!(served(3), local(3));
    assert_ne!(local(0), local(3), "the count changes what the policy sees");
}

#[test]
fn malformed_messages_get_named_errors_and_the_next_good_one_an_action() {
    let policy = policy();
    let good = bytes(&cloud_message(vec![]));
    let first = action(&decode(&answer(&policy, &good, LIMIT, 0.0)));
    assert_eq!(first.len(), 9);
    let base = cloud_message(vec![]);
    let nan_cloud = NdArray::from_f32(vec![1, 3], &[0.1, f32::NAN, 1.0]).to_value();
    let outside = NdArray::from_f32(vec![1, 3], &[5.0, 5.0, 5.0]).to_value();
    let cases: Vec<(Vec<u8>, &str, &str)> = vec![
        (vec![0xc1], "not_msgpack", "msgpack"),
        (vec![0x82, 0xa1], "not_msgpack", "not msgpack"),
        (bytes(&Value::Array(vec![])), "not_msgpack", "map"),
        (
            bytes(&replace(&base, "instruction", Value::from(3))),
            "wrong_type",
            "instruction",
        ),
        (
            bytes(&Value::Map(vec![(
                Value::from("instruction"),
                Value::from("x"),
            )])),
            "missing_key",
            "point_cloud",
        ),
        (
            bytes(&replace(
                &base,
                "point_cloud",
                NdArray::from_f32(vec![3, 2], &[0.0; 6]).to_value(),
            )),
            "bad_shape",
            "N x 3",
        ),
        (
            bytes(&replace(
                &base,
                "point_cloud",
                u8_array(vec![1, 3], vec![0; 3]),
            )),
            "bad_dtype",
            "point_cloud",
        ),
        (
            bytes(&replace(&base, "point_cloud", nan_cloud)),
            "not_finite",
            "NaN",
        ),
        (
            bytes(&replace(
                &base,
                "point_cloud",
                NdArray::from_f32(vec![0, 3], &[]).to_value(),
            )),
            "empty_cloud",
            "no point",
        ),
        (
            bytes(&replace(
                &replace(&base, "point_cloud", outside),
                "colors",
                u8_array(vec![1, 3], vec![0; 3]),
            )),
            "empty_cloud",
            "workspace",
        ),
        (
            bytes(&replace(&base, "colors", u8_array(vec![2, 3], vec![0; 6]))),
            "bad_shape",
            "colors",
        ),
        (
            bytes(&replace(&base, "gripper_open", Value::from("yes"))),
            "wrong_type",
            "gripper_open",
        ),
        (
            bytes(&replace(&base, "actions_taken", Value::from(-1))),
            "wrong_type",
            "actions_taken",
        ),
        (
            bytes(&replace(&base, "actions_taken", Value::from("2"))),
            "wrong_type",
            "actions_taken",
        ),
        (
            bytes(&cameras_message(camera(Some(vec![]), 16))),
            "missing_key",
            "depth",
        ),
        (
            bytes(&cameras_message(camera(None, 15))),
            "bad_shape",
            "depth",
        ),
        (vec![0x90; LIMIT + 1], "too_large", "limit"),
    ];
    for (frame, kind, text) in cases {
        let reply = decode(&answer(&policy, &frame, LIMIT, 0.0));
        let (got, message) = error_kind(&reply).unwrap_or_else(|| panic!("{kind}: {reply}"));
        assert_eq!(got, kind, "{message}");
        assert!(message.contains(text), "{kind}: {message}");
        let again = action(&decode(&answer(&policy, &good, LIMIT, 0.0)));
        assert_eq!(again, first, "after {kind}");
    }
}

#[test]
fn cameras_are_fused_and_heatmaps_come_back_when_asked() {
    let policy = policy();
    let message = replace(
        &cameras_message(camera(None, 16)),
        "return_heatmaps",
        Value::Boolean(true),
    );
    let reply = decode(&answer(&policy, &bytes(&message), LIMIT, 1.5));
    assert!(error_kind(&reply).is_none(), "{reply}");
    let map = reply.as_map().unwrap();
    let maps =
        codec::decode_array(codec::get(map, "heatmaps").unwrap(), "heatmaps", 1 << 20).unwrap();
    assert_eq!(maps.shape, [2, 3, 28, 28]);
    let fine = codec::decode_array(codec::get(map, "fine_point").unwrap(), "fine", 64).unwrap();
    let fine = fine.to_f32("fine").unwrap();
    assert!(Bounds::RLBENCH.contains(bridgevla_geom::Vec3::new(fine[0], fine[1], fine[2])));
    assert_eq!(action(&reply)[..3], fine[..]);
    let timing = codec::get(map, "server_timing").unwrap().as_map().unwrap();
    assert_eq!(
        codec::get(timing, "queue_ms").and_then(|v| v.as_f64()),
        Some(1.5)
    );
}
