//! `export_episode` writes RLBench's pickles that the importer reads back to the same
//! episode, and that Python's `pickle` loads through RLBench's class names with the
//! world points PyRep's formula gives (`scripts/check_rlbench_export.py`; skipped where
//! python3 has no numpy and pillow).

use bridgevla_data::{Episode, LazyEpisode};
use bridgevla_rlbench::{ImportOptions, export_episode, import_rlbench};
use std::path::{Path, PathBuf};
use std::process::Command;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/rlbench/peract")
}

/// Imports the fixture's PerAct episodes into `dir/first` and exports them there.
fn exported(dir: &Path) -> PathBuf {
    let first = dir.join("first");
    import_rlbench(
        &fixture(),
        &first,
        &ImportOptions::default(),
        |_, _, _, _| {},
    )
    .unwrap();
    for i in 0..2 {
        export_episode(&Episode::dir(&first, "open_drawer", i)).unwrap();
    }
    first
}

#[test]
fn exported_episodes_import_back_to_themselves() {
    let tmp = tempfile::tempdir().unwrap();
    let first = exported(tmp.path());
    // The exported folders are PerAct-layout RLBench episodes: import them again.
    let second = tmp.path().join("second");
    let report =
        import_rlbench(&first, &second, &ImportOptions::default(), |_, _, _, _| {}).unwrap();
    assert_eq!(report.imported(), 2);
    for i in 0..2 {
        let a = LazyEpisode::open(&Episode::dir(&first, "open_drawer", i)).unwrap();
        let b = LazyEpisode::open(&Episode::dir(&second, "open_drawer", i)).unwrap();
        let (ea, eb) = (&a.episode, &b.episode);
        assert_eq!(
            (ea.variation, &ea.instructions, &ea.camera_names),
            (eb.variation, &eb.instructions, &eb.camera_names)
        );
        for (f, (fa, fb)) in ea.frames.iter().zip(&eb.frames).enumerate() {
            assert_eq!(
                (fa.gripper_open, fa.ignore_collisions),
                (fb.gripper_open, fb.ignore_collisions)
            );
            assert_eq!(fa.joint_velocities, fb.joint_velocities);
            let (pa, pb) = (fa.gripper_pose.to_xyz_quat(), fb.gripper_pose.to_xyz_quat());
            assert!(
                pa.iter().zip(pb).all(|(x, y)| (x - y).abs() < 1e-6),
                "{pa:?} {pb:?}"
            );
            for (ca, cb) in a
                .camera_models(f)
                .unwrap()
                .iter()
                .zip(b.camera_models(f).unwrap())
            {
                let (ma, mb) = (ca.extrinsics.to_matrix(), cb.extrinsics.to_matrix());
                assert!(ma.abs_diff_eq(mb, 1e-5), "frame {f}: {ma} vs {mb}");
                assert_eq!(ca.intrinsics, cb.intrinsics);
                assert_eq!((ca.near, ca.far, ca.width), (cb.near, cb.far, cb.width));
            }
        }
    }
}

#[test]
fn python_loads_the_export_through_rlbench_classes() {
    let has_numpy = Command::new("python3")
        .args(["-c", "import numpy, PIL"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !has_numpy {
        eprintln!("skipped: python3 with numpy and pillow is not installed");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let first = exported(tmp.path());
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/check_rlbench_export.py");
    let out = Command::new("python3")
        .arg(script)
        .arg(Episode::dir(&first, "open_drawer", 0))
        .arg(Episode::dir(&first, "open_drawer", 1))
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("ok: 2 episodes"), "{stdout}");
}
