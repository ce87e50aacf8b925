"""The whole comparison in one command: the expert (EP's reference), constant velocity, and per
model directory DAP with post-tuning, without it, and (with --num-samples K) with K sampled
candidates ranked by the server; then the markdown table of docs/CLOSED_LOOP.md.

    python -m dap_train.eval.closed_loop.compare --model dap-fixture=../models/dap-fixture \
        --model dap-small=../models/dap-small --episodes 8 --out ../out/closed-loop

Each model gets a dap-server of its own (started from <repo>/target/release/dap-server, or
--server-bin) for its rows; all rows run on the same seeds.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from dap_train.eval.closed_loop import harness, table


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m dap_train.eval.closed_loop.compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", action="append", default=[], metavar="LABEL=DIR",
                   help="a model directory and its row label (repeatable)")
    p.add_argument("--episodes", type=int, default=8, help="episodes per family")
    p.add_argument("--max-seconds", type=float, default=harness.DEFAULT_MAX_SECONDS)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--families")
    p.add_argument("--num-samples", type=int, default=0, help="also a sampled row per model with K candidates")
    p.add_argument("--temperature", type=float, default=1.0, help="temperature of the sampled rows")
    p.add_argument("--no-ablation", action="store_true", help="skip the no-post-tuning rows")
    p.add_argument("--server-bin")
    p.add_argument("--out", default="../out/closed-loop")
    a = p.parse_args(argv)

    common = ["--episodes", str(a.episodes), "--max-seconds", str(a.max_seconds), "--workers", str(a.workers),
              "--out", a.out, "--quiet"] + (["--families", a.families] if a.families else [])
    if a.server_bin:
        common += ["--server-bin", a.server_bin]
    runs = [["--planner", "expert"], ["--planner", "cv"]]
    for m in a.model:
        label, _, d = m.partition("=")
        if not d:
            raise SystemExit(f"--model {m!r}: expected LABEL=DIR")
        base = ["--planner", "dap", "--model-dir", d]
        runs.append(base + ["--label", label])
        if not a.no_ablation:
            runs.append(base + ["--label", f"{label}-no-post-tuning", "--skip-post-tuning"])
        if a.num_samples > 1:
            runs.append(base + ["--label", f"{label}-k{a.num_samples}-t{a.temperature:g}",
                                "--num-samples", str(a.num_samples), "--temperature", str(a.temperature)])
    labels = []
    for r in runs:
        args = harness.parser().parse_args(r + common)
        s = harness.run(args)
        labels.append(s["label"])
        o = s["overall"]
        print(f"{s['label']}: PDMS {o['pdms']:.3f} over {o['episodes']} episodes ({s['wall_s']} s)", flush=True)
    runs_by_label = {lb: table.load(Path(a.out) / lb) for lb in labels}
    md = table.table(runs_by_label)
    (Path(a.out) / "table.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
