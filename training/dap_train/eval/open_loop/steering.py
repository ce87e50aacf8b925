"""Steering diagnostics: does a planner turn where the logged future turns, and which way.

    python -m dap_train.eval.open_loop.steering --data DIR --model models/NAME [--graph PLANNER.onnx]
        [--split test] [--limit N]

The targets are the curvature bins of the logged futures' action tokens, fitted in closed loop
(`ActionTokenizer.fit_future`, the Stage-I targets); a step "turns" when its bin is not the zero
bin of the zero-centred κ grid. The planner is the model's checkpoint (PyTorch), or `--graph`:
another planner graph on the same VQ-VAE and layout (an ablation's `planner.onnx`), run with ONNX
Runtime. Per scenario family and over all scenes:

  target_turn     fraction of steps whose target turns;
  greedy_turn     fraction of the greedy decode's steps that turn;
  sign_agree      over the steps whose target turns, the fraction where the greedy step turns
                  the same way (a straight greedy step counts as a miss);
  first_sign_agree  the same for step 1 only, before the decode's own BEV blocks and actions
                  can compound an error;
  false_turn      over the steps whose target is straight, the fraction where the greedy step turns;
  tf_straight_mass  teacher-forced (logged tokens as the inputs), the mean probability of the
                  zero curvature bin (summed over the accelerations) where the target turns.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def steering_stats(pred_k: np.ndarray, target_k: np.ndarray, zero: int) -> dict:
    """pred_k, target_k [B,T] curvature bin indices; `zero` the zero bin. See the module doc."""
    pred_k, target_k = np.asarray(pred_k), np.asarray(target_k)
    if pred_k.shape != target_k.shape or pred_k.ndim != 2:
        raise ValueError(f"pred {pred_k.shape} and target {target_k.shape} must both be [B,T]")
    ps, ts = np.sign(pred_k - zero), np.sign(target_k - zero)
    turn = ts != 0

    def frac(flags: np.ndarray, keep: np.ndarray) -> float | None:
        return float(flags[keep].mean()) if keep.any() else None

    return {"steps": int(turn.size), "target_turn": float(turn.mean()) if turn.size else None,
            "greedy_turn": float((ps != 0).mean()) if ps.size else None,
            "sign_agree": frac(ps == ts, turn), "first_sign_agree": frac((ps == ts)[:, :1], turn[:, :1]),
            "false_turn": frac(ps != 0, ~turn)}


def straight_mass(action_logits: np.ndarray, n_kappa: int, n_accel: int, zero: int) -> np.ndarray:
    """[...,A] action logits (A = n_kappa·n_accel, token = iκ·n_accel + ia) → [...] probability
    of the zero curvature bin."""
    z = np.asarray(action_logits, np.float64)
    p = np.exp(z - z.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    return p.reshape(*p.shape[:-1], n_kappa, n_accel).sum(-1)[..., zero]


def zero_bin(spec) -> int:
    """The zero curvature bin of a zero-centred grid (the legacy grid has none)."""
    if not spec.centred:
        raise SystemExit("steering diagnostics need the zero-centred κ grid; this model has the legacy grid")
    return spec.kappa_bins // 2


def teacher_forced_logits(backend, layout, tok, scenes, codes: np.ndarray, sb, chunk: int = 32) -> np.ndarray:
    """[B,T,A] action logits of `backend` (decode.TorchBackend or OrtBackend) with the logged
    future tokens of `sb` (its BEV blocks and actions) forced as the inputs, in the decode loop."""
    from dap_train.model.decode import decode

    voc, M = sb.vocab, layout.M
    bev = (sb.ids[:, sb.v_target_pos] - voc.bev_start).numpy().reshape(len(sb), layout.T, M)
    act = sb.actions.numpy()
    out = []
    for i in range(0, len(sb), chunk):
        j = slice(i, i + chunk)
        forced = list(zip(bev[j], act[j]))
        out.append(np.stack([d.action_logits for d in decode(backend, layout, tok, scenes[j], codes[j], forced=forced)]))
    return np.concatenate(out)


def evaluate(cfg, vq, backend, samples) -> dict:
    from dap_train.model.action_tokens import ActionTokenizer
    from dap_train.model.decode import decode, encode_scene_codes
    from dap_train.model.layout import Layout
    from dap_train.train.bc import SequenceBatch

    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    zero, na = zero_bin(cfg.actions), tok.n_accel
    scenes = [s.to_scene() for s in samples]
    codes = encode_scene_codes(vq, scenes)
    pred = np.array([d.action_tokens for d in decode(backend, lay, tok, scenes, codes)]) // na
    # The Stage-I sequences hold the fitted targets (their `actions`) and the teacher-forced inputs.
    sb = SequenceBatch.from_samples(cfg, vq, samples)
    target = sb.actions.numpy() // na
    mass = straight_mass(teacher_forced_logits(backend, lay, tok, scenes, codes, sb), tok.n_kappa, na, zero)
    fams = np.array([getattr(s, "family", "") for s in samples])

    def one(keep: np.ndarray) -> dict:
        r = steering_stats(pred[keep], target[keep], zero)
        turn = target[keep] != zero
        r["tf_straight_mass"] = float(mass[keep][turn].mean()) if turn.any() else None
        r["scenes"] = int(keep.sum())
        return r

    out = {"all": one(np.ones(len(samples), bool))}
    for f in sorted(set(fams)):
        out[f] = one(fams == f)
    return out


def main(argv: list[str] | None = None) -> None:
    from dap_train.data.scene_format import read_scenes, shard_paths
    from dap_train.model.decode import OrtBackend, TorchBackend
    from dap_train.train.run_files import load_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--model", type=Path, required=True, help="a pipeline output folder (checkpoint.pt)")
    ap.add_argument("--graph", type=Path, help="a planner.onnx on the model's VQ-VAE (e.g. an ablation's)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--limit", type=int, default=200)
    a = ap.parse_args(argv)
    samples = [s for p in shard_paths(a.data, a.split) for s in read_scenes(p)][: a.limit]
    if not samples:
        ap.error(f"no {a.split} scenes under {a.data}")
    cfg, vq, pl = load_model(a.model)
    if a.graph is not None and not a.graph.is_file():
        ap.error(f"--graph {a.graph}: no such file")
    backend = OrtBackend(str(a.graph)) if a.graph else TorchBackend(pl)
    print(json.dumps(evaluate(cfg, vq, backend, samples), indent=1))


if __name__ == "__main__":
    main()
