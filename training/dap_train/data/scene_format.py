"""The scene shard format, version 1 (docs/SCENE_FORMAT.md): written here, read here and by the
Rust server's batch tools (src/scene/).

    file   := magic "DAPSCENE" · u32 format_version · u32 flags (0) · record*
    record := u32 header_len · u32 blob_len · u32 crc32(header ‖ blob) · header · blob

All integers little-endian. `header` is UTF-8 JSON (the request fields, the ground truth that
is small, and where each array lies in `blob`); `blob` holds the arrays back to back. A reader
holds one record at a time, so a shard of any size streams in bounded memory.
"""
from __future__ import annotations

import json
import os
import struct
import zlib
from pathlib import Path
from typing import BinaryIO, Iterator

import numpy as np

from dap_train.config import RasterSpec
from dap_train.data.sample import Lane, SceneSample

MAGIC = b"DAPSCENE"
FORMAT_VERSION = 1
FILE_HEADER = struct.Struct("<8sII")
RECORD_HEADER = struct.Struct("<III")
# Limits every reader enforces before it allocates (a record is ~30 kB in practice).
MAX_HEADER_BYTES = 4 << 20
MAX_BLOB_BYTES = 64 << 20
EXTENSION = ".dapscene"

_DTYPES = {"u8": np.dtype("u1"), "i32": np.dtype("<i4"), "f32": np.dtype("<f4")}


class SceneFormatError(ValueError):
    pass


# ------------------------------------------------------------------------------ writing


def _ego_rows(arr: np.ndarray, times: np.ndarray) -> list[dict]:
    return [{"t": round(float(t), 6), "pose": {"x": float(r[0]), "y": float(r[1]), "yaw": float(r[2])},
             "speed": float(r[3]), "acceleration": float(r[4])} for t, r in zip(times, arr)]


class _Blob:
    def __init__(self):
        self.parts: list[bytes] = []
        self.size = 0
        self.index: dict[str, dict] = {}

    def add(self, name: str, arr: np.ndarray, dtype: str) -> None:
        shape = [int(d) for d in arr.shape]
        if dtype == "bits":
            # 0/255 rasters: one bit per value, C order, most significant bit first.
            raw = np.packbits(np.asarray(arr).ravel() >= 128, bitorder="big").tobytes()
        else:
            raw = np.ascontiguousarray(arr, _DTYPES[dtype]).tobytes()
        self.index[name] = {"dtype": dtype, "shape": shape, "offset": self.size, "nbytes": len(raw)}
        self.parts.append(raw)
        self.size += len(raw)


def _raster_dtype(arr: np.ndarray) -> str:
    return "bits" if bool(np.isin(arr, (0, 255)).all()) else "u8"


def encode(s: SceneSample) -> bytes:
    """One record: the bytes from header_len to the end of the blob."""
    blob = _Blob()
    blob.add("bev_history", s.bev, _raster_dtype(s.bev))
    blob.add("bev_future", s.bev_future, _raster_dtype(s.bev_future))
    blob.add("agent_boxes", s.agents, "f32")
    blob.add("agent_valid", s.agent_valid.astype(np.uint8), "u8")
    pts = [np.stack([ln.centre, ln.left, ln.right], 1) for ln in s.lanes]
    blob.add("lane_points", np.concatenate(pts) if pts else np.zeros((0, 3, 2), np.float32), "f32")
    header = {
        "scene_id": s.scene_id, "family": s.family, "split": s.split, "seed": int(s.seed),
        "t0_s": float(s.t0_s), "dt_s": float(s.dt_s), "command": int(s.command),
        "ego": {"length": float(s.ego_length), "width": float(s.ego_width)},
        "ego_history": _ego_rows(s.history, s.history_times),
        "ego_future": _ego_rows(s.future, s.future_times),
        "raster": s.raster.to_json(),
        "agents": {"ids": [int(i) for i in s.agent_ids], "kinds": list(s.agent_kinds),
                   "times": [round(float(t), 6) for t in s.agent_times]},
        "lanes": [{"id": ln.id, "width": float(ln.width), "left": ln.left_type, "right": ln.right_type,
                   "points": int(len(ln.centre))} for ln in s.lanes],
        "arrays": blob.index,
        "source": s.source,
    }
    hb = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
    body = b"".join(blob.parts)
    if len(hb) > MAX_HEADER_BYTES or len(body) > MAX_BLOB_BYTES:
        raise SceneFormatError(f"{s.scene_id}: record over the format's limits")
    crc = zlib.crc32(body, zlib.crc32(hb))
    return RECORD_HEADER.pack(len(hb), len(body), crc) + hb + body


class SceneWriter:
    """Appends records to a new shard; written to NAME.part and renamed on close, so that a
    shard that exists is complete."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._tmp = self.path.with_name(self.path.name + ".part")
        self._f: BinaryIO = open(self._tmp, "wb")
        self._f.write(FILE_HEADER.pack(MAGIC, FORMAT_VERSION, 0))
        self.count = 0

    def write(self, sample: SceneSample) -> None:
        self.write_record(encode(sample))

    def write_record(self, record: bytes) -> None:
        self._f.write(record)
        self.count += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()
            os.replace(self._tmp, self.path)

    def __enter__(self) -> "SceneWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------------------ reading


def _array(header: dict, blob: bytes, name: str) -> np.ndarray:
    a = header["arrays"][name]
    shape, dtype, off, nb = tuple(int(d) for d in a["shape"]), a["dtype"], int(a["offset"]), int(a["nbytes"])
    n = int(np.prod(shape, dtype=np.int64)) if shape else 1
    want = (n + 7) // 8 if dtype == "bits" else n * _DTYPES[dtype].itemsize if dtype in _DTYPES else -1
    if want < 0:
        raise SceneFormatError(f"array {name}: unknown dtype {dtype!r}")
    if nb != want or off < 0 or off + nb > len(blob):
        raise SceneFormatError(f"array {name}: {nb} bytes at {off} do not hold {dtype}{list(shape)} in a {len(blob)}-byte blob")
    raw = blob[off:off + nb]
    if dtype == "bits":
        bits = np.unpackbits(np.frombuffer(raw, np.uint8), count=n, bitorder="big")
        return (bits * np.uint8(255)).reshape(shape)
    return np.frombuffer(raw, _DTYPES[dtype]).reshape(shape).copy()


def _ego(rows: list[dict]) -> np.ndarray:
    return np.array([[r["pose"]["x"], r["pose"]["y"], r["pose"]["yaw"], r["speed"], r["acceleration"]]
                     for r in rows], np.float32).reshape(-1, 5)


def decode(header_bytes: bytes, blob: bytes) -> SceneSample:
    h = json.loads(header_bytes)
    pts = _array(h, blob, "lane_points")
    lanes, at = [], 0
    for ln in h["lanes"]:
        n = int(ln["points"])
        if n < 0 or at + n > len(pts):
            raise SceneFormatError(f"lane {ln['id']}: {n} points past the {len(pts)} in lane_points")
        p = pts[at:at + n]
        lanes.append(Lane(ln["id"], float(ln["width"]), ln["left"], ln["right"], p[:, 0], p[:, 1], p[:, 2]))
        at += n
    return SceneSample(
        scene_id=h["scene_id"], family=h["family"], split=h["split"], seed=int(h["seed"]),
        command=int(h["command"]), t0_s=float(h["t0_s"]), dt_s=float(h["dt_s"]),
        history=_ego(h["ego_history"]), future=_ego(h["ego_future"]),
        bev=_array(h, blob, "bev_history"), bev_future=_array(h, blob, "bev_future"),
        agent_ids=np.array(h["agents"]["ids"], np.int32), agent_kinds=list(h["agents"]["kinds"]),
        agents=_array(h, blob, "agent_boxes"), agent_valid=_array(h, blob, "agent_valid").astype(bool),
        lanes=lanes, ego_length=float(h["ego"]["length"]), ego_width=float(h["ego"]["width"]),
        raster=RasterSpec.from_json(h["raster"]), source=h.get("source", {}))


def iter_records(path: str | os.PathLike) -> Iterator[tuple[bytes, bytes]]:
    """(header, blob) of each record in order, one at a time, checked against the format's
    limits, the bytes left in the file and the checksum."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(FILE_HEADER.size)
        if len(head) < FILE_HEADER.size or head[:8] != MAGIC:
            raise SceneFormatError(f"{path}: not a scene shard (no {MAGIC.decode()} magic)")
        _, version, flags = FILE_HEADER.unpack(head)
        if version != FORMAT_VERSION or flags != 0:
            raise SceneFormatError(f"{path}: format_version {version} flags {flags}, this reader knows version {FORMAT_VERSION} flags 0")
        pos, i = FILE_HEADER.size, 0
        while True:
            rh = f.read(RECORD_HEADER.size)
            if not rh:
                return
            if len(rh) < RECORD_HEADER.size:
                raise SceneFormatError(f"{path}: record {i}: truncated record header")
            hl, bl, crc = RECORD_HEADER.unpack(rh)
            left = size - pos - RECORD_HEADER.size
            if hl > MAX_HEADER_BYTES or bl > MAX_BLOB_BYTES or hl + bl > left:
                raise SceneFormatError(f"{path}: record {i}: header {hl} + blob {bl} bytes, {left} left in the file "
                                       f"(limits {MAX_HEADER_BYTES}, {MAX_BLOB_BYTES})")
            hb, blob = f.read(hl), f.read(bl)
            if zlib.crc32(blob, zlib.crc32(hb)) != crc:
                raise SceneFormatError(f"{path}: record {i}: checksum mismatch")
            yield hb, blob
            pos += RECORD_HEADER.size + hl + bl
            i += 1


def read_scenes(path: str | os.PathLike) -> Iterator[SceneSample]:
    for i, (hb, blob) in enumerate(iter_records(path)):
        try:
            yield decode(hb, blob)
        except (KeyError, TypeError, ValueError) as e:
            raise SceneFormatError(f"{path}: record {i}: {e}") from e


def read_scene(path: str | os.PathLike, index: int) -> SceneSample:
    """Record `index` (0-based); the records before it are checked but not decoded."""
    n = 0
    for i, (hb, blob) in enumerate(iter_records(path)):
        if i == index:
            try:
                return decode(hb, blob)
            except (KeyError, TypeError, ValueError) as e:
                raise SceneFormatError(f"{path}: record {i}: {e}") from e
        n = i + 1
    raise SceneFormatError(f"{path}: has {n} records, no record {index}")


def shard_paths(directory: str | os.PathLike, split: str | None = None) -> list[Path]:
    pat = f"{split}-*{EXTENSION}" if split else f"*{EXTENSION}"
    return sorted(Path(directory).glob(pat))
