"""One configuration of the model and its data layout; the manifest is written from it."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field


ACTION_DECODE_RULES = ("expected", "argmax")

# Ego-state features the planner can be given at its command position (the manifest's
# `ego_state`, fed by the server from the request's newest EgoState): name → (offset, scale) of
# the value fed, (raw − offset) × scale.
EGO_FEATURES = {"speed": (0.0, 0.1)}


def ego_state_manifest(features: tuple[str, ...]) -> dict | None:
    """The manifest's `ego_state` section for these features (None for a model without them)."""
    if not features:
        return None
    return {"input": "ego_state",
            "features": [{"name": f, "offset": EGO_FEATURES[f][0], "scale": EGO_FEATURES[f][1]} for f in features]}


def ego_state_values(features: tuple[str, ...], speed: float) -> list[float]:
    """The values fed for one row: each feature's (raw − offset) × scale, raw from the newest ego
    state (t = 0)."""
    raw = {"speed": float(speed)}
    return [(raw[f] - EGO_FEATURES[f][0]) * EGO_FEATURES[f][1] for f in features]


def other_action_rule(rule: str) -> str:
    """The action rule that is not `rule` (of ACTION_DECODE_RULES)."""
    return next(r for r in ACTION_DECODE_RULES if r != rule)


def manifest_action_rule(manifest: dict) -> str:
    """A manifest's `decoding.action`; manifests written before it existed mean argmax."""
    return manifest.get("decoding", {}).get("action", "argmax")


@dataclass(frozen=True)
class RasterSpec:
    """The semantic BEV raster, in the ego frame at t = 0.

    Pixel (r, c) has its centre at x = (ego_row - r) * mpp, y = (ego_col - c) * mpp:
    row 0 is the far front, column 0 the far left.
    """

    channels: tuple[str, ...] = ("drivable", "lane_centerline", "lane_divider", "vehicles", "ego")
    height: int = 64
    width: int = 32
    meters_per_pixel: float = 2.0
    ego_row: int = 56
    ego_col: int = 16
    orientation: str = "row0_front_col0_left"

    @property
    def num_channels(self) -> int:
        return len(self.channels)

    def to_json(self) -> dict:
        """The raster spec as manifest.json and the scene shards carry it."""
        return {"channels": list(self.channels), "height": self.height, "width": self.width,
                "meters_per_pixel": self.meters_per_pixel, "ego_row": self.ego_row, "ego_col": self.ego_col,
                "orientation": self.orientation, "lane_centre_channel": "lane_centerline"}

    @classmethod
    def from_json(cls, d: dict) -> "RasterSpec":
        return cls(channels=tuple(d["channels"]), height=int(d["height"]), width=int(d["width"]),
                   meters_per_pixel=float(d["meters_per_pixel"]), ego_row=int(d["ego_row"]),
                   ego_col=int(d["ego_col"]), orientation=d["orientation"])


@dataclass(frozen=True)
class ActionSpec:
    """κ–a discretisation (paper Eq. 2–3): piecewise curvature grid, uniform acceleration grid.

    With `centred` (the default) every grid has a bin centred on zero: the curvature centres are
    0, ±fine_step … ±fine_limit, then ±(fine_limit + coarse_step) … ±coarse_limit, with the edges
    halfway between them, and the acceleration range is a whole number of steps around 0
    (−6.25 … 4.25 gives the centres −6.0 … 4.0), so that driving straight at constant speed is
    one token. `centred=False` is the earlier grid, whose edges (not centres) sit on zero; the
    models exported with it (dap-fixture) keep it through their saved configuration."""

    # Curvature (1/m): fine steps around zero, coarse outside.
    kappa_fine_limit: float = 0.02
    kappa_fine_step: float = 0.0025
    kappa_coarse_limit: float = 0.2
    kappa_coarse_step: float = 0.02
    # Acceleration (m/s²): uniform bins of width accel_step on [accel_min, accel_max].
    accel_min: float = -6.25
    accel_max: float = 4.25
    accel_step: float = 0.5
    # ε of Eq. 3 (m/s): the speed floor under which curvature is not amplified.
    eps_speed: float = 0.5
    centred: bool = True

    @classmethod
    def legacy(cls) -> "ActionSpec":
        """The grid without zero-centred bins (edges on zero), as dap-fixture was exported."""
        return cls(accel_min=-6.0, accel_max=4.0, centred=False)

    @classmethod
    def from_manifest(cls, a: dict) -> "ActionSpec":
        """The spec whose grid a manifest's `actions` section describes (default or legacy)."""
        for spec in (cls(), cls.legacy()):
            if (len(spec.kappa_edges()) == len(a["kappa_edges"])
                    and all(math.isclose(x, y, abs_tol=1e-12) for x, y in zip(spec.kappa_edges(), a["kappa_edges"]))
                    and math.isclose(spec.accel_min, a["accel_min"]) and math.isclose(spec.accel_step, a["accel_step"])
                    and len(spec.accel_centers()) == len(a["accel_centers"])):
                return spec
        raise ValueError("manifest actions: the grid is neither the default nor the legacy κ–a grid")

    def kappa_edges(self) -> list[float]:
        n_fine = round(self.kappa_fine_limit / self.kappa_fine_step)
        n_coarse = round((self.kappa_coarse_limit - self.kappa_fine_limit) / self.kappa_coarse_step)
        pos = [i * self.kappa_fine_step for i in range(n_fine + 1)]
        pos += [self.kappa_fine_limit + (i + 1) * self.kappa_coarse_step for i in range(n_coarse)]
        if self.centred:
            # `pos` are the non-negative centres; the edges lie halfway between neighbours.
            pos = [0.5 * (pos[i] + pos[i + 1]) for i in range(len(pos) - 1)] + [pos[-1] + 0.5 * self.kappa_coarse_step]
            return [-p for p in reversed(pos)] + pos
        return [-p for p in reversed(pos[1:])] + pos

    def kappa_centers(self) -> list[float]:
        e = self.kappa_edges()
        c = [0.5 * (e[i] + e[i + 1]) for i in range(len(e) - 1)]
        if self.centred:
            c[len(c) // 2] = 0.0  # exactly zero, not a rounding residue
        return c

    @property
    def accel_bins(self) -> int:
        return round((self.accel_max - self.accel_min) / self.accel_step)

    def accel_centers(self) -> list[float]:
        return [self.accel_min + (i + 0.5) * self.accel_step for i in range(self.accel_bins)]

    @property
    def kappa_bins(self) -> int:
        return len(self.kappa_edges()) - 1

    @property
    def num_actions(self) -> int:
        return self.kappa_bins * self.accel_bins


@dataclass(frozen=True)
class ModelConfig:
    name: str = "dap-small"
    version: str = "0.1.0"
    history_steps: int = 4  # H
    horizon_steps: int = 8  # T
    dt_s: float = 0.5
    raster: RasterSpec = field(default_factory=RasterSpec)
    actions: ActionSpec = field(default_factory=ActionSpec)
    # VQ-VAE
    codebook_size: int = 256  # K
    code_dim: int = 32
    vq_channels: tuple[int, ...] = (32, 64, 64)  # one stride-2 stage each
    # Per-stage (row, column) strides, 1 or 2 each; empty: (2, 2) at every stage. (2, 1) keeps the
    # column resolution at that stage, e.g. ((2, 2), (2, 2), (1, 2)) gives a 16 × 4 latent grid on a
    # 64 × 32 raster (M = 64 tokens of 4 × 8 pixels).
    vq_strides: tuple[tuple[int, int], ...] = ()
    # Extra weight of the vehicles channel's reconstruction loss (multiplies its positive-class
    # weight), and the weight of a soft Dice term on it: small boxes must survive the tokens.
    vq_vehicle_weight: float = 1.0
    vq_vehicle_dice: float = 0.0
    vq_commitment: float = 0.25
    vq_ema_decay: float = 0.99
    # Planner transformer
    n_layers: int = 2
    n_heads: int = 4
    d_model: int = 128
    n_experts: int = 4
    expert_top_k: int = 2
    d_expert: int = 256
    n_commands: int = 4
    # How a greedy plan picks each action token (the manifest's `decoding.action`, which the Rust
    # server follows): "expected", the token of the mean (κ, a) under the step's distribution,
    # or "argmax", its most likely token. The mean is the L2-optimal point estimate of the step;
    # the most likely token of a spread-out distribution is often far from it.
    action_decode: str = "expected"
    # The ego's own state at the command position (EGO_FEATURES names; empty: none, the models
    # before it). Its MLP output is added to the command position's embedding.
    ego_features: tuple[str, ...] = ()

    def stage_strides(self) -> list[tuple[int, int]]:
        """The (row, column) stride of each VQ-VAE encoder stage."""
        return list(self.vq_strides) if self.vq_strides else [(2, 2)] * len(self.vq_channels)

    @property
    def latent_hw(self) -> tuple[int, int]:
        fh = fw = 1
        for sh, sw in self.stage_strides():
            fh, fw = fh * sh, fw * sw
        return self.raster.height // fh, self.raster.width // fw

    @property
    def bev_tokens(self) -> int:  # M
        h, w = self.latent_hw
        return h * w

    @property
    def head_dim(self) -> int:
        return self.d_model // self.n_heads

    def validate(self) -> None:
        st = self.stage_strides()
        if len(st) != len(self.vq_channels) or any(s not in (1, 2) for p in st for s in p):
            raise ValueError(f"vq_strides {self.vq_strides}: one (row, column) pair of 1 or 2 per stage of {self.vq_channels}")
        fh = fw = 1
        for sh, sw in st:
            fh, fw = fh * sh, fw * sw
        if self.raster.height % fh or self.raster.width % fw:
            raise ValueError(f"raster {self.raster.height}x{self.raster.width} not divisible by {fh}x{fw}")
        if self.d_model % self.n_heads:
            raise ValueError("d_model must divide by n_heads")
        if not 1 <= self.expert_top_k <= self.n_experts:
            raise ValueError("expert_top_k must be in 1..n_experts")
        unknown = [f for f in self.ego_features if f not in EGO_FEATURES]
        if unknown:
            raise ValueError(f"ego_features {unknown} unknown, expected some of {sorted(EGO_FEATURES)}")
        if self.action_decode not in ACTION_DECODE_RULES:
            raise ValueError(f"action_decode must be one of {ACTION_DECODE_RULES}, got {self.action_decode!r}")
        if not math.isclose(self.actions.accel_bins * self.actions.accel_step,
                            self.actions.accel_max - self.actions.accel_min):
            raise ValueError("acceleration range must be a whole number of steps")

    def to_dict(self) -> dict:
        return asdict(self)


def paper_scale() -> ModelConfig:
    """The paper's model size (~120M parameters, §1 and §4): a 12-layer, 768-wide planner with
    8 experts (top-2) per layer over a 1024-code BEV codebook (the best ablation setting, C = 1024),
    on the same raster, horizon and action grid as the default configuration."""
    return ModelConfig(name="dap-paper", codebook_size=1024, code_dim=64, vq_channels=(64, 128, 128),
                       n_layers=12, n_heads=12, d_model=768, n_experts=8, expert_top_k=2, d_expert=608)


def planner_parameter_count(cfg: ModelConfig) -> int:
    """Parameters of planner.Planner for `cfg`, counted from the shapes alone (no allocation)."""
    d, L, E, dh = cfg.d_model, cfg.n_layers, cfg.n_experts, cfg.d_expert
    vocab = cfg.n_commands + cfg.codebook_size + cfg.actions.num_actions + 2
    emb = (vocab + cfg.history_steps + cfg.horizon_steps + cfg.bev_tokens + 4) * d  # token, step, slot, type
    attn = (3 * d * d + 3 * d) + (d * d + d)
    moe = d * E + E * ((d * dh + dh) + (dh * d + d))
    block = 2 * (2 * d) + attn + moe  # two LayerNorms
    ego = (len(cfg.ego_features) * d + d + d * d + d) if cfg.ego_features else 0  # two-layer MLP
    return emb + ego + L * block + 2 * d + vocab * d  # final LayerNorm, bias-free shared head



def config_from_manifest(m: dict) -> ModelConfig:
    """The configuration a model directory's manifest.json describes, as far as the planner and
    the decode layout need it (the VQ-VAE's channel widths are not in the manifest: its stage
    count is, through M, and the widths are left 0)."""
    r, d = m["raster"], m["model"]
    h, w, n_tok = r["height"], r["width"], m["bev_tokens_per_step"]
    grid = m.get("bev_grid")  # [rows, columns] of the latent grid; absent: square strides
    strides: tuple = ()
    if grid is not None:
        fh, fw = h // int(grid[0]), w // int(grid[1])
        if int(grid[0]) * int(grid[1]) != n_tok or fh * int(grid[0]) != h or fw * int(grid[1]) != w:
            raise ValueError(f"manifest: bev_grid {grid} does not tile a {h}x{w} raster into {n_tok} tokens")
        nh, nw = fh.bit_length() - 1, fw.bit_length() - 1
        stages = max(nh, nw)
        strides = tuple((2 if i < nh else 1, 2 if i < nw else 1) for i in range(stages))
    else:
        stages = next((n for n in range(8) if (h >> n) * (w >> n) == n_tok and h % (1 << n) == 0 and w % (1 << n) == 0), None)
    if stages is None:
        raise ValueError(f"manifest: no encoder depth gives {n_tok} tokens for a {h}x{w} raster")
    rule = manifest_action_rule(m)
    return ModelConfig(name=m["name"], version=m["version"], history_steps=m["history_steps"],
                       horizon_steps=m["horizon_steps"], dt_s=m["dt_s"],
                       raster=RasterSpec(channels=tuple(r["channels"]), height=h, width=w,
                                         meters_per_pixel=r["meters_per_pixel"], ego_row=r["ego_row"],
                                         ego_col=r["ego_col"], orientation=r.get("orientation", "row0_front_col0_left")),
                       actions=ActionSpec.from_manifest(m["actions"]), codebook_size=m["codebook_size"],
                       n_layers=d["n_layers"], n_heads=d["n_heads"], d_model=d["d_model"], n_experts=d["n_experts"],
                       expert_top_k=d["expert_top_k"], d_expert=d["d_expert"], n_commands=m["vocab"]["command"][1],
                       action_decode=rule, vq_channels=(0,) * stages, vq_strides=strides,
                       ego_features=tuple(f["name"] for f in m.get("ego_state", {}).get("features", [])))
