"""A client of `bridgevla serve`, for the robot side.

Needs only `msgpack` and `websockets` from PyPI (numpy arrays are sent as they are when
numpy is installed; without it, pass `Array(bytes, dtype, shape)`). The wire format is
openpi's `msgpack_numpy`, so openpi's own `WebsocketClientPolicy` talks to the server too.

    from bridgevla_client import Client
    client = Client("ws://gpu-box:8000")
    print(client.metadata)                  # bounds, cameras, action layout, ...
    for step in range(25):                  # one episode: at most 25 keyframe actions
        cameras = {                          # every camera: RGB, depth (m), K, camera-to-base
            "front": {"rgb": rgb, "depth": depth, "intrinsics": K, "extrinsics": T},
        }
        reply = client.act("open the top drawer", cameras=cameras, gripper_open=True,
                           actions_taken=step)
        x, y, z, qx, qy, qz, qw, gripper_open, ignore_collisions = reply["action"]
        robot.move_to((x, y, z), (qx, qy, qz, qw), ignore_collisions=ignore_collisions > 0.5)
        robot.set_gripper(open=gripper_open > 0.5)

Run `python3 bridgevla_client.py ws://HOST:PORT` to check a server: it prints the
metadata and the action for a small synthetic cloud.
"""

import asyncio
import struct
import sys

import msgpack
import websockets

try:
    import numpy as np
except ImportError:  # numpy is optional
    np = None


class Array:
    """An array without numpy: raw little-endian C-order bytes, a numpy dtype string
    ('<f4', '|u1', ...) and a shape."""

    def __init__(self, data, dtype, shape):
        self.data, self.dtype, self.shape = bytes(data), dtype, tuple(shape)

    def floats(self):
        """The values of an '<f4' array as a flat list."""
        return list(struct.unpack("<%df" % (len(self.data) // 4), self.data))


def _pack(obj):
    if isinstance(obj, Array):
        return {b"__ndarray__": True, b"data": obj.data, b"dtype": obj.dtype, b"shape": obj.shape}
    if np is not None and isinstance(obj, np.ndarray):
        obj = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    return obj


def _unpack(obj):
    if b"__ndarray__" in obj:
        data, dtype, shape = obj[b"data"], obj[b"dtype"], obj[b"shape"]
        if np is not None:
            return np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape)
        return Array(data, dtype, shape)
    return obj


def packb(obj):
    return msgpack.packb(obj, default=_pack, use_bin_type=True)


def unpackb(data):
    return msgpack.unpackb(data, object_hook=_unpack)


class ServerError(RuntimeError):
    """The server refused a request: `kind` names the problem (missing_key, bad_shape, ...)."""

    def __init__(self, kind, message):
        super().__init__(f"{kind}: {message}")
        self.kind, self.message = kind, message


class Client:
    """One connection to a server; `act` blocks until the reply."""

    def __init__(self, url="ws://127.0.0.1:8000"):
        self._loop = asyncio.new_event_loop()
        self._socket = self._loop.run_until_complete(
            websockets.connect(url, max_size=None, compression=None)
        )
        self.metadata = unpackb(self._loop.run_until_complete(self._socket.recv()))

    def request(self, observation):
        """Sends an observation map, returns the reply map (raises ServerError on an error)."""
        self._loop.run_until_complete(self._socket.send(packb(observation)))
        reply = unpackb(self._loop.run_until_complete(self._socket.recv()))
        if "error" in reply:
            raise ServerError(reply["error"]["kind"], reply["error"]["message"])
        return reply

    def act(self, instruction, cameras=None, point_cloud=None, colors=None,
            gripper_open=True, actions_taken=None, return_heatmaps=False):
        """The action for cameras ({name: {rgb, depth, intrinsics, extrinsics}}) or a
        point cloud (N x 3 float32, metres, base frame) with colours (N x 3 uint8).
        `actions_taken`: the keyframe actions already taken in this episode (0 for the
        first), which a policy trained with the step in its prompt needs
        (`metadata["needs_actions_taken"]`)."""
        observation = {"instruction": instruction, "gripper_open": bool(gripper_open),
                       "return_heatmaps": bool(return_heatmaps)}
        if actions_taken is not None:
            observation["actions_taken"] = int(actions_taken)
        if cameras is not None:
            observation["cameras"] = cameras
        else:
            observation["point_cloud"], observation["colors"] = point_cloud, colors
        return self.request(observation)

    def close(self):
        self._loop.run_until_complete(self._socket.close())
        self._loop.close()


def _check(url):
    client = Client(url)
    print("metadata:", client.metadata)
    # A 10 x 10 grid on a table 0.8 m up, inside the default workspace.
    points = [(0.1 + 0.04 * (i % 10), -0.2 + 0.04 * (i // 10), 0.8) for i in range(100)]
    cloud = Array(b"".join(struct.pack("<3f", *p) for p in points), "<f4", (100, 3))
    colors = Array(bytes([200, 30, 30] * 100), "|u1", (100, 3))
    reply = client.act("push the red button", point_cloud=cloud, colors=colors)
    action = reply["action"]
    print("action:", list(action) if np is not None else action.floats())
    try:
        client.request({"instruction": "push the red button"})
    except ServerError as e:
        print("a bad request is refused:", e.kind)
    client.close()


if __name__ == "__main__":
    _check(sys.argv[1] if len(sys.argv) > 1 else "ws://127.0.0.1:8000")
