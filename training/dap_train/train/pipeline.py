"""The whole training run on simulator scenes, in one command:

    python -m dap_train.data.generate --out DIR --split train --samples N   # and --split test
    python -m dap_train.train.pipeline --data DIR --out models/NAME --preset tiny|small \
        [--variants traj_only,bc,sac_bc]

Stages: VQ-VAE on raster frames sampled from the train split → the training sequences (token
ids, BEV codes, rewards; built a shard at a time) → Stage I behaviour cloning
(train.bc.train_planner, with scheduled sampling; `traj_only` is the same without the BEV loss) →
Stage II offline SAC-BC (sac_bc) on the BC planner with the rewards of the logged futures →
open-loop metrics (eval.open_loop.metrics) of every variant and of constant velocity on the test split
(or val, when there is no test split) → export (export.onnx.export_model: the ONNX graphs and
manifest.json; the shipped variant to OUT, the others to OUT/ablations/<variant>) → a check that
ONNX Runtime loads the planner and that its greedy tokens equal PyTorch's on a few scenes.
Writes OUT/checkpoint.pt (config, VQ-VAE, planner, critics), the graphs, manifest.json and
OUT/training.json (stage statistics and wall times, parity, metrics).
"""
from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from dap_train.config import ModelConfig, paper_scale
from dap_train.eval.open_loop.metrics import BASELINES, evaluate_planner
from dap_train.eval.open_loop.scoring import baseline_scores, earlier_scores, record_scores, rescore, score_planner
from dap_train.model.decode import TorchBackend
from dap_train.model.planner import Planner
from dap_train.model.vqvae import VQVAE
from dap_train.train.bc import (BCWeights, check_schedule, reconstruction_iou, save_atomic, train_planner, training_device,
                                train_vqvae)
from dap_train.train.counterfactual import CounterfactualSpec
from dap_train.train.rewards import RewardConfig
from dap_train.train.run_files import (check_parity, count_split, export_all, iter_split, load_stage1, read_split,
                                       run_checkpoint)
from dap_train.train.sac_bc import CriticHeads, SACBCConfig, train_sac_bc
from dap_train.train.sequences import sequence_cache_root, training_sequences


@dataclass(frozen=True)
class Preset:
    model: dict  # ModelConfig overrides
    vq_steps: int
    bc_steps: int
    sac_steps: int
    batch: int
    bc_lr: float = 1e-3
    ss_warmup: float = 0.0  # the teacher-forced fraction of Stage I before scheduled sampling ramps up
    ss_full: float = 1.0  # the fraction of Stage I by which p has reached 1; it stays at 1 after
    bc_tail_steps: int = 0  # after Stage I's schedule, this many more steps at p = 1 ...
    bc_tail_lr: float = 3e-4  # ... with this constant learning rate (a warm restart)
    bf16: bool = False  # Stage I under bfloat16 autocast (train.bc.train_planner), where the CPU has it
    max_train: int | None = None
    eval_scenes: int = 64
    parity_scenes: int = 4
    vq_frames: int = 60_000  # raster frames sampled from the train split for the VQ-VAE
    vq_batch: int = 64
    reward: dict = field(default_factory=dict)  # RewardConfig overrides (train.rewards): Stage II's reward
    ss_passes: int = 1  # chained scheduled-sampling passes (train.bc.sampled_inputs; 2T: a full rollout)
    curve_every: int = 0  # a learning-curve point (train and val losses) every N Stage-I steps
    history_dropout: float = 0.0  # Stage I's past-motion dropout (train.bc.drop_history_actions)
    device: str = "cpu"  # where Stage I trains: cpu, cuda, cuda:N or auto (train.bc.training_device)


PAPER_KEYS = ("codebook_size", "code_dim", "vq_channels", "n_layers", "n_heads", "d_model", "n_experts",
              "expert_top_k", "d_expert")

PRESETS = {
    "tiny": Preset(model=dict(codebook_size=32, code_dim=8, vq_channels=(8, 8, 8), n_layers=1, n_heads=2, d_model=32,
                              n_experts=2, expert_top_k=1, d_expert=32),
                   vq_steps=40, bc_steps=12, sac_steps=6, batch=4, eval_scenes=8, parity_scenes=2),
    # The shipped default: the 2-layer, 128-wide MoE planner (ModelConfig's defaults), sized for a
    # batch-1 Plan within 40 ms on two CPU cores; the step counts fit about 75 min of two cores
    # (traj_only, bc and sac_bc together, 73 min measured), about half an epoch of 50 000 scenes.
    # Scheduled sampling stays teacher-forced for the first quarter of Stage I. Twice the Stage-I
    # steps under bfloat16 (--bc-steps 1600 --bf16, 101 min) scored the same, and so did p reaching 1
    # half-way (--ss-full 0.5) and a tail at p = 1 (--bc-tail-steps 300): the model card.
    # It is scored on 5,000 test scenes (about 215 episodes; 1,000 are only 43, too few to tell
    # collision rates a point apart: dap_train.eval.open_loop.metrics.paired_difference).
    "small": Preset(model={}, vq_steps=1200, bc_steps=800, sac_steps=300, batch=32, eval_scenes=5000,
                    parity_scenes=8, ss_warmup=0.25),
    # v2: the ego's speed at the command position, a 16 × 4 latent grid (M = 64 tokens of 8 × 16 m)
    # with a 1,024-code codebook and a vehicles-weighted reconstruction loss (chosen on the val
    # split by dap_train.train.vq_sweep), multi-step scheduled sampling (4 chained passes: the
    # first two steps free-running), learning curves every 100 steps; on the v2 data (docs/DATA.md).
    "v2": Preset(model=dict(version="0.2.0", codebook_size=1024,
                            vq_strides=((2, 2), (2, 2), (2, 1)), vq_vehicle_weight=3.0, vq_vehicle_dice=1.0,
                            ego_features=("speed",)),
                 vq_steps=1200, bc_steps=1200, sac_steps=300, batch=32, eval_scenes=3000, parity_scenes=8,
                 ss_warmup=0.2, ss_full=0.5, ss_passes=4, curve_every=100,
                 # Stage II's reward with the two terms PDMS rewards: progress and collisions.
                 reward=dict(w_prog=1.0, w_col=5.0)),
    # The paper's scale (config.paper_scale, ~120 M parameters), for a GPU: the same command and
    # code; the paper's learning rate. Not trained here.
    "paper": Preset(model={k: getattr(paper_scale(), k) for k in PAPER_KEYS}, vq_steps=20_000, bc_steps=100_000,
                    sac_steps=20_000, batch=64, bc_lr=1e-4, eval_scenes=5000, parity_scenes=8, vq_frames=600_000),
}

# Stage-I/II variants that `run` can train on the same data and budget (the ablation table):
# traj_only is BC without the BEV loss (λ_bev = 0), bc is Stage I, sac_bc is Stage II on bc.
VARIANTS = ("traj_only", "bc", "sac_bc")


def vq_frames(data: Path, n_train: int, max_frames: int, seed: int, limit: int | None = None) -> np.ndarray:
    """uint8 [N,C,h,w]: raster frames for the VQ-VAE, an even share of history and future frames
    from every train scene (all of them when the split is small), read one scene at a time."""
    rng = np.random.default_rng(seed)
    out = []
    for s in iter_split(data, "train", limit):
        frames = np.concatenate([s.bev, s.bev_future]) if s.bev_future is not None and len(s.bev_future) else s.bev
        k = int(np.clip(max_frames // max(n_train, 1), 1, len(frames)))
        out.append(frames[np.sort(rng.choice(len(frames), k, replace=False))])
    return np.concatenate(out)


def scores_of(v: str, cfg: ModelConfig, vq: VQVAE, pl: Planner, test: list, cache: Path | None, wall: dict,
              log=print) -> tuple[dict, dict, dict]:
    """score_planner's (metrics, other rule's metrics, outcomes) of variant `v`, from the stage
    cache's scores_<v>.pt when it holds them, else scored and kept there; the wall seconds go to
    wall["eval_<v>"] (cache entries written before the wall time was kept have none)."""
    path = None if cache is None else cache / f"scores_{v}.pt"
    if path is not None and path.exists():
        entry = torch.load(path, weights_only=False)
        if len(entry) == 4:
            wall[f"eval_{v}"] = entry[3]
        log(f"[{v}] scores from {path}")
        return tuple(entry[:3])
    t = time.time()
    scored = score_planner(cfg, vq, pl, test)
    wall[f"eval_{v}"] = round(time.time() - t, 1)
    if path is not None:
        save_atomic((*scored, wall[f"eval_{v}"]), path)
    return scored


def counterfactual_spec(sac: SACBCConfig, variants, seed: int) -> CounterfactualSpec | None:
    """What the Stage-II configuration asks for: K candidates per state with its γ and n_step."""
    if "sac_bc" not in variants or sac.counterfactual_actions <= 0:
        return None
    return CounterfactualSpec(sac.counterfactual_actions, sac.gamma, sac.n_step, seed)


def config_for_data(preset: Preset, sample, name: str) -> ModelConfig:
    """The preset's model on the data's layout (history, horizon, dt and raster come from the scenes)."""
    cfg = replace(ModelConfig(), name=name, history_steps=len(sample.history), horizon_steps=len(sample.future),
                  dt_s=float(sample.dt_s), raster=sample.raster, **preset.model)
    cfg.validate()
    return cfg


def sac_config(pairs: list[str]) -> SACBCConfig:
    """SACBCConfig with `key=value` overrides (the command line's --sac), each checked against
    the field's name and type."""
    defaults = asdict(SACBCConfig())
    over = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in defaults:
            raise SystemExit(f"--sac {pair!r}: expected KEY=VALUE with KEY one of {sorted(defaults)}")
        kind = type(defaults[key])
        try:
            over[key] = kind(value)
        except ValueError:
            raise SystemExit(f"--sac {pair!r}: {key} takes a value of type {kind.__name__}") from None
    return SACBCConfig(**over)


# What a record written before an option existed trained with.
_EARLIER_DEFAULTS = {"ss_full": 1.0, "bf16": False}


def default_ship(variants: list[str]) -> str:
    """The variant a run exports as the model unless --ship says: SAC-BC when trained, else the
    last one."""
    return "sac_bc" if "sac_bc" in variants else variants[-1]


def run(data: Path, out: Path, preset_name: str, seed: int = 0, variants: tuple[str, ...] = ("bc", "sac_bc"),
        steps: dict | None = None, log=print, stage1_from: Path | None = None,
        sac: SACBCConfig | None = None, ship: str | None = None, cache: Path | None = None,
        extra_data: tuple[Path, ...] = (), init_from: Path | None = None,
        seq_cache: Path | None = None, init_variant: str | None = None) -> dict:
    """Trains `variants` on the same data and step budget, evaluates each (and constant velocity)
    on the test split, and exports the last Stage-I/II variant (sac_bc when trained) to `out`;
    the others go to out/ablations/<variant>/ (graphs and manifest).

    With `stage1_from` (an earlier run's output folder) the VQ-VAE and the Stage-I planners are
    that run's (its checkpoint's `stage1` weights) instead of being trained again: only the
    sequences, Stage II, the evaluation and the export run. The record keeps the earlier run's
    VQ-VAE statistics, Stage-I losses and wall times, and names the folder.

    With `cache` (a folder outside the repository, keyed by the run's settings: `run_cache`), the
    run is resumable stage by stage: the VQ-VAE is kept there once trained, each Stage-I variant
    saves its weights, optimiser and curve there every 200 steps and continues from them, and each
    variant's scores are kept once measured; a stopped run given the same cache continues where it
    stopped. The training sequences are then kept per source in `seq_cache` (default
    ~/.cache/dap/sequences: train.sequences), shared with every run that tokenizes the same
    scenes with the same VQ-VAE."""
    preset = replace(PRESETS[preset_name], **(steps or {}))
    sac = sac or SACBCConfig()
    unknown = set(variants) - set(VARIANTS)
    if unknown or not variants:
        raise SystemExit(f"unknown variants {sorted(unknown)}; expected some of {list(VARIANTS)}")
    if "sac_bc" in variants and "bc" not in variants:
        raise SystemExit("sac_bc fine-tunes the bc planner: train bc too")
    if ship is not None and ship not in variants:
        raise SystemExit(f"--ship {ship}: not one of the variants trained ({','.join(variants)})")
    try:
        check_schedule(preset.ss_warmup, preset.ss_full)
    except ValueError as e:
        raise SystemExit(f"--ss-warmup/--ss-full: {e}") from None
    device = _device(preset.device)
    if not (math.isfinite(preset.bc_lr) and preset.bc_lr > 0):
        raise SystemExit(f"--bc-lr {preset.bc_lr}: expected a finite learning rate > 0")
    if preset.bc_tail_steps < 0 or not preset.bc_tail_lr > 0:
        raise SystemExit(f"--bc-tail-steps {preset.bc_tail_steps} / --bc-tail-lr {preset.bc_tail_lr}: expected "
                         f"a step count >= 0 and a learning rate > 0")
    t0 = time.time()
    wall: dict[str, float] = {}

    def lap(name: str, since: float) -> float:
        wall[name] = round(time.time() - since, 1)
        return time.time()

    torch.manual_seed(seed)
    n_train = count_split(data, "train", preset.max_train)
    if not n_train:
        raise SystemExit(f"no train scenes under {data}")
    eval_split = "test" if count_split(data, "test", 1) else ("val" if count_split(data, "val", 1) else "train")
    test = read_split(data, eval_split, preset.eval_scenes)
    earlier: dict | None = None
    if stage1_from is not None:
        cfg, vq, planners, earlier = load_stage1(stage1_from, variants)
        cfg = replace(cfg, name=out.name)
        seen = earlier.get("train_scenes")
        # Stage II may run on the first --max-train scenes of the split Stage I saw (the split is
        # prefix-stable: docs/DATA.md), never on more or other scenes.
        prefix = preset.max_train is not None and isinstance(seen, int) and n_train <= seen
        if seen != n_train and not prefix:
            raise SystemExit(f"{stage1_from}: its Stage I saw {seen} train scenes, {data} has {n_train}"
                             + ("" if preset.max_train is not None else
                                "; --max-train N runs Stage II on the first N of them"))
        if preset.bc_tail_steps and earlier.get("bc_tail_steps"):
            raise SystemExit(f"{stage1_from}: its Stage I already had {earlier['bc_tail_steps']} tail steps; "
                             f"a second tail would not be what the recorded command trains")
        vq_stats = earlier["vqvae"]
        wall.update({k: v for k, v in earlier.get("wall_s", {}).items()
                     if k == "vqvae" or (k.startswith("train_") and k != "train_sac_bc")})
        log(f"Stage I from {stage1_from}: VQ-VAE and {sorted(planners)}")
    else:
        cfg = config_for_data(preset, next(iter_split(data, "train", 1)), out.name)
        planners = {}
    init_weights: dict = {}
    if init_from is not None:
        # A DAgger round: the earlier run's VQ-VAE as it is, its Stage-I planners as the starting
        # weights of this Stage I (train.dagger's relabelled states added with --extra-data).
        # With init_variant, every Stage-I variant starts from that one variant's weights (e.g. the
        # traj-only ablation of a round, from the same weights as the round's bc).
        cfg0, vq0, init_planners, before = load_stage1(init_from, (init_variant,) if init_variant else variants)
        if earlier is not None:
            raise SystemExit("--init-from and --stage1-from exclude each other")
        cfg = replace(cfg0, name=out.name)
        if init_variant:
            init_weights = {v: init_planners[init_variant].state_dict() for v in variants if v != "sac_bc"}
        else:
            init_weights = {v: p.state_dict() for v, p in init_planners.items()}
        earlier_vq = (vq0, before["vqvae"])
        log(f"Stage I starts from {init_from}: {sorted(init_weights)}"
            + (f", each from its {init_variant} weights" if init_variant else ""))
    log(f"{n_train} train scenes, {len(test)} {eval_split} scenes; {cfg.name}: M={cfg.bev_tokens}, "
        f"T={cfg.horizon_steps}, H={cfg.history_steps}; variants {list(variants)}")

    t = time.time()
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        log(f"stage cache {cache}")
    if earlier is None and init_from is not None:
        vq, vq_stats = earlier_vq
    elif earlier is None:
        vq = VQVAE(cfg)
        vq_path = None if cache is None else cache / "vqvae.pt"
        if vq_path is not None and vq_path.exists():
            ck = torch.load(vq_path, weights_only=False)
            vq.load_state_dict(ck["vqvae"])
            vq.eval()
            vq_stats, wall["vqvae"] = ck["stats"], ck["wall_s"]
            log(f"VQ-VAE from {vq_path}")
        else:
            frames = torch.from_numpy(vq_frames(data, n_train, preset.vq_frames, seed, preset.max_train))
            vq_stats = train_vqvae(cfg, vq, frames, preset.vq_steps, batch=min(preset.vq_batch, len(frames)),
                                   seed=seed, log=log)
            del frames
            if count_split(data, "val", 1):
                from dap_train.train.bc import vehicles_found

                vf = torch.from_numpy(np.stack([s.bev[-1] for s in read_split(data, "val", 2000)])).float() / 255.0
                vq_stats["val_iou"] = dict(zip(cfg.raster.channels, reconstruction_iou(vq, vf)))
                vq_stats["val_vehicles_found"] = vehicles_found(vq, vf)
            t = lap("vqvae", t)
            if vq_path is not None:
                save_atomic({"vqvae": vq.state_dict(), "stats": vq_stats, "wall_s": wall["vqvae"]}, vq_path)
    reward = RewardConfig(**preset.reward)
    # The training sequences are the tokenizer's codes of every train scene, as costly as a stage on
    # the larger data sets: with the stage cache, each source is kept in the shared sequence cache
    # (train.sequences), which a DAgger round on the same VQ-VAE reads again for the logged scenes.
    sb, val_sb, wall["sequences"] = training_sequences(
        cfg, vq, data, preset.max_train, reward, counterfactual_spec(sac, variants, seed), tuple(extra_data),
        val=bool(preset.curve_every), cache=(seq_cache or sequence_cache_root()) if cache is not None else None, log=log)
    t = time.time()
    log(f"{len(sb)} training sequences of {sb.ids.shape[1]} tokens")
    curves: dict[str, list] = {}

    metrics, outcomes = baseline_scores(test)
    other_metrics: dict[str, dict] = {}
    # Stage-I planners reused unchanged keep the earlier record's scores where they still hold; only
    # BC is decoded again under the model's rule, for its per-scene outcomes against SAC-BC.
    reuse = {} if preset.bc_tail_steps else earlier_scores(earlier, data, eval_split, len(test), cfg.action_decode)
    reused: list[str] = []
    losses: dict[str, dict] = dict(earlier["final_losses"]) if earlier else {}
    losses.pop("sac_bc", None)
    critics = None
    for v in variants:
        if v == "sac_bc":
            continue
        w = BCWeights(bev=0.0) if v == "traj_only" else BCWeights()
        if v not in planners:
            torch.manual_seed(seed)  # the same initial weights for every Stage-I variant
            pl = Planner(cfg)
            if v in init_weights:
                pl.load_state_dict(init_weights[v])
            curves[v] = []
            t_path = None if cache is None else cache / f"stage1_{v}.walltime"
            losses[v] = train_planner(pl, sb, preset.bc_steps, batch=preset.batch, lr=preset.bc_lr, w=w,
                                      seed=seed, ss_warmup=preset.ss_warmup, ss_full=preset.ss_full, bf16=preset.bf16,
                                      log=lambda m, v=v: log(f"[{v}] {m}"), val=val_sb, curve=curves[v],
                                      curve_every=preset.curve_every, ss_passes=preset.ss_passes,
                                      history_dropout=preset.history_dropout, device=device,
                                      resume_path=None if cache is None else cache / f"stage1_{v}.pt")
            t = lap(f"train_{v}", t)
            if t_path is not None:
                # A resumed stage's wall time is the sum over its runs.
                wall[f"train_{v}"] += float(t_path.read_text()) if t_path.exists() else 0.0
                t_path.write_text(str(wall[f"train_{v}"]))
            planners[v] = pl
        if preset.bc_tail_steps:
            losses[v] = train_planner(planners[v], sb, preset.bc_tail_steps, batch=preset.batch, lr=preset.bc_tail_lr,
                                      w=w, seed=seed + 1, bf16=preset.bf16, p_fixed=1.0, lr_constant=True,
                                      log=lambda m, v=v: log(f"[{v} tail] {m}"), device=device)
            t = lap(f"train_{v}_tail", t)
        pl = planners[v]
        if v in reuse.get("open_loop", {}) and v in reuse.get("open_loop_other_rule", {}).get("metrics", {}):
            other_metrics[v] = reuse["open_loop_other_rule"]["metrics"][v]
            if v == "bc" and "sac_bc" in variants:
                metrics[v], outcomes[v] = evaluate_planner(cfg, vq, TorchBackend(pl), test, outcomes=True)
            else:
                metrics[v] = reuse["open_loop"][v]
            reused.append(v)
            log(f"[{v}] the scores of {stage1_from} on the same weights and scenes"
                + (", decoded again under its rule for the paired comparison" if v in outcomes else ""))
            t = lap(f"eval_{v}", t)
        else:
            metrics[v], other_metrics[v], outcomes[v] = scores_of(v, cfg, vq, pl, test, cache, wall, log)
        t = time.time()
    if "sac_bc" in variants:
        pl = Planner(cfg)
        critics = CriticHeads.for_planner(pl)
        sac_path = None if cache is None else cache / "stage2_sac_bc.pt"
        if sac_path is not None and sac_path.exists():
            ck2 = torch.load(sac_path, weights_only=False)
            pl.load_state_dict(ck2["planner"])
            critics.load_state_dict(ck2["critics"])
            losses["sac_bc"], wall["train_sac_bc"] = ck2["losses"], ck2["wall_s"]
            log(f"[sac_bc] Stage II from {sac_path}")
        else:
            pl.load_state_dict(planners["bc"].state_dict())
            critics, losses["sac_bc"] = train_sac_bc(pl, sb, preset.sac_steps, batch=preset.batch, cfg=sac,
                                                     critics=critics, seed=seed, log=lambda m: log(f"[sac_bc] {m}"))
            t = lap("train_sac_bc", t)
            if sac_path is not None:
                save_atomic({"planner": pl.state_dict(), "critics": critics.state_dict(), "losses": losses["sac_bc"],
                             "wall_s": wall["train_sac_bc"]}, sac_path)
        planners["sac_bc"] = pl
        metrics["sac_bc"], other_metrics["sac_bc"], outcomes["sac_bc"] = scores_of("sac_bc", cfg, vq, pl, test, cache,
                                                                                    wall, log)
        t = time.time()
    shipped = ship or default_ship(list(planners))
    planner = planners[shipped]

    out.mkdir(parents=True, exist_ok=True)
    ck = run_checkpoint(cfg, vq, planners, shipped)
    if critics is not None:
        ck["critics"] = critics.state_dict()
    torch.save(ck, out / "checkpoint.pt")
    card = {"preset": preset_name, "seed": seed, "data": str(data), "train_scenes": n_train, "train_sequences": len(sb),
            "eval_split": eval_split, "eval_scenes": len(test), "variants": list(variants), "shipped": shipped,
            "vq_steps": preset.vq_steps, "bc_steps": preset.bc_steps, "sac_steps": preset.sac_steps,
            "batch": preset.batch, "bc_lr": preset.bc_lr, "ss_warmup": preset.ss_warmup,
            "ss_full": preset.ss_full, "bc_tail_steps": preset.bc_tail_steps, "bc_tail_lr": preset.bc_tail_lr,
            "bf16": preset.bf16,
            "ss_passes": preset.ss_passes, "history_dropout": preset.history_dropout, "device": str(device),
            "curve_every": preset.curve_every, "curves": curves,
            "reward": asdict(reward), "extra_data": [str(e) for e in extra_data],
            "init_from": None if init_from is None else str(init_from),
            "init_variant": init_variant,
            "critic_warmup": sac.critic_warmup, "sac_bc_config": asdict(sac), "vqvae": vq_stats,
            "bc_final_losses": losses.get("bc", losses.get("traj_only")), "sac_bc_final_losses": losses.get("sac_bc"),
            "final_losses": losses, "mean_logged_reward": float(sb.rewards.mean()),
            "threads": torch.get_num_threads()}
    if earlier is not None:
        card["stage1_from"] = str(stage1_from)
        # The Stage I reused was itself a round from earlier weights: the command that reproduces
        # the whole run names them.
        card["init_from"], card["init_variant"] = earlier.get("init_from"), earlier.get("init_variant")
        card["train_scenes"] = earlier.get("train_scenes", n_train)
        card["stage2_train_scenes"] = n_train
        for k in ("vq_steps", "bc_steps", "batch", "bc_lr", "ss_warmup", "ss_full", "bf16"):
            card[k] = earlier.get(k, _EARLIER_DEFAULTS.get(k, card[k]))
        card["stage1_elapsed_s"] = earlier.get("elapsed_s")
    export_all(cfg, vq, planners, shipped, out, {k: card[k] for k in ("preset", "train_scenes", "seed")})
    t = lap("export", t)
    card["parity"] = check_parity(cfg, vq, planner, out, test[: preset.parity_scenes])
    record_scores(card, cfg, metrics, other_metrics, outcomes)
    if reused:
        # The paired comparisons of reused planners that were not decoded again.
        for key, pair in reuse.get("paired", {}).items():
            if key not in card["paired"] and {pair["a"], pair["b"]} <= set(reused) | set(BASELINES):
                card["paired"][key] = pair
        card["scores_reused"] = {"from": str(stage1_from), "variants": reused,
                                 "decoded_again": [v for v in reused if v in outcomes]}
    lap("parity", t)
    card["wall_s"] = wall
    card["elapsed_s"] = round(time.time() - t0, 1)
    if cache is not None:
        # A run continued from its stage cache: the stages' own times, summed over the runs that
        # made them, and this last run's time apart.
        card["last_run_s"] = card["elapsed_s"]
        card["elapsed_s"] = round(sum(wall.values()), 1)
    (out / "training.json").write_text(json.dumps(card, indent=1) + "\n")
    log(f"done in {card['elapsed_s']} s → {out}; parity {card['parity']}")
    return card


def _device(name: str) -> torch.device:
    """`--device` resolved (`auto` to what this machine has), or the run stopped saying why."""
    try:
        return training_device(name)
    except ValueError as e:
        raise SystemExit(f"--device: {e}") from None


def run_cache(data: Path, out: Path, preset_name: str, seed: int, variants, over: dict, sac: SACBCConfig,
              extra: tuple[Path, ...] = (), init_from: Path | None = None, stage1_from: Path | None = None,
              init_variant: str | None = None) -> Path:
    """~/.cache/dap/runs/<out name>-<hash>: the stage cache of a run, keyed by everything that
    decides what it trains (preset, overrides, seed, variants, Stage-II settings, the checkpoint it
    starts from) and by the data (each split's summary, which names its shards, counts and seeds)."""
    import hashlib
    import os

    summaries = {sp: (data / f"{sp}.json").read_text() for sp in ("train", "val", "test") if (data / f"{sp}.json").exists()}
    summaries["extra"] = [(Path(e) / "train.json").read_text() for e in extra if (Path(e) / "train.json").exists()]
    for name, start in (("init_from", init_from), ("stage1_from", stage1_from)):
        if start is not None:
            ck = Path(start) / "checkpoint.pt"
            summaries[name] = hashlib.sha256(ck.read_bytes()).hexdigest() if ck.exists() else str(start)
    if init_variant:
        summaries["init_variant"] = init_variant
    preset = asdict(replace(PRESETS[preset_name], **over))
    # Settings added later enter the key only when set, so that earlier runs keep their caches.
    for k, default in (("history_dropout", 0.0), ("device", "cpu")):
        if preset.get(k) == default:
            preset.pop(k)
    key = json.dumps({"preset": preset, "seed": seed, "variants": list(variants),
                      "sac": asdict(sac), "data": summaries}, sort_keys=True, default=str)
    root = Path(os.environ.get("DAP_CACHE", Path.home() / ".cache" / "dap")) / "runs"
    return root / f"{out.name}-{hashlib.sha256(key.encode()).hexdigest()[:12]}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default="bc,sac_bc",
                    help=f"comma-separated, of {','.join(VARIANTS)} (traj_only for the ablation table)")
    for k in ("vq_steps", "bc_steps", "bc_tail_steps", "sac_steps", "batch", "max_train", "eval_scenes", "ss_passes",
              "curve_every"):
        ap.add_argument("--" + k.replace("_", "-"), type=int, default=None, help="override the preset's value")
    for k in ("ss_warmup", "ss_full"):
        ap.add_argument("--" + k.replace("_", "-"), type=float, default=None,
                        help="override the preset's scheduled-sampling schedule (fractions of the Stage-I steps)")
    ap.add_argument("--history-dropout", type=float, default=None,
                    help="past-motion dropout: the probability that a Stage-I training row's history action "
                         "tokens are hidden (train.bc.drop_history_actions; default: the preset's)")
    ap.add_argument("--device", default=None,
                    help="where Stage I trains: cpu (the default), cuda, cuda:N, or auto (CUDA when PyTorch sees "
                         "a GPU); the VQ-VAE, Stage II and the evaluation stay on the CPU")
    ap.add_argument("--bc-lr", type=float, default=None,
                    help="the peak learning rate of Stage I's cosine schedule (default: the preset's), e.g. lower "
                         "for a DAgger round that continues from --init-from")
    ap.add_argument("--bc-tail-lr", type=float, default=None,
                    help="the constant learning rate of the --bc-tail-steps phase (at p = 1)")
    ap.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None,
                    help="Stage I under bfloat16 autocast (default: the preset's choice)")
    ap.add_argument("--sac", action="append", default=[], metavar="KEY=VALUE",
                    help="override a Stage-II setting of sac_bc.SACBCConfig (repeatable), e.g. --sac alpha=0.1")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    ap.add_argument("--stage1-from", type=Path, default=None,
                    help="an earlier run's output folder: reuse its VQ-VAE and Stage-I planners, train Stage II")
    ap.add_argument("--ship", choices=VARIANTS, default=None,
                    help="the variant exported as the model (default: sac_bc when trained); the others go to "
                         "OUT/ablations/. With --rescore: make another variant of the finished run the model")
    ap.add_argument("--extra-data", type=Path, action="append", default=[],
                    help="another directory whose train split is added to the training sequences (repeatable; "
                         "DAgger's relabelled states from dap_train.train.dagger)")
    ap.add_argument("--init-from", type=Path, default=None,
                    help="an earlier run's output folder: its VQ-VAE, and its Stage-I planners as the starting "
                         "weights (a DAgger round)")
    ap.add_argument("--init-variant", choices=[v for v in VARIANTS if v != "sac_bc"], default=None,
                    help="with --init-from: every Stage-I variant starts from this variant's weights (default: "
                         "each from its own), e.g. --variants traj_only --init-variant bc for a round's ablation")
    ap.add_argument("--resume", action="store_true",
                    help="keep each finished stage in a cache outside the repository (~/.cache/dap/runs/, keyed by "
                         "the settings and the data) and continue a stopped run from it")
    ap.add_argument("--rescore", action="store_true",
                    help="score the finished run in --out again (both action rules, the same weights) and "
                         "update its record and manifests, without training; on the first --eval-scenes N "
                         "scenes of its split when given, else on as many as before")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.rescore:
        rescore(a.data, a.out, ship=a.ship, eval_scenes=a.eval_scenes)
        return
    over = {k: getattr(a, k) for k in ("vq_steps", "bc_steps", "bc_tail_steps", "sac_steps", "batch", "max_train",
                                       "eval_scenes", "ss_warmup", "ss_full", "bc_lr", "bc_tail_lr", "ss_passes",
                                       "curve_every", "history_dropout")
            if getattr(a, k) is not None}
    if a.bf16 is not None:
        over["bf16"] = a.bf16
    if a.device is not None:  # resolved here, so that `auto` keys the cache by the device it picked
        over["device"] = str(_device(a.device))
    variants = tuple(v for v in a.variants.split(",") if v)
    sac = sac_config(a.sac)
    if a.bc_lr is not None and a.stage1_from is not None:
        raise SystemExit("--bc-lr: the Stage I of --stage1-from is reused as it was trained; this run trains none")
    if a.init_variant and a.init_from is None:
        raise SystemExit("--init-variant needs --init-from")
    cache = (run_cache(a.data, a.out, a.preset, a.seed, variants, over, sac, tuple(a.extra_data), a.init_from,
                       a.stage1_from, a.init_variant)
             if a.resume else None)
    run(a.data, a.out, a.preset, a.seed, variants, over, stage1_from=a.stage1_from, sac=sac, ship=a.ship, cache=cache,
        extra_data=tuple(a.extra_data), init_from=a.init_from, init_variant=a.init_variant)


if __name__ == "__main__":
    main()
