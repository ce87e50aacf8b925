"""The int8 planner graph: `planner.int8.onnx` beside `planner.onnx`, with `graphs.planner_int8`
and an informational `quantization` object in the manifest (docs/ONNX_CONTRACT.md, "The int8
planner graph").

    python -m dap_train.export.quantize MODEL_DIR [--calibration-scenes tests/fixtures/parity.json ...]
        [--exclude NAME] [--weights uint8|int8] [--json OUT] [--no-dynamic]

Static QDQ quantization with fixed activation scales (`onnxruntime.quantization.quantize_static`)
of the weight-bearing MatMuls only (the attention QKV and output projections, the MoE routers
and expert fc1/fc2, the output head): weights symmetric per output channel, activations uint8
with one scale and zero point per tensor, calibrated once (MinMax) on the real inputs of every
planner call the reference decoder makes on the calibration scenes (recorded by wrapping the
fp32 graph's OrtBackend). The scales are constants of the graph, so quantizing a row's
activations depends on that row alone, and the integer products are exact: a row's logits and
cache stay bitwise the same alone and in any batch, as in the fp32 graph. Dynamic quantization
(the scale of each MatMul input computed at run time over the whole tensor, i.e. over every row
of the call) breaks that; it is measured once for comparison only.

Weights are 8-bit uint8 with zero point 128 by default: ONNX Runtime's uint8 × uint8 kernels widen
to 16 bits before multiplying and never saturate. `--weights int8` gives 7-bit int8 weights
(`reduce_range`) for the uint8 × int8 kernels, which on CPUs without VNNI add pairs of products
in 16 bits (8-bit weights would saturate there) and use VNNI where the CPU has it.

Which MatMuls stay fp32 is chosen by measurement: for each candidate exclusion set
(`EXCLUSIONS`) the graph's greedy tokens (BEV and action) are compared with the fp32 graph's on
the scenes, along the fp32 plans (next token) and in its own plans (free running), and one
call timed at batches 1 and 32; the smallest set (fewest fp32 weights) with at least
`MIN_ACTION_AGREEMENT` of the action tokens equal both ways wins, the faster on a tie.
`--exclude NAME` skips the search. The table goes to `--json` and, summarised, into the
manifest's `quantization.measurements`.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx

from dap_train.config import config_from_manifest, manifest_action_rule
from dap_train.export.planner_graph import planner_inputs, planner_outputs
from dap_train.export.quant_graph import (ALWAYS_FP32, EXCLUSIONS, PARTS, excluded_nodes, experts_3d,
                                         quantized_matmuls, weight_matmuls)
from dap_train.model.action_tokens import ActionTokenizer
from dap_train.model.decode import OrtBackend, Scene, decode
from dap_train.model.layout import Layout

ROOT = Path(__file__).resolve().parents[3]
INT8_FILE = "planner.int8.onnx"
DEFAULT_SCENES = ["tests/fixtures/parity.json", "tests/fixtures/dap-small/parity.json"]
MIN_ACTION_AGREEMENT = 0.95
WEIGHT_TYPES = ("uint8", "int8")
WEIGHTS = "uint8"
CACHE_PREFIXES = ("past_key_", "past_value_")

# ---- scenes and the calls of their plans --------------------------------------------------------


def load_scenes(paths: list[Path]) -> tuple[list[Scene], list[str]]:
    from dap_train.data.client_scene import scene_from_json

    scenes, ids = [], []
    for p in paths:
        try:
            fx = json.loads(Path(p).read_text())
            for s in fx["scenes"]:
                scenes.append(scene_from_json(s))
                ids.append(f"{Path(p).parent.name}/{s['scene_id']}")
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SystemExit(f"{p}: cannot read its scenes: {e}") from e
    if not scenes:
        raise SystemExit("no calibration scenes")
    return scenes, ids


def encode_codes(model_dir: Path, manifest: dict, scenes: list[Scene]) -> np.ndarray:
    """[B,H,M] history codes of the scenes, by the model's own `bev_encoder.onnx` (as the server
    encodes them)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    sess = ort.InferenceSession(str(model_dir / manifest["graphs"]["bev_encoder"]["file"]), so,
                                providers=["CPUExecutionProvider"])
    bev = np.stack([s.bev for s in scenes]).astype(np.float32) / 255.0
    b, h = bev.shape[:2]
    codes = sess.run(None, {"bev": bev.reshape(b * h, *bev.shape[2:])})[0]
    return codes.reshape(b, h, -1)


class Recorder:
    """A planner backend that keeps a copy of every call's inputs (the caches as they were before
    the call) before running it."""

    def __init__(self, backend: OrtBackend, n_layers: int):
        self.backend, self.names, self.feeds = backend, planner_inputs(n_layers, backend.ego_state), []

    def __getattr__(self, name):
        return getattr(self.backend, name)

    def run(self, ids, steps, slots, types, mask, write_index, logit_index, cache, ego_state=None):
        keys, values = cache
        arrays = [ids, steps, slots, types, mask, write_index, logit_index]
        for k, v in zip(keys, values):
            arrays += [k, v]
        if self.backend.ego_state:
            arrays.append(ego_state)
        self.feeds.append({n: np.array(a, copy=True) for n, a in zip(self.names, arrays)})
        return self.backend.run(ids, steps, slots, types, mask, write_index, logit_index, cache, ego_state=ego_state)


class ModelScenes:
    """A model directory's manifest, layout and tokenizer, and the scenes' history codes."""

    def __init__(self, model_dir: Path, scene_paths: list[Path]):
        self.dir = Path(model_dir).resolve()
        try:
            self.manifest = json.loads((self.dir / "manifest.json").read_text())
        except (OSError, ValueError) as e:
            raise SystemExit(f"{self.dir / 'manifest.json'}: {e}") from e
        self.cfg = config_from_manifest(self.manifest)
        self.layout = Layout(self.cfg)
        self.tok = ActionTokenizer(self.cfg.actions, self.cfg.dt_s)
        self.rule = manifest_action_rule(self.manifest)
        self.n_layers = self.manifest["model"]["n_layers"]
        self.scene_paths = [Path(p) for p in scene_paths]
        self.scenes, self.scene_ids = load_scenes(self.scene_paths)
        self.codes = encode_codes(self.dir, self.manifest, self.scenes)
        self.fp32 = self.dir / self.manifest["graphs"]["planner"]["file"]

    def decode_each(self, backend) -> list:
        """Greedy decodes, one scene per plan (batch 1)."""
        return [decode(backend, self.layout, self.tok, self.scenes[i:i + 1], self.codes[i:i + 1],
                       action_rule=self.rule)[0] for i in range(len(self.scenes))]

    def next_tokens(self, backend, ref: list) -> list[tuple[np.ndarray, np.ndarray]]:
        """The backend's own greedy picks at every position of the plans `ref` (teacher-forced
        along them, one scene per plan): (BEV codes [T,M], action tokens [T]) per scene."""
        out = []
        for i, r in enumerate(ref):
            d = decode(backend, self.layout, self.tok, self.scenes[i:i + 1], self.codes[i:i + 1],
                       forced=[(r.bev_tokens, r.action_tokens)], action_rule=self.rule)[0]
            acts = self.tok.expected_tokens(d.action_logits)[0] if self.rule == "expected" else d.action_logits.argmax(-1)
            out.append((d.bev_logits.argmax(-1), np.asarray(acts, np.int64)))
        return out

    def compare(self, path: Path, ref: list) -> dict:
        """Token agreement of the planner graph at `path` with the reference plans `ref`."""
        backend = OrtBackend(str(path), threads=1)
        return agreement(ref, self.decode_each(backend), self.next_tokens(backend, ref))

    def calibration_feeds(self) -> list[dict]:
        """The inputs of every planner call of the scenes' greedy plans in the fp32 graph, all
        scenes in one batch (rows in lockstep)."""
        rec = Recorder(OrtBackend(str(self.fp32), threads=2), self.n_layers)
        decode(rec, self.layout, self.tok, self.scenes, self.codes, action_rule=self.rule)
        return rec.feeds


# ---- quantizing ---------------------------------------------------------------------------------


class FeedReader:
    """onnxruntime.quantization's CalibrationDataReader over recorded feeds."""

    def __init__(self, feeds: list[dict]):
        self._it = iter(feeds)

    def get_next(self):
        return next(self._it, None)


def quantize_static_planner(src: Path, dst: Path, feeds: list[dict], exclude: list[str],
                            weights: str = WEIGHTS) -> None:
    """`src` (fp32, form 2) → `dst`: QDQ with uint8 activations at the fixed scales calibrated
    (MinMax, one scale and zero point per tensor) on `feeds`, and per-output-channel symmetric
    weights, on the weight MatMuls except `exclude`. `weights`: "uint8" (8 bits, zero point 128:
    uint8 × uint8 kernels, which widen to 16 bits before multiplying and never saturate) or
    "int8" (7 bits, `reduce_range`: uint8 × int8 kernels, which on CPUs without VNNI add pairs
    of products in 16 bits and would saturate with 8-bit weights). The MatMul outputs stay
    float (no requantization), so ONNX Runtime runs each as MatMulIntegerToFloat."""
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static

    if weights not in WEIGHT_TYPES:
        raise ValueError(f"weights must be one of {', '.join(WEIGHT_TYPES)}, not {weights!r}")

    class Reader(FeedReader, CalibrationDataReader):
        pass

    src, dst = Path(src).resolve(), Path(dst).resolve()  # the calibrator runs in a temporary directory
    model = experts_3d(onnx.load(str(src)))
    nodes = [m["node"] for m in weight_matmuls(model) if m["node"] not in set(exclude) and m["kind"] not in ALWAYS_FP32]
    with tempfile.TemporaryDirectory(prefix="dap-quant-") as tmp:
        # The calibrator writes its augmented graph into the working directory; its session
        # takes the caches as plain inputs, so TensorScatter warns that it copies them.
        cwd = os.getcwd()
        os.chdir(tmp)
        ort.set_default_logger_severity(3)
        level = logging.getLogger().level
        logging.getLogger().setLevel(logging.ERROR)  # its advice to pre-process (shape inference) first
        try:
            quantize_static(model, str(dst), Reader(feeds), quant_format=QuantFormat.QDQ,
                            op_types_to_quantize=["MatMul"], nodes_to_quantize=nodes, per_channel=True,
                            reduce_range=weights == "int8", activation_type=QuantType.QUInt8,
                            weight_type=QuantType.QUInt8 if weights == "uint8" else QuantType.QInt8,
                            calibrate_method=CalibrationMethod.MinMax,
                            extra_options={"MatMulConstBOnly": True, "WeightSymmetric": True,
                                           "ActivationSymmetric": False,
                                           "QDQOpTypePerChannelSupportToAxis": {"MatMul": 1},
                                           "OpTypesToExcludeOutputQuantization": ["MatMul"]})
        finally:
            logging.getLogger().setLevel(level)
            ort.set_default_logger_severity(2)
            os.chdir(cwd)
    _restamp(dst, src)


def quantize_dynamic_planner(src: Path, dst: Path) -> None:
    """For comparison only: dynamic quantization of the same MatMuls (the activation scale of
    each call computed over its whole input tensor)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    model = experts_3d(onnx.load(str(src)))
    nodes = [m["node"] for m in weight_matmuls(model) if m["kind"] not in ALWAYS_FP32]
    quantize_dynamic(model, str(dst), op_types_to_quantize=["MatMul"], nodes_to_quantize=nodes, per_channel=True,
                     weight_type=QuantType.QInt8, extra_options={"MatMulConstBOnly": True})
    _restamp(dst, src)


def _restamp(dst: Path, src: Path) -> None:
    """The quantized graph keeps the fp32 graph's model properties and I/O, plus dap.precision."""
    q, s = onnx.load(str(dst)), onnx.load(str(src))
    if [i.name for i in q.graph.input] != [i.name for i in s.graph.input] or \
            [o.name for o in q.graph.output] != [o.name for o in s.graph.output]:
        raise ValueError(f"{dst}: the quantized graph's inputs or outputs differ from {src}'s")
    props = {p.key: p.value for p in s.metadata_props}
    props["dap.precision"] = "int8"
    del q.metadata_props[:]
    onnx.helper.set_model_props(q, props)
    q.producer_name, q.producer_version = "dap_train.export.quantize", "1"
    onnx.save_model(q, str(dst))


# ---- measuring ----------------------------------------------------------------------------------


def agreement(ref: list, free: list, picks: list) -> dict:
    """Token agreement with the reference greedy plans `ref`, two ways, BEV and action tokens:
    `next_token`, the share of positions where the graph's own greedy pick along the reference
    plan (teacher-forced, the same context) equals the reference token; `free_running`, the
    share of positions where the graph's own greedy plans equal the reference plans (after a
    plan's first different token its context differs, so every later position of it compares
    different questions and usually differs too)."""
    mean = lambda xs: round(float(np.mean(xs)), 4)
    first = []
    for a, b in zip(ref, free):
        d = np.nonzero(a.action_tokens != b.action_tokens)[0]
        first.append(int(d[0]) + 1 if len(d) else None)
    return {
        "next_token": {"action": mean([(r.action_tokens == p[1]).mean() for r, p in zip(ref, picks)]),
                       "bev": mean([(r.bev_tokens == p[0]).mean() for r, p in zip(ref, picks)])},
        "free_running": {"action": mean([(a.action_tokens == b.action_tokens).mean() for a, b in zip(ref, free)]),
                         "bev": mean([(a.bev_tokens == b.bev_tokens).mean() for a, b in zip(ref, free)]),
                         "plans_identical": int(sum(bool((a.action_tokens == b.action_tokens).all() and
                                                         (a.bev_tokens == b.bev_tokens).all())
                                                    for a, b in zip(ref, free))),
                         "first_different_action_step": first},
        "plans": len(ref)}


def time_calls(paths: dict[str, Path], feeds: dict[int, dict], threads: int = 2, reps: int = 9) -> dict:
    """Median ms of one planner call per graph and batch, caches bound in place, the graphs
    alternating in blocks of consecutive calls."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    sessions = {k: ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"]) for k, p in paths.items()}
    out: dict[str, dict] = {k: {} for k in paths}
    for batch, f in feeds.items():
        bound = {}
        for k, s in sessions.items():
            io = s.io_binding()
            for n, v in f.items():
                if n.startswith(CACHE_PREFIXES):
                    val = ort.OrtValue.ortvalue_from_numpy(v.copy())
                    io.bind_ortvalue_input(n, val)
                    io.bind_ortvalue_output(n.replace("past_", "present_"), val)
                else:
                    io.bind_cpu_input(n, v)
            io.bind_output("logits")
            s.run_with_iobinding(io)
            bound[k] = (s, io)
        times = {k: [] for k in paths}
        for _ in range(3):
            for k, (s, io) in bound.items():
                for _ in range(max(2, reps // 3)):
                    t0 = time.perf_counter()
                    s.run_with_iobinding(io)
                    times[k].append(time.perf_counter() - t0)
        for k in paths:
            out[k][str(batch)] = round(1e3 * float(np.median(times[k])), 3)
    return out


def batch_feeds(feeds: list[dict], batch: int, call: int | None = None) -> dict:
    """One recorded call (default: a step's call (b), the last call of the plans) with its rows
    repeated or cut to `batch` rows."""
    f = feeds[-1 if call is None else call]
    rows = next(iter(f.values())).shape[0]
    idx = np.arange(batch) % rows
    s = f["input_ids"].shape[1]
    out = {}
    for n, v in f.items():
        if n == "logit_index":
            per_row = v.reshape(rows, -1) - (np.arange(rows) * s)[:, None]
            out[n] = (per_row[idx] + (np.arange(batch) * s)[:, None]).reshape(-1).astype(np.int64)
        else:
            out[n] = np.ascontiguousarray(v[idx])
    return out


def measure(ms: ModelScenes, feeds: list[dict], candidates: list[str], workdir: Path, dynamic: bool = True,
            threads: int = 2, weights: str = WEIGHTS) -> dict:
    """The candidate exclusion sets on this model (and, once each, the other weight type and
    dynamic quantization): token agreement with the fp32 graph's greedy plans, the fp32 share
    of the MatMul weights, the time of one call at batches 1 and 32."""
    fp32_model = onnx.load(str(ms.fp32))
    matmuls = weight_matmuls(fp32_model)
    total = sum(m["weights"] for m in matmuls)
    ref = ms.decode_each(OrtBackend(str(ms.fp32), threads=1))
    other = next(w for w in WEIGHT_TYPES if w != weights)
    runs = [(name, name, weights) for name in candidates] + [(f"none, {other} weights", "none", other)]
    paths, rows = {"fp32": ms.fp32}, {}
    for i, (label, name, w) in enumerate(runs):
        excl = set(excluded_nodes(fp32_model, name, ms.n_layers))
        path = workdir / f"planner.{i}.onnx"
        quantize_static_planner(ms.fp32, path, feeds, sorted(excl), weights=w)
        kept = [m for m in matmuls if m["node"] in excl]
        rows[label] = {"method": "static", "exclusion": name, "weights": w, "fp32_matmuls": len(kept),
                       "quantized_matmuls": len(matmuls) - len(kept),
                       "fp32_weight_fraction": round(sum(m["weights"] for m in kept) / total, 4),
                       "agreement": ms.compare(path, ref)}
        paths[label] = path
        print(f"{ms.dir.name} {label}: {rows[label]['agreement']}", file=sys.stderr)
    if dynamic:
        path = workdir / "planner.dynamic.onnx"
        quantize_dynamic_planner(ms.fp32, path)
        rows["dynamic"] = {"method": "dynamic", "exclusion": "none", "weights": "int8", "fp32_matmuls": 0,
                           "quantized_matmuls": len(matmuls), "fp32_weight_fraction": 0.0,
                           "agreement": ms.compare(path, ref)}
        paths["dynamic"] = path
        print(f"{ms.dir.name} dynamic: {rows['dynamic']['agreement']}", file=sys.stderr)
    times = time_calls(paths, {b: batch_feeds(feeds, b) for b in (1, 32)}, threads=threads)
    for name, row in rows.items():
        row["call_ms"] = times[name]
        row["call_ratio_over_fp32"] = {b: round(t / times["fp32"][b], 3) for b, t in times[name].items()}
    return {"weights": weights, "threads": threads, "fp32_call_ms": times["fp32"], "candidates": rows}


def passes(agreement: dict) -> bool:
    """At least MIN_ACTION_AGREEMENT of the action tokens agree with fp32, both along the fp32
    plans (next token) and in the graph's own greedy plans (free running)."""
    return min(agreement["next_token"]["action"], agreement["free_running"]["action"]) >= MIN_ACTION_AGREEMENT


def pick(rows: dict, weights: str = WEIGHTS) -> str:
    """The smallest static exclusion set (fewest fp32 weights) of the chosen weight type that
    `passes`; on a tie the faster at batch 32."""
    ok = [(r["fp32_weight_fraction"], r["call_ms"]["32"], r["exclusion"]) for r in rows.values()
          if r["method"] == "static" and r["weights"] == weights and passes(r["agreement"])]
    if not ok:
        raise SystemExit(f"no exclusion set reaches {MIN_ACTION_AGREEMENT:.0%} action-token agreement")
    return min(ok)[2]


# ---- the model directory ------------------------------------------------------------------------


def _sha256(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def int8_entry(model_dir: Path, n_layers: int, ego_state: bool = False) -> dict:
    """`graphs.planner_int8` for MODEL_DIR/planner.int8.onnx: the same inputs and outputs as
    `graphs.planner`."""
    path = Path(model_dir) / INT8_FILE
    return {"file": INT8_FILE, "sha256": _sha256(path), "inputs": planner_inputs(n_layers, ego_state),
            "outputs": planner_outputs(n_layers)}


def write_int8(ms: ModelScenes, exclusion: str, feeds: list[dict], weights: str = WEIGHTS) -> dict:
    """MODEL_DIR/planner.int8.onnx with `exclusion` kept fp32, loaded by ONNX Runtime as the
    server loads it; the manifest gets `graphs.planner_int8` and `quantization` (replacing
    earlier ones), every other field as it was."""
    from dap_train.export.onnx import check_loads

    fp32_model = onnx.load(str(ms.fp32))
    excl = excluded_nodes(fp32_model, exclusion, ms.n_layers)
    path = ms.dir / INT8_FILE
    tmp = ms.dir / f".{INT8_FILE}.new"
    try:
        quantize_static_planner(ms.fp32, tmp, feeds, excl, weights=weights)
        try:
            onnx.checker.check_model(str(tmp), full_check=True)
        except onnx.checker.ValidationError as e:
            raise ValueError(f"{tmp}: the int8 planner graph does not pass onnx.checker: {e}") from e
        check_loads(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    ref = ms.decode_each(OrtBackend(str(ms.fp32), threads=1))
    agree = ms.compare(path, ref)
    planner = ms.manifest["graphs"]["planner"]
    entry = int8_entry(ms.dir, ms.n_layers, "ego_state" in ms.manifest)
    if (entry["inputs"], entry["outputs"]) != (planner["inputs"], planner["outputs"]):
        raise SystemExit(f"{ms.dir}: graphs.planner's inputs or outputs are not the form-2 names")
    q = onnx.load(str(path))
    quant = {
        "method": "static",
        "format": "QDQ",
        "tool": f"onnxruntime.quantization.quantize_static {__import__('onnxruntime').__version__}",
        "op_types": ["MatMul"],
        "weight_type": weights, "weight_bits": 8 if weights == "uint8" else 7, "weight_symmetric": True,
        "per_channel": True,
        "activation_type": "uint8", "activation_symmetric": False,
        "activation_scales": "fixed: one scale and zero point per tensor, calibrated (MinMax)",
        "calibration_scenes": [_rel(p) for p in ms.scene_paths], "calibration_scene_count": len(ms.scenes),
        "calibration_calls": len(feeds),
        "quantized_matmuls": quantized_matmuls(q),
        "fp32_exclusion": exclusion, "fp32_nodes": sorted(excl),
        "agreement": {"next_token": agree["next_token"],
                      "free_running": {k: v for k, v in agree["free_running"].items()
                                       if k != "first_different_action_step"},
                      "plans": agree["plans"]},
        "min_action_agreement": MIN_ACTION_AGREEMENT,
        "source_sha256": planner["sha256"],
    }
    man = {k: v for k, v in ms.manifest.items() if k != "quantization"}
    man["graphs"] = {**ms.manifest["graphs"], "planner_int8": entry}
    man["quantization"] = quant
    (ms.dir / "manifest.json").write_text(json.dumps(man, indent=2) + "\n")
    ms.manifest = man
    return man


def _rel(p: Path) -> str:
    p = Path(p).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def add_int8(model_dir: Path, scene_paths: list[Path] | None = None, exclusion: str | None = None,
             weights: str = WEIGHTS, dynamic: bool = True, threads: int = 2) -> dict:
    """Adds planner.int8.onnx and its manifest entries to a form-2 model directory. Without
    `exclusion` the candidates are measured and one picked (`pick`). Returns the record: the
    choice, the manifest's new entries and the measurement table."""
    paths = [Path(p) for p in (scene_paths or [ROOT / p for p in DEFAULT_SCENES])]
    ms = ModelScenes(Path(model_dir), paths)
    if ms.manifest.get("schema_version") != 2:
        raise SystemExit(f"{ms.dir}: schema_version {ms.manifest.get('schema_version')}; only form-2 (2) planners "
                         "are quantized (python -m dap_train.export.reform first)")
    feeds = ms.calibration_feeds()
    measured = None
    if exclusion is None:
        with tempfile.TemporaryDirectory(prefix="dap-int8-") as tmp:
            measured = measure(ms, feeds, EXCLUSIONS, Path(tmp), dynamic=dynamic, threads=threads, weights=weights)
        exclusion = pick(measured["candidates"], weights)
        print(f"{ms.dir}: keeps fp32: {exclusion}", file=sys.stderr)
    man = write_int8(ms, exclusion, feeds, weights=weights)
    return {"model_dir": _rel(ms.dir), "scenes": [_rel(p) for p in paths], "n_scenes": len(ms.scenes),
            "calibration_calls": len(feeds), "weights": weights, "picked": exclusion,
            "min_action_agreement": MIN_ACTION_AGREEMENT, "planner_int8": man["graphs"]["planner_int8"],
            "quantization": man["quantization"], "measurements": measured}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model_dir", type=Path)
    ap.add_argument("--calibration-scenes", type=Path, nargs="+", default=None,
                    help="parity.json files whose scenes calibrate and are measured on "
                         f"(default: {' '.join(DEFAULT_SCENES)})")
    ap.add_argument("--exclude", default=None, help="the MatMuls kept fp32: none, or parts joined by '+' "
                    f"({', '.join(PARTS)}, layerN); default: chosen by measurement among {', '.join(EXCLUSIONS)}")
    ap.add_argument("--weights", choices=WEIGHT_TYPES, default=WEIGHTS)
    ap.add_argument("--json", type=Path, default=None, help="also write the record (and measurement table) here")
    ap.add_argument("--no-dynamic", action="store_true", help="do not measure dynamic quantization for comparison")
    ap.add_argument("--threads", type=int, default=2, help="intra-op threads of the timed calls")
    a = ap.parse_args(argv)
    out = add_int8(a.model_dir, a.calibration_scenes, a.exclude, a.weights, not a.no_dynamic, a.threads)
    text = json.dumps(out, indent=1)
    if a.json:
        a.json.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
