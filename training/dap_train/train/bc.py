"""Stage I behaviour cloning (paper §3.1c): the VQ-VAE first, then the planner with weighted
cross-entropy (λ_traj > λ_bev), the MoE balance loss and scheduled sampling (Eq. 6)."""
from __future__ import annotations

import math
from pathlib import Path
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from dap_train.config import ModelConfig, ego_state_values
from dap_train.model.action_tokens import ActionTokenizer
from dap_train.model.decode import Scene, full_sequence
from dap_train.model.layout import Layout
from dap_train.model.planner import Planner, block_mask
from dap_train.model.vocab import TYPE_ACTION, TYPE_QUERY
from dap_train.model.vqvae import VQVAE


@dataclass
class BCWeights:
    traj: float = 1.0  # λ_traj
    bev: float = 0.25  # λ_bev < λ_traj
    balance: float = 0.01  # MoE load-balancing loss


def codebook_stats(idx: torch.Tensor, k: int) -> dict:
    counts = torch.bincount(idx.flatten(), minlength=k).float()
    p = counts / counts.sum()
    ent = -(p[p > 0] * p[p > 0].log()).sum()
    return {"perplexity": float(ent.exp()), "dead_codes": int((counts == 0).sum())}


def reconstruction_iou(vq: VQVAE, bev: torch.Tensor) -> list[float]:
    """IoU per channel of the thresholded reconstruction against the input (both at 0.5)."""
    with torch.no_grad():
        rec = vq.decode(vq.encode(bev)) > 0.5
    tgt = bev > 0.5
    inter = (rec & tgt).sum(dim=(0, 2, 3)).float()
    union = (rec | tgt).sum(dim=(0, 2, 3)).float()
    return [float(i / u) if u > 0 else 1.0 for i, u in zip(inter, union)]


def vehicles_found(vq: VQVAE, bev: torch.Tensor, radius_m: float = 40.0, cover: float = 0.5) -> dict:
    """Of the other vehicles within `radius_m` of the ego (connected components of the vehicles
    channel whose centroid is that close to the ego pixel), the share the reconstruction finds:
    at least `cover` of the component's pixels set in the thresholded reconstruction."""
    from scipy import ndimage

    cfg = vq.cfg
    ch = list(cfg.raster.channels).index("vehicles")
    with torch.no_grad():
        rec = (vq.decode(vq.encode(bev)) > 0.5)[:, ch].numpy()
    tgt = (bev[:, ch] > 0.5).numpy()
    r = cfg.raster
    found = total = pred = pred_true = 0
    for b in range(tgt.shape[0]):
        # Precision: reconstructed blobs near the ego that lie mostly on a true vehicle.
        plab, pn = ndimage.label(rec[b])
        if pn:
            pidx = np.arange(1, pn + 1)
            py, px = (np.asarray(v) for v in zip(*ndimage.center_of_mass(rec[b], plab, pidx)))
            pnear = np.hypot(py - r.ego_row, px - r.ego_col) * r.meters_per_pixel <= radius_m
            on_true = ndimage.sum(tgt[b], plab, pidx) >= cover * ndimage.sum(np.ones_like(plab), plab, pidx)
            pred += int(pnear.sum())
            pred_true += int((pnear & on_true).sum())
        lab, n = ndimage.label(tgt[b])
        if n == 0:
            continue
        idx = np.arange(1, n + 1)
        cy, cx = (np.asarray(v) for v in zip(*ndimage.center_of_mass(tgt[b], lab, idx)))
        near = np.hypot(cy - r.ego_row, cx - r.ego_col) * r.meters_per_pixel <= radius_m
        size = ndimage.sum(np.ones_like(lab), lab, idx)
        hit = ndimage.sum(rec[b], lab, idx)
        ok = hit >= cover * size
        found += int((ok & near).sum())
        total += int(near.sum())
    return {"vehicles_within_m": radius_m, "vehicles": total, "found": found,
            "share_found": round(found / total, 4) if total else None,
            "reconstructed": pred, "reconstructed_on_a_vehicle": pred_true,
            "precision": round(pred_true / pred, 4) if pred else None}


def _as_unit(x: torch.Tensor) -> torch.Tensor:
    """Rasters as f32 in 0..1: uint8 0/255 frames are converted, float frames pass through."""
    return x.float() / 255.0 if x.dtype == torch.uint8 else x


def train_vqvae(cfg: ModelConfig, vq: VQVAE, frames: torch.Tensor, steps: int, batch: int = 64,
                lr: float = 2e-3, seed: int = 0, log=print) -> dict:
    """frames: [N,C,H,W], f32 in 0..1 or uint8 0/255 (kept as bytes; batches are converted)."""
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(vq.parameters(), lr=lr, weight_decay=1e-4)
    vq.train()
    # Rare channels (centre lines, boxes) would otherwise be drowned by the empty background.
    probe = _as_unit(frames[torch.randint(0, frames.shape[0], (min(4096, frames.shape[0]),), generator=g)])
    pos = probe.mean(dim=(0, 2, 3)).clamp(1e-3, 0.5)
    pos_weight = ((1 - pos) / pos).sqrt()
    chans = list(cfg.raster.channels)
    veh = chans.index("vehicles") if "vehicles" in chans else None
    if veh is not None:
        pos_weight[veh] *= cfg.vq_vehicle_weight
    pos_weight = pos_weight.view(1, -1, 1, 1)
    for it in range(steps):
        idx = torch.randint(0, frames.shape[0], (batch,), generator=g)
        x = _as_unit(frames[idx])
        if it == 0:
            # Seed the codebook from encoder outputs so that no code starts dead.
            with torch.no_grad():
                z = vq.encoder(x).permute(0, 2, 3, 1).reshape(-1, cfg.code_dim)
                pick = torch.randint(0, z.shape[0], (cfg.codebook_size,), generator=g)
                vq.codebook.embed.copy_(z[pick])
                vq.codebook.embed_sum.copy_(z[pick])
        logits, commit, codes = vq(x)
        rec = F.binary_cross_entropy_with_logits(logits, x, pos_weight=pos_weight)
        loss = rec + commit
        if veh is not None and cfg.vq_vehicle_dice > 0:
            p, t = torch.sigmoid(logits[:, veh]), x[:, veh]
            dice = 1.0 - (2.0 * (p * t).sum() + 1.0) / (p.sum() + t.sum() + 1.0)
            loss = loss + cfg.vq_vehicle_dice * dice
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vq.parameters(), 1.0)
        opt.step()
        if it % max(1, steps // 5) == 0 or it == steps - 1:
            log(f"vqvae {it}/{steps} rec {rec.item():.4f} commit {commit.item():.4f} {codebook_stats(codes, cfg.codebook_size)}")
    vq.eval()
    with torch.no_grad():
        n = min(frames.shape[0], 20_000)  # usage statistics on up to 20 000 frames
        all_codes = torch.cat([vq.encode(_as_unit(frames[i:min(i + 256, n)])) for i in range(0, n, 256)])
    stats = codebook_stats(all_codes, cfg.codebook_size)
    stats["iou"] = dict(zip(cfg.raster.channels, reconstruction_iou(vq, _as_unit(frames[:2048]))))
    stats["frames"] = int(frames.shape[0])
    return stats


def check_schedule(warmup: float, full: float) -> None:
    """Refuses a scheduled-sampling schedule whose ramp does not start before it ends."""
    if not 0.0 <= warmup < full <= 1.0:
        raise ValueError(f"scheduled sampling: need 0 <= warmup < full <= 1, got warmup {warmup}, full {full}")


def scheduled_sampling_p(it: int, steps: int, warmup: float = 0.0, p_max: float = 1.0, full: float = 1.0) -> float:
    """The scheduled-sampling ratio p of Eq. 6 at iteration `it` of `steps`: 0 for the first
    `warmup` fraction of training, then a linear ramp that reaches `p_max` (1 by default, pure
    model-generated prefixes as at inference) once the `full` fraction of the steps is done (the
    last iteration by default), and stays there. A single iteration is teacher-forced (p = 0)."""
    check_schedule(warmup, full)
    if steps <= 1:
        return 0.0
    start, end = warmup * (steps - 1), full * (steps - 1)
    if it <= start:
        return 0.0
    return float(min(p_max, p_max * (it - start) / max(end - start, 1e-9)))


def _encode_frames(vq: VQVAE, frames: np.ndarray, chunk: int = 256) -> np.ndarray:
    """[N,S,C,h,w] uint8 rasters → [N,S,M] codes (converted to float a chunk at a time)."""
    n, s = frames.shape[:2]
    flat = frames.reshape(n * s, *frames.shape[2:])
    with torch.no_grad():
        codes = torch.cat([vq.encode(torch.from_numpy(flat[i:i + chunk].astype(np.float32) / 255.0))
                           for i in range(0, n * s, chunk)])
    return codes.numpy().reshape(n, s, -1)


class SequenceBatch:
    """Training sequences in the decode layout, with the loss positions and targets.

    `future_bev` gives the future BEV codes [N,T,M] directly; `future_rasters` ([N,T,C,h,w]
    uint8, a shard's `bev_future`) are encoded with `vq` instead. `rewards` [N,T] are the
    per-step rewards of the logged future (dap_train.train.rewards), kept for Stage II; `cf_actions`
    [N,T,K] and `cf_delta` [N,T,K], when built, are candidate actions per state and their
    counterfactual reward differences (dap_train.train.counterfactual)."""

    cf_actions: torch.Tensor | None = None
    cf_delta: torch.Tensor | None = None

    def __init__(self, cfg: ModelConfig, vq: VQVAE, scenes: list[Scene], futures: list[np.ndarray],
                 future_bev: np.ndarray | None = None, future_rasters: np.ndarray | None = None,
                 rewards: np.ndarray | None = None):
        lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
        codes = _encode_frames(vq, np.stack([s.bev for s in scenes]))
        if future_bev is None and future_rasters is not None:
            future_bev = _encode_frames(vq, np.asarray(future_rasters))
        self.future_codes = None if future_bev is None else torch.as_tensor(np.asarray(future_bev))
        self.rewards = None if rewards is None else torch.as_tensor(np.asarray(rewards, np.float32))
        ids = []
        for i, s in enumerate(scenes):
            prefix = lay.prefix(s.command, codes[i].tolist(), tok.tokenize_history(s.poses.tolist()))
            # `futures` rows are x, y, yaw, speed; the ego starts at the request's current speed.
            fut_actions = tok.fit_future(float(s.speeds[-1]), futures[i].tolist())
            # Without rendered future frames the BEV targets repeat the current frame's codes.
            fut_codes = future_bev[i] if future_bev is not None else np.repeat(codes[i][-1:], cfg.horizon_steps, 0)
            seq = full_sequence(lay, prefix, fut_codes, np.array(fut_actions))
            ids.append(seq.ids)
        self.ids = torch.tensor(ids)
        # The ego-state inputs of each sequence ([N,F]; None for a planner without ego features).
        self.ego = (torch.tensor([ego_state_values(cfg.ego_features, float(s.speeds[-1])) for s in scenes],
                                 dtype=torch.float32) if cfg.ego_features else None)
        self.steps = torch.tensor(seq.steps).expand_as(self.ids)
        self.slots = torch.tensor(seq.slots).expand_as(self.ids)
        self.types = torch.tensor(seq.types).expand_as(self.ids)
        self.mask = block_mask(seq.types, seq.steps)
        types = seq.types
        # Q position m of step s predicts the V token M positions later; the last V of a step
        # predicts the A right after it.
        self.q_pos = torch.tensor([i for i, t in enumerate(types) if t == TYPE_QUERY])
        self.v_target_pos = self.q_pos + lay.M
        fut_start = lay.prefix_len()
        self.a_target_pos = torch.tensor([i for i, t in enumerate(types) if t == TYPE_ACTION and i >= fut_start])
        self.a_pred_pos = self.a_target_pos - 1
        self.vocab = lay.vocab
        # Data actions A_t^gt [N,T] (indices in the action range).
        self.actions = self.ids[:, self.a_target_pos] - lay.vocab.action_start

    @classmethod
    def from_samples(cls, cfg: ModelConfig, vq: VQVAE, samples: list, reward_cfg=None,
                     counterfactual=None) -> "SequenceBatch":
        """From data.SceneSamples: their future rasters as BEV targets and the rewards of their
        logged futures; with a `counterfactual.CounterfactualSpec`, the candidate actions and
        their counterfactual reward differences too."""
        from dap_train.train.rewards import RewardConfig, step_rewards

        rc = reward_cfg or RewardConfig()
        rewards = np.stack([step_rewards(s.future[:, :3], s, rc)["reward"] for s in samples])
        fut = np.stack([s.bev_future for s in samples]) if all(s.bev_future is not None and len(s.bev_future)
                                                                for s in samples) else None
        sb = cls(cfg, vq, [s.to_scene() for s in samples], [s.future_xyyv() for s in samples],
                 future_rasters=fut, rewards=rewards)
        if counterfactual is not None and counterfactual.actions > 0:
            from dap_train.train import counterfactual as cf

            tok = ActionTokenizer(cfg.actions, cfg.dt_s)
            cand = np.stack([cf.candidate_actions(s.scene_id, sb.actions[i].numpy(), tok.n_kappa, tok.n_accel,
                                                  counterfactual.actions, counterfactual.seed)
                             for i, s in enumerate(samples)])
            delta = np.stack([cf.deltas(s, sb.actions[i].numpy(), cand[i], tok, counterfactual.gamma,
                                        counterfactual.n_step, rc) for i, s in enumerate(samples)])
            sb.cf_actions, sb.cf_delta = torch.from_numpy(cand), torch.from_numpy(delta)
        return sb

    def __len__(self) -> int:
        return self.ids.shape[0]

    def to(self, device: str | torch.device) -> "SequenceBatch":
        """A copy whose tensors are on `device` (this one when they are there already)."""
        device = torch.device(device)
        if self.ids.device == device:
            return self
        out = self.__class__.__new__(self.__class__)
        out.__dict__.update({k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in vars(self).items()})
        return out

    def ego_at(self, idx: torch.Tensor) -> torch.Tensor | None:
        """The ego-state inputs of rows `idx` (None without ego features)."""
        return None if self.ego is None else self.ego[idx]

    @classmethod
    def concat(cls, parts: list["SequenceBatch"]) -> "SequenceBatch":
        """One batch from several built on the same configuration (e.g. one per shard)."""
        if not parts:
            raise ValueError("no parts to concatenate")
        out = cls.__new__(cls)
        out.__dict__.update(parts[0].__dict__)
        out.ids = torch.cat([p.ids for p in parts])
        out.steps = parts[0].steps[:1].expand_as(out.ids)
        out.slots = parts[0].slots[:1].expand_as(out.ids)
        out.types = parts[0].types[:1].expand_as(out.ids)
        out.actions = torch.cat([p.actions for p in parts])
        for name in ("future_codes", "rewards", "cf_actions", "cf_delta", "ego"):
            vals = [getattr(p, name) for p in parts]
            setattr(out, name, None if any(v is None for v in vals) else torch.cat(vals))
        return out


def _bev_and_action_logits(planner: Planner, sb: SequenceBatch, idx: torch.Tensor, ids: torch.Tensor):
    """The planner over rows `idx` with input `ids`: (BEV logits at the queries [B,nq,K], action
    logits at the action slots [B,T,A], balance loss). The output projection runs only there."""
    b = ids.shape[0]
    voc = sb.vocab
    nq = sb.q_pos.numel()
    at = torch.cat([sb.q_pos, sb.a_pred_pos]).unsqueeze(0).expand(b, -1)
    logits, _, _, aux = planner(ids, sb.steps[idx], sb.slots[idx], sb.types[idx],
                                sb.mask.unsqueeze(0).expand(b, -1, -1), *planner.empty_cache(b), at,
                                ego_state=sb.ego_at(idx))
    return (logits[:, :nq, voc.bev_start:voc.bev_start + voc.n_codes],
            logits[:, nq:, voc.action_start:voc.action_start + voc.n_actions], aux)


def token_losses(sb: SequenceBatch, idx: torch.Tensor, bev_logits: torch.Tensor,
                 act_logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(BEV cross-entropy, action cross-entropy) of rows `idx` against their logged tokens."""
    voc, tgt = sb.vocab, sb.ids[idx]
    l_bev = F.cross_entropy(bev_logits.reshape(-1, voc.n_codes), (tgt[:, sb.v_target_pos] - voc.bev_start).reshape(-1))
    l_traj = F.cross_entropy(act_logits.reshape(-1, voc.n_actions), (tgt[:, sb.a_target_pos] - voc.action_start).reshape(-1))
    return l_bev, l_traj


def history_action_positions(sb: SequenceBatch) -> torch.Tensor:
    """The positions of the history's κ–a tokens A_{-H+1} … A_0 in the training sequence (the
    prefix's action positions, before the first query block)."""
    types = sb.types[0]
    pos = torch.arange(types.numel(), device=types.device)
    return pos[(types == TYPE_ACTION) & (pos < int(sb.q_pos.min()))]


def drop_history_actions(sb: SequenceBatch, ids: torch.Tensor, p: float, g: torch.Generator) -> torch.Tensor:
    """Past-motion dropout: in each row, with probability `p`, every history action token is
    replaced by the pad token, so that the row's future must be read from the rasters, the command
    and the ego state rather than continued from the past motion (the usual remedy for a cloned
    policy that copies its own past actions; on dap-v2 it did not help, its card's notes). `ids`
    is changed in place and returned.

    The pad token is never attended to when serving (`docs/DECODING.md`), and a served prefix
    always carries its history actions, so the serving contract does not change."""
    if p <= 0:
        return ids
    drop = torch.rand(ids.shape[0], generator=g) < p  # drawn on the CPU generator wherever ids are
    if bool(drop.any()):
        hist = history_action_positions(sb)
        rows = drop.nonzero().squeeze(1).to(ids.device)
        ids[rows.unsqueeze(1), hist.unsqueeze(0)] = sb.vocab.pad_id
    return ids


@torch.no_grad()
def sampled_inputs(planner: Planner, sb: SequenceBatch, idx: torch.Tensor, p_bev: float, p_action: float,
                   g: torch.Generator, passes: int = 1, ids: torch.Tensor | None = None) -> torch.Tensor:
    """Scheduled sampling (Eq. 6): the input ids of rows `idx`, where a gradient-free pass predicts
    every future BEV token and action token, and each logged one is replaced by its greedy
    prediction with probability p_bev (BEV) or p_action (actions).

    With `passes` k > 1 the passes are repeated, each on the inputs the previous one left (the
    positions drawn for replacement stay the same). A step's BEV block depends on the steps
    before it and its action on the block too, so each pass makes one more of V_1, A_1, V_2, …
    what a free-running rollout from the logged history gives: k = 2T is the planner's own
    multi-step rollout at p = 1; k = 1 is the one-pass approximation from teacher-forced
    predictions. `ids` gives the rows' inputs before sampling (default: their logged tokens)."""
    ids = sb.ids[idx].clone() if ids is None else ids.clone()
    if p_bev <= 0 and p_action <= 0:
        return ids
    rv = ra = None
    logged_v, logged_a = ids[:, sb.v_target_pos].clone(), ids[:, sb.a_target_pos].clone()
    for _ in range(max(1, passes)):
        bev_logits, act_logits, _ = _bev_and_action_logits(planner, sb, idx, ids)
        pv = bev_logits.argmax(-1) + sb.vocab.bev_start
        pa = act_logits.argmax(-1) + sb.vocab.action_start
        if rv is None:  # drawn on the CPU generator, so that every device draws the same positions
            rv = (torch.rand(pv.shape, generator=g) < p_bev).to(pv.device)
            ra = (torch.rand(pa.shape, generator=g) < p_action).to(pa.device)
        ids[:, sb.v_target_pos] = torch.where(rv, pv, logged_v)
        ids[:, sb.a_target_pos] = torch.where(ra, pa, logged_a)
    return ids


def bc_terms(planner: Planner, sb: SequenceBatch, idx: torch.Tensor, w: BCWeights, p_sample: float,
             g: torch.Generator, passes: int = 1, history_dropout: float = 0.0) -> tuple[torch.Tensor, dict]:
    """Stage I's loss on rows `idx` and its terms {traj, bev, balance}, detached, all tensors on the
    planner's device."""
    base = drop_history_actions(sb, sb.ids[idx].clone(), history_dropout, g) if history_dropout > 0 else None
    ids = sampled_inputs(planner, sb, idx, p_sample, p_sample, g, passes, ids=base)
    bev_logits, act_logits, aux = _bev_and_action_logits(planner, sb, idx, ids)
    l_bev, l_traj = token_losses(sb, idx, bev_logits, act_logits)
    loss = w.traj * l_traj + w.bev * l_bev + w.balance * aux
    return loss, {"traj": l_traj.detach(), "bev": l_bev.detach(), "balance": aux.detach()}


def bf16_supported() -> bool:
    """Whether this CPU runs bfloat16 matrix products natively (AVX-512-BF16 or AMX)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def stage1_step(planner: Planner, opt: torch.optim.Optimizer, sb: SequenceBatch, idx: torch.Tensor, w: BCWeights,
                p: float, g: torch.Generator, passes: int = 1, history_dropout: float = 0.0,
                bf16: bool = False) -> tuple[torch.Tensor, dict]:
    """One Stage-I update on rows `idx` (on the planner's device): the loss under bfloat16
    autocast with `bf16`, backward, gradient clip at 1.0, an optimiser step. Returns `bc_terms`."""
    with torch.autocast(idx.device.type, dtype=torch.bfloat16, enabled=bf16):
        loss, terms = bc_terms(planner, sb, idx, w, p, g, passes, history_dropout)
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(planner.parameters(), 1.0)
    opt.step()
    return loss, terms


def training_device(name: str) -> torch.device:
    """`--device`: "cpu", "cuda" (or "cuda:N"), or "auto" (CUDA when PyTorch sees a GPU)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError as e:
        raise ValueError(f"device {name!r}: expected cpu, cuda, cuda:N or auto ({e})") from None
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device {name!r}: expected cpu, cuda, cuda:N or auto")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r}: PyTorch sees no CUDA GPU on this machine")
    return dev


@torch.no_grad()
def eval_losses(planner: Planner, sb: SequenceBatch, rows: int = 256, batch: int = 64) -> dict:
    """Teacher-forced losses (action and BEV cross-entropy) over the first `rows` sequences of `sb`,
    in eval mode: the validation points of a learning curve."""
    was = planner.training
    planner.eval()
    n = min(rows, len(sb))
    tot = {"traj": 0.0, "bev": 0.0}
    for i in range(0, n, batch):
        idx = torch.arange(i, min(i + batch, n), device=sb.ids.device)
        l_bev, l_traj = token_losses(sb, idx, *_bev_and_action_logits(planner, sb, idx, sb.ids[idx])[:2])
        tot["bev"] += len(idx) * float(l_bev)
        tot["traj"] += len(idx) * float(l_traj)
    planner.train(was)
    return {k: round(v / n, 5) for k, v in tot.items()}


def save_atomic(obj, path: Path) -> None:
    """torch.save through a temporary file, so that a run stopped mid-write leaves no torn cache entry."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


def train_planner(planner: Planner, sb: SequenceBatch, steps: int, batch: int = 16, lr: float = 1e-3,
                  w: BCWeights = BCWeights(), seed: int = 0, ss_warmup: float = 0.0, ss_full: float = 1.0,
                  bf16: bool = False, p_fixed: float | None = None, lr_constant: bool = False, log=print,
                  val: SequenceBatch | None = None, curve: list | None = None, curve_every: int = 0,
                  resume_path: Path | None = None, save_every: int = 200, ss_passes: int = 1,
                  history_dropout: float = 0.0, device: str | torch.device = "cpu") -> dict:
    """Stage I: `steps` AdamW updates (cosine decay from `lr`) with scheduled sampling whose p is 0
    for the first `ss_warmup` fraction of the steps, then rises linearly to 1, which it reaches once
    the `ss_full` fraction is done and keeps to the end (so that the planner trains on its own
    predictions while the learning rate is still useful).

    `p_fixed` holds p at that value instead, and `lr_constant` keeps the learning rate at `lr`:
    together, a further phase on the planner's own predictions after a full schedule (a warm
    restart; the pipeline's --bc-tail-steps).

    With `bf16` the forward passes run under bfloat16 autocast (mixed precision: the weights, the
    optimiser state and the losses stay float32), where the CPU supports it natively; about a
    quarter less time per step on AVX-512-BF16. Export and evaluation stay float32.

    `ss_passes` k: the scheduled-sampling predictions come from k chained passes
    (`sampled_inputs`), a multi-step free-running rollout for k = 2T.

    `history_dropout` p: each training row's history action tokens are hidden with probability p
    (`drop_history_actions`), for the sampling passes and the loss alike.

    Learning curve: with `curve` (a list) and `curve_every` N, every N steps and at the end it gets
    {step, p, lr, train: the mean losses since the last point, val: `eval_losses` on `val`}.

    Resumable: with `resume_path`, the weights, the optimiser, the random generator, the step and
    the curve are saved there every `save_every` steps, and a run that finds the file continues
    from it (the same updates as an uninterrupted run).

    `device` ("cpu", "cuda", `training_device`): where the planner and the sequences are while
    training; the planner is back on the CPU when this returns. The random draws (rows, sampled
    positions) come from one CPU generator on every device, so a run on another device sees the
    same rows; its updates differ only by the device's arithmetic. The CUDA path is checked on the
    CPU by running a step with every tensor on a fake CUDA device (tests/test_stage1.py); it has not
    been run on a GPU in this project."""
    device = torch.device(device)
    if bf16 and device.type == "cpu" and not bf16_supported():
        log("bfloat16 is not native on this CPU: training in float32")
        bf16 = False
    check_schedule(ss_warmup, ss_full)
    g = torch.Generator().manual_seed(seed)
    planner.to(device)
    sb = sb.to(device)
    val = None if val is None else val.to(device)
    opt = torch.optim.AdamW(planner.parameters(), lr=lr, weight_decay=1e-4)
    start, stats_resumed = 0, {}
    if resume_path is not None and Path(resume_path).exists():
        ck = torch.load(resume_path, map_location=device, weights_only=False)
        planner.load_state_dict(ck["planner"])
        opt.load_state_dict(ck["opt"])
        g.set_state(ck["generator"].cpu())
        start = int(ck["step"])
        stats_resumed = ck.get("stats", {})
        if curve is not None:
            curve[:] = ck.get("curve", [])
        log(f"planner: resumed at step {start}/{steps} from {resume_path}")
    planner.train()
    stats: dict = stats_resumed if start else {}
    acc: dict = {}

    def save(step: int) -> None:
        save_atomic({"planner": planner.state_dict(), "opt": opt.state_dict(), "generator": g.get_state(),
                     "step": step, "curve": list(curve or []), "stats": stats}, Path(resume_path))

    for it in range(start, steps):
        p = p_fixed if p_fixed is not None else scheduled_sampling_p(it, steps, warmup=ss_warmup, full=ss_full)
        idx = torch.randint(0, len(sb), (batch,), generator=g).to(device)
        lr_t = lr if lr_constant else lr * 0.5 * (1 + math.cos(math.pi * it / steps))
        for group in opt.param_groups:
            group["lr"] = lr_t
        loss, terms = stage1_step(planner, opt, sb, idx, w, p, g, ss_passes, history_dropout, bf16)
        stats = {k: float(v) for k, v in terms.items()}
        for k in ("traj", "bev"):
            acc.setdefault(k, []).append(stats[k])
        if it % max(1, steps // 5) == 0 or it == steps - 1:
            log(f"planner {it}/{steps} p={p:.2f} lr={lr_t:.2e} loss {loss.item():.3f} {stats}")
        if curve is not None and curve_every > 0 and ((it + 1) % curve_every == 0 or it == steps - 1):
            point = {"step": it + 1, "p": round(p, 4), "lr": lr_t,
                     "train": {k: round(float(np.mean(v)), 5) for k, v in acc.items()}}
            if val is not None:
                point["val"] = eval_losses(planner, val)
            curve.append(point)
            acc = {}
            log(f"planner curve {point}")
        if resume_path is not None and ((it + 1) % save_every == 0 or it == steps - 1):
            save(it + 1)
    planner.eval()
    planner.to("cpu")
    return stats
