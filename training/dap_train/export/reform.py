"""Rewrites a model directory's planner graph from form 1 (manifest schema_version 1) to form 2,
with the same weights, and its manifest to schema_version 2; the BEV graphs and every other
manifest field stay as they are.

    python -m dap_train.export.reform MODEL_DIR                    # weights read out of planner.onnx
    python -m dap_train.export.reform MODEL_DIR --from-checkpoint  # weights from MODEL_DIR/checkpoint.pt

Without a checkpoint the planner's weights are recovered from the form-1 graph: the embeddings,
LayerNorms and biases are initializers under their parameter names; each Linear weight is an
initializer holding the transposed matrix, named by the exporter (val_NN). Every parameter is
identified by the node that applies it (an embedding's Gather, a LayerNormalization, a Linear's
MatMul and bias Add), whose metadata names the module (`pkg.torch.onnx.name_scopes`) and, for a
MatMul, the parameter (`pkg.torch.onnx.fx_node`). Either way the weights are checked against the form-1
graph before anything is written: its logits and caches on random inputs against
`Planner.forward` (within 1e-5), then whole greedy decodes of random scenes in both forms
(logits within 1e-4, tokens equal but at near ties).
"""
from __future__ import annotations

import argparse
import ast
import json
import os
import re
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from dap_train.config import ModelConfig, config_from_manifest
from dap_train.export.legacy_form import INPUTS, LegacyOrtBackend, LegacyTorchBackend, legacy_decode
from dap_train.export.onnx import SCHEMA_VERSION, manifest_v2, write_planner
from dap_train.model.action_tokens import ActionTokenizer
from dap_train.model.decode import OrtBackend, Scene, decode
from dap_train.model.layout import Layout
from dap_train.model.planner import Planner, block_mask

RECOVERY_TOL = 1e-5
DECODE_TOL = 1e-4
NEAR_TIE = 1e-3


class ReformError(Exception):
    pass


def _meta(node: onnx.NodeProto) -> dict[str, str]:
    return {p.key: p.value for p in node.metadata_props}


def _module(node: onnx.NodeProto) -> str | None:
    """The innermost planner module a node was exported from (`pkg.torch.onnx.name_scopes`),
    without the wrapper's `planner.` prefix."""
    scopes = _meta(node).get("pkg.torch.onnx.name_scopes")
    if scopes is None:
        return None
    try:
        names = ast.literal_eval(scopes)
    except (ValueError, SyntaxError):
        return None
    modules = [n for n in names if isinstance(n, str) and n.startswith("planner.")]
    return modules[-1].removeprefix("planner.") if modules else None


def _is_linear(node: onnx.NodeProto) -> bool:
    return "torch.nn.modules.linear.Linear" in _meta(node).get("pkg.torch.onnx.class_hierarchy", "")


def _node_params(node: onnx.NodeProto, inits: dict) -> list[tuple[str, str, bool]]:
    """(parameter, initializer, transposed) for each weight `node` applies: an embedding's
    Gather, a LayerNormalization's scale and bias, a Linear's MatMul (the weight transposed) and
    its bias Add. Other initializers are the exporter's constants."""
    mod = _module(node)
    if mod is None:
        return []
    ins = list(node.input)
    if node.op_type == "Gather" and ins and ins[0] in inits:
        return [(f"{mod}.weight", ins[0], False)]
    if node.op_type == "LayerNormalization":
        return [(f"{mod}.{p}", i, False) for p, i in zip(("weight", "bias"), ins[1:3]) if i in inits]
    if not _is_linear(node):
        return []
    if node.op_type == "MatMul" and len(ins) == 2 and ins[1] in inits:
        fx = _meta(node).get("pkg.torch.onnx.fx_node", "")
        m = re.search(r"aten\.linear\.default\]\(args = \(%\w+, %p_planner_(\w+?)(?:, |\))", fx)
        if m is not None and m.group(1) != f"{mod}.weight".replace(".", "_"):
            raise ReformError(f"MatMul {node.name}: its module {mod} and its parameter p_planner_{m.group(1)} disagree")
        return [(f"{mod}.weight", ins[1], True)]
    if node.op_type == "Add":
        return [(f"{mod}.bias", i, False) for i in ins if i in inits and len(inits[i].dims) == 1]
    return []


def recover_state_dict(path: Path, planner: Planner) -> dict[str, torch.Tensor]:
    """The state dict of `planner`'s architecture read out of the form-1 graph at `path`.

    Each parameter is found through the node that applies it (the exporter may merge equal
    initializers, e.g. zero biases, under one name); an initializer named after a parameter
    must hold the same values."""
    try:
        model = onnx.load(str(path))
    except Exception as e:  # noqa: BLE001 - onnx raises several types for unreadable files
        raise ReformError(f"{path}: cannot read the graph: {e}") from e
    names = [i.name for i in model.graph.input]
    if names != INPUTS:
        raise ReformError(f"{path}: not a form-1 planner graph (inputs {names})")
    want = {k: tuple(v.shape) for k, v in planner.state_dict().items()}
    inits = {i.name: i for i in model.graph.initializer}
    state: dict[str, torch.Tensor] = {}

    def put(key: str, arr: np.ndarray, source: str) -> None:
        if key not in want:
            raise ReformError(f"{path}: {source} maps to {key}, which the planner does not have")
        if tuple(arr.shape) != want[key]:
            raise ReformError(f"{path}: {source} has shape {list(arr.shape)}, {key} needs {list(want[key])}")
        t = torch.from_numpy(np.array(arr, np.float32))
        if key in state and not torch.equal(state[key], t):
            raise ReformError(f"{path}: {key} found twice with different values (again in {source})")
        state[key] = t

    try:
        for node in model.graph.node:
            for key, name, transposed in _node_params(node, inits):
                a = numpy_helper.to_array(inits[name])
                put(key, a.T if transposed else a, f"{name} ({node.op_type} {node.name})")
    except ReformError as e:
        raise ReformError(f"{path}: {e}") from e
    for name, init in inits.items():
        key = name.removeprefix("planner.")
        if name.startswith("planner.") and key in want:
            put(key, numpy_helper.to_array(init), name)
    missing = sorted(set(want) - set(state))
    if missing:
        raise ReformError(f"{path}: no initializer found for {missing}")
    return state


def _random_calls(cfg: ModelConfig, vocab_size: int, rng: np.random.Generator):
    """Two form-1 calls on random tokens: a first call with an empty past, then one on its cache."""
    lay = Layout(cfg)
    B, L, h, d, M = 2, cfg.n_layers, cfg.n_heads, cfg.head_dim, cfg.bev_tokens
    prefix = lay.prefix(1, rng.integers(0, cfg.codebook_size, (cfg.history_steps, M)).tolist(),
                        rng.integers(0, cfg.actions.num_actions, cfg.history_steps).tolist())
    first = prefix + lay.query_block(1)
    second = lay.bev_block(1, rng.integers(0, cfg.codebook_size, M).tolist())
    for rows, past in ((first, None), (second, first)):
        S = len(rows)
        ids = rng.integers(0, vocab_size, (B, S))
        P = 0 if past is None else len(past)
        types = ([] if past is None else past.types) + rows.types
        steps = ([] if past is None else past.steps) + rows.steps
        mask = np.broadcast_to(block_mask(types, steps, P).numpy(), (B, S, P + S)).copy()
        t = lambda f: np.tile(np.array(getattr(rows, f), np.int64), (B, 1))
        pk = rng.standard_normal((L, B, h, P, d)).astype(np.float32)
        pv = rng.standard_normal((L, B, h, P, d)).astype(np.float32)
        li = np.tile(np.arange(S, dtype=np.int64), (B, 1))
        yield ids, t("steps"), t("slots"), t("types"), mask, pk, pv, li


def check_against_form1(path: Path, planner: Planner, seed: int = 0) -> float:
    """Largest |Δ| of logits and caches between the form-1 graph and `planner` (Planner.forward)."""
    old, ref = LegacyOrtBackend(str(path)), LegacyTorchBackend(planner)
    worst = 0.0
    for args in _random_calls(planner.cfg, planner.vocab.size, np.random.default_rng(seed)):
        for a, b in zip(old.run(*args), ref.run(*args)):
            worst = max(worst, float(np.abs(a - b).max()))
    if not worst <= RECOVERY_TOL:
        raise ReformError(f"{path}: the planner's logits or caches differ from the graph's by {worst:.2e} > {RECOVERY_TOL}")
    return worst


def random_scenes(cfg: ModelConfig, n: int, seed: int) -> tuple[list[Scene], np.ndarray]:
    """Scenes with random commands, straight histories at random speeds and random BEV codes."""
    rng = np.random.default_rng(seed)
    H, r = cfg.history_steps, cfg.raster
    scenes = []
    for _ in range(n):
        v = float(rng.uniform(0, 20))
        x = (np.arange(H) - (H - 1)) * v * cfg.dt_s
        poses = np.stack([x, np.zeros(H), np.zeros(H)], 1)
        scenes.append(Scene(int(rng.integers(0, cfg.n_commands)), poses, np.full(H, v),
                            np.zeros((H, r.num_channels, r.height, r.width), np.uint8)))
    return scenes, rng.integers(0, cfg.codebook_size, (n, H, cfg.bev_tokens))


def compare_decodes(old_path: Path, new_path: Path, cfg: ModelConfig, n: int = 4, seed: int = 0) -> dict:
    """Greedy decodes of `n` random scenes with the form-1 graph (its 2T-call loop) and the form-2
    graph (the reference loop): largest logit difference, scenes with equal tokens, near ties."""
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    scenes, codes = random_scenes(cfg, n, seed)
    a = legacy_decode(LegacyOrtBackend(str(old_path)), lay, tok, scenes, codes)
    b = decode(OrtBackend(str(new_path)), lay, tok, scenes, codes)
    worst, equal, ties = 0.0, 0, 0
    for x, y in zip(a, b):
        same = (x.bev_tokens == y.bev_tokens).all() and (x.action_tokens == y.action_tokens).all()
        if same:
            worst = max(worst, float(np.abs(x.bev_logits - y.bev_logits).max()),
                        float(np.abs(x.action_logits - y.action_logits).max()))
            equal += 1
        elif min(x.min_margin, y.min_margin) < NEAR_TIE:
            ties += 1
        else:
            raise ReformError(f"{new_path}: greedy tokens differ from the form-1 graph's (margin {x.min_margin:.2e})")
    if not worst <= DECODE_TOL:
        raise ReformError(f"{new_path}: decode logits differ from the form-1 graph's by {worst:.2e} > {DECODE_TOL}")
    return {"scenes": n, "equal": equal, "near_ties": ties, "max_logit_diff": worst}


def reform(model_dir: Path, from_checkpoint: bool = False, scenes: int = 4) -> dict:
    """Rewrites model_dir/planner.onnx in form 2 and model_dir/manifest.json as schema_version 2."""
    mpath = model_dir / "manifest.json"
    try:
        manifest = json.loads(mpath.read_text())
    except (OSError, ValueError) as e:
        raise ReformError(f"{mpath}: cannot read the manifest: {e}") from e
    if manifest.get("schema_version") != 1:
        raise ReformError(f"{mpath}: schema_version {manifest.get('schema_version')}, only 1 is rewritten")
    old_path = model_dir / manifest["graphs"]["planner"]["file"]
    cfg = config_from_manifest(manifest)
    if from_checkpoint:
        from dap_train.train.run_files import load_model

        _, _, planner = load_model(model_dir)
        source = str(model_dir / "checkpoint.pt")
    else:
        planner = Planner(cfg).eval()
        planner.load_state_dict(recover_state_dict(old_path, planner))
        source = str(old_path)
    if planner.vocab.to_manifest() != manifest["vocab"]:
        raise ReformError(f"{mpath}: vocab {manifest['vocab']} does not match the planner's {planner.vocab.to_manifest()}")
    form1_diff = check_against_form1(old_path, planner)
    tmp = model_dir / ".planner.form2"
    tmp.mkdir(exist_ok=True)
    try:
        entry = write_planner(planner, tmp)
        decodes = compare_decodes(old_path, tmp / "planner.onnx", planner.cfg, n=scenes)
        os.replace(tmp / "planner.onnx", old_path.with_name("planner.onnx"))
    finally:
        for p in tmp.iterdir():
            p.unlink()
        tmp.rmdir()
    out = manifest_v2(manifest, planner, entry)
    mpath.write_text(json.dumps(out, indent=2) + "\n")
    return {"model_dir": str(model_dir), "weights": source, "form1_max_diff": form1_diff, "decodes": decodes,
            "schema_version": SCHEMA_VERSION, "kv_capacity": out["kv_capacity"], "planner_sha256": entry["sha256"]}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model_dir", type=Path)
    ap.add_argument("--from-checkpoint", action="store_true",
                    help="take the planner's weights from MODEL_DIR/checkpoint.pt (checked against the graph)")
    ap.add_argument("--scenes", type=int, default=4, help="random scenes decoded in both forms (default 4)")
    a = ap.parse_args(argv)
    try:
        print(json.dumps(reform(a.model_dir, a.from_checkpoint, a.scenes), indent=1))
    except ReformError as e:
        raise SystemExit(f"reform: {e}") from e


if __name__ == "__main__":
    main()
