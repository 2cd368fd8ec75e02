//! The grounding readers on `scripts/make_grounding_fixture.py`'s datasets: each format
//! gives its records with the boxes drawn, skips and counts the broken ones, and the
//! letterboxed images put each named colour inside its box.

use bridgevla_data::grounding::{GroundingSet, letterbox, read_grounding};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/grounding")
}

fn expected() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(fixture().join("expected.json")).unwrap())
        .unwrap()
}

fn check_counts(set: &GroundingSet, kind: &str) {
    let e = &expected()[kind];
    assert_eq!(
        set.records.len() as u64,
        e["records"].as_u64().unwrap(),
        "{kind}: {}",
        set.summary()
    );
    let skipped: BTreeMap<String, usize> = serde_json::from_value(e["skipped"].clone()).unwrap();
    assert_eq!(set.skipped, skipped, "{kind}");
}

/// The drawn box of `colour` in `image`, normalised.
fn drawn(image: &Path, colour: &str) -> [f32; 4] {
    let e = expected();
    let name = image.file_name().unwrap().to_str().unwrap();
    let scene = e["scenes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["image"] == name)
        .unwrap();
    let (w, h) = (
        scene["size"][0].as_f64().unwrap(),
        scene["size"][1].as_f64().unwrap(),
    );
    let b: Vec<f64> = serde_json::from_value(scene["boxes"][colour].clone()).unwrap();
    [
        (b[0] / w) as f32,
        (b[1] / h) as f32,
        (b[2] / w) as f32,
        (b[3] / h) as f32,
    ]
}

fn colour_of(prompt: &str) -> &str {
    ["red", "green", "blue", "yellow"]
        .into_iter()
        .find(|c| prompt.contains(c))
        .unwrap()
}

fn close(a: [f32; 4], b: [f32; 4]) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-3)
}

#[test]
fn each_format_gives_the_drawn_boxes_and_counts_what_it_skips() {
    let robopoint = read_grounding(&fixture().join("robopoint.json")).unwrap();
    check_counts(&robopoint, "robopoint");
    let coco = read_grounding(&fixture().join("coco/instances_val.json")).unwrap();
    check_counts(&coco, "coco");
    let jsonl = read_grounding(&fixture().join("records.jsonl")).unwrap();
    check_counts(&jsonl, "jsonl");
    for set in [&robopoint, &coco, &jsonl] {
        for r in set.records.iter().filter(|r| r.boxes.len() == 1) {
            let want = drawn(&r.image, colour_of(&r.prompt));
            assert!(
                close(r.boxes[0], want),
                "{}: {:?} vs {want:?}",
                r.prompt,
                r.boxes[0]
            );
        }
    }
    // COCO's prompts are the category names; RoboPoint's the sentence after the template.
    assert!(
        coco.records
            .iter()
            .all(|r| ["red", "green", "blue", "yellow"].contains(&r.prompt.as_str()))
    );
    assert!(robopoint.records.iter().any(|r| r.prompt == "the red box."));
    assert!(
        robopoint
            .records
            .iter()
            .any(|r| r.prompt.starts_with("Detect every"))
    );
}

#[test]
fn a_folder_reads_every_file_of_either_kind() {
    let all = read_grounding(&fixture()).unwrap();
    let e = expected();
    let n = |k: &str| e[k]["records"].as_u64().unwrap() as usize;
    assert_eq!(all.records.len(), n("robopoint") + n("jsonl"));
    assert_eq!(
        all.skipped.get("a JSON file of neither kind"),
        Some(&1),
        "{}",
        all.summary()
    );
}

#[test]
fn a_file_without_a_usable_record_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("empty.jsonl");
    std::fs::write(&path, "{\"image\": \"x.png\", \"prompt\": \"p\", \"boxes\": [[0, 0, 1, 1]], \"units\": \"pixels\"}\n").unwrap();
    let err = read_grounding(&path).unwrap_err().to_string();
    assert!(
        err.contains("no usable grounding record") && err.contains("1 image missing"),
        "{err}"
    );
    let path = tmp.path().join("other.json");
    std::fs::write(&path, "{\"hello\": 1}").unwrap();
    let err = read_grounding(&path).unwrap_err().to_string();
    assert!(err.contains("neither a RoboPoint list"), "{err}");
}

#[test]
fn letterboxed_images_keep_each_colour_inside_its_box() {
    let set = read_grounding(&fixture().join("records.jsonl")).unwrap();
    let rgb = |c: &str| match c {
        "red" => [220, 30, 30],
        "green" => [30, 180, 40],
        "blue" => [40, 60, 220],
        _ => [230, 210, 30],
    };
    for size in [32, 64] {
        for r in &set.records {
            let view = letterbox(r, size).unwrap();
            assert_eq!(view.rgb.len(), size * size);
            let (cx, cy) = view.centres()[0];
            let (col, row) = (cx.floor() as usize, cy.floor() as usize);
            assert!(view.inside(col, row));
            let got = view.rgb[row * size + col];
            let want = rgb(colour_of(&r.prompt));
            let diff = got
                .iter()
                .zip(want)
                .map(|(a, b)| (*a as i32 - b).abs())
                .max()
                .unwrap();
            assert!(diff < 40, "{} at {size}: {got:?} vs {want:?}", r.prompt);
            // The padding is black, the image grey: the corners of a non-square image are padding.
            let (w, h) = image::image_dimensions(&r.image).unwrap();
            if w != h {
                assert_eq!(view.rgb[0], [0, 0, 0]);
            }
        }
    }
}
