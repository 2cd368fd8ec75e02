#!/usr/bin/env python3
"""Writes tiny 2D grounding datasets in the three formats `pretrain --data` reads.

    pip install pillow
    python3 scripts/make_grounding_fixture.py crates/bridgevla-data/tests/fixtures/grounding

What it writes, under the given folder:

    images/scene<i>.png, scene<i>.jpg   coloured rectangles on grey, of several sizes
    robopoint.json                      RoboPoint's detection JSON (LLaVA conversations):
                                        referring boxes and every-instance lists
    coco/instances_val.json, coco/images/   a COCO instances file
    records.jsonl                       the plain JSONL, in pixels and normalised
    expected.json                       how many records each must give, and why the rest
                                        are skipped

Each format also holds broken records of the kinds real files have, which a reader must
skip and count: a missing image, an unparseable answer, a crowd annotation, a line
without units, a box outside the image.
"""

import json
import os
import random
import shutil
import sys

from PIL import Image, ImageDraw

COLOURS = {"red": (220, 30, 30), "green": (30, 180, 40), "blue": (40, 60, 220), "yellow": (230, 210, 30)}
SIZES = [(64, 48), (40, 60), (56, 56), (72, 40)]
REFER = "Please provide the bounding box coordinate of the region this sentence describes: "
INSTANCES = (" Format the result as a list of tuples, i.e. [(x1, y1, w1, h1), (x2, y2, w2, h2), ...], "
             "where x and y are the normalized pixel locations of the object centers, and w and h are "
             "the normalized object widths and heights. All values of x, y, w, and h should be between 0 and 1.")


def scene(rng, i):
    """An image with two or three rectangles of different colours; their pixel boxes."""
    w, h = SIZES[i % len(SIZES)]
    img = Image.new("RGB", (w, h), (128, 128, 128))
    draw = ImageDraw.Draw(img)
    boxes = {}
    for colour in rng.sample(sorted(COLOURS), 2 + i % 2):
        bw, bh = rng.randint(8, w // 3), rng.randint(8, h // 3)
        x, y = rng.randint(0, w - bw), rng.randint(0, h - bh)
        draw.rectangle([x, y, x + bw - 1, y + bh - 1], fill=COLOURS[colour])
        boxes[colour] = [x, y, x + bw, y + bh]
    return img, boxes


def norm(b, w, h):
    return [round(b[0] / w, 4), round(b[1] / h, 4), round(b[2] / w, 4), round(b[3] / h, 4)]


def main(out):
    if os.path.exists(out):
        shutil.rmtree(out)
    os.makedirs(os.path.join(out, "images"))
    os.makedirs(os.path.join(out, "coco", "images"))
    rng = random.Random(3)
    scenes = []
    for i in range(8):
        img, boxes = scene(rng, i)
        name = f"scene{i}.jpg" if i == 5 else f"scene{i}.png"
        img.save(os.path.join(out, "images", name), quality=95)
        img.save(os.path.join(out, "coco", "images", name), quality=95)
        scenes.append((name, img.size, boxes))

    robopoint = []
    for name, (w, h), boxes in scenes:
        turns = []
        for colour, b in boxes.items():
            turns += [{"from": "human", "value": f"<image>\n{REFER}the {colour} box."},
                      {"from": "gpt", "value": str(norm(b, w, h))}]
        first = next(iter(boxes))
        b = norm(boxes[first], w, h)
        cxcywh = [((b[0] + b[2]) / 2, (b[1] + b[3]) / 2, b[2] - b[0], b[3] - b[1])]
        turns += [{"from": "human", "value": f"Detect every {first} box in the image.{INSTANCES}"},
                  {"from": "gpt", "value": "[" + ", ".join("(%.4f, %.4f, %.4f, %.4f)" % t for t in cxcywh) + "]"},
                  {"from": "human", "value": "What colour is the background?"},
                  {"from": "gpt", "value": "grey"}]
        robopoint.append({"id": name, "image": f"images/{name}", "conversations": turns})
    robopoint.append({"id": "gone", "image": "images/missing.png", "conversations": robopoint[0]["conversations"]})
    robopoint.append({"id": "bad", "image": "images/scene0.png", "conversations": [
        {"from": "human", "value": f"<image>\n{REFER}the red box."}, {"from": "gpt", "value": "[0.1, 0.2, oops]"}]})
    with open(os.path.join(out, "robopoint.json"), "w") as f:
        json.dump(robopoint, f, indent=1)

    coco = {"images": [], "annotations": [], "categories": [{"id": k + 1, "name": c} for k, c in enumerate(sorted(COLOURS))]}
    ids = {c: k + 1 for k, c in enumerate(sorted(COLOURS))}
    for i, (name, (w, h), boxes) in enumerate(scenes):
        coco["images"].append({"id": i, "file_name": name, "width": w, "height": h})
        for colour, b in boxes.items():
            coco["annotations"].append({"id": len(coco["annotations"]), "image_id": i, "category_id": ids[colour],
                                        "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]], "iscrowd": 0,
                                        "area": (b[2] - b[0]) * (b[3] - b[1])})
    coco["annotations"].append({"id": 999, "image_id": 0, "category_id": 1, "bbox": [0, 0, 10, 10], "iscrowd": 1})
    coco["annotations"].append({"id": 1000, "image_id": 0, "category_id": 77, "bbox": [0, 0, 10, 10], "iscrowd": 0})
    with open(os.path.join(out, "coco", "instances_val.json"), "w") as f:
        json.dump(coco, f)

    lines = []
    for i, (name, (w, h), boxes) in enumerate(scenes):
        for colour, b in boxes.items():
            if i % 2:
                lines.append({"image": f"images/{name}", "prompt": f"the {colour} box", "boxes": [b], "units": "pixels"})
            else:
                lines.append({"image": f"images/{name}", "prompt": f"the {colour} box", "boxes": [norm(b, w, h)],
                              "units": "normalized"})
    lines.append({"image": "images/scene0.png", "prompt": "the red box", "boxes": [[0, 0, 5, 5]]})
    lines.append({"image": "images/scene0.png", "prompt": "the red box", "boxes": [[1.5, 1.2, 1.9, 1.8]],
                  "units": "normalized"})
    with open(os.path.join(out, "records.jsonl"), "w") as f:
        for line in lines:
            f.write(json.dumps(line) + "\n")
        f.write("{not json\n")

    boxes_total = sum(len(b) for _, _, b in scenes)
    expected = {
        "robopoint": {"records": boxes_total + len(scenes),
                      "skipped": {"image missing or unreadable": 1, "unparseable box answer": 1}},
        "coco": {"records": boxes_total,
                 "skipped": {"a COCO annotation of an unknown image or category": 1}},
        "jsonl": {"records": boxes_total,
                  "skipped": {"a line without \"units\": \"pixels\" or \"normalized\"": 1,
                              "box empty, inverted or outside the image": 1, "malformed JSON line": 1}},
        "scenes": [{"image": n, "size": list(s), "boxes": b} for n, s, b in scenes],
    }
    with open(os.path.join(out, "expected.json"), "w") as f:
        json.dump(expected, f, indent=1)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "crates/bridgevla-data/tests/fixtures/grounding")
