"""The robot side of ``asrse3 serve``: a small client without torch (numpy, zenoh, msgpack only).

    from common.client import PolicyClient, in_hand_image
    from common.config import EnvConfig
    from common.geometry import heightmap_from_points

    with PolicyClient("tcp/192.168.1.20:7448") as policy:          # where `asrse3 serve --listen` listens
        heightmap = heightmap_from_points(points_xyz, EnvConfig())  # metres, workspace frame
        reply = policy.act(heightmap, holding=False)
        reply.pose       # {"x", "y", "z", "theta", "phi", "psi"}: metres / radians, workspace frame
        reply.primitive  # "pick" (hand empty) or "place" (holding)
        # after a successful pick, send what the hand holds with every request until the place:
        in_hand = in_hand_image(heightmap, reply)
        reply = policy.act(next_heightmap, holding=True, in_hand=in_hand)

Request and reply schema: ``common.act_wire`` (``serve_request``, ``serve_reply``, ``error``) and
docs/inference.md. A refused request raises ``PolicyError`` with the server's reason; no reply within
``timeout`` raises ``TimeoutError``.
"""

from __future__ import annotations

import time
from types import TracebackType
from typing import Any

import numpy as np

from common import geometry
from common.act_wire import ErrorReply, ServeReply, decode_serve_reply, encode_serve_request
from common.config import TransportConfig
from common.errors import Asrse3Error
from common.keys import Keys
from common.transport import open_session, query_once

DEFAULT_PORT = 7448
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
DEFAULT_NAME = "policy"
DEFAULT_RUN = "default"
_ROUTE_RETRY_SECONDS = 0.05


class PolicyError(Asrse3Error):
    """The policy server refused the request; the message is its reason (what to fix)."""


class PolicyClient:
    """Asks one policy server (``serve/<name>/act`` of run ``run``) for actions."""

    def __init__(
        self,
        endpoint: str = DEFAULT_ENDPOINT,
        name: str = DEFAULT_NAME,
        run: str = DEFAULT_RUN,
        timeout: float = 5.0,
    ) -> None:
        self.key = Keys(run).serve_act(name)
        self.endpoint, self.timeout = endpoint, timeout
        self.session = open_session(TransportConfig(connect=[endpoint], shared_memory=False))
        self.workspace: dict[str, Any] = {}  # the server's workspace, from its latest reply
        self._request = 0

    def act(
        self, heightmap: np.ndarray, holding: bool = False, in_hand: np.ndarray | None = None
    ) -> ServeReply:
        """The policy's action for this heightmap (metres, rows = x, columns = y, see docs/inference.md)."""
        self._request += 1
        payload = encode_serve_request(self._request, heightmap, holding, in_hand)
        deadline = time.monotonic() + self.timeout
        while True:
            # a query sent before the route to the server exists returns at once with no reply: ask again
            left = deadline - time.monotonic()
            data = query_once(self.session, self.key, payload, max(left, 0.01))
            if data is not None:
                break
            if time.monotonic() >= deadline:
                raise TimeoutError(
                    f"no policy server answered on {self.key} via {self.endpoint} within {self.timeout:g} s: "
                    "is `asrse3 serve` running there, with this --name and run?"
                )
            time.sleep(_ROUTE_RETRY_SECONDS)
        reply = decode_serve_reply(data)
        if isinstance(reply, ErrorReply):
            raise PolicyError(f"policy server refused request {reply.request}: {reply.reason}")
        self.workspace = reply.workspace
        return reply

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def in_hand_image(heightmap: np.ndarray, reply: ServeReply) -> np.ndarray:
    """(C, 24, 24) image of what the pick ``reply`` grasped, from the heightmap it was chosen on: the θ-rotated
    24×24 crop at the pick pixel in x-y-θ (C = 1), the three voxel projections at the pick pose in 6-DOF
    (C = 3) — the same ``common.geometry`` functions the simulator uses."""
    if reply.primitive != "pick":
        raise ValueError("in_hand_image needs the reply of a pick")
    px, py = int(reply.action[0]), int(reply.action[1])
    pose = reply.pose
    if len(reply.action) == 3:
        return geometry.rotated_crop(heightmap, px, py, pose["theta"])[0][None].astype(np.float32)
    res = float(reply.workspace["resolution"])
    proj = geometry.projection(heightmap, px, py, pose["z"], pose["theta"], pose["phi"], pose["psi"], res)
    return proj[0].astype(np.float32)
