//! The `bridgevla` program as a user runs it.

use std::path::PathBuf;
use std::process::{Command, Output};

fn bridgevla() -> Command {
    Command::new(env!("CARGO_BIN_EXE_bridgevla"))
}

/// A fresh folder, removed with its contents when the returned guard drops.
fn temp_dir(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("bridgevla-cli-{name}-"))
        .tempdir()
        .expect("a temporary folder")
}

/// Running the program as a test expects it to go.
trait Run {
    /// Runs it; fails the test, showing stderr, unless it succeeds.
    fn succeeds(&mut self) -> Output;
    /// Runs it; fails the test unless it exits with status 1 (a reported error, not a
    /// usage error or a panic). Returns stderr.
    fn fails(&mut self) -> String {
        self.fails_with(1)
    }
    /// The same with exit status `code` (2: a usage error clap reports).
    fn fails_with(&mut self, code: i32) -> String;
}

impl Run for Command {
    fn succeeds(&mut self) -> Output {
        let out = self.output().expect("the program starts");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{self:?} failed: {err}");
        out
    }

    fn fails_with(&mut self, code: i32) -> String {
        let out = self.output().expect("the program starts");
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(out.status.code(), Some(code), "{self:?} should fail: {err}");
        assert!(!err.contains("panicked"), "{self:?} panicked: {err}");
        err
    }
}

/// `gen` of one push_buttons demo with `size`-pixel cameras into `data`.
fn gen_one_demo(data: &std::path::Path, size: &str) -> Command {
    let mut cmd = bridgevla();
    cmd.args(["gen", "--tasks", "push_buttons", "--episodes", "1"])
        .args(["--image-size", size, "--out"])
        .arg(data);
    cmd
}

/// `train` of the tiny preset for two steps on push_buttons in `data` into `out`.
fn train_tiny(data: &std::path::Path, out: &std::path::Path) -> Command {
    train_tiny_on("push_buttons", data, out)
}

/// The same on `task`.
fn train_tiny_on(task: &str, data: &std::path::Path, out: &std::path::Path) -> Command {
    let mut cmd = bridgevla();
    cmd.args(["train", "--tasks", task, "--preset", "tiny"])
        .args(["--steps", "2", "--batch", "2", "--data"])
        .arg(data)
        .arg("--out")
        .arg(out);
    cmd
}

#[test]
fn help_lists_only_built_commands() {
    let out = bridgevla().arg("--help").succeeds();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("render"), "{text}");
}

#[test]
fn render_example_writes_views() {
    let tmp = temp_dir("example");
    let dir = tmp.path();
    bridgevla()
        .args(["render", "--example", "--size", "64", "--out"])
        .arg(dir)
        .succeeds();
    for name in ["top", "front", "right"] {
        let img = image::open(dir.join(format!("{name}.png")))
            .unwrap()
            .to_rgb8();
        assert_eq!(img.dimensions(), (64, 64));
        // The table covers most of the top view.
        if name == "top" {
            let lit = img.pixels().filter(|p| p.0 != [0, 0, 0]).count();
            assert!(lit > 64 * 64 / 2, "{lit}");
        }
        assert!(dir.join(format!("{name}_depth.png")).exists());
    }
    assert!(dir.join("views.png").exists());
}

#[test]
fn render_ply_and_bad_inputs() {
    let tmp = temp_dir("ply");
    let dir = tmp.path();
    let good = dir.join("good.ply");
    std::fs::write(
        &good,
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n\
         0.2 0 1.1 255 0 0\n5 5 5 0 255 0\n",
    )
    .unwrap();
    let out = bridgevla()
        .args(["render", "--size", "32", "--ply"])
        .arg(&good)
        .arg("--out")
        .arg(dir.join("views"))
        .succeeds();
    assert!(String::from_utf8_lossy(&out.stdout).contains("2 points, 1 inside"));

    let nan = dir.join("nan.ply");
    std::fs::write(
        &nan,
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 1\nnan 0 1\n",
    )
    .unwrap();
    let truncated = dir.join("truncated.ply");
    std::fs::write(
        &truncated,
        "ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0",
    )
    .unwrap();
    let cases = [
        (
            vec![
                "--ply".to_string(),
                dir.join("missing.ply").display().to_string(),
            ],
            "missing.ply",
            1,
        ),
        (
            vec!["--ply".to_string(), nan.display().to_string()],
            "point 1",
            1,
        ),
        (
            vec!["--ply".to_string(), truncated.display().to_string()],
            "truncated",
            1,
        ),
        (
            vec![
                "--example".to_string(),
                "--bounds".to_string(),
                "0,0,0,1".to_string(),
            ],
            "six numbers",
            2, // clap's value parser: a usage error
        ),
    ];
    for (args, expect, code) in cases {
        let err = bridgevla()
            .arg("render")
            .args(&args)
            .arg("--out")
            .arg(dir.join("bad"))
            .fails_with(code);
        assert!(err.contains(expect), "{args:?}: {err}");
    }
}

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../bridgevla-model/tests/fixtures/tiny-paligemma")
}

#[test]
fn vlm_hidden_reproduces_the_transformers_fixture() {
    let tmp = temp_dir("vlm");
    let dir = tmp.path();
    let out_file = dir.join("hidden.safetensors");
    let images: Vec<String> = (0..3)
        .map(|i| fixture().join(format!("view{i}.png")).display().to_string())
        .collect();
    let prompt = std::fs::read_to_string(fixture().join("prompt.txt")).unwrap();
    bridgevla()
        .args(["vlm-hidden", "--model"])
        .arg(fixture())
        .args(["--images", &images.join(","), "--prompt", &prompt, "--out"])
        .arg(&out_file)
        .succeeds();
    let dev = candle_core::Device::Cpu;
    let got = candle_core::safetensors::load(&out_file, &dev).unwrap();
    let want =
        candle_core::safetensors::load(fixture().join("expected.safetensors"), &dev).unwrap();
    let diff = bridgevla_model::max_abs_diff(&got["hidden"], &want["hidden"]).unwrap();
    assert!(diff < 1e-3, "{diff}");
    // In bf16, written as f32, near transformers' f32 (8 significant bits per weight).
    let half_file = dir.join("hidden-bf16.safetensors");
    bridgevla()
        .args(["vlm-hidden", "--dtype", "bf16", "--model"])
        .arg(fixture())
        .args(["--images", &images.join(","), "--prompt", &prompt, "--out"])
        .arg(&half_file)
        .succeeds();
    let half = candle_core::safetensors::load(&half_file, &dev).unwrap();
    assert_eq!(half["hidden"].dtype(), candle_core::DType::F32);
    let relative = bridgevla_model::relative_l2(&want["hidden"], &half["hidden"]).unwrap();
    assert!(relative < 3e-2, "bf16: {relative}");
    // A wrong image size is refused with the file's name.
    let err = bridgevla()
        .args(["vlm-hidden", "--model"])
        .arg(fixture())
        .args([
            "--images",
            &format!(
                "{},{},{}",
                images[0],
                images[1],
                dir.join("nope.png").display()
            ),
        ])
        .args(["--prompt", "x", "--out"])
        .arg(&out_file)
        .fails();
    assert!(err.contains("nope.png"), "{err}");
}

#[test]
fn preset_writes_config_and_tokenizer() {
    let tmp = temp_dir("preset");
    let dir = tmp.path();
    bridgevla()
        .args(["preset", "small", "--out"])
        .arg(dir)
        .succeeds();
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["vision_config"]["image_size"], 112);
    assert!(dir.join("tokenizer.json").exists());
    let err = bridgevla()
        .args(["preset", "huge", "--out"])
        .arg(dir)
        .fails();
    assert!(err.contains("unknown preset 'huge'"), "{err}");
}

#[test]
fn render_an_episode_frame() {
    use bridgevla_data::{CameraFrame, Episode, Frame, write_episode};
    use bridgevla_geom::{Camera, DepthImage, Intrinsics, Pose, RgbImage, Vec3};
    let (w, h) = (16, 12);
    let camera = Camera {
        width: w,
        height: h,
        intrinsics: Intrinsics::from_fov(w, h, 60.0),
        extrinsics: Camera::look_at(Vec3::new(1.2, 0.0, 1.6), Vec3::new(0.2, 0.0, 0.8), Vec3::Z)
            .unwrap(),
        near: 0.01,
        far: 4.5,
    };
    let frame = Frame {
        gripper_pose: Pose::IDENTITY,
        gripper_open: true,
        joint_velocities: vec![0.0; 7],
        ignore_collisions: false,
        cameras: vec![CameraFrame {
            camera,
            rgb: RgbImage {
                width: w,
                height: h,
                // The benchmark's red (217, 26, 26) lit at 80 %.
                data: vec![[174, 21, 21]; w * h],
            },
            depth: DepthImage {
                width: w,
                height: h,
                data: vec![1.2; w * h],
            },
            mask: vec![0; w * h],
        }],
    };
    let ep = Episode {
        task: "reach_target".into(),
        variation: 0,
        instructions: vec!["reach the red target".into()],
        seed: 1,
        camera_names: vec!["front".into()],
        frames: vec![frame],
    };
    let tmp = temp_dir("episode");
    let root = tmp.path();
    let dir = Episode::dir(root, "reach_target", 0);
    std::fs::create_dir_all(&dir).unwrap();
    write_episode(&dir, &ep).unwrap();
    let out = bridgevla()
        .args(["render", "--size", "32", "--episode"])
        .arg(&dir)
        .arg("--out")
        .arg(root.join("views"))
        .succeeds();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("192 points"), "{stdout}");
    let plain = std::fs::read(root.join("views/top.png")).unwrap();
    // Repainted as training's colour swap would: instruction and views alike.
    let out = bridgevla()
        .args(["render", "--size", "32", "--colour-swap", "1", "--episode"])
        .arg(&dir)
        .arg("--out")
        .arg(root.join("views"))
        .succeeds();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains(r#"colour swap 1: "reach the red target" -> "reach the "#)
            && !stdout.contains(r#"-> "reach the red target""#),
        "{stdout}"
    );
    assert_ne!(std::fs::read(root.join("views/top.png")).unwrap(), plain);
    let err = bridgevla()
        .args(["render", "--frame", "3", "--episode"])
        .arg(dir)
        .arg("--out")
        .arg(root.join("views"))
        .fails();
    assert!(err.contains("frame 3"), "{err}");
}

#[test]
fn tasks_gen_show_and_resume() {
    let out = bridgevla().args(["tasks", "--json"]).succeeds();
    let list: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let names: Vec<&str> = list
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["name"].as_str().unwrap())
        .collect();
    assert!(
        names.len() >= 12 && names.contains(&"open_drawer"),
        "{names:?}"
    );

    let tmp = temp_dir("gen");
    let dir = tmp.path();
    let report = dir.join("report.json");
    let gen_demos = || {
        bridgevla()
            .args([
                "gen",
                "--tasks",
                "push_buttons,stack_blocks",
                "--episodes",
                "2",
            ])
            .args(["--image-size", "32", "--out"])
            .arg(dir.join("data"))
            .arg("--report")
            .arg(&report)
            .succeeds()
    };
    gen_demos();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    for task in ["push_buttons", "stack_blocks"] {
        assert_eq!(json["tasks"][task]["episodes"], 2, "{json}");
        assert_eq!(json["tasks"][task]["expert_success"], 2, "{json}");
    }
    let episode = dir.join("data/stack_blocks/all_variations/episodes/episode1");
    let written = std::fs::metadata(episode.join("episode.json"))
        .unwrap()
        .modified()
        .unwrap();
    // A second run keeps what is there.
    gen_demos();
    let kept = std::fs::metadata(episode.join("episode.json"))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(written, kept);

    let sheet = dir.join("sheet.png");
    bridgevla()
        .args(["show", "--episode"])
        .arg(&episode)
        .arg("--out")
        .arg(&sheet)
        .succeeds();
    let img = image::open(&sheet).unwrap().to_rgb8();
    // Four camera columns; frame 0 plus the expert's keyframes as rows.
    assert_eq!(img.width(), 4 * 32 + 3 * 3);
    assert!(img.height() >= 3 * 32, "{}", img.height());

    let err = bridgevla()
        .args(["gen", "--tasks", "fold_laundry", "--out"])
        .arg(dir.join("bad"))
        .fails();
    assert!(
        err.contains("fold_laundry") && err.contains("open_drawer"),
        "{err}"
    );
}

#[test]
fn bench_training_writes_the_peer_schema() {
    let tmp = temp_dir("bench-training");
    let dir = tmp.path();
    let json = dir.join("train.json");
    bridgevla()
        .args([
            "bench",
            "--training",
            "--preset",
            "tiny",
            "--batch",
            "2",
            "--calls",
            "1",
            "--task",
            "push_buttons",
            "--json",
        ])
        .arg(&json)
        .succeeds();
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["preset"], "tiny");
    assert_eq!(v["batch"], 2);
    for key in [
        "backbone_forward_ms",
        "backbone_train_step_ms",
        "full_train_step_ms",
    ] {
        assert!(v[key].as_f64().is_some_and(|t| t > 0.0), "{key}: {v}");
    }
}

#[test]
fn train_reads_several_demo_roots_each_holding_the_tasks() {
    let tmp = temp_dir("roots");
    let dir = tmp.path();
    let (plain, perturbed, other) = (dir.join("plain"), dir.join("perturbed"), dir.join("other"));
    gen_one_demo(&plain, "32").succeeds();
    gen_one_demo(&perturbed, "32")
        .args(["--factors", "table_color"])
        .succeeds();
    let run = dir.join("run");
    let out = train_tiny(&plain, &run)
        .arg("--data")
        .arg(&perturbed)
        .succeeds();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains("demos: push_buttons 2 "), "{log}");
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    let more = config["more_data"][0].as_str().unwrap_or_default();
    assert!(more.ends_with("perturbed"), "{config}");

    // Every root must hold every task trained on.
    bridgevla()
        .args([
            "gen",
            "--tasks",
            "close_jar",
            "--episodes",
            "1",
            "--image-size",
            "32",
            "--out",
        ])
        .arg(&other)
        .succeeds();
    let err = train_tiny(&plain, &dir.join("run2"))
        .arg("--data")
        .arg(&other)
        .fails();
    assert!(
        err.contains("push_buttons") && err.contains("other") && err.contains("close_jar"),
        "{err}"
    );
}

#[test]
fn mistakes_fail_cleanly_and_destroy_nothing() {
    let tmp = temp_dir("mistakes");
    let dir = tmp.path();
    let data = dir.join("data");
    gen_one_demo(&data, "32").succeeds();
    let err = gen_one_demo(&data, "64").fails();
    assert!(err.contains("--image-size 32, not 64"), "{err}");

    // A new run never goes over a folder that is not a run.
    let model = dir.join("model");
    bridgevla()
        .args(["preset", "tiny", "--out"])
        .arg(&model)
        .succeeds();
    let before = std::fs::read(model.join("config.json")).unwrap();
    let train = |out: &std::path::Path| train_tiny(&data, out);
    let err = train(&model).fails();
    assert!(err.contains("not a bridgevla run"), "{err}");
    assert_eq!(std::fs::read(model.join("config.json")).unwrap(), before);

    let run = dir.join("run");
    train(&run).succeeds();
    // With --resume only the flags that do not change what is learnt are taken.
    let err = bridgevla()
        .args(["train", "--seed", "3", "--resume"])
        .arg(&run)
        .fails_with(2);
    assert!(err.contains("--seed"), "{err}");
    let err = bridgevla()
        .args(["train", "--dtype", "bf16", "--resume"])
        .arg(&run)
        .fails_with(2);
    assert!(err.contains("--dtype"), "{err}");
    bridgevla()
        .args(["train", "--steps", "3", "--resume"])
        .arg(&run)
        .succeeds();
    let state = std::fs::read_to_string(run.join("checkpoint/state.json")).unwrap();
    assert!(state.contains("\"step\":3"), "{state}");
    let eval = |size: Option<&str>| {
        let mut cmd = bridgevla();
        cmd.args([
            "eval",
            "--tasks",
            "push_buttons",
            "--episodes",
            "1",
            "--seeds",
            "1",
        ])
        .arg("--checkpoint")
        .arg(&run);
        if let Some(size) = size {
            cmd.args(["--image-size", size]);
        }
        cmd
    };
    let err = eval(Some("64")).fails();
    assert!(err.contains("trained on 32-pixel cameras"), "{err}");
    let out = eval(None).succeeds();
    // A run folder knows its demos: the result is split by the variations they show.
    let text = String::from_utf8_lossy(&out.stdout);
    // Its one episode is of variation 0, which the demos show.
    assert!(
        text.contains("(every episode is in a variation the demos show)"),
        "{text}"
    );

    // A picture with an unsupported extension fails before the file is touched.
    let episode = data.join("push_buttons/all_variations/episodes/episode0");
    let kept = dir.join("k.gif");
    std::fs::write(&kept, b"precious").unwrap();
    let err = bridgevla()
        .args(["show", "--episode"])
        .arg(&episode)
        .arg("--out")
        .arg(&kept)
        .fails();
    assert!(err.contains("k.gif"), "{err}");
    assert_eq!(std::fs::read(&kept).unwrap(), b"precious");
    // An episode without frames is an error naming the file, not a panic.
    let json_path = episode.join("episode.json");
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json_path).unwrap()).unwrap();
    json["frames"] = serde_json::json!([]);
    std::fs::write(&json_path, json.to_string()).unwrap();
    let err = bridgevla()
        .args(["show", "--episode"])
        .arg(&episode)
        .arg("--out")
        .arg(dir.join("sheet.png"))
        .fails();
    assert!(
        err.contains("no frames") && err.contains("episode.json"),
        "{err}"
    );
    let err = bridgevla().args(["check", "--data"]).arg(&data).fails();
    assert!(err.contains("no frames"), "{err}");

    // vlm-hidden reads the backbone of a run that train wrote, from exactly three views.
    let views = dir.join("views");
    bridgevla()
        .args(["render", "--example", "--size", "28", "--out"])
        .arg(&views)
        .succeeds();
    let view = |v: &str| views.join(format!("{v}.png")).display().to_string();
    let vlm = |images: &[&str]| {
        let list: Vec<String> = images.iter().map(|v| view(v)).collect();
        let mut cmd = bridgevla();
        cmd.args([
            "vlm-hidden",
            "--prompt",
            "push the button",
            "--images",
            &list.join(","),
        ])
        .arg("--model")
        .arg(&run)
        .arg("--out")
        .arg(dir.join("hidden.safetensors"));
        cmd
    };
    vlm(&["top", "front", "right"]).succeeds();
    let err = vlm(&["top", "front"]).fails();
    assert!(err.contains("takes 3 images"), "{err}");

    // A cause is said once, not once per layer of error.
    let err = bridgevla()
        .args(["render", "--out"])
        .arg(dir.join("r"))
        .arg("--ply")
        .arg(dir.join("missing.ply"))
        .fails();
    assert_eq!(err.matches("No such file").count(), 1, "{err}");

    // Counts the data cannot back fail at once, naming the limit.
    let huge = "100000000000";
    let err = bridgevla()
        .args([
            "gen",
            "--tasks",
            "push_buttons",
            "--episodes",
            huge,
            "--out",
        ])
        .arg(dir.join("huge"))
        .fails();
    assert!(err.contains("more than the limit"), "{err}");
    let err = bridgevla()
        .args([
            "eval",
            "--policy",
            "noop",
            "--tasks",
            "push_buttons",
            "--episodes",
            huge,
        ])
        .fails();
    assert!(err.contains("more than the limit"), "{err}");
    let err = bridgevla()
        .args([
            "render",
            "--example",
            "--size",
            "1024",
            "--splat-radius",
            "0.05",
            "--out",
        ])
        .arg(dir.join("r"))
        .fails();
    assert!(err.contains("more than the limit"), "{err}");

    let err = bridgevla().args(["bench", "--calls", "0"]).fails_with(2);
    assert!(err.contains("--calls"), "{err}");
}

#[test]
fn a_served_checkpoint_evaluates_as_the_local_one() {
    use std::io::BufRead;
    let tmp = temp_dir("serve");
    let dir = tmp.path();
    let data = dir.join("data");
    gen_one_demo(&data, "32").succeeds();
    let run = dir.join("run");
    train_tiny(&data, &run).succeeds();
    let config = dir.join("serve.toml");
    std::fs::write(&config, "max_batch = 1\n").unwrap();
    let mut server = bridgevla()
        .args(["serve", "--port", "0", "--checkpoint"])
        .arg(&run)
        .arg("--config")
        .arg(&config)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    let stdout = server.stdout.take().unwrap();
    std::io::BufReader::new(stdout)
        .read_line(&mut first)
        .unwrap();
    let url = first
        .split_whitespace()
        .find(|w| w.starts_with("ws://"))
        .unwrap_or_else(|| panic!("no address in {first:?}"))
        .to_string();
    let eval = |agent: &[&str], json: &std::path::Path| {
        bridgevla()
            .args([
                "eval",
                "--tasks",
                "push_buttons",
                "--episodes",
                "2",
                "--seeds",
                "1",
            ])
            .args(agent)
            .arg("--json")
            .arg(json)
            .succeeds();
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
        report["tasks"].clone()
    };
    let run_text = run.display().to_string();
    let local = eval(&["--checkpoint", &run_text], &dir.join("local/eval.json"));
    let remote = eval(&["--remote", &url], &dir.join("remote/eval.json"));
    assert_eq!(local, remote);
    // The same actions, step by step, in each episode's log.
    let log =
        |side: &str| std::fs::read_to_string(dir.join(side).join("eval_episodes.jsonl")).unwrap();
    assert_eq!(log("local").lines().count(), 2);
    assert_eq!(log("local"), log("remote"));
    // SIGINT: the server finishes and exits cleanly.
    let pid = server.id().to_string();
    std::process::Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .unwrap();
    assert!(server.wait().unwrap().success());
}

#[test]
fn imported_rlbench_demos_check_show_render_export_and_train() {
    let fixture = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../bridgevla-rlbench/tests/fixtures/rlbench/upstream/push_buttons");
    let tmp = temp_dir("rlbench");
    // A task the benchmark does not have: imported data trains all the same.
    let src = tmp.path().join("rlbench");
    std::fs::create_dir_all(&src).unwrap();
    std::os::unix::fs::symlink(&fixture, src.join("close_jar")).unwrap();
    let data = tmp.path().join("data");
    let import = || {
        let mut cmd = bridgevla();
        cmd.args(["import", "rlbench", "--src"])
            .arg(&src)
            .arg("--out")
            .arg(&data);
        cmd
    };
    let out = import().succeeds();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("imported 2 episodes, kept 0"), "{stdout}");
    let out = import().succeeds();
    assert!(String::from_utf8_lossy(&out.stdout).contains("imported 0 episodes, kept 2"));
    let out = bridgevla().args(["check", "--data"]).arg(&data).succeeds();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("close_jar") && stdout.contains("ok:"),
        "{stdout}"
    );
    let episode = data.join("close_jar/all_variations/episodes/episode0");
    bridgevla()
        .args(["show", "--episode"])
        .arg(&episode)
        .arg("--out")
        .arg(tmp.path().join("sheet.png"))
        .succeeds();
    bridgevla()
        .args(["render", "--size", "32", "--episode"])
        .arg(&episode)
        .arg("--out")
        .arg(tmp.path().join("views"))
        .succeeds();
    let out = bridgevla()
        .args(["export", "rlbench", "--data"])
        .arg(&data)
        .succeeds();
    assert!(String::from_utf8_lossy(&out.stdout).contains("into 2 episodes of close_jar"));
    assert!(
        episode.join("low_dim_obs.pkl").is_file() && episode.join("variation_number.pkl").is_file()
    );
    let run = tmp.path().join("run");
    train_tiny_on("close_jar", &data, &run).succeeds();
    assert!(run.join("checkpoint").is_dir());
    let out = bridgevla()
        .args(["validate", "--checkpoint"])
        .arg(&run)
        .arg("--data")
        .arg(&data)
        .succeeds();
    assert!(String::from_utf8_lossy(&out.stdout).contains("close_jar"));
    let err = bridgevla()
        .args(["train", "--tasks", "open_jar", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(tmp.path().join("run2"))
        .fails();
    assert!(
        err.contains("no task \"open_jar\"") && err.contains("close_jar"),
        "{err}"
    );
}

#[test]
fn pretraining_on_grounding_records_and_scoring_them() {
    let fixture = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../bridgevla-data/tests/fixtures/grounding");
    let tmp = temp_dir("records");
    let run = tmp.path().join("stage1");
    let out = bridgevla()
        .args([
            "pretrain", "--preset", "tiny", "--steps", "2", "--batch", "2", "--data",
        ])
        .arg(fixture.join("robopoint.json"))
        .args(["--grounding-mix", "0.5", "--out"])
        .arg(&run)
        .succeeds();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("1 image missing or unreadable"), "{stderr}");
    let out = bridgevla()
        .args(["validate", "--checkpoint"])
        .arg(&run)
        .arg("--grounding")
        .arg(fixture.join("records.jsonl"))
        .succeeds();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("grounding on 20 held-out records"),
        "{stdout}"
    );
    let empty = tmp.path().join("nothing.jsonl");
    std::fs::write(
        &empty,
        "{\"image\": \"gone.png\", \"prompt\": \"x\", \"boxes\": [], \"units\": \"pixels\"}\n",
    )
    .unwrap();
    let err = bridgevla()
        .args(["pretrain", "--preset", "tiny", "--data"])
        .arg(&empty)
        .arg("--out")
        .arg(tmp.path().join("never"))
        .fails();
    assert!(err.contains("no usable grounding record"), "{err}");
    assert!(!tmp.path().join("never").exists());
    let err = bridgevla()
        .args(["pretrain", "--grounding-mix", "0.5", "--out"])
        .arg(tmp.path().join("never"))
        .fails_with(2);
    assert!(err.contains("--data"), "{err}");
}

#[test]
fn a_random_checkpoint_benches_in_bf16() {
    let tmp = temp_dir("bf16");
    let ckpt = tmp.path().join("tiny-random");
    let out = bridgevla()
        .args([
            "preset",
            "tiny",
            "--random-weights",
            "--dtype",
            "bf16",
            "--out",
        ])
        .arg(&ckpt)
        .succeeds();
    assert!(String::from_utf8_lossy(&out.stdout).contains("wrote 4 files"));
    assert!(ckpt.join("model.safetensors.index.json").is_file());
    let out = bridgevla()
        .args(["bench", "--calls", "2", "--dtype", "bf16", "--checkpoint"])
        .arg(&ckpt)
        .succeeds();
    assert!(String::from_utf8_lossy(&out.stdout).contains("median"));
    let err = bridgevla()
        .args(["bench", "--calls", "2", "--dtype", "bf16"])
        .fails();
    assert!(err.contains("needs --checkpoint"), "{err}");
    // Mixed-precision training steps from the same checkpoint.
    let json = tmp.path().join("training.json");
    bridgevla()
        .args([
            "bench",
            "--training",
            "--preset",
            "tiny",
            "--batch",
            "1",
            "--calls",
            "1",
        ])
        .args(["--dtype", "bf16", "--checkpoint"])
        .arg(&ckpt)
        .arg("--json")
        .arg(&json)
        .succeeds();
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["dtype"], "bf16", "{v}");
    assert!(
        v["full_train_step_ms"].as_f64().is_some_and(|t| t > 0.0),
        "{v}"
    );
}

#[test]
fn a_device_this_build_cannot_use_is_named() {
    let err = bridgevla().args(["bench", "--device", "gpu"]).fails_with(2);
    assert!(err.contains("cpu, cuda or cuda:N"), "{err}");
    if !cfg!(feature = "cuda") {
        for command in [
            &["bench", "--calls", "1"][..],
            &["pretrain", "--out", "/nonexistent/never"],
        ] {
            let err = bridgevla()
                .args(command)
                .args(["--device", "cuda:1"])
                .fails();
            assert!(
                err.contains("--device cuda:1") && err.contains("--features cuda"),
                "{err}"
            );
        }
    }
}

#[test]
fn perturbations_are_listed_shown_recorded_and_evaluated() {
    let tmp = temp_dir("perturb");
    let dir = tmp.path();
    let out = bridgevla().args(["tasks", "--factors"]).succeeds();
    let listing = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        listing.contains("light_color") && listing.contains("object_mass"),
        "{listing}"
    );

    let sheet = dir.join("factors.png");
    bridgevla()
        .args(["show", "--task", "push_buttons", "--image-size", "32"])
        .args(["--factors", "manip_obj_color,light_color", "--out"])
        .arg(&sheet)
        .succeeds();
    let rows = image::open(&sheet).unwrap().to_rgb8().height();
    assert!(
        rows > 2 * 32,
        "none and light_color (manip_obj_color cannot apply)"
    );
    let err = bridgevla()
        .args([
            "show",
            "--task",
            "push_buttons",
            "--factors",
            "colour",
            "--out",
        ])
        .arg(&sheet)
        .fails();
    assert!(
        err.contains("\"colour\"") && err.contains("camera_pose"),
        "{err}"
    );

    let scenes = dir.join("scenes.png");
    bridgevla()
        .args([
            "show",
            "--grounding",
            "2",
            "--grounding-objects",
            "benchmark",
            "--out",
        ])
        .arg(&scenes)
        .succeeds();
    let rows = image::open(&scenes).unwrap().to_rgb8().height();
    assert!(rows > 2 * 128, "two scenes at the training's camera size");
    let err = bridgevla()
        .args([
            "show",
            "--grounding",
            "2",
            "--grounding-objects",
            "ycb",
            "--out",
        ])
        .arg(&scenes)
        .fails_with(2);
    assert!(
        err.contains("\"ycb\"") && err.contains("benchmark"),
        "{err}"
    );

    let data = dir.join("data");
    let record = |factors: &str| {
        let mut cmd = bridgevla();
        cmd.args(["gen", "--tasks", "push_buttons", "--episodes", "1"])
            .args(["--image-size", "16", "--factors", factors, "--out"])
            .arg(&data);
        cmd
    };
    record("light_color").succeeds();
    let err = record("none").fails();
    assert!(err.contains("--factors light_color, not none"), "{err}");

    let json = dir.join("suite/colosseum.json");
    bridgevla()
        .args(["eval", "--policy", "expert", "--suite", "colosseum"])
        .args([
            "--factors",
            "light_color,distractor_object",
            "--tasks",
            "push_buttons",
        ])
        .args([
            "--episodes",
            "1",
            "--seeds",
            "1",
            "--image-size",
            "16",
            "--json",
        ])
        .arg(&json)
        .succeeds();
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["suite"], "colosseum");
    assert_eq!(
        v["rows"]["push_buttons"]["light_color"]["success_mean"], 1.0,
        "{v}"
    );
    assert_eq!(v["mean"]["light_color+distractor_object"], 1.0, "{v}");
    assert!(json.with_extension("png").is_file());
}

#[test]
fn gembench_levels_are_listed_and_evaluated() {
    let dir = temp_dir("gembench");
    let listed = bridgevla()
        .args(["tasks", "--suite", "gembench", "--tasks", "open_drawer"])
        .succeeds();
    let listed = String::from_utf8_lossy(&listed.stdout);
    assert!(
        listed.contains("close_drawer") && listed.contains("(none for these"),
        "{listed}"
    );
    let json = dir.path().join("gembench.json");
    let eval = |extra: &[&str]| {
        let mut cmd = bridgevla();
        cmd.args(["eval", "--policy", "expert", "--suite", "gembench"])
            .args(["--tasks", "push_buttons", "--episodes", "1", "--seeds", "1"])
            .args(["--image-size", "16"])
            .args(extra)
            .arg("--json")
            .arg(&json);
        cmd
    };
    eval(&[]).succeeds();
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["settings"], serde_json::json!(["L1", "L2", "L4"]), "{v}");
    assert_eq!(
        v["rows"]["push_buttons_in_order"]["L4"]["success_mean"], 1.0,
        "{v}"
    );
    let err = eval(&["--factors", "light_color"]).fails();
    assert!(
        err.contains("--factors belongs to --suite colosseum"),
        "{err}"
    );
}

#[test]
fn recipes_are_listed_and_a_folder_keeps_to_its_recipe() {
    let listed = bridgevla().args(["recipe", "--list"]).succeeds();
    let listed = String::from_utf8_lossy(&listed.stdout);
    assert!(
        listed.contains("twelve-task-3-demos") && listed.contains("25 x 3"),
        "{listed}"
    );
    let err = bridgevla().args(["recipe", "thirteen-task"]).fails();
    assert!(
        err.contains("\"thirteen-task\"") && err.contains("six-task"),
        "{err}"
    );
    // A folder another recipe made is refused before anything is written to it.
    let dir = temp_dir("recipe");
    let record = serde_json::json!({"recipe": {"name": "six-task", "version": 1, "about": "",
        "tasks": ["turn_tap"], "demos": 1, "stage1": null, "finetune": {"steps": 1,
        "grounding_every": null, "gripper_state_prompt": null, "eval_every": null,
        "eval_episodes": 1}, "eval": {"episodes": 1, "seeds": 1}}, "seed": 0});
    std::fs::write(dir.path().join("recipe.json"), record.to_string()).unwrap();
    let err = bridgevla()
        .args(["recipe", "quickstart", "--out"])
        .arg(dir.path())
        .fails();
    assert!(
        err.contains("holds recipe six-task v1 at seed 0, not quickstart v2"),
        "{err}"
    );
    assert!(!dir.path().join("demos").exists());
}

#[test]
fn an_unknown_kernel_path_is_refused_naming_it() {
    let err = bridgevla()
        .env("BRIDGEVLA_KERNELS", "avx3")
        .args(["tasks"])
        .fails();
    assert!(
        err.contains("BRIDGEVLA_KERNELS") && err.contains("avx3"),
        "{err}"
    );
    bridgevla()
        .env("BRIDGEVLA_KERNELS", "avx2")
        .args(["tasks"])
        .succeeds();
}

/// `--view-fusion` decodes a local checkpoint's heatmaps; asked of a reference policy it
/// is refused, not ignored.
#[test]
fn eval_refuses_a_view_fusion_it_would_ignore() {
    let err = bridgevla()
        .args(["eval", "--policy", "expert", "--tasks", "open_drawer"])
        .args(["--episodes", "1", "--seeds", "1", "--view-fusion", "mean"])
        .fails();
    assert!(
        err.contains("--view-fusion mean") && err.contains("--remote"),
        "{err}"
    );
}

/// `eval --demo-scenes DIR` replays the scenes of DIR's demos and says so in eval.json;
/// a folder without a gen.json is refused by name.
#[test]
fn eval_replays_the_demo_scenes_of_a_gen_folder() {
    let tmp = temp_dir("demo_scenes");
    let (data, json) = (tmp.path().join("demos"), tmp.path().join("eval.json"));
    gen_one_demo(&data, "16").args(["--seed", "5"]).succeeds();
    bridgevla()
        .args(["eval", "--policy", "expert", "--tasks", "push_buttons"])
        .args(["--episodes", "1", "--seeds", "1", "--image-size", "16"])
        .arg("--demo-scenes")
        .arg(&data)
        .arg("--json")
        .arg(&json)
        .succeeds();
    let text = std::fs::read_to_string(&json).expect("eval.json");
    let report: serde_json::Value = serde_json::from_str(&text).expect("JSON");
    assert_eq!(report["demo_scenes"], 5, "{text}");
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).expect("a folder");
    let err = bridgevla()
        .args(["eval", "--policy", "expert", "--tasks", "push_buttons"])
        .arg("--demo-scenes")
        .arg(&empty)
        .fails();
    assert!(err.contains("gen.json") && err.contains("empty"), "{err}");
}

/// `eval --record DIR`: a rerun file per episode when built with the `record` feature,
/// otherwise an error that says how to build it.
#[test]
fn eval_records_each_episode_or_says_how_to_build_it() {
    let tmp = temp_dir("record");
    let dir = tmp.path();
    let mut cmd = bridgevla();
    cmd.args(["eval", "--policy", "expert", "--tasks", "open_drawer"])
        .args(["--episodes", "1", "--seeds", "1"])
        .args(["--image-size", "16", "--record"])
        .arg(dir.join("rec"));
    if cfg!(feature = "record") {
        cmd.succeeds();
        let file = dir.join("rec/none/open_drawer/seed0_episode000.rrd");
        assert!(file.is_file(), "{}", file.display());
    } else {
        let err = cmd.fails();
        assert!(err.contains("--features record"), "{err}");
    }
}
