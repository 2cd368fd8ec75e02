#!/usr/bin/env python3
"""Checks episodes written by `bridgevla export rlbench` the way RLBench's users read them.

    pip install numpy pillow
    python3 scripts/check_rlbench_export.py DATA/<task>/all_variations/episodes/episode0 [...]

For each episode folder: `pickle.load`s `low_dim_obs.pkl` through stand-in classes of
RLBench's module and class names (`rlbench.demo.Demo`,
`rlbench.backend.observation.Observation`), and the two variation pickles; checks the
fields PerAct's and RVT's loaders read; and turns each camera's depth PNG into world
points by PyRep's formula (`pointcloud_from_depth_and_camera_params`, from the pickled
`misc`), which must match the points of the episode's own `episode.json` cameras.
Exits 1 naming the first mismatch.
"""

import json
import os
import pickle
import sys
import tempfile

import numpy as np
from PIL import Image

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from make_rlbench_fixture import stand_in_modules  # noqa: E402

DEPTH_SCALE = 2**24 - 1


def fail(message):
    print(f"error: {message}", file=sys.stderr)
    sys.exit(1)


def depth_metres(path, near, far):
    """RLBench's image_to_float_array, then near + d * (far - near)."""
    rgb = np.array(Image.open(path)).astype(np.float64)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        fail(f"{path}: not an RGB depth image")
    d = (rgb[..., 0] * 65536 + rgb[..., 1] * 256 + rgb[..., 2]) / DEPTH_SCALE
    return near + d * (far - near)


def pyrep_points(depth, extrinsics, intrinsics):
    """PyRep's world points: inv([K [R^T | -R^T C]; 0 0 0 1]) applied to (u d, v d, d, 1)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    pixels = np.stack([u * depth, v * depth, depth, np.ones_like(depth)], -1).reshape(-1, 4)
    r, c = extrinsics[:3, :3], extrinsics[:3, 3:]
    projection = np.concatenate([intrinsics @ np.concatenate([r.T, -r.T @ c], 1), [[0, 0, 0, 1]]])
    world = pixels @ np.linalg.inv(projection)[:3].T
    return world.reshape(h, w, 3)


def our_points(depth, camera):
    """episode.json's convention: positive focal lengths, x right, y down, camera to world."""
    h, w = depth.shape
    k, m = np.array(camera["intrinsics"]), np.array(camera["extrinsics"])
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    cam = np.stack([(u - k[0, 2]) / k[0, 0] * depth, (v - k[1, 2]) / k[1, 1] * depth, depth], -1)
    return cam @ m[:3, :3].T + m[:3, 3]


def check(folder):
    from rlbench.backend.observation import Observation
    from rlbench.demo import Demo

    meta = json.load(open(os.path.join(folder, "episode.json")))
    demo = pickle.load(open(os.path.join(folder, "low_dim_obs.pkl"), "rb"))
    if not isinstance(demo, Demo) or len(demo._observations) != len(meta["frames"]):
        fail(f"{folder}: the Demo does not hold the episode's {len(meta['frames'])} frames")
    variation = pickle.load(open(os.path.join(folder, "variation_number.pkl"), "rb"))
    descriptions = pickle.load(open(os.path.join(folder, "variation_descriptions.pkl"), "rb"))
    if variation != meta["variation"] or descriptions != meta["instructions"]:
        fail(f"{folder}: variation pickles {variation!r} {descriptions!r} differ from episode.json")
    worst = 0.0
    for i in (0, len(meta["frames"]) - 1):
        obs, frame = demo._observations[i], meta["frames"][i]
        if not isinstance(obs, Observation) or obs.front_rgb is not None:
            fail(f"{folder}: observation {i} is not an image-less Observation")
        if obs.gripper_pose.shape != (7,) or np.abs(obs.gripper_pose - frame["gripper_pose"]).max() > 1e-6:
            fail(f"{folder}: frame {i} gripper_pose {obs.gripper_pose}")
        if bool(obs.gripper_open) != frame["gripper_open"] or bool(obs.ignore_collisions) != frame["ignore_collisions"]:
            fail(f"{folder}: frame {i} gripper or collision flag")
        for name, camera in zip(meta["cameras"], frame["cameras"]):
            near, far = obs.misc[f"{name}_camera_near"], obs.misc[f"{name}_camera_far"]
            depth = depth_metres(os.path.join(folder, f"{name}_depth", f"{i}.png"), near, far)
            theirs = pyrep_points(depth, obs.misc[f"{name}_camera_extrinsics"], obs.misc[f"{name}_camera_intrinsics"])
            if obs.misc[f"{name}_camera_intrinsics"][0, 0] >= 0:
                fail(f"{folder}: {name} intrinsics must have PyRep's negative focal lengths")
            worst = max(worst, float(np.abs(theirs - our_points(depth, camera)).max()))
    if worst > 1e-4:
        fail(f"{folder}: PyRep's points and episode.json's differ by {worst:.6f} m")
    return worst


def main(folders):
    if not folders:
        fail("usage: check_rlbench_export.py EPISODE_DIR [...]")
    stand_in_modules(tempfile.mkdtemp())
    worst = max(check(f) for f in folders)
    print(f"ok: {len(folders)} episodes load through RLBench's classes; "
          f"PyRep's points match episode.json's within {worst * 1000:.4f} mm")


if __name__ == "__main__":
    main(sys.argv[1:])
