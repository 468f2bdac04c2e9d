"""A client of `robouniview serve` (docs/server.md) with the in-process `Policy`'s interface.

    client = robouniview.client.PolicyClient("127.0.0.1", 8000)
    action = client.step(rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction)
    client.reset()  # at the start of each subtask
    client.close()

Each connection is one robot with its own LSTM history on the server; closing the connection
drops that history. `robouniview.calvin.RoboUniViewModel(client, env)` runs CALVIN through it.

Needs the `client` extra (`pip install "robouniview[client]"`: websockets and msgpack). The
messages are openpi's (msgpack maps, numpy arrays in msgpack-numpy form), so openpi's
`WebsocketClientPolicy` talks to the same server.
"""

import json
import os
from typing import Any, Dict, List, Optional

import numpy as np

__all__ = ["API_KEY_ENV", "PolicyClient", "RemoteAction", "ServerError", "pack", "unpack", "camera_dict"]


def _deps():
    try:
        import msgpack
        import websockets.sync.client as ws_client
    except ImportError as e:
        raise ImportError(
            "robouniview.client needs websockets and msgpack: pip install \"robouniview[client]\""
        ) from e
    return msgpack, ws_client


def _pack_array(obj: Any) -> Any:
    """numpy arrays and scalars as openpi's msgpack_numpy writes them."""
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in ("V", "O", "c"):
            raise ValueError(f"unsupported dtype {obj.dtype}")
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _unpack_array(obj: Dict) -> Any:
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def pack(obj: Any) -> bytes:
    msgpack, _ = _deps()
    return msgpack.packb(obj, default=_pack_array)


def unpack(data: bytes) -> Any:
    msgpack, _ = _deps()
    return msgpack.unpackb(data, object_hook=_unpack_array)


def camera_dict(cam: Any) -> Dict[str, Any]:
    """A calibration as the server takes it: a `robouniview.Camera` (or anything with
    `extrinsic`, `intrinsic`, `width`, `height`), or such a dict already."""
    if isinstance(cam, dict):
        return cam
    return {
        "extrinsic": np.asarray(cam.extrinsic, np.float64),
        "intrinsic": np.asarray(cam.intrinsic, np.float64),
        "width": int(cam.width),
        "height": int(cam.height),
    }


class ServerError(ValueError):
    """The server refused a request; `field` names the observation field when one is at fault."""

    def __init__(self, message: str, field: Optional[str] = None):
        super().__init__(message)
        self.field = field


class RemoteAction:
    """One step's action from the server, with `robouniview.Action`'s attributes, plus
    `server_timing` (ms: queue_ms, infer_ms, batch_ms, batch_size, prev_total_ms) and
    `robot_steps` (this robot's steps since its reset)."""

    def __init__(self, reply: Dict[str, Any]):
        actions = np.asarray(reply["actions"], np.float32)
        self._actions = actions.copy()
        self.gripper = float(actions[6])
        self.gripper_prob = float(reply["gripper_prob"])
        self.warnings: List[str] = list(reply.get("warnings", []))
        self.server_timing: Dict[str, float] = dict(reply.get("server_timing", {}))
        self.latency_ms = float(self.server_timing.get("infer_ms", 0.0))
        self.robot_steps = int(reply.get("robot_steps", 0))

    @property
    def arm(self) -> np.ndarray:
        return self._actions[:6].copy()

    def as_array(self) -> np.ndarray:
        return self._actions.copy()

    def __repr__(self) -> str:
        return f"RemoteAction(arm={self.arm.tolist()}, gripper={self.gripper}, gripper_prob={self.gripper_prob:.4f})"


#: The environment variable `robouniview serve` and `PolicyClient` read the API key from.
API_KEY_ENV = "ROBOUNIVIEW_API_KEY"


class PolicyClient:
    """PolicyClient(host="127.0.0.1", port=8000, *, timeout=60.0, api_key=None)

    api_key: for a server started with `--api-key` (sent as openpi's `Authorization: Api-Key
    <key>` header); default: the ROBOUNIVIEW_API_KEY environment variable, else none.

    One WebSocket connection to `robouniview serve`: one robot on the server. `step` and
    `reset` as `robouniview.Policy`; `metadata` is what the server sent on connect (protocol,
    robot_id, cameras, robot_obs_len, max_batch, max_message_bytes, the model's config as JSON).
    Raises ServerError (a ValueError) for a request the server refused, naming the field;
    ConnectionError when the connection ends.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8000, *, timeout: float = 60.0, api_key: Optional[str] = None):
        _, ws_client = _deps()
        self.uri = f"ws://{host}:{port}"
        self.timeout = timeout
        if api_key is None:
            api_key = os.environ.get(API_KEY_ENV) or None
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        try:
            self._ws = ws_client.connect(
                self.uri, compression=None, max_size=None, open_timeout=timeout, additional_headers=headers
            )
        except Exception as e:
            status = getattr(getattr(e, "response", None), "status_code", None)
            if status == 401:
                raise PermissionError(
                    f"robouniview server at {self.uri}: the API key is "
                    f"{'wrong' if api_key else 'missing'} (api_key= or {API_KEY_ENV})"
                ) from e
            raise
        self.metadata: Dict[str, Any] = unpack(self._ws.recv(timeout=timeout))
        self.robot_id: int = int(self.metadata.get("robot_id", -1))
        self.last_reply: Optional[Dict[str, Any]] = None

    def _request(self, message: Dict[str, Any]) -> Dict[str, Any]:
        from websockets.exceptions import ConnectionClosed

        try:
            self._ws.send(pack(message))
            reply = self._ws.recv(timeout=self.timeout)
        except ConnectionClosed as e:
            raise ConnectionError(f"robouniview server at {self.uri}: connection closed ({e})") from e
        if isinstance(reply, str):
            try:
                err = json.loads(reply)
            except ValueError:
                raise ServerError(reply) from None
            raise ServerError(err.get("error", reply), err.get("field"))
        self.last_reply = unpack(reply)
        return self.last_reply

    def step(self, rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction: str, *, reset: bool = False) -> RemoteAction:
        """One control step of this connection's robot (the arguments of `Policy.step`).
        `reset=True` clears the robot's history first, in the same request (`reset()` without
        its own round trip)."""
        obs = np.asarray(robot_obs)
        if obs.dtype not in (np.float32, np.float64):
            obs = obs.astype(np.float64)
        message = {
            "rgb_static": np.asarray(rgb_static),
            "rgb_gripper": np.asarray(rgb_gripper),
            "calib_static": camera_dict(calib_static),
            "calib_gripper": camera_dict(calib_gripper),
            "robot_obs": obs,
            "instruction": str(instruction),
        }
        if reset:
            message["reset"] = True
        return RemoteAction(self._request(message))

    def reset(self) -> None:
        """Start a new subtask: clears this robot's history on the server."""
        self._request({"reset": True})

    def close(self) -> None:
        """Close the connection (the server drops this robot's history)."""
        self._ws.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
