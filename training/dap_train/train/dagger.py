"""DAgger in highway-env: roll the current planner out in closed loop, label the states it visits
with the IDM/MOBIL expert, and write them as scenes to train on with the logged data.

    python -m dap_train.train.dagger --model MODEL_DIR --out DIR --split train --episodes N \
        [--profile v2] [--families ...] [--every 2] [--round K] [--workers N] [--beta B]

At every `every`-th replan of an episode (the planner drives, `eval.closed_loop.sim`), the world
is copied (the other road users, their states, the road) and the ego in the copy is handed back
to highway-env's IDM/MOBIL expert with its route for the horizon (T steps of dt): the sample's
history is the H frames the planner drove through, its future the expert's continuation from
there, rendered as the data generator renders it (data.episode). A continuation in which the
expert crashes or leaves the lanes is dropped, as the generator drops such samples. Episodes
are seeded from the split's seed range at an offset per round, so rounds do not revisit each
other's episodes or the logged data's.

The planner is the model directory's PyTorch weights (checkpoint.pt), decoded greedily under
its action rule by the reference decoder, and tracked by the closed-loop harness's controller.
With --served it is the served planner instead: dap-server started on the model directory, with
the post-tuning and guards of its configuration (the defaults, and any DAP_SECTION__KEY variables
in the environment), so that the states relabelled are the ones the shipped service drives into,
a car the guards hold at a standstill among them.
Writes DIR/{split}-00000.dapscene … and DIR/{split}.json, the format of data.generate, so that
the pipeline reads them as another split directory. Each finished episode is kept in DIR/parts
first, so that a stopped collection, run again with the same arguments, drives only the episodes
it had not finished.

With --beta B the episodes are driven by DAgger's mixture policy (Ross, Gordon and Bagnell 2011:
π = β·π* + (1 − β)·π̂): at each replan the expert's own plan (the closed-loop harness's
expert-tracked planner) is taken with probability B, the model's otherwise, drawn from a
generator seeded by the episode. A planner that leaves the road within seconds of a curve gives
few states to relabel; the mixture keeps such episodes going through the curve while most of
the plans, and the states they lead to, are still the model's.
"""
from __future__ import annotations

import argparse
import copy
import json
import time
import zlib
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from dap_train.config import ModelConfig
from dap_train.data.episode import LoggedEpisode, log_frame, samples_from_episode
from dap_train.data.generate import SPLIT_SEEDS
from dap_train.data.scenarios import LOG_HZ, SIM_HZ, V2_TRAIN_FAMILIES
from dap_train.data.scene_format import SceneWriter, read_scenes
from dap_train.data.world import extract_lanes
from dap_train.eval.closed_loop.sim import Observation, Plan, Planner, run_episode

# Episode offsets inside a split's seed range: round k uses seeds from base + ROUND_OFFSET·(k+1).
ROUND_OFFSET = 1_000_000


class TorchPlanner(Planner):
    """The model's greedy plan from PyTorch (decode.decode on TorchBackend), as the closed-loop
    harness's planners give it: T poses in the ego frame at the tick."""

    native = False
    needs_raster = True

    def __init__(self, cfg: ModelConfig, vq, planner, label: str = "dap-torch"):
        from dap_train.model.action_tokens import ActionTokenizer
        from dap_train.model.decode import TorchBackend
        from dap_train.model.layout import Layout

        self.cfg, self.vq, self.label = cfg, vq, label
        self.backend = TorchBackend(planner)
        self.layout, self.tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)

    def plan(self, obs: Observation) -> Plan:
        from dap_train.data.geometry import poses_to_frame
        from dap_train.model.decode import Scene, decode, encode_scene_codes

        hist = obs.ego_history
        pose0 = hist[-1, :3]
        poses = poses_to_frame(hist[:, :3], pose0)
        scene = Scene(command=int(obs.command), poses=poses, speeds=hist[:, 3].astype(np.float64),
                      bev=np.stack(obs.bev_history))
        d = decode(self.backend, self.layout, self.tok, [scene], encode_scene_codes(self.vq, [scene]))[0]
        det = self.tok.detokenize(d.action_tokens.tolist(), float(hist[-1, 3]))
        T = len(det)
        return Plan(t=(np.arange(T) + 1) * self.cfg.dt_s,
                    xyyaw=np.array([[p["x"], p["y"], p["yaw"]] for p in det]),
                    speed=np.array([p["speed"] for p in det]))


class ServedPlanner(Planner):
    """The served planner (eval.closed_loop.planners.DapServer) at `server` (HOST:PORT): one
    PlanStream session per episode. Its client connects at the first episode of each process, so
    that the forked workers of `drive_in_workers` each open their own channel."""

    native = False
    needs_raster = True

    def __init__(self, server: str, label: str = "dap-served"):
        self.server, self.label = server, label
        self._client = None
        self.plans = 0

    def _planner(self):
        if self._client is None:
            from dap_train.eval.closed_loop.planners import DapServer

            self._client = DapServer(self.server, label=self.label, connect={"env": False})
        return self._client

    def begin(self, episode_id: str) -> None:
        self._planner().begin(episode_id)

    def plan(self, obs: Observation) -> Plan:
        self.plans += 1
        return self._planner().plan(obs)

    def end(self) -> None:
        if self._client is not None:
            self._client.end()

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None


class MixedPlanner(Planner):
    """DAgger's mixture policy, drawn per replan: the expert's plan with probability `beta`, the
    learner's otherwise. The draws come from a generator seeded by the episode id (and `seed`),
    so an episode is driven the same way again; `counts` says whose plans an episode took."""

    native = False
    needs_raster = True

    def __init__(self, learner: Planner, expert: Planner, beta: float, seed: int = 0):
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta: expected a probability in [0, 1], got {beta}")
        self.learner, self.expert, self.beta, self.seed = learner, expert, float(beta), int(seed)
        self.label = f"{getattr(learner, 'label', 'planner')}+expert@{beta:g}"
        self.rng = np.random.default_rng(seed)
        self.counts: Counter = Counter()
        self._last, self._episode = None, ""

    def begin(self, episode_id: str) -> None:
        self.rng = np.random.default_rng([zlib.crc32(episode_id.encode()), self.seed])
        self.counts = Counter()
        self._last, self._episode = None, episode_id
        self.learner.begin(episode_id)
        self.expert.begin(episode_id)

    def plan(self, obs: Observation) -> Plan:
        who = "expert" if self.rng.random() < self.beta else "learner"
        if who == "expert" and self._last == "learner":
            # An expert that carries state from its previous tick (the tracked expert's lane
            # decision) starts again after the learner's plans, as at the episode's start.
            self.expert.begin(self._episode)
        self.counts[who] += 1
        self._last = who
        return (self.expert if who == "expert" else self.learner).plan(obs)

    def end(self) -> None:
        self.learner.end()
        self.expert.end()

    def close(self) -> None:
        self.learner.close()
        self.expert.close()


class Relabeler:
    """The `on_log` of sim.run_episode: keeps the frames the planner drove through and, at every
    `every`-th replan, the sample whose future is the expert's continuation from that state."""

    def __init__(self, cfg: ModelConfig, family: str, seed: int, split: str, every: int = 2):
        self.cfg, self.family, self.seed, self.split, self.every = cfg, family, seed, split, every
        self.frames: list = []
        self.samples: list = []
        self.ticks = 0
        self.dropped = 0
        self._lanes = None

    def _map(self, world):
        if self._lanes is None:
            lanes = extract_lanes(world.road.network)
            self._lanes = lanes, [ln.centre for ln in lanes], [ln.width for ln in lanes]
        return self._lanes

    def __call__(self, t: float, world, counter: list[int], driving: bool) -> None:
        lanes, centres, widths = self._map(world)
        self.frames.append(log_frame(self.cfg, world.road, world.ego, world.layers, centres, widths, counter, t))
        H = self.cfg.history_steps
        if not driving:
            return
        self.ticks += 1
        if (self.ticks - 1) % self.every or len(self.frames) < H:
            return
        future = self.expert_future(world, counter, t, centres, widths)
        if future is None:
            self.dropped += 1
            return
        ep = LoggedEpisode(self.family, self.seed, lanes, self.frames[-H:] + future,
                           float(world.ego.LENGTH), float(world.ego.WIDTH), {"dagger": True})
        got = samples_from_episode(self.cfg, ep, self.split, stride=H + self.cfg.horizon_steps)
        if got:
            s = got[0]
            s.scene_id = f"{self.family}-{self.split}-dagger-s{self.seed}-t{int(round(t * 10)):04d}"
            self.samples.append(s)
        else:
            self.dropped += 1

    def expert_future(self, world, counter: list[int], t: float, centres, widths) -> list | None:
        """The T frames of the expert's continuation from the current state, on a copy of the
        world; None if the copy cannot be made or the expert leaves the lanes or crashes."""
        env = world.episode.env
        i = world.road.vehicles.index(world.ego)
        env2 = copy.deepcopy(env)
        road2 = env2.road
        ego2 = road2.vehicles[i]
        ego2.__dict__.pop("act", None)  # the planner's controller → highway-env's IDM/MOBIL again
        per_log = SIM_HZ // LOG_HZ
        dt = 1.0 / SIM_HZ
        out = []
        for k in range(1, self.cfg.horizon_steps * per_log + 1):
            road2.act()
            road2.step(dt)
            if k % per_log == 0:
                f = log_frame(self.cfg, road2, ego2, world.layers, centres, widths, counter, t + k * dt)
                if not f.ok:
                    return None
                out.append(f)
        env2.close()
        return out


def collect(cfg: ModelConfig, planner: Planner, jobs: list[tuple[str, int]], split: str, every: int = 2,
            profile: str = "v2", log=print, max_seconds: float | None = None,
            parts: Path | None = None) -> tuple[list, dict]:
    """Runs `jobs` (family, seed) with `planner` driving; returns the relabelled samples and
    per-episode statistics. With `parts` (a folder), each finished episode's samples and
    statistics are kept there (`<family>-<seed>.dapscene`, then `.json`), and an episode found
    there is read back instead of driven again: a stopped collection continues where it stopped."""
    samples, stats = [], []
    for fam, seed in jobs:
        name = f"{fam}-{seed}"
        done = None if parts is None else parts / f"{name}.json"
        if done is not None and done.exists():
            st = json.loads(done.read_text())
            got = list(read_scenes(parts / f"{name}.dapscene")) if st["samples"] else []
            if len(got) != st["samples"]:
                raise SystemExit(f"{parts / (name + '.dapscene')}: {len(got)} scenes, its {done.name} says {st['samples']}")
            samples += got
            stats.append(st)
            log(f"dagger {fam} {seed}: {len(got)} samples from {parts}")
            continue
        rl = Relabeler(cfg, fam, seed, split, every)
        rec = run_episode(planner, fam, seed, cfg.raster, cfg.history_steps, max_seconds=max_seconds, profile=profile,
                          on_log=rl)
        samples += rl.samples
        # No expert reference run beside the rollouts: an episode's PDMS (its progress term) is
        # mostly undefined, kept as null rather than as JSON's non-standard NaN.
        st = {"family": fam, "seed": seed, "end": rec["end"], "samples": len(rl.samples),
              "dropped": rl.dropped, "pdms": rec["pdms"] if np.isfinite(rec["pdms"]) else None,
              "wall_s": rec["wall_s"]}
        if isinstance(planner, MixedPlanner):
            st["expert_plans"], st["learner_plans"] = planner.counts["expert"], planner.counts["learner"]
        stats.append(st)
        if done is not None:
            if rl.samples:
                tmp = parts / f"{name}.dapscene.tmp"
                with SceneWriter(tmp) as w:
                    for s in rl.samples:
                        w.write(s)
                tmp.replace(parts / f"{name}.dapscene")
            done.with_suffix(".json.tmp").write_text(json.dumps(st) + "\n")
            done.with_suffix(".json.tmp").replace(done)
        log(f"dagger {fam} {seed}: {rec['end']}, {len(rl.samples)} samples ({rl.dropped} dropped)"
            + (f", PDMS {st['pdms']:.3f}" if st["pdms"] is not None else "")
            + (f", {st['expert_plans']} of {st['expert_plans'] + st['learner_plans']} plans the expert's"
               if "expert_plans" in st else ""))
    return samples, {"episodes": stats}


def drive_in_workers(cfg: ModelConfig, planner: Planner, jobs: list[tuple[str, int]], split: str, every: int,
                     profile: str, parts: Path, workers: int, max_seconds: float | None = None) -> None:
    """Drives `jobs` in `workers` forked processes (every workers-th job each, one torch thread
    each), each keeping its finished episodes in `parts`; the caller then reads them all back
    with `collect` in job order, so the result does not depend on the number of workers. A
    worker that fails fails the collection, naming the worker and its exit code."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_worker, args=(cfg, planner, jobs[w::workers], split, every, profile, parts, max_seconds),
                         name=f"dagger-worker-{w}") for w in range(workers)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    bad = [f"{p.name} exited with {p.exitcode}" for p in procs if p.exitcode != 0]
    if bad:
        raise SystemExit("dagger: " + "; ".join(bad) + f" (finished episodes are kept in {parts})")


def _worker(cfg, planner, jobs, split, every, profile, parts, max_seconds) -> None:
    torch.set_num_threads(1)
    collect(cfg, planner, jobs, split, every, profile, max_seconds=max_seconds, parts=parts)


def parts_folder(out: Path, model: Path, split: str, profile: str, every: int, beta: float = 0.0,
                 served: dict | None = None) -> Path:
    """OUT/parts, the episodes of one collection: refused when it holds another model's or
    other settings' episodes (its key.json: the checkpoint's sha256, split, profile, every and,
    when the mixture drives, beta; when the served planner drives, `served`: the server's
    configuration overrides)."""
    import hashlib

    key = {"checkpoint_sha256": hashlib.sha256((model / "checkpoint.pt").read_bytes()).hexdigest(), "split": split,
           "profile": profile, "every": every}
    if beta:
        key["beta"] = beta
    if served is not None:
        key["served"] = served
    parts = out / "parts"
    kf = parts / "key.json"
    if kf.exists() and json.loads(kf.read_text()) != key:
        raise SystemExit(f"{parts}: holds the episodes of another model or other settings ({kf}); "
                         f"choose another --out or remove {parts}")
    parts.mkdir(parents=True, exist_ok=True)
    kf.write_text(json.dumps(key, indent=1) + "\n")
    return parts


def round_jobs(split: str, families, episodes: int, round_index: int) -> list[tuple[str, int]]:
    base = SPLIT_SEEDS[split] + ROUND_OFFSET * (round_index + 1)
    return [(families[e % len(families)], base + e) for e in range(episodes)]


def write_split(out: Path, split: str, samples: list, summary: dict, shard_size: int = 2000) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob(f"{split}-*.dapscene"):
        old.unlink()
    shards = []
    for i in range(0, max(len(samples), 1), shard_size):
        path = out / f"{split}-{len(shards):05d}.dapscene"
        with SceneWriter(path) as w:
            for s in samples[i:i + shard_size]:
                w.write(s)
        shards.append(path.name)
    (out / f"{split}.json").write_text(json.dumps({**summary, "split": split, "samples": len(samples),
                                                   "shards": shards}, indent=1) + "\n")


def main(argv: list[str] | None = None) -> None:
    from dap_train.train.run_files import load_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, required=True, help="a pipeline output folder (checkpoint.pt)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--split", default="train", choices=sorted(SPLIT_SEEDS))
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--families", default=",".join(V2_TRAIN_FAMILIES))
    ap.add_argument("--profile", default="v2")
    ap.add_argument("--every", type=int, default=2, help="relabel every N-th replan (2 Hz ticks)")
    ap.add_argument("--round", type=int, default=0, help="the DAgger round (its seeds)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--workers", type=int, default=1,
                    help="episodes driven in N processes at once (one thread each); they meet in DIR/parts")
    ap.add_argument("--beta", type=float, default=0.0,
                    help="the mixture policy: the expert's plan is driven at a replan with this probability")
    ap.add_argument("--served", action="store_true",
                    help="drive the served planner: dap-server on --model (a model directory with manifest.json), "
                         "with its configured post-tuning and guards, instead of the PyTorch reference decode")
    a = ap.parse_args(argv)
    if not 0.0 <= a.beta <= 1.0:
        raise SystemExit(f"--beta: expected a probability in [0, 1], got {a.beta}")
    for flag, v in (("--workers", a.workers), ("--episodes", a.episodes), ("--every", a.every)):
        if v < 1:
            raise SystemExit(f"{flag}: expected a count of at least 1, got {v}")
    if a.threads:
        torch.set_num_threads(a.threads)
    cfg, vq, pl = load_model(a.model)
    fams = [f for f in a.families.split(",") if f]
    t0 = time.time()
    jobs = round_jobs(a.split, fams, a.episodes, a.round)
    from dap_train.eval.closed_loop.planners import config_overrides

    served = config_overrides() if a.served else None
    parts = parts_folder(a.out, a.model, a.split, a.profile, a.every, a.beta, served)
    proc = None
    if a.served:
        from dap_train.eval.closed_loop.planners import start_server

        if not (a.model / "manifest.json").exists():
            raise SystemExit(f"--served: {a.model} has no manifest.json (dap-server serves an exported model directory)")
        proc, addr = start_server(str(a.model))
        planner: Planner = ServedPlanner(addr)
    else:
        planner = TorchPlanner(cfg, vq, pl)
    if a.beta:
        from dap_train.eval.closed_loop.planners import TrackedExpert

        planner = MixedPlanner(planner, TrackedExpert(cfg.horizon_steps, cfg.dt_s), a.beta, seed=a.round)
    try:
        if a.workers > 1:
            drive_in_workers(cfg, planner, jobs, a.split, a.every, a.profile, parts, a.workers)
        samples, stats = collect(cfg, planner, jobs, a.split, a.every, a.profile, parts=parts)
    finally:
        planner.close()
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=60)
    pdms = [e["pdms"] for e in stats["episodes"] if e["pdms"] is not None and np.isfinite(e["pdms"])]
    ends = dict(Counter(e["end"] for e in stats["episodes"]))
    summary = {"dagger_round": a.round, "model": str(a.model), "profile": a.profile, "families_requested": fams,
               "every": a.every, "elapsed_s": round(time.time() - t0, 1),
               **({"served": served} if served is not None else {}),
               "episodes_wall_s": round(sum(e["wall_s"] for e in stats["episodes"]), 1),
               "mean_pdms": round(float(np.mean(pdms)), 4) if pdms else None, "ends": ends, **stats}
    if a.beta:
        ex = sum(e.get("expert_plans", 0) for e in stats["episodes"])
        summary["beta"] = a.beta
        summary["expert_plan_share"] = round(ex / max(ex + sum(e.get("learner_plans", 0) for e in stats["episodes"]), 1), 4)
    write_split(a.out, a.split, samples, summary)
    print(f"{len(samples)} relabelled {a.split} scenes from {a.episodes} episodes "
          f"({', '.join(f'{k} {v}' for k, v in sorted(ends.items()))}; {summary['episodes_wall_s']} s of rollouts) "
          f"→ {a.out}")


if __name__ == "__main__":
    main()
