//! `import_rlbench` on the datasets `scripts/make_rlbench_fixture.py` made the way RLBench
//! makes them: the imported clouds land on the known world points, the keyframes are the
//! ones the stream was built with, reruns resume, and each kind of broken episode is
//! skipped with its reason while the others are imported.

use bridgevla_data::{Episode, LazyEpisode, keyframes};
use bridgevla_rlbench::import::Outcome;
use bridgevla_rlbench::{ImportOptions, import_rlbench};
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/rlbench")
}

fn expected() -> serde_json::Value {
    let text = std::fs::read_to_string(fixture().join("expected.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// A writable copy of the fixture's two datasets under one root.
fn copy_fixture(to: &Path) -> PathBuf {
    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for entry in std::fs::read_dir(from).unwrap() {
            let entry = entry.unwrap();
            let target = to.join(entry.file_name());
            if entry.path().is_dir() {
                copy(&entry.path(), &target);
            } else {
                std::fs::copy(entry.path(), target).unwrap();
            }
        }
    }
    let root = to.join("src");
    for layout in ["peract", "upstream"] {
        copy(&fixture().join(layout), &root);
    }
    root
}

/// Imports both layouts of a fresh copy; returns the copy's root and the output root.
fn import_all(dir: &Path) -> (PathBuf, PathBuf, bridgevla_rlbench::ImportReport) {
    let src = copy_fixture(dir);
    let out = dir.join("out");
    let report = import_rlbench(&src, &out, &ImportOptions::default(), |_, _, _, _| {}).unwrap();
    (src, out, report)
}

/// The output folder an expected episode (by its fixture-relative source) was imported to.
fn out_dir(out: &Path, source: &str) -> PathBuf {
    let task = source.split('/').nth(1).unwrap();
    let number: usize = source.rsplit("episode").next().unwrap().parse().unwrap();
    Episode::dir(out, task, number)
}

#[test]
fn both_layouts_import_onto_the_known_world_points() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, out, report) = import_all(tmp.path());
    assert_eq!(
        (report.imported(), report.kept(), report.skipped()),
        (4, 0, 0)
    );
    let expected = expected();
    let frames = expected["frames"].as_u64().unwrap() as usize;
    for e in expected["episodes"].as_array().unwrap() {
        let source = e["source"].as_str().unwrap();
        let lazy = LazyEpisode::open(&out_dir(&out, source)).unwrap();
        let ep = &lazy.episode;
        let strings = |v: &serde_json::Value| -> Vec<String> {
            v.as_array()
                .unwrap()
                .iter()
                .map(|s| s.as_str().unwrap().to_string())
                .collect()
        };
        assert_eq!(ep.task, e["task"].as_str().unwrap());
        assert_eq!(
            ep.variation as u64,
            e["variation"].as_u64().unwrap(),
            "{source}"
        );
        assert_eq!(ep.instructions, strings(&e["instructions"]), "{source}");
        assert_eq!(ep.camera_names, strings(&e["cameras"]), "{source}");
        assert_eq!(lazy.len(), frames);
        let source_tag = lazy.source.as_deref().unwrap();
        assert!(
            source_tag.ends_with(source.split_once('/').unwrap().1),
            "{source_tag}"
        );
        let keys = keyframes(&ep.motion());
        let want: Vec<usize> = serde_json::from_value(expected["keyframes"].clone()).unwrap();
        assert_eq!(keys, want, "{source}");
        let flags: Vec<bool> = ep.frames.iter().map(|f| f.ignore_collisions).collect();
        let want: Vec<bool> = serde_json::from_value(e["ignore_collisions"].clone()).unwrap();
        assert_eq!(flags, want, "{source}");
        assert!(ep.frames[0].gripper_open && !ep.frames[frames - 1].gripper_open);
        lazy.verify().unwrap();
    }
    let width = expected["width"].as_u64().unwrap() as usize;
    let mut checked = 0;
    let mut worst = 0.0f32;
    for p in expected["points"].as_array().unwrap() {
        let source = p["source"].as_str().unwrap();
        let lazy = LazyEpisode::open(&out_dir(&out, source)).unwrap();
        let camera = p["camera"].as_str().unwrap();
        let Some(c) = lazy.episode.camera_names.iter().position(|n| n == camera) else {
            continue; // overhead: not among the cameras imported by default
        };
        let frame = p["frame"].as_u64().unwrap() as usize;
        let cams = lazy.cameras(frame).unwrap();
        let cloud = cams[c]
            .camera
            .unproject(&cams[c].depth, &cams[c].rgb)
            .unwrap();
        let (u, v) = (
            p["u"].as_u64().unwrap() as usize,
            p["v"].as_u64().unwrap() as usize,
        );
        let xyz: Vec<f32> = serde_json::from_value(p["xyz"].clone()).unwrap();
        let got = cloud.points()[v * width + u];
        let err = (got - glam::Vec3::new(xyz[0], xyz[1], xyz[2])).length();
        worst = worst.max(err);
        assert!(
            err < 0.005,
            "{source} {camera} frame {frame} ({u}, {v}): {got} vs {xyz:?}"
        );
        checked += 1;
    }
    assert!(checked >= 200, "{checked} points checked");
    eprintln!(
        "{checked} known world points, worst error {:.3} mm",
        worst * 1000.0
    );
}

#[test]
fn cameras_can_be_chosen_and_a_missing_one_skips_only_its_episodes() {
    let tmp = tempfile::tempdir().unwrap();
    let src = copy_fixture(tmp.path());
    let options = ImportOptions {
        tasks: Some(vec!["push_buttons".into()]),
        cameras: Some(vec!["front".into(), "overhead".into()]),
    };
    let report = import_rlbench(&src, &tmp.path().join("out"), &options, |_, _, _, _| {}).unwrap();
    assert_eq!((report.imported(), report.skipped()), (1, 1));
    let (skipped, why) = &report.episodes[1];
    assert!(skipped.dir.ends_with("episode1"));
    let Outcome::Skipped { reason } = why else {
        panic!("{why:?}")
    };
    assert!(
        reason.contains("overhead_rgb") && reason.contains("missing"),
        "{reason}"
    );
    let e = LazyEpisode::open(&Episode::dir(&tmp.path().join("out"), "push_buttons", 0)).unwrap();
    assert_eq!(e.episode.camera_names, ["front", "overhead"]);
}

#[test]
fn a_rerun_keeps_what_was_imported_and_another_source_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let (src, out, _) = import_all(tmp.path());
    let json = Episode::dir(&out, "open_drawer", 1).join("episode.json");
    let before = std::fs::metadata(&json).unwrap().modified().unwrap();
    let again = import_rlbench(&src, &out, &ImportOptions::default(), |_, _, _, _| {}).unwrap();
    assert_eq!((again.imported(), again.kept()), (0, 4));
    assert_eq!(
        std::fs::metadata(&json).unwrap().modified().unwrap(),
        before
    );
    // An interrupted episode (a half-filled folder) is redone, not kept.
    let first = Episode::dir(&out, "open_drawer", 0);
    std::fs::remove_file(first.join("episode.json")).unwrap();
    let resumed = import_rlbench(&src, &out, &ImportOptions::default(), |_, _, _, _| {}).unwrap();
    assert_eq!((resumed.imported(), resumed.kept()), (1, 3));
    // The episodes of another dataset would land on these folders: refused.
    let other = tmp.path().join("other");
    std::fs::create_dir_all(other.join("open_drawer")).unwrap();
    std::fs::rename(
        src.join("open_drawer/all_variations"),
        other.join("open_drawer/all_variations"),
    )
    .unwrap();
    let err = import_rlbench(&other, &out, &ImportOptions::default(), |_, _, _, _| {}).unwrap_err();
    let err = err.to_string();
    assert!(
        err.contains("already holds an episode from rlbench:")
            && err.contains("import into a new folder"),
        "{err}"
    );
}

/// Breaks one episode of a fresh copy with `damage`, imports everything, and returns the
/// reason that episode was skipped (the other three must import).
fn skipped_because(episode: &str, damage: impl FnOnce(&Path)) -> String {
    let tmp = tempfile::tempdir().unwrap();
    let src = copy_fixture(tmp.path());
    damage(&src.join(episode));
    let report = import_rlbench(
        &src,
        &tmp.path().join("out"),
        &ImportOptions::default(),
        |_, _, _, _| {},
    )
    .unwrap();
    assert_eq!(
        (report.imported(), report.skipped()),
        (3, 1),
        "{:?}",
        report.episodes
    );
    report
        .episodes
        .iter()
        .find_map(|(s, o)| match o {
            Outcome::Skipped { reason } if s.dir.ends_with(episode) => Some(reason.clone()),
            _ => None,
        })
        .unwrap()
}

const PERACT0: &str = "open_drawer/all_variations/episodes/episode0";
const UPSTREAM1: &str = "push_buttons/variation2/episodes/episode1";

#[test]
fn each_kind_of_broken_episode_is_skipped_with_its_reason() {
    let why = skipped_because(PERACT0, |d| {
        std::fs::remove_dir_all(d.join("wrist_depth")).unwrap()
    });
    assert!(why.contains("wrist_depth"), "{why}");
    let why = skipped_because(UPSTREAM1, |d| {
        let pkl = d.join("low_dim_obs.pkl");
        let bytes = std::fs::read(&pkl).unwrap();
        std::fs::write(&pkl, &bytes[..bytes.len() / 2]).unwrap();
    });
    assert!(
        why.contains("low_dim_obs.pkl") && why.contains("truncated"),
        "{why}"
    );
    let why = skipped_because(PERACT0, |d| {
        let pkl = d.join("low_dim_obs.pkl");
        let bytes = std::fs::read(&pkl).unwrap();
        let text = bytes
            .windows(12)
            .position(|w| w == b"rlbench.demo")
            .unwrap();
        let mut bad = bytes.clone();
        bad[text..text + 12].copy_from_slice(b"rlbench.evil");
        std::fs::write(&pkl, bad).unwrap();
    });
    assert!(why.contains("unknown global rlbench.evil.Demo"), "{why}");
    let why = skipped_because(UPSTREAM1, |d| {
        std::fs::remove_file(d.join("front_rgb/7.png")).unwrap()
    });
    assert!(
        why.contains("front_rgb") && why.contains("7 images") && why.contains("8 frames"),
        "{why}"
    );
    let why = skipped_because(PERACT0, |d| {
        let deep = image::ImageBuffer::<image::Luma<u16>, _>::from_pixel(16, 12, image::Luma([7]));
        deep.save(d.join("front_depth/3.png")).unwrap();
    });
    assert!(
        why.contains("front_depth/3.png") && why.contains("L16"),
        "{why}"
    );
    let why = skipped_because(PERACT0, |d| {
        std::fs::remove_file(d.join("variation_descriptions.pkl")).unwrap()
    });
    assert!(why.contains("variation_descriptions.pkl"), "{why}");
}

#[test]
fn nothing_importable_is_an_error_naming_the_first_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let err = import_rlbench(
        tmp.path(),
        &tmp.path().join("out"),
        &ImportOptions::default(),
        |_, _, _, _| {},
    )
    .unwrap_err();
    assert!(err.to_string().contains("no RLBench episodes"), "{err}");
    let src = copy_fixture(tmp.path());
    let options = ImportOptions {
        tasks: None,
        cameras: Some(vec!["gripper_cam".into()]),
    };
    let err = import_rlbench(&src, &tmp.path().join("out"), &options, |_, _, _, _| {}).unwrap_err();
    assert!(
        err.to_string()
            .contains("no episode could be imported (4 tried"),
        "{err}"
    );
    assert!(err.to_string().contains("gripper_cam"), "{err}");
}
