"""Reads scenes in the JSON form of the fixtures (`tests/fixtures/parity.json`)."""
from __future__ import annotations

import base64

import numpy as np

from dap_train.model.decode import Scene


def scene_from_json(j: dict) -> Scene:
    frames = []
    for r in j["bev_history"]:
        raw = np.frombuffer(base64.b64decode(r["data"]), np.uint8)
        frames.append(raw.reshape(r["channels"], r["height"], r["width"]))
    ego = j["ego_history"]
    poses = np.array([[e["pose"]["x"], e["pose"]["y"], e["pose"]["yaw"]] for e in ego])
    return Scene(command=int(j["command"]), poses=poses, speeds=np.array([e["speed"] for e in ego]),
                 bev=np.stack(frames))


def scenes_from_fixture(fx: dict) -> list[Scene]:
    return [scene_from_json(s) for s in fx["scenes"]]
