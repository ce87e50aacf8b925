"""Builds the committed test fixtures: a small model of the real architecture, briefly trained
on procedural scenes, exported to ONNX; fixture scenes with the PyTorch reference decoder's
greedy tokens and logits; shared κ–a tokenizer test vectors.

    python -m dap_train.export.fixtures --model-out ../models/dap-fixture --fixtures-out ../tests/fixtures
    python -m dap_train.export.fixtures ... --from-checkpoint   # re-export after a code change, no training
    python -m dap_train.export.fixtures --model-out ../models/dap-small --fixtures-out ../tests/fixtures/dap-small \
        --scenes ../data --split test   # parity scenes of a pipeline-trained model, from simulator data
    python -m dap_train.export.fixtures --model-out ../models/dap-small --fixtures-out ../tests/fixtures/dap-small \
        --scenes-json ../tests/fixtures/dap-small/parity.json   # the same scenes again, from a parity.json

With --scenes or --scenes-json the model's graphs are kept as they are (re-export a pipeline-trained
model's planner with `python -m dap_train.export.reform`); only the parity fixtures are written.
"""
from __future__ import annotations

import argparse
import base64
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from dap_train.config import ActionSpec, ModelConfig, manifest_action_rule, other_action_rule
from dap_train.data.synthetic import make_scene
from dap_train.export.onnx import export_model
from dap_train.model.action_tokens import ActionTokenizer, kappa_accel
from dap_train.model.decode import TorchBackend, decode, encode_scene_codes
from dap_train.model.layout import Layout
from dap_train.model.planner import Planner
from dap_train.model.vqvae import VQVAE
from dap_train.train.bc import SequenceBatch, train_planner, train_vqvae

N_FIXTURE_SCENES = 8
FIXTURE_SEED_BASE = 1_000_000  # fixture scenes are held out from the training seeds


def fixture_config() -> ModelConfig:
    # The fixture model keeps the argmax rule, so that the server's parity is checked under both
    # rules: argmax here, "expected" on dap-small. It takes the ego's speed (the manifest's
    # ego_state), dap-small does not, so that the server is tested with and without it.
    return ModelConfig(name="dap-fixture", version="0.2.0", actions=ActionSpec.legacy(), action_decode="argmax",
                       ego_features=("speed",))


def scene_to_json(scene, scene_id: str, cfg: ModelConfig) -> dict:
    H = cfg.history_steps
    ego = []
    for i in range(H):
        x, y, yaw = (float(v) for v in scene.poses[i])
        ego.append({"pose": {"x": x, "y": y, "yaw": yaw}, "t": (i - (H - 1)) * cfg.dt_s,
                    "speed": float(scene.speeds[i]), "acceleration": 0.0})
    r = cfg.raster
    return {"scene_id": scene_id, "command": int(scene.command), "ego_history": ego,
            "bev_history": [{"channels": r.num_channels, "height": r.height, "width": r.width,
                             "data": base64.b64encode(f.astype(np.uint8).tobytes()).decode()}
                            for f in scene.bev]}


def action_vectors(cfg: ModelConfig, rng: np.random.Generator) -> dict:
    tok = ActionTokenizer(cfg.actions, cfg.dt_s)
    cases = []
    for k in range(40):
        n = int(rng.integers(2, 12))
        v = float(rng.uniform(0, 30)) if k % 10 else 0.0
        yaw = float(rng.uniform(-math.pi, math.pi))
        x = y = 0.0
        poses = []
        for _ in range(n):
            poses.append([x, y, yaw])
            kap = float(rng.normal(0, 0.05 if k % 7 else 0.5))
            v = max(0.0, v + float(rng.normal(0, 1.5 if k % 5 else 6.0)) * cfg.dt_s)
            yaw = (yaw + kap * v * cfg.dt_s + math.pi) % (2 * math.pi) - math.pi
            x += v * cfg.dt_s * math.cos(yaw)
            y += v * cfg.dt_s * math.sin(yaw)
        ka = kappa_accel(poses, cfg.dt_s, cfg.actions.eps_speed)
        toks = tok.tokenize(poses)
        v0 = float(rng.uniform(0, 30))
        det = tok.detokenize(toks, v0)
        cases.append({"poses": poses, "kappa_accel": [list(p) for p in ka], "tokens": toks, "v0": v0,
                      "detokenized": [[d["x"], d["y"], d["yaw"], d["speed"], d["curvature"], d["acceleration"]] for d in det]})
    return {"dt": cfg.dt_s, "cases": cases}


def build(model_out: Path, fixtures_out: Path, vq_steps: int, planner_steps: int, n_train: int, seed: int,
          batch: int = 8) -> None:
    t0 = time.time()
    torch.manual_seed(seed)
    cfg = fixture_config()
    samples = [make_scene(cfg, seed * 100_000 + i) for i in range(n_train)]
    scenes = [s for s, _ in samples]
    futures = [m["future"] for _, m in samples]
    frames = torch.from_numpy(np.concatenate([s.bev for s in scenes]).astype(np.float32) / 255.0)
    print(f"{len(scenes)} procedural scenes in {time.time() - t0:.1f}s")
    vq = VQVAE(cfg)
    vq_stats = train_vqvae(cfg, vq, frames, vq_steps, seed=seed)
    print("vq-vae:", vq_stats)
    planner = Planner(cfg)
    sb = SequenceBatch(cfg, vq, scenes, futures)
    bc_stats = train_planner(planner, sb, planner_steps, batch=batch, seed=seed)
    model_out.mkdir(parents=True, exist_ok=True)
    torch.save({"config": cfg.to_dict(), "vqvae": vq.state_dict(), "planner": planner.state_dict()},
               model_out / "checkpoint.pt")
    card = {"training": {"data": f"{n_train} procedural scenes (dap_train.data.synthetic), seed {seed}",
                         "vqvae_steps": vq_steps, "planner_steps": planner_steps, "batch": batch,
                         "vqvae": vq_stats, "bc_final_losses": bc_stats}}
    (model_out / "training.json").write_text(json.dumps(card, indent=1) + "\n")
    write_fixtures(cfg, vq, planner, model_out, fixtures_out, card)
    print(f"done in {time.time() - t0:.1f}s")


def load_checkpoint(model_dir: Path) -> tuple[ModelConfig, VQVAE, Planner]:
    ck = torch.load(model_dir / "checkpoint.pt", weights_only=True)
    cfg = fixture_config()
    vq, planner = VQVAE(cfg), Planner(cfg)
    vq.load_state_dict(ck["vqvae"])
    planner.load_state_dict(ck["planner"])
    return cfg, vq.eval(), planner.eval()


def write_fixtures(cfg: ModelConfig, vq: VQVAE, planner: Planner, model_out: Path, fixtures_out: Path, card: dict) -> None:
    """Exports the graphs and writes the fixture scenes with the reference decoder's tokens."""
    manifest = export_model(cfg, vq, planner, model_out, extra=card, **int8_options(model_out))
    print(f"exported {model_out} ({manifest['model']['parameters']} parameters)")
    fx = [make_scene(cfg, FIXTURE_SEED_BASE + i)[0] for i in range(N_FIXTURE_SCENES)]
    write_parity(cfg, vq, planner, model_out, fixtures_out, [(f"fixture-{i:02d}", s) for i, s in enumerate(fx)])
    (fixtures_out / "action_tokens.json").write_text(json.dumps(action_vectors(cfg, np.random.default_rng(7))) + "\n")


def int8_options(model_dir: Path) -> dict:
    """export_model's int8 options that rebuild the int8 planner a model directory has
    (`graphs.planner_int8`), with the same fp32 exclusion and calibration scenes; none if it has
    none."""
    try:
        m = json.loads((model_dir / "manifest.json").read_text())
    except (OSError, ValueError):
        return {}
    if "planner_int8" not in m.get("graphs", {}):
        return {}
    from dap_train.export.quantize import ROOT

    q = m.get("quantization", {})
    scenes = [ROOT / p for p in q.get("calibration_scenes", [])] or None
    return {"int8": q.get("fp32_exclusion", "auto"), "int8_scenes": scenes}


def write_parity(cfg: ModelConfig, vq: VQVAE, planner: Planner, model_dir: Path, fixtures_out: Path,
                 scenes: list[tuple[str, object]]) -> None:
    """parity.json and parity_logits.f32 under `fixtures_out`: `scenes` ((id, decode.Scene)) with
    the PyTorch reference decoder's greedy tokens and logits for the exported `model_dir`, under
    the manifest's action rule (`decoding.action`; absent: argmax), and the tokens under the other
    rule (`expected.other_rule`), which a request can ask for."""
    manifest = json.loads((model_dir / "manifest.json").read_text())
    rule = manifest_action_rule(manifest)
    other = other_action_rule(rule)
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    fx = [s for _, s in scenes]
    codes = encode_scene_codes(vq, fx)
    dec = decode(TorchBackend(planner), lay, tok, fx, codes, action_rule=rule)
    dec_other = decode(TorchBackend(planner), lay, tok, fx, codes, action_rule=other)
    fixtures_out.mkdir(parents=True, exist_ok=True)
    logits = bytearray()
    out = []
    for i, ((sid, s), d, o) in enumerate(zip(scenes, dec, dec_other)):
        j = scene_to_json(s, sid, cfg)
        j["expected"] = {"history_codes": codes[i].tolist(), "bev_tokens": d.bev_tokens.tolist(),
                         "action_tokens": d.action_tokens.tolist(), "min_margin": d.min_margin,
                         "action_rule": rule,
                         "other_rule": {"action_rule": other, "bev_tokens": o.bev_tokens.tolist(),
                                        "action_tokens": o.action_tokens.tolist(), "min_margin": o.min_margin}}
        out.append(j)
        logits += d.bev_logits.astype("<f4").tobytes() + d.action_logits.astype("<f4").tobytes()
        print(f"{sid}: actions {d.action_tokens.tolist()} ({rule}, min margin {d.min_margin:.2e}); "
              f"{other}: {o.action_tokens.tolist()} (min margin {o.min_margin:.2e})")
    (fixtures_out / "parity.json").write_text(json.dumps({
        "model_dir": str(model_dir.name), "planner_sha256": manifest["graphs"]["planner"]["sha256"],
        "logits_file": "parity_logits.f32",
        "logits_layout": "per scene: bev f32[T,M,K] then action f32[T,A], little-endian",
        "scenes": out}, indent=1) + "\n")
    (fixtures_out / "parity_logits.f32").write_bytes(bytes(logits))


def simulator_scenes(data: Path, split: str, n: int) -> list[tuple[str, object]]:
    """`n` scenes of a generated split, spread over its scenario families (round robin)."""
    from dap_train.data.scene_format import read_scenes, shard_paths

    by_family: dict[str, list] = {}
    for p in shard_paths(data, split):
        for s in read_scenes(p):
            by_family.setdefault(s.family, []).append(s)
        if sum(min(len(v), n) for v in by_family.values()) >= n * max(len(by_family), 1) and len(by_family) >= 4:
            break
    picked, i = [], 0
    while len(picked) < n and any(i < len(v) for v in by_family.values()):
        for fam in sorted(by_family):
            if i < len(by_family[fam]) and len(picked) < n:
                picked.append(by_family[fam][i * 7 % len(by_family[fam])])
        i += 1
    return [(s.scene_id, s.to_scene()) for s in picked]


def scenes_from_parity(path: Path) -> list[tuple[str, object]]:
    """The scenes ((id, decode.Scene)) of an earlier parity.json, in its order."""
    from dap_train.data.client_scene import scene_from_json

    try:
        fx = json.loads(path.read_text())
        return [(s["scene_id"], scene_from_json(s)) for s in fx["scenes"]]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"{path}: cannot read its parity scenes: {e}") from e


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-out", type=Path, required=True)
    ap.add_argument("--fixtures-out", type=Path, required=True)
    ap.add_argument("--vq-steps", type=int, default=400)
    ap.add_argument("--planner-steps", type=int, default=150)
    ap.add_argument("--train-scenes", type=int, default=400)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--from-checkpoint", action="store_true",
                    help="re-export and regenerate the fixtures from model-out/checkpoint.pt, without training")
    ap.add_argument("--scenes", type=Path, default=None,
                    help="with --from-checkpoint: parity scenes from this generated data folder (its --split) "
                         "for a pipeline-trained model, whose graphs are kept as they are")
    ap.add_argument("--split", default="test")
    ap.add_argument("--scenes-json", type=Path, default=None,
                    help="parity scenes taken from this parity.json (e.g. the committed one, to regenerate it "
                         "for a pipeline-trained model without its simulator data); the graphs are kept")
    a = ap.parse_args()
    if a.scenes is not None and a.scenes_json is not None:
        ap.error("--scenes and --scenes-json are exclusive")
    if a.scenes_json is not None:
        from dap_train.train.run_files import load_model

        scenes = scenes_from_parity(a.scenes_json)
        cfg, vq, planner = load_model(a.model_out)
        write_parity(cfg, vq, planner, a.model_out, a.fixtures_out, scenes)
        return
    if a.scenes is not None:
        from dap_train.train.run_files import load_model

        cfg, vq, planner = load_model(a.model_out)
        write_parity(cfg, vq, planner, a.model_out, a.fixtures_out, simulator_scenes(a.scenes, a.split, N_FIXTURE_SCENES))
        return
    if a.from_checkpoint:
        cfg, vq, planner = load_checkpoint(a.model_out)
        card = json.loads((a.model_out / "training.json").read_text())
        write_fixtures(cfg, vq, planner, a.model_out, a.fixtures_out, card)
        return
    build(a.model_out, a.fixtures_out, a.vq_steps, a.planner_steps, a.train_scenes, a.seed, a.batch)


if __name__ == "__main__":
    main()
