//! 2D grounding datasets for stage 1: images, a prompt each, and the boxes it names.
//!
//! Three formats, told apart by their content:
//!
//! - RoboPoint's (and BridgeVLA's) detection JSON: a list of LLaVA-style
//!   `{"image", "conversations": [{"from": "human", "value"}, {"from": "gpt", "value"}, ...]}`
//!   items, with the two prompt kinds the reference trains on: "Please provide the bounding
//!   box coordinate of the region this sentence describes: ..." answered by a normalised
//!   `[x1, y1, x2, y2]`, and a question ending in "Format the result as a list of tuples,
//!   ..." answered by `[(cx, cy, w, h), ...]` for every instance (normalised).
//! - COCO's `instances_*.json`: every (image, category) pair with an instance is a record,
//!   the category's name its prompt, all its instances (crowds aside) its boxes.
//! - JSONL, one `{"image", "prompt", "boxes": [[x1, y1, x2, y2], ...], "units": "pixels" |
//!   "normalized"}` per line.
//!
//! Images are found relative to the annotation file's folder, then its `images/`
//! sub-folder. A record that cannot be used is skipped and counted by reason; a file
//! without any usable record is an error. [`letterbox`] scales an image into a square
//! view (aspect kept, padded with black), boxes with it.

use crate::{DataError, Result};
use bridgevla_geom::WithPath;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The referring-expression prompt of RoboPoint's data (answered by one box).
pub const REFER_PROMPT: &str =
    "Please provide the bounding box coordinate of the region this sentence describes: ";
/// The end of RoboPoint's every-instance prompt (answered by a list of boxes).
pub const INSTANCES_SUFFIX: &str = " Format the result as a list of tuples, i.e. [(x1, y1, w1, h1), (x2, y2, w2, h2), ...], where x and y are the normalized pixel locations of the object centers, and w and h are the normalized object widths and heights. All values of x, y, w, and h should be between 0 and 1.";

/// A box `[x1, y1, x2, y2]` as a fraction of the image's width and height.
pub type NormalisedBox = [f32; 4];

/// One image, one prompt, the boxes it names.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundingRecord {
    pub image: PathBuf,
    pub prompt: String,
    pub boxes: Vec<NormalisedBox>,
}

/// The usable records of a file or folder, and how many were skipped, by reason.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GroundingSet {
    pub records: Vec<GroundingRecord>,
    pub skipped: BTreeMap<String, usize>,
}

impl GroundingSet {
    fn skip(&mut self, reason: impl Into<String>) {
        *self.skipped.entry(reason.into()).or_default() += 1;
    }

    /// Every record kept and skipped, as one line: `12 records (skipped: 2 image missing)`.
    pub fn summary(&self) -> String {
        let skipped: Vec<String> = self
            .skipped
            .iter()
            .map(|(r, n)| format!("{n} {r}"))
            .collect();
        match skipped.is_empty() {
            true => format!("{} records", self.records.len()),
            false => format!(
                "{} records (skipped: {})",
                self.records.len(),
                skipped.join(", ")
            ),
        }
    }
}

/// Reads a grounding file (`.json` of RoboPoint's or COCO's kind, or `.jsonl`), or every
/// such file of a folder.
pub fn read_grounding(path: &Path) -> Result<GroundingSet> {
    let files: Vec<PathBuf> = if path.is_dir() {
        let mut files: Vec<PathBuf> = std::fs::read_dir(path)
            .with_path(path)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "json" || x == "jsonl"))
            .collect();
        files.sort();
        files
    } else {
        vec![path.to_path_buf()]
    };
    let mut set = GroundingSet::default();
    for file in &files {
        match read_file(file, &mut set) {
            // In a folder, a JSON file of another kind is passed over, and counted.
            Err(DataError::Inconsistent { .. }) if path.is_dir() => {
                set.skip("a JSON file of neither kind")
            }
            other => other?,
        }
    }
    if set.records.is_empty() {
        return Err(DataError::Invalid(format!(
            "{}: no usable grounding record ({}); expected RoboPoint's detection JSON, COCO's \
             instances JSON or JSONL lines of {{\"image\", \"prompt\", \"boxes\", \"units\"}}",
            path.display(),
            if set.skipped.is_empty() {
                "no record at all".to_string()
            } else {
                set.summary()
            }
        )));
    }
    Ok(set)
}

fn read_file(file: &Path, set: &mut GroundingSet) -> Result<()> {
    let text = std::fs::read_to_string(file).with_path(file)?;
    let folder = file.parent().unwrap_or(Path::new("."));
    let images = ImageFinder::new(folder);
    if file.extension().is_some_and(|x| x == "jsonl") {
        for line in text.lines().filter(|l| !l.trim().is_empty()) {
            match serde_json::from_str::<Value>(line) {
                Ok(v) => jsonl_record(&v, &images, set),
                Err(_) => set.skip("malformed JSON line"),
            }
        }
        return Ok(());
    }
    let value: Value = serde_json::from_str(&text).with_path(file)?;
    match &value {
        Value::Array(items) => items
            .iter()
            .for_each(|item| robopoint_item(item, &images, set)),
        Value::Object(o) if o.contains_key("annotations") && o.contains_key("images") => {
            coco(o, &images, set)
        }
        _ => {
            return Err(DataError::Inconsistent {
                path: file.to_path_buf(),
                message: "neither a RoboPoint list of conversations nor a COCO file \
                          (with \"images\" and \"annotations\")"
                    .into(),
            });
        }
    }
    Ok(())
}

/// Resolves image paths and reads their sizes (from the header only).
struct ImageFinder<'a> {
    folder: &'a Path,
}

impl<'a> ImageFinder<'a> {
    fn new(folder: &'a Path) -> Self {
        Self { folder }
    }

    /// The image's path and `(width, height)`, if it is there and readable.
    fn find(&self, name: &str) -> Option<(PathBuf, (u32, u32))> {
        [
            self.folder.join(name),
            self.folder.join("images").join(name),
        ]
        .into_iter()
        .find(|p| p.is_file())
        .and_then(|p| image::image_dimensions(&p).ok().map(|d| (p, d)))
    }
}

/// Checks a normalised box: finite, ordered, non-empty, and overlapping the image.
fn valid(b: NormalisedBox) -> Option<NormalisedBox> {
    let ok = b.iter().all(|v| v.is_finite())
        && b[0] < b[2]
        && b[1] < b[3]
        && b[2] > 0.0
        && b[3] > 0.0
        && b[0] < 1.0
        && b[1] < 1.0;
    ok.then_some(b)
}

fn push(set: &mut GroundingSet, image: PathBuf, prompt: &str, boxes: Vec<NormalisedBox>) {
    let prompt = prompt.trim();
    if prompt.is_empty() {
        return set.skip("empty prompt");
    }
    match boxes.iter().map(|&b| valid(b)).collect::<Option<Vec<_>>>() {
        Some(boxes) if !boxes.is_empty() => set.records.push(GroundingRecord {
            image,
            prompt: prompt.to_string(),
            boxes,
        }),
        Some(_) => set.skip("no box"),
        None => set.skip("box empty, inverted or outside the image"),
    }
}

/// The numbers of an answer such as `[0.1, 0.2, 0.3, 0.4]` or `[(0.5, 0.5, 0.1, 0.2), ...]`,
/// grouped by their innermost brackets.
fn number_groups(answer: &str) -> Option<Vec<Vec<f32>>> {
    let mut groups = Vec::new();
    let mut depth = 0;
    let mut current = String::new();
    let mut max_depth = 0;
    for c in answer.trim().chars() {
        match c {
            '[' | '(' => {
                depth += 1;
                max_depth = max_depth.max(depth);
                current.clear();
            }
            ']' | ')' => {
                let numbers = current.trim().trim_matches(',').trim();
                if !numbers.is_empty() {
                    let group = numbers
                        .split(',')
                        .map(|s| s.trim().parse::<f32>().ok())
                        .collect::<Option<Vec<f32>>>()?;
                    groups.push(group);
                }
                current.clear();
                depth -= 1;
                if depth < 0 {
                    return None;
                }
            }
            _ if depth > 0 => current.push(c),
            c if c.is_whitespace() => {}
            _ => return None,
        }
    }
    (depth == 0 && max_depth > 0).then_some(groups)
}

fn robopoint_item(item: &Value, images: &ImageFinder, set: &mut GroundingSet) {
    let (Some(image), Some(turns)) = (
        item.get("image").and_then(Value::as_str),
        item.get("conversations").and_then(Value::as_array),
    ) else {
        return set.skip("no image or conversations");
    };
    let Some((path, _)) = images.find(image) else {
        return set.skip("image missing or unreadable");
    };
    for pair in turns.chunks(2) {
        let [question, answer] = pair else {
            return set.skip("a question without an answer");
        };
        let (Some(q), Some(a)) = (
            question.get("value").and_then(Value::as_str),
            answer.get("value").and_then(Value::as_str),
        ) else {
            set.skip("a turn without a value");
            continue;
        };
        let q = q.replace("<image>\n", "").replace("<image>", "");
        if !a.trim_start().starts_with('[') {
            // Not a box answer (RoboPoint also has pointing and free-text questions).
            continue;
        }
        let Some(groups) = number_groups(a) else {
            set.skip("unparseable box answer");
            continue;
        };
        if let Some(referred) = q.trim_start().strip_prefix(REFER_PROMPT.trim_start()) {
            match groups.as_slice() {
                [b] if b.len() == 4 => {
                    push(set, path.clone(), referred, vec![[b[0], b[1], b[2], b[3]]])
                }
                _ => set.skip("a referring answer that is not one [x1, y1, x2, y2]"),
            }
        } else if let Some(question) = q.strip_suffix(INSTANCES_SUFFIX) {
            match groups.iter().map(|g| cxcywh(g)).collect::<Option<Vec<_>>>() {
                Some(boxes) => push(set, path.clone(), question, boxes),
                None => set.skip("an instance answer that is not a list of (cx, cy, w, h)"),
            }
        } else {
            set.skip("a box question of neither of the reference's two kinds");
        }
    }
}

/// `(cx, cy, w, h)` -> `[x1, y1, x2, y2]`.
fn cxcywh(g: &[f32]) -> Option<NormalisedBox> {
    let [cx, cy, w, h] = g else { return None };
    Some([cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0])
}

fn coco(o: &serde_json::Map<String, Value>, images: &ImageFinder, set: &mut GroundingSet) {
    let categories: BTreeMap<i64, &str> = o
        .get("categories")
        .and_then(Value::as_array)
        .into_iter()
        .flatten()
        .filter_map(|c| Some((c.get("id")?.as_i64()?, c.get("name")?.as_str()?)))
        .collect();
    let mut files: BTreeMap<i64, &str> = BTreeMap::new();
    for image in o
        .get("images")
        .and_then(Value::as_array)
        .into_iter()
        .flatten()
    {
        match (
            image.get("id").and_then(Value::as_i64),
            image.get("file_name").and_then(Value::as_str),
        ) {
            (Some(id), Some(name)) => {
                files.insert(id, name);
            }
            _ => set.skip("a COCO image without id or file_name"),
        }
    }
    // (image id, category id) -> boxes in pixels.
    let mut groups: BTreeMap<(i64, i64), Vec<[f64; 4]>> = BTreeMap::new();
    for a in o
        .get("annotations")
        .and_then(Value::as_array)
        .into_iter()
        .flatten()
    {
        if a.get("iscrowd").and_then(Value::as_i64) == Some(1) {
            continue;
        }
        let bbox = a.get("bbox").and_then(Value::as_array).and_then(|b| {
            let v: Option<Vec<f64>> = b.iter().map(Value::as_f64).collect();
            v.filter(|v| v.len() == 4)
        });
        match (
            a.get("image_id").and_then(Value::as_i64),
            a.get("category_id").and_then(Value::as_i64),
            bbox,
        ) {
            (Some(img), Some(cat), Some(b)) => groups
                .entry((img, cat))
                .or_default()
                .push([b[0], b[1], b[2], b[3]]),
            _ => set.skip("a COCO annotation without image_id, category_id or a 4-number bbox"),
        }
    }
    for ((img, cat), boxes) in groups {
        let (Some(name), Some(category)) = (files.get(&img), categories.get(&cat)) else {
            set.skip("a COCO annotation of an unknown image or category");
            continue;
        };
        let Some((path, (w, h))) = images.find(name) else {
            set.skip("image missing or unreadable");
            continue;
        };
        let (w, h) = (w as f64, h as f64);
        let boxes = boxes
            .iter()
            .map(|b| {
                [
                    (b[0] / w) as f32,
                    (b[1] / h) as f32,
                    ((b[0] + b[2]) / w) as f32,
                    ((b[1] + b[3]) / h) as f32,
                ]
            })
            .collect();
        push(set, path, category, boxes);
    }
}

fn jsonl_record(v: &Value, images: &ImageFinder, set: &mut GroundingSet) {
    let (Some(image), Some(prompt), Some(boxes)) = (
        v.get("image").and_then(Value::as_str),
        v.get("prompt").and_then(Value::as_str),
        v.get("boxes").and_then(Value::as_array),
    ) else {
        return set.skip("a line without image, prompt or boxes");
    };
    let pixels = match v.get("units").and_then(Value::as_str) {
        Some("pixels") => true,
        Some("normalized" | "normalised") => false,
        _ => return set.skip("a line without \"units\": \"pixels\" or \"normalized\""),
    };
    let Some((path, (w, h))) = images.find(image) else {
        return set.skip("image missing or unreadable");
    };
    let parsed: Option<Vec<NormalisedBox>> = boxes
        .iter()
        .map(|b| {
            let v: Vec<f32> = b
                .as_array()?
                .iter()
                .map(|x| x.as_f64().map(|x| x as f32))
                .collect::<Option<_>>()?;
            let [x1, y1, x2, y2] = v.as_slice() else {
                return None;
            };
            Some(match pixels {
                true => [x1 / w as f32, y1 / h as f32, x2 / w as f32, y2 / h as f32],
                false => [*x1, *y1, *x2, *y2],
            })
        })
        .collect();
    match parsed {
        Some(boxes) => push(set, path, prompt, boxes),
        None => set.skip("a box that is not 4 numbers"),
    }
}

/// An image scaled into a `size` x `size` view, aspect kept, centred on black.
#[derive(Debug, Clone, PartialEq)]
pub struct Letterboxed {
    /// Row-major RGB, `size * size` pixels.
    pub rgb: Vec<[u8; 3]>,
    /// The boxes in view pixels (continuous: pixel `i` spans `[i, i + 1)`).
    pub boxes: Vec<[f32; 4]>,
}

impl Letterboxed {
    /// The boxes' centres in continuous view coordinates (pixel `i` spans `[i, i + 1)`,
    /// as heatmap targets take them).
    pub fn centres(&self) -> Vec<(f32, f32)> {
        self.boxes
            .iter()
            .map(|b| ((b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0))
            .collect()
    }

    /// Whether view pixel `(col, row)` lies in one of the boxes.
    pub fn inside(&self, col: usize, row: usize) -> bool {
        let (x, y) = (col as f32 + 0.5, row as f32 + 0.5);
        self.boxes
            .iter()
            .any(|b| b[0] <= x && x <= b[2] && b[1] <= y && y <= b[3])
    }
}

/// Reads a record's image and letterboxes it with its boxes.
pub fn letterbox(record: &GroundingRecord, size: usize) -> Result<Letterboxed> {
    let img = image::open(&record.image)
        .map_err(Box::new)
        .with_path(&record.image)?
        .to_rgb8();
    let (w, h) = img.dimensions();
    let scale = size as f32 / w.max(h) as f32;
    let (sw, sh) = (
        ((w as f32 * scale).round() as u32).clamp(1, size as u32),
        ((h as f32 * scale).round() as u32).clamp(1, size as u32),
    );
    let resized = image::imageops::resize(&img, sw, sh, image::imageops::FilterType::Triangle);
    let (ox, oy) = ((size as u32 - sw) / 2, (size as u32 - sh) / 2);
    let mut rgb = vec![[0u8; 3]; size * size];
    for (x, y, p) in resized.enumerate_pixels() {
        rgb[(y + oy) as usize * size + (x + ox) as usize] = p.0;
    }
    let boxes = record
        .boxes
        .iter()
        .map(|b| {
            let clamp = |v: f32| v.clamp(0.0, 1.0);
            [
                ox as f32 + clamp(b[0]) * sw as f32,
                oy as f32 + clamp(b[1]) * sh as f32,
                ox as f32 + clamp(b[2]) * sw as f32,
                oy as f32 + clamp(b[3]) * sh as f32,
            ]
        })
        .collect();
    Ok(Letterboxed { rgb, boxes })
}
