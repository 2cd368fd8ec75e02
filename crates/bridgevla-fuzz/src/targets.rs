//! What is fuzzed: each target turns one input into a call of a real reader, on files
//! it writes into its own scratch folder. Errors are the expected answer to most inputs;
//! only panics and hangs are findings.

use bridgevla_data::{LazyEpisode, keyframes, training_pairs, write_episode};
use bridgevla_geom::{Bounds, PointCloud, World, example, ply};
use bridgevla_model::{BridgeVla, PromptTokenizer, preset, tokenizer::instruction_tokenizer};
use candle_core::Device;
use std::path::{Path, PathBuf};

/// What feeds one input to a reader.
type Run = Box<dyn Fn(&[u8])>;

/// A reader under test: its name, the valid inputs the mutations start from, and the
/// call that feeds it one input.
pub struct Target {
    pub name: &'static str,
    pub seeds: Vec<Vec<u8>>,
    run: Run,
}

impl Target {
    fn new(name: &'static str, seeds: Vec<Vec<u8>>, run: impl Fn(&[u8]) + 'static) -> Self {
        Self {
            name,
            seeds,
            run: Box::new(run),
        }
    }

    /// Feeds one input to the reader.
    pub fn run(&self, input: &[u8]) {
        (self.run)(input)
    }
}

/// The names [`by_name`] knows.
pub const NAMES: [&str; 6] = [
    "ply",
    "episode",
    "checkpoint",
    "message",
    "pickle",
    "grounding",
];

/// The target called `name`, set up in a scratch folder under `scratch`.
pub fn by_name(name: &str, scratch: &Path) -> anyhow::Result<Target> {
    let dir = scratch.join(name);
    std::fs::create_dir_all(&dir)?;
    match name {
        "ply" => ply_files(&dir),
        "episode" => episode_files(dir),
        "checkpoint" => checkpoint_files(dir),
        "message" => Ok(messages()),
        "pickle" => pickles(),
        "grounding" => grounding_files(dir),
        other => anyhow::bail!("unknown target {other:?} (known: {})", NAMES.join(", ")),
    }
}

/// `bridgevla_geom::ply::parse_ply`: ASCII and binary files, with and without colours
/// and with an element before the vertices.
fn ply_files(dir: &Path) -> anyhow::Result<Target> {
    let cloud = example::tabletop(0.02);
    let path = dir.join("binary.ply");
    ply::write_ply(&path, &cloud)?;
    let binary = std::fs::read(&path)?;
    let seeds = vec![binary, ascii(&cloud, true), ascii(&cloud, false)];
    Ok(Target::new("ply", seeds, |input| {
        if let Ok(cloud) = ply::parse_ply(input, Path::new("fuzz.ply")) {
            let _ = cloud.check_finite();
        }
    }))
}

/// An ASCII PLY of the first 200 points, with colours and a face element or without.
fn ascii(cloud: &PointCloud<World>, colours: bool) -> Vec<u8> {
    let n = cloud.len().min(200);
    let mut text = format!("ply\nformat ascii 1.0\ncomment fuzz seed\nelement vertex {n}\n");
    text += "property float x\nproperty float y\nproperty double z\n";
    if colours {
        text += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
        text += "element face 1\nproperty list uchar int vertex_indices\n";
    }
    text += "end_header\n";
    for (p, c) in cloud.points().iter().zip(cloud.colors()).take(n) {
        text += &format!("{} {} {}", p.x, p.y, p.z);
        if colours {
            text += &format!(" {} {} {}", c[0], c[1], c[2]);
        }
        text += "\n";
    }
    if colours {
        text += "3 0 1 2\n";
    }
    text.into_bytes()
}

/// `episode.json` of a recorded demo (its images stay valid): opening, checking every
/// image, reading frames, fusing clouds, finding keyframes.
fn episode_files(dir: PathBuf) -> anyhow::Result<Target> {
    let demo = bridgevla_sim::record_expert("push_buttons", 0, 0, 16, &Default::default())?;
    write_episode(&dir, &demo.episode)?;
    let json = std::fs::read(dir.join("episode.json"))?;
    Ok(Target::new("episode", vec![json], move |input| {
        if std::fs::write(dir.join("episode.json"), input).is_err() {
            return;
        }
        let Ok(episode) = LazyEpisode::open(&dir) else {
            return;
        };
        let _ = episode.verify();
        let keys = keyframes(&episode.episode.motion());
        let _ = training_pairs(&keys, episode.len(), 10);
        for frame in [0, episode.len() / 2, episode.len().saturating_sub(1)] {
            let _ = episode.cloud(frame, &Bounds::RLBENCH);
        }
    }))
}

/// A checkpoint folder of the tiny preset: one of `config.json`, `model.safetensors`
/// and `tokenizer.json` is replaced by the input (its first byte picks which), then the
/// folder is loaded as `eval` and `train --init` load it.
fn checkpoint_files(dir: PathBuf) -> anyhow::Result<Target> {
    let config = preset::preset("tiny")?;
    let (model, params) = BridgeVla::random(&config, 0, &Device::Cpu, false)?;
    model.save(&params, &dir)?;
    instruction_tokenizer()?
        .save(dir.join("tokenizer.json"), false)
        .map_err(anyhow::Error::msg)?;
    let read = |name: &str| std::fs::read(dir.join(name));
    let files = [
        ("config.json", read("config.json")?),
        ("model.safetensors", read("model.safetensors")?),
        ("tokenizer.json", read("tokenizer.json")?),
    ];
    let seeds = (0u8..)
        .zip(&files)
        .map(|(i, (_, bytes))| [&[i][..], bytes].concat())
        .collect();
    Ok(Target::new("checkpoint", seeds, move |input| {
        let Some((&pick, content)) = input.split_first() else {
            return;
        };
        let (name, original) = &files[pick as usize % files.len()];
        let path = dir.join(name);
        if std::fs::write(&path, content).is_ok()
            && let Ok((model, _)) = BridgeVla::from_dir(&dir, &Device::Cpu, false, 0)
        {
            let tokenizer = dir.join("tokenizer.json");
            let _ = PromptTokenizer::from_file(&tokenizer, model.config())
                .and_then(|t| t.encode("push the red button"));
        }
        // The other inputs mutate one file of a whole checkpoint again.
        let _ = std::fs::write(&path, original);
    }))
}

/// The size limit the fuzzed decoder runs under (small, so that limits are hit too).
const MESSAGE_LIMIT: usize = 1 << 20;

/// The server's decoder of observation frames (`bridgevla_serve::decode_observation`):
/// a point-cloud message and a two-camera message, as openpi's client packs them.
fn messages() -> Target {
    use bridgevla_serve::NdArray;
    use rmpv::Value;
    let key = |k: &str| Value::Binary(k.as_bytes().to_vec());
    let bytes = |v: &Value| {
        let mut out = Vec::new();
        let _ = rmpv::encode::write_value(&mut out, v);
        out
    };
    let u8s = |shape: Vec<usize>, data: Vec<u8>| NdArray::from_u8(shape, data).to_value();
    let cloud = example::tabletop(0.1);
    let xyz: Vec<f32> = cloud.points().iter().flat_map(|p| p.to_array()).collect();
    let rgb: Vec<u8> = cloud.colors().iter().flatten().copied().collect();
    let n = cloud.len();
    let with_cloud = Value::Map(vec![
        (key("instruction"), Value::from("push the red button")),
        (
            key("point_cloud"),
            NdArray::from_f32(vec![n, 3], &xyz).to_value(),
        ),
        (key("colors"), u8s(vec![n, 3], rgb)),
        (key("gripper_open"), Value::Boolean(false)),
    ]);
    let (w, h) = (8, 6);
    let camera = Value::Map(vec![
        (key("rgb"), u8s(vec![h, w, 3], vec![90; w * h * 3])),
        (
            key("depth"),
            NdArray::from_f32(vec![h, w], &[1.0; 48]).to_value(),
        ),
        (
            key("intrinsics"),
            NdArray::from_f32(vec![3, 3], &[5.0, 0.0, 4.0, 0.0, 5.0, 3.0, 0.0, 0.0, 1.0])
                .to_value(),
        ),
        (
            key("extrinsics"),
            NdArray::from_f32(
                vec![4, 4],
                &[
                    1., 0., 0., 0.2, 0., -1., 0., 0., 0., 0., -1., 2., 0., 0., 0., 1.,
                ],
            )
            .to_value(),
        ),
    ]);
    let with_cameras = Value::Map(vec![
        (Value::from("instruction"), Value::from("open the drawer")),
        (
            Value::from("cameras"),
            Value::Map(vec![
                (Value::from("front"), camera.clone()),
                (Value::from("wrist"), camera),
            ]),
        ),
        (Value::from("return_heatmaps"), Value::Boolean(true)),
    ]);
    let seeds = vec![bytes(&with_cloud), bytes(&with_cameras)];
    Target::new("message", seeds, |input| {
        let _ = bridgevla_serve::decode_observation(input, MESSAGE_LIMIT);
    })
}

/// `bridgevla_rlbench::demo::read_demo`: RLBench's `low_dim_obs.pkl` of every pickle
/// protocol, from the importer's fixture.
fn pickles() -> anyhow::Result<Target> {
    let root =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../bridgevla-rlbench/tests/fixtures/rlbench");
    let seeds = [
        "peract/open_drawer/all_variations/episodes/episode0/low_dim_obs.pkl",
        "peract/open_drawer/all_variations/episodes/episode1/low_dim_obs.pkl",
        "upstream/push_buttons/variation2/episodes/episode0/low_dim_obs.pkl",
        "upstream/push_buttons/variation2/episodes/episode1/low_dim_obs.pkl",
    ]
    .iter()
    .map(|p| std::fs::read(root.join(p)))
    .collect::<std::io::Result<_>>()?;
    Ok(Target::new("pickle", seeds, |input| {
        let _ = bridgevla_rlbench::demo::read_demo(input);
    }))
}

/// `bridgevla_data::grounding::read_grounding` and `letterbox`: RoboPoint, COCO and JSONL
/// files of the data crate's fixture, over its images (copied into the scratch folder).
fn grounding_files(dir: PathBuf) -> anyhow::Result<Target> {
    let root =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../bridgevla-data/tests/fixtures/grounding");
    let images = dir.join("images");
    std::fs::create_dir_all(&images)?;
    for entry in std::fs::read_dir(root.join("images"))? {
        let entry = entry?;
        std::fs::copy(entry.path(), images.join(entry.file_name()))?;
    }
    // The first byte picks the file kind: even JSON, odd JSONL.
    let seed = |kind: u8, file: &str| -> anyhow::Result<Vec<u8>> {
        let mut bytes = vec![kind];
        bytes.extend(std::fs::read(root.join(file))?);
        Ok(bytes)
    };
    let seeds = vec![
        seed(0, "robopoint.json")?,
        seed(2, "coco/instances_val.json")?,
        seed(1, "records.jsonl")?,
    ];
    Ok(Target::new("grounding", seeds, move |input| {
        let Some((&kind, body)) = input.split_first() else {
            return;
        };
        let name = if kind % 2 == 0 {
            "records.json"
        } else {
            "records.jsonl"
        };
        let path = dir.join(name);
        if std::fs::write(&path, body).is_err() {
            return;
        }
        if let Ok(set) = bridgevla_data::grounding::read_grounding(&path)
            && let Some(record) = set.records.first()
        {
            let _ = bridgevla_data::grounding::letterbox(record, 16);
        }
    }))
}
