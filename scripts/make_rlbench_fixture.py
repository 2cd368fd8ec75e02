#!/usr/bin/env python3
"""Writes tiny RLBench datasets made the way RLBench makes them, for the importer's tests.

    pip install numpy pillow
    python3 scripts/make_rlbench_fixture.py crates/bridgevla-rlbench/tests/fixtures/rlbench

What it writes, under the given folder:

    peract/open_drawer/all_variations/episodes/episode{0,1}/   PerAct's generator layout
    upstream/push_buttons/variation2/episodes/episode{0,1}/    upstream RLBench's layout
    expected.json                                              what an import must give

Each episode is a `low_dim_obs.pkl` (a pickled `rlbench.demo.Demo` of
`rlbench.backend.observation.Observation`s, pickled by Python's own `pickle` through
stand-in classes of the same module and class names; image fields None; numpy arrays),
the variation pickles, and per camera `<camera>_{rgb,depth,mask}/<i>.png`: depth encoded
as RLBench encodes it (24 bits over the clip planes), masks as RGB-coded handles, cameras
posed in CoppeliaSim's sensor frame with PyRep's negative focal lengths. The scene is a
plane, z = TABLE_Z, so the world point behind every pixel is known in closed form;
`expected.json` lists those points for sampled pixels, computed here from the ray and
the plane (not from any depth decoding), with the keyframes the stream was built to have.
"""

import json
import os
import pickle
import shutil
import sys
import tempfile

import numpy as np
from PIL import Image

WIDTH, HEIGHT = 16, 12  # not square, so a swapped width and height shows
FRAMES = 8
TABLE_Z = 0.75
NEAR, FAR = 0.01, 4.5
DEPTH_SCALE = 2**24 - 1
# Built to have keyframes [2, 5, 7]: the arm stops at frame 2, the gripper closes at 5,
# and the last frame is always one.
EXPECTED_KEYFRAMES = [2, 5, 7]


def stand_in_modules(root):
    """rlbench.demo.Demo and rlbench.backend.observation.Observation, as plain classes."""
    os.makedirs(os.path.join(root, "rlbench", "backend"))
    for init in ("rlbench/__init__.py", "rlbench/backend/__init__.py"):
        open(os.path.join(root, init), "w").close()
    with open(os.path.join(root, "rlbench", "demo.py"), "w") as f:
        f.write(
            "class Demo(object):\n"
            "    def __init__(self, observations, random_seed=None):\n"
            "        self._observations = observations\n"
            "        self.random_seed = random_seed\n"
        )
    with open(os.path.join(root, "rlbench", "backend", "observation.py"), "w") as f:
        f.write(
            "class Observation(object):\n"
            "    def __init__(self, **fields):\n"
            "        self.__dict__.update(fields)\n"
        )
    sys.path.insert(0, root)


def look_at(eye, target):
    """CoppeliaSim sensor pose: columns are image-left, image-up and the optical axis."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = -right, -down, forward, eye
    return m


def intrinsics(fov_deg):
    """PyRep's VisionSensor.get_intrinsic_matrix for a WIDTH x HEIGHT sensor."""
    res = np.array([WIDTH, HEIGHT], float)
    pa_x = pa_y = np.radians(fov_deg)
    ratio = res[0] / res[1]
    if ratio > 1:
        pa_y = 2 * np.arctan(np.tan(pa_y / 2) / ratio)
    elif ratio < 1:
        pa_x = 2 * np.arctan(np.tan(pa_x / 2) * ratio)
    f = -res / (2 * np.tan(np.array([pa_x, pa_y]) / 2))
    return np.array([[f[0], 0.0, res[0] / 2], [0.0, f[1], res[1] / 2], [0.0, 0.0, 1.0]])


def cameras_at(frame):
    """Each camera's (extrinsics, intrinsics) at `frame`; the wrist camera moves."""
    wrist_eye = [0.15 + 0.02 * frame, -0.05, 1.25 - 0.02 * frame]
    return {
        "front": (look_at([1.35, 0.0, 1.58], [0.2, 0.0, TABLE_Z]), intrinsics(40)),
        "left_shoulder": (look_at([0.25, 0.65, 1.55], [0.25, -0.1, TABLE_Z]), intrinsics(40)),
        "right_shoulder": (look_at([0.25, -0.65, 1.55], [0.3, 0.15, TABLE_Z]), intrinsics(40)),
        "overhead": (look_at([0.2, 0.02, 2.2], [0.25, 0.0, TABLE_Z]), intrinsics(40)),
        "wrist": (look_at(wrist_eye, [0.3, 0.1, TABLE_Z]), intrinsics(60)),
    }


def plane_points(extrinsics, k):
    """(depth along the optical axis, world point) of every pixel, from the ray alone."""
    u, v = np.meshgrid(np.arange(WIDTH, dtype=float), np.arange(HEIGHT, dtype=float))
    ray_cam = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
    ray = ray_cam @ extrinsics[:3, :3].T
    eye = extrinsics[:3, 3]
    t = (TABLE_Z - eye[2]) / ray[..., 2]
    assert (t > NEAR).all() and (t < FAR).all(), "every pixel must see the table"
    return t, eye + t[..., None] * ray


def depth_png(depth):
    """RLBench's float_array_to_rgb_image of the depth normalised over the clip planes."""
    scaled = np.floor((depth - NEAR) / (FAR - NEAR) * DEPTH_SCALE + 0.5)
    v = np.clip(scaled, 0, DEPTH_SCALE).astype(np.uint32)
    rgb = np.stack([v >> 16, (v >> 8) & 255, v & 255], -1).astype(np.uint8)
    return Image.fromarray(rgb)


def rgb_png(points, frame):
    """A colour pattern of the world point (red by x, green by y), so a flip shows."""
    r = np.clip((points[..., 0] + 0.5) * 200, 0, 255)
    g = np.clip((points[..., 1] + 0.8) * 150, 0, 255)
    b = np.full(r.shape, 40 + 10 * frame)
    return Image.fromarray(np.stack([r, g, b], -1).astype(np.uint8))


def mask_png(points):
    """RGB-coded handles (R + 256 G + 65536 B): two objects split at y = 0."""
    handle = np.where(points[..., 1] > 0, 97, 70000)
    rgb = np.stack([handle & 255, (handle >> 8) & 255, (handle >> 16) & 255], -1)
    return Image.fromarray(rgb.astype(np.uint8))


def observation(frame, cameras, peract):
    from rlbench.backend.observation import Observation

    misc = {}
    for name, (ext, k) in cameras.items():
        misc[f"{name}_camera_extrinsics"] = ext
        misc[f"{name}_camera_intrinsics"] = k
        misc[f"{name}_camera_near"] = NEAR
        misc[f"{name}_camera_far"] = FAR
    misc["variation_index"] = 0
    misc["joint_poses"] = [np.arange(7, dtype=float) + j for j in range(7)]
    stopped = frame == EXPECTED_KEYFRAMES[0]
    fields = {
        f"{c}_{kind}": None
        for c in ("left_shoulder", "right_shoulder", "overhead", "wrist", "front")
        for kind in ("rgb", "depth", "mask", "point_cloud")
    }
    quat = np.array([0.0, 1.0, 0.0, 0.0]) + 0.01 * frame * np.array([0.0, 0.0, 1.0, 0.0])
    fields.update(
        joint_velocities=np.full(7, 0.02 if stopped else 0.6),
        joint_positions=np.linspace(-1.0, 1.0, 7) + 0.01 * frame,
        joint_forces=np.zeros(7),
        gripper_open=1.0 if frame < EXPECTED_KEYFRAMES[1] else 0.0,
        gripper_pose=np.concatenate([[0.3 + 0.01 * frame, 0.1, 1.0 - 0.02 * frame], quat / np.linalg.norm(quat)]),
        gripper_matrix=np.eye(4),
        gripper_joint_positions=np.array([0.04, 0.04]),
        gripper_touch_forces=np.zeros(6),
        task_low_dim_state=np.arange(3, dtype=float),
        misc=misc,
    )
    if peract:
        fields["ignore_collisions"] = np.array(1.0 if frame == 3 else 0.0)
    return Observation(**fields)


def write_episode(folder, camera_names, protocol, peract, variation, descriptions):
    from rlbench.demo import Demo

    os.makedirs(folder)
    observations, points = [], {}
    for frame in range(FRAMES):
        cams = cameras_at(frame)
        for name in camera_names:
            ext, k = cams[name]
            depth, world = plane_points(ext, k)
            points[(name, frame)] = world
            for kind, img in (("rgb", rgb_png(world, frame)), ("depth", depth_png(depth)), ("mask", mask_png(world))):
                os.makedirs(os.path.join(folder, f"{name}_{kind}"), exist_ok=True)
                img.save(os.path.join(folder, f"{name}_{kind}", f"{frame}.png"))
        observations.append(observation(frame, cams, peract))
    demo = Demo(observations, random_seed=np.random.RandomState(7).get_state())
    if peract:
        demo.variation_number = variation
    with open(os.path.join(folder, "low_dim_obs.pkl"), "wb") as f:
        pickle.dump(demo, f, protocol=protocol)
    if peract:
        with open(os.path.join(folder, "variation_number.pkl"), "wb") as f:
            pickle.dump(variation, f, protocol=protocol)
        with open(os.path.join(folder, "variation_descriptions.pkl"), "wb") as f:
            pickle.dump(descriptions, f, protocol=protocol)
    return points


# The corners, the centre and a few pixels off every axis of symmetry.
SAMPLED_PIXELS = [(0, 0), (WIDTH - 1, 0), (0, HEIGHT - 1), (WIDTH - 1, HEIGHT - 1),
                  (WIDTH // 2, HEIGHT // 2), (3, 9), (12, 2), (5, 5)]


def sampled_points(points, source):
    """Sampled pixels of frame 0 and of the last frame, as {camera, frame, u, v, xyz}."""
    out = []
    for (name, frame), world in sorted(points.items()):
        if frame not in (0, FRAMES - 1):
            continue
        for u, v in SAMPLED_PIXELS:
            out.append({"source": source, "camera": name, "frame": frame, "u": u, "v": v,
                        "xyz": [round(float(x), 6) for x in world[v, u]]})
    return out


def main(out):
    if os.path.exists(out):
        shutil.rmtree(out)
    stand_in_modules(tempfile.mkdtemp())
    four = ["front", "left_shoulder", "right_shoulder", "wrist"]
    expected = {"keyframes": EXPECTED_KEYFRAMES, "width": WIDTH, "height": HEIGHT, "frames": FRAMES,
                "episodes": [], "points": []}
    peract = os.path.join(out, "peract", "open_drawer", "all_variations", "episodes")
    drawer = [["open the bottom drawer", "grip the bottom handle and pull it open"],
              ["open the top drawer", "slide the top drawer out"]]
    for n, protocol in ((0, 4), (1, 2)):
        src = f"peract/open_drawer/all_variations/episodes/episode{n}"
        pts = write_episode(os.path.join(peract, f"episode{n}"), four, protocol, True, n * 2, drawer[n])
        expected["episodes"].append({"source": src, "task": "open_drawer", "variation": n * 2,
                                     "instructions": drawer[n], "cameras": four,
                                     "ignore_collisions": [f == 3 for f in range(FRAMES)]})
        expected["points"] += sampled_points(pts, src)
    variation = os.path.join(out, "upstream", "push_buttons", "variation2")
    buttons = ["push the maroon button", "press the maroon button"]
    for n, protocol, cams in ((0, 5, four + ["overhead"]), (1, 3, ["front", "wrist"])):
        src = f"upstream/push_buttons/variation2/episodes/episode{n}"
        pts = write_episode(os.path.join(variation, "episodes", f"episode{n}"), cams, protocol, False, 2, buttons)
        expected["episodes"].append({"source": src, "task": "push_buttons", "variation": 2,
                                     "instructions": buttons, "cameras": [c for c in four if c in cams],
                                     "ignore_collisions": [False] * FRAMES})
        expected["points"] += sampled_points(pts, src)
    with open(os.path.join(variation, "variation_descriptions.pkl"), "wb") as f:
        pickle.dump(buttons, f)
    with open(os.path.join(out, "expected.json"), "w") as f:
        json.dump(expected, f, indent=0)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "crates/bridgevla-rlbench/tests/fixtures/rlbench")
