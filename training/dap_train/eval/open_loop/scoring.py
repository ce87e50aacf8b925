"""The open-loop scores of a run record (OUT/training.json): every variant under both action rules,
the paired comparisons with their episode-bootstrap intervals, the reuse of an earlier record's
scores (--stage1-from), and the rescoring of a finished run without training (--rescore)."""
from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import torch

from dap_train.config import ModelConfig, other_action_rule
from dap_train.eval.open_loop.metrics import BASELINES, evaluate_baseline, evaluate_planner, paired_difference
from dap_train.model.decode import TorchBackend
from dap_train.model.planner import Planner
from dap_train.model.vqvae import VQVAE
from dap_train.train.run_files import check_parity, export_all, planner_from, read_checkpoint, read_split, run_checkpoint


def score_planner(cfg: ModelConfig, vq: VQVAE, planner: Planner, test: list) -> tuple[dict, dict, dict]:
    """Open-loop metrics of `planner` on `test` under cfg's action rule, and under the other rule,
    which a request can ask the server for; and the per-scene outcomes under cfg's rule."""
    backend = TorchBackend(planner)
    other = replace(cfg, action_decode=other_action_rule(cfg.action_decode))
    metrics, outcomes = evaluate_planner(cfg, vq, backend, test, outcomes=True)
    return metrics, evaluate_planner(other, vq, backend, test), outcomes


def baseline_scores(test: list) -> tuple[dict, dict]:
    """The open-loop metrics and per-scene outcomes of every baseline of metrics.BASELINES on `test`."""
    metrics, outcomes = {}, {}
    for b in BASELINES:
        metrics[b], outcomes[b] = evaluate_baseline(test, outcomes=True, baseline=b)
    return metrics, outcomes


# The paired comparisons of a run record, (a, b) for b − a: the L2 target's against both
# baselines, SAC-BC's collision target's, and the BEV loss's ablation.
PAIRS = (("constant_velocity", "bc"), ("lane_constant_velocity", "bc"), ("bc", "sac_bc"), ("bc", "traj_only"))
PAIRED_METRICS = ("l2_4s", "collision", "offroad")


def paired_record(outcomes: dict) -> dict:
    """b − a on the same scenes for each pair of PAIRS present in `outcomes` (variant → the
    scene_outcomes of its rows), with the episode-bootstrap intervals (metrics.paired_difference)."""
    res = {}
    for a, b in PAIRS:
        if a in outcomes and b in outcomes:
            res[f"{b}-{a}"] = {"a": a, "b": b, **{m: paired_difference(outcomes[a][m], outcomes[b][m],
                                                                         outcomes[a]["episode"])
                                                   for m in PAIRED_METRICS}}
    return res


def earlier_scores(earlier: dict | None, data: Path, eval_split: str, n_eval: int, rule: str) -> dict:
    """The open-loop entries of an earlier run's record (`--stage1-from`) that still hold for its
    Stage-I planners when they are reused unchanged: scored on the same data, split, number of
    scenes and action rule. Empty when any of these differ (then everything is scored again)."""
    if not earlier or "open_loop" not in earlier:
        return {}
    same = (earlier.get("data") == str(data), earlier.get("eval_split") == eval_split,
            earlier.get("eval_scenes") == n_eval, earlier.get("action_decode") == rule)
    return earlier if all(same) else {}


def record_scores(card: dict, cfg: ModelConfig, metrics: dict, other: dict, outcomes: dict) -> None:
    """The run record's open-loop entries: `metrics` under cfg's action rule, `other` under the other,
    and the paired comparisons of the per-scene `outcomes`."""
    card["open_loop"] = metrics
    card["action_decode"] = cfg.action_decode
    card["open_loop_other_rule"] = {"action_decode": other_action_rule(cfg.action_decode), "metrics": other}
    card["paired"] = paired_record(outcomes)


def with_decoding(manifest: dict, rule: str) -> dict:
    """`manifest` with `decoding.action` = `rule`, in the place export_model writes it."""
    out = {}
    for k, v in manifest.items():
        if k == "decoding":
            continue
        out[k] = v
        if k == "actions":
            out["decoding"] = {"action": rule}
    return out


def rescore(data: Path, out: Path, log=print, ship: str | None = None, eval_scenes: int | None = None) -> dict:
    """Scores a finished run's planners again (out/checkpoint.pt: the shipped planner and its
    Stage-I variants, the same weights) on the same split and number of scenes (or on the first
    `eval_scenes` of that split), under both action rules, and rewrites its training.json record
    and the `decoding.action` of its manifests (the graphs stay as they are). For a change of the
    evaluation or of the decoding that needs no training. With `ship` another variant than the run's becomes the shipped one:
    every variant is exported again (the shipped one to `out`, the others to out/ablations/),
    the parity check runs on it, and the checkpoint records it."""
    t0 = time.time()
    card_path = out / "training.json"
    try:
        card = json.loads(card_path.read_text())
        ck, cfg, vq = read_checkpoint(out)
    except (OSError, ValueError, RuntimeError, KeyError) as e:
        raise SystemExit(f"{out}: cannot read the run to rescore (training.json, checkpoint.pt): {e}") from e
    if eval_scenes is not None and eval_scenes < 1:
        raise SystemExit(f"--eval-scenes {eval_scenes}: expected a positive number of scenes")
    want = eval_scenes or card["eval_scenes"]
    test = read_split(data, card["eval_split"], want)
    if len(test) != want:
        raise SystemExit(f"{data}: {len(test)} {card['eval_split']} scenes, "
                         + (f"--eval-scenes asks for {want}" if eval_scenes else f"the run was scored on {want}"))
    if want != card["eval_scenes"]:
        log(f"scoring on {want} {card['eval_split']} scenes (the run was scored on {card['eval_scenes']})")
        card["eval_scenes"] = want
    # Checkpoints written before `variants` existed hold the shipped planner and the Stage-I ones.
    weights = ck.get("variants") or {**(ck.get("stage1") or {}), card["shipped"]: ck["planner"]}
    missing = [v for v in card["variants"] if v not in weights]
    if missing:
        raise SystemExit(f"{out / 'checkpoint.pt'}: no weights for {missing}")
    if ship is not None and ship not in card["variants"]:
        raise SystemExit(f"--ship {ship}: not one of the run's variants ({','.join(card['variants'])})")
    planners = {v: planner_from(cfg, weights[v]) for v in card["variants"]}
    other = {}
    metrics, outcomes = baseline_scores(test)
    for v in card["variants"]:
        metrics[v], other[v], outcomes[v] = score_planner(cfg, vq, planners[v], test)
        log(f"[{v}] L2@4s {metrics[v]['l2_4s']:.2f} m ({cfg.action_decode}), "
            f"{other[v]['l2_4s']:.2f} m ({other_action_rule(cfg.action_decode)})")
    record_scores(card, cfg, metrics, other, outcomes)
    if ship is not None and ship != card["shipped"]:
        log(f"shipping {ship} in place of {card['shipped']}: exporting every variant again")
        critics = ck.get("critics")
        ck = run_checkpoint(cfg, vq, planners, ship)
        if critics is not None:
            ck["critics"] = critics
        torch.save(ck, out / "checkpoint.pt")
        export_all(cfg, vq, planners, ship, out, {k: card[k] for k in ("preset", "train_scenes", "seed")})
        card["reshipped"] = {"from": card["shipped"], "to": ship}
        card["shipped"] = ship
        # As many scenes as the run checked.
        card["parity"] = check_parity(cfg, vq, planners[ship], out, test[: card["parity"]["scenes"]])
    card["rescored"] = {"wall_s": round(time.time() - t0, 1)}
    card_path.write_text(json.dumps(card, indent=1) + "\n")
    for m in [out / "manifest.json", *sorted((out / "ablations").glob("*/manifest.json"))]:
        m.write_text(json.dumps(with_decoding(json.loads(m.read_text()), cfg.action_decode), indent=2) + "\n")
    log(f"rescored {out} in {card['rescored']['wall_s']} s")
    return card
