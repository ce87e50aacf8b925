"""Writes the small committed shard the Rust tests read (tests/fixtures/scenes/sample.dapscene):
two scenes from each family, from the test split's first episodes, with a turn at the junctions.

    python -m dap_train.data.fixture_shard --out ../tests/fixtures/scenes/sample.dapscene
"""
from __future__ import annotations

import argparse
from pathlib import Path

from dap_train.config import ModelConfig
from dap_train.data.episode import generate_episode
from dap_train.data.generate import episode_plan
from dap_train.data.scenarios import FAMILIES
from dap_train.data.scene_format import SceneWriter


def pick(split: str = "test", per_family: int = 2) -> list:
    cfg = ModelConfig()
    out = []
    for e, fam in enumerate(FAMILIES):
        # The family's first episode, or the first of its next few that has a turn.
        for k in range(5):
            family, seed = episode_plan(split, e + k * len(FAMILIES))
            assert family == fam
            ss = generate_episode(cfg, family, seed, split)
            turns = [s for s in ss if s.command != 2]
            if turns or family in ("highway", "merge"):
                break
        chosen = ([turns[len(turns) // 2]] if turns else []) + [ss[len(ss) // 3], ss[(2 * len(ss)) // 3]]
        seen, uniq = set(), []
        for s in chosen:
            if s.scene_id not in seen:
                seen.add(s.scene_id)
                uniq.append(s)
        out += uniq[:per_family]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with SceneWriter(a.out) as w:
        for s in pick():
            w.write(s)
            print(f"{s.scene_id}: command {s.command}, {len(s.agent_ids)} agents, {len(s.lanes)} lanes")
    print(f"{a.out}: {w.count} scenes, {a.out.stat().st_size} bytes")


if __name__ == "__main__":
    main()
