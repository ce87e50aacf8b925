"""Writes MODEL_CARD.md of a pipeline-trained model from what the run recorded.

    python -m dap_train.export.model_card models/dap-small [--latency bench.json]
        [--data-info DATA/train.json] [--notes notes.md] [--served report.json]

Every figure in the card comes from a file: OUT/training.json (the pipeline's record: data,
steps, wall times, VQ-VAE statistics, open-loop metrics of every variant and of constant
velocity), OUT/manifest.json (architecture, parameters, FLOPs), the `dap-cli bench --json`
summary of the Rust server on this model (--latency), the `dap-cli score` report of the served,
post-tuned plans on the same scenes (--served), the committed closed-loop records in
OUT/closed_loop/ (dap_train.eval.closed_loop.card makes that section from them) and hand-written
notes (--notes: known limits and deviations), included verbatim.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

LABELS = {"constant_velocity": "constant velocity", "lane_constant_velocity": "constant speed along the lane",
          "traj_only": "DAP traj-only (no BEV loss)",
          "bc": "DAP BC (Stage I)", "sac_bc": "DAP SAC-BC (Stage II)",
          "served": "the model as served (`dap-server`, post-tuned)"}
RULE_TEXT = {"expected": "the `expected` rule, each action token the token of the mean (κ, a) under its step's "
                         "distribution",
             "argmax": "the `argmax` rule, each action token the most likely one"}
COLUMNS = [("l2_1s", "L2@1s"), ("l2_2s", "L2@2s"), ("l2_3s", "L2@3s"), ("l2_4s", "L2@4s"),
           ("l2_avg_1s", "avg@1s"), ("l2_avg_2s", "avg@2s"), ("l2_avg_3s", "avg@3s"), ("l2_avg_4s", "avg@4s"),
           ("ade", "ADE"), ("fde", "FDE")]


CLOSED_LOOP_INTRO = ("Reproduce with {how} (highway-env at 10 Hz, a replan every 0.5 s over "
                     "`PlanStream`, the tracker that the section names between replans, every row on the same "
                     "seeds; definitions, and where they depart from NAVSIM's, in `docs/CLOSED_LOOP.md`). Every "
                     "DAP row decodes with its manifest's action rule. The section below is made from the "
                     "per-episode records in `closed_loop/` by `python -m dap_train.eval.closed_loop.card`.")


# render()'s optional input files, in the order of its parameters; each is the command line's --flag.
INPUTS = ("latency", "data_info", "notes", "served")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _f(v, pct: bool = False) -> str:
    if v is None:
        return "–"
    return f"{100 * v:.1f}%" if pct else f"{v:.2f}"


def metrics_table(ol: dict, order: list[str]) -> str:
    head = ["planner"] + [c for _, c in COLUMNS] + ["collision", "off-road", "BEV token acc."]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in order:
        m = ol.get(name)
        if m is None:
            continue
        cells = [LABELS.get(name, name)] + [_f(m.get(k)) for k, _ in COLUMNS]
        bev = _f(m.get("bev_token_acc"), True)
        if m.get("bev_token_acc_copy_last") is not None:
            bev += f" (copy-last {_f(m['bev_token_acc_copy_last'], True)})"
        cells += [_f(m.get("collision_rate"), True), _f(m.get("offroad_rate"), True), bev]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


SHORT = {"constant_velocity": "constant velocity", "lane_constant_velocity": "lane constant speed", "traj_only": "traj-only", "bc": "BC", "sac_bc": "SAC-BC"}


def _interval(d: dict, scale: float) -> str:
    if d.get("diff") is None:
        return "–"
    lo, hi = d["ci95"]
    return f"{scale * d['diff']:+.2f} [{scale * lo:+.2f}, {scale * hi:+.2f}]"


def paired_table(paired: dict) -> str:
    """One row per pair: b − a in L2 at 4 s, collision and off-road rate, with the 95% interval
    over episodes and the discordant scenes."""
    if not paired:
        return ""
    head = ["b − a", "L2@4s (m)", "collision (points)", "scenes colliding: a only / b only",
            "off-road (points)", "episodes"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in paired.values():
        c = p["collision"]
        rows.append("| " + " | ".join([
            f"{SHORT.get(p['b'], p['b'])} − {SHORT.get(p['a'], p['a'])}", _interval(p["l2_4s"], 1.0),
            _interval(c, 100.0), f"{c.get('only_a', '–')} / {c.get('only_b', '–')}",
            _interval(p["offroad"], 100.0), str(p["l2_4s"]["groups"])]) + " |")
    return "\n".join(rows)


def served_metrics(report: Path, card: dict) -> dict:
    """The overall row of a `dap-cli score` report (its report.json) in the pipeline's metric names,
    checked against the card: the same number of scenes, scored under the card's action rule."""
    try:
        r = json.loads(report.read_text())
        overall, scored, failed, decode = r["overall"], int(r["scored"]), int(r["failed"]), str(r["action_decode"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"{report}: not a readable dap-cli score report ({type(e).__name__}: {e})") from e
    if scored + failed != card["eval_scenes"]:
        raise SystemExit(f"{report}: {scored + failed} scenes scored, but the card's metrics are on "
                         f"{card['eval_scenes']} `{card['eval_split']}` scenes; score the same scenes")
    rule = card.get("action_decode", "argmax")
    if decode != "ACTION_DECODE_MODEL_DEFAULT" and rule.upper() not in decode:
        raise SystemExit(f"{report}: scored with {decode}, but the card's rows use the `{rule}` rule")
    m = {k: overall.get(k) for k, _ in COLUMNS}
    m.update({"collision_rate": overall.get("collision_rate"), "offroad_rate": overall.get("off_road_rate"),
              "scored": scored, "failed": failed})
    if m["l2_4s"] is None:
        raise SystemExit(f"{report}: its overall row has no l2_4s")
    return m


def _gain_text(name: str, l2: float, cv4: float) -> str:
    gain = 1 - l2 / cv4 if cv4 else float("nan")
    return (f"{name} {l2:.2f} m against {cv4:.2f} m for constant velocity, a {abs(100 * gain):.1f}% "
            f"{'reduction' if gain >= 0 else 'increase'} (the target is a 30% reduction: "
            f"{'met' if gain >= 0.30 else 'not met'})")


def family_table(ol: dict, order: list[str], counts: bool = True) -> str:
    fams = sorted({f for n in order for f in ol.get(n, {}).get("by_family", {})})
    if not fams:
        return ""
    head = ["planner"] + [f"{f} L2@4s" for f in fams] + [f"{f} collision" for f in fams]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in order:
        bf = ol.get(name, {}).get("by_family")
        if not bf:
            continue
        cells = [LABELS.get(name, name)] + [_f(bf.get(f, {}).get("l2_4s")) for f in fams]
        cells += [_f(bf.get(f, {}).get("collision_rate"), True) for f in fams]
        rows.append("| " + " | ".join(cells) + " |")
    per = ", ".join(f"{f} {ol[order[0]]['by_family'][f]['scenes']}" for f in fams
                    if f in ol.get(order[0], {}).get("by_family", {}))
    return "\n".join(rows) + (f"\n\nScenes per family: {per}." if counts and per else "")


def _device_words(device: str) -> str:
    """Where the run trained, for the card: the CPU, or Stage I on the named GPU device."""
    return "CPU" if device == "cpu" else f"CPU; Stage I on {device}"


def _ss_text(warmup: float, full: float = 1.0) -> str:
    ramp = "rising linearly from 0 to 1" if not warmup else \
        f"0 for the first {100 * warmup:.0f}% of the steps, then rising linearly to 1"
    if full >= 1.0:
        return ramp
    return f"{ramp} at {100 * full:.0f}% of the steps and staying at 1 for the last {100 * (1 - full):.0f}%"


def _sac_overrides(card: dict) -> dict:
    """The Stage-II settings of the run that differ from sac_bc.SACBCConfig's defaults."""
    from dap_train.train.sac_bc import SACBCConfig

    default = asdict(SACBCConfig())
    return {k: v for k, v in (card.get("sac_bc_config") or {}).items() if k in default and default[k] != v}


def _sac_text(card: dict) -> str:
    over = _sac_overrides(card)
    if not over:
        return ""
    return " (Stage-II settings changed from `SACBCConfig`'s defaults: " + ", ".join(f"{k} {v}" for k, v in over.items()) + ")"


def _pretrain_text(card: dict) -> str:
    c = card.get("sac_bc_config") or {}
    cf = (f", with the critics also regressed towards the counterfactual returns of {c['counterfactual_actions']} "
          f"candidate actions per state (`dap_train/train/counterfactual.py`, weight {c.get('lambda_cf', 1.0):g})"
          if c.get("counterfactual_actions") else "")
    if not c.get("critic_pretrain_steps"):
        return cf
    return (f", after {c['critic_pretrain_steps']:,} critic-only updates on the Stage-I planner's cached features of "
            f"up to {c.get('critic_pretrain_rows', 0):,} sequences{cf}")


def _warmup_text(critic_warmup) -> str:
    if not critic_warmup:
        return ""
    return f" (its first {100 * critic_warmup:.0f}% train the critics and the BC term with the actor term off)"


def curves_section(card: dict, out: Path) -> list[str]:
    """The learning curves of the record (train and val losses every N Stage-I steps): a plot,
    out/learning_curves.png, and the table of its points."""
    curves = {v: c for v, c in (card.get("curves") or {}).items() if c}
    if not curves:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for v, pts in curves.items():
        steps = [p["step"] for p in pts]
        for ax, key in zip(axes, ("traj", "bev")):
            ax.plot(steps, [p["train"][key] for p in pts], label=f"{v} train")
            if all("val" in p for p in pts):
                ax.plot(steps, [p["val"][key] for p in pts], "--", label=f"{v} val (teacher-forced)")
    for ax, name in zip(axes, ("action cross-entropy", "BEV cross-entropy")):
        ax.set_xlabel("Stage-I step")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "learning_curves.png", dpi=110)
    plt.close(fig)
    lines = ["### Learning curves", "",
             f"Every {card.get('curve_every')} Stage-I steps: the mean training losses since the last point (under "
             "that point's scheduled sampling) and the teacher-forced losses on 512 val scenes "
             "(`train.bc.eval_losses`). The plot is `learning_curves.png`.", "",
             "![Learning curves](learning_curves.png)", "",
             "| variant | step | p | train action CE | train BEV CE | val action CE | val BEV CE |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for v, pts in curves.items():
        for p in pts:
            val = p.get("val", {})
            lines.append(f"| {v} | {p['step']} | {p['p']:.2f} | {p['train']['traj']:.3f} | {p['train']['bev']:.3f} | "
                         f"{_f(val.get('traj'))} | {_f(val.get('bev'))} |")
    return lines + [""]


def render(out: Path, latency: Path | None = None, data_info: Path | None = None, notes: Path | None = None,
           served: Path | None = None) -> str:
    from dap_train.eval.open_loop.metrics import BASELINES

    card = json.loads((out / "training.json").read_text())
    man = json.loads((out / "manifest.json").read_text())
    m = man["model"]
    ol = card["open_loop"]
    # Records written before the lane baseline existed have constant velocity only.
    order = [v for v in (*BASELINES, "traj_only", "bc", "sac_bc") if v in ol]
    shipped = card.get("shipped", "sac_bc")
    # A record without the key predates the rule: its rows are argmax decodes.
    rule = card.get("action_decode", "argmax")
    cv4, dap4 = ol["constant_velocity"]["l2_4s"], ol[shipped]["l2_4s"]
    wall = card.get("wall_s", {})
    lines = [f"# {man['name']} {man['version']}", ""]
    lines += [f"DAP planner ({LABELS.get(shipped, shipped)}), trained by `dap_train.train.pipeline` on highway-env scenes. "
              f"{m['parameters']:,} parameters: {m['n_layers']} layers, d_model {m['d_model']}, {m['n_heads']} heads, "
              f"{m['n_experts']} experts (top-{m['expert_top_k']}) of width {m['d_expert']}; VQ-VAE codebook "
              f"K = {man['codebook_size']}, M = {man['bev_tokens_per_step']} BEV tokens per step; "
              f"H = {man['history_steps']} history frames, T = {man['horizon_steps']} steps of {man['dt_s']} s; "
              f"{man['vocab']['action'][1]} κ–a action tokens ({len(man['actions']['kappa_centers'])} curvature × "
              f"{len(man['actions']['accel_centers'])} acceleration bins). "
              f"{m['flops_per_plan'] / 1e9:.2f} GFLOP per greedy plan (active experts).", ""]
    lines += ["## Data", ""]
    d = f"{card['train_scenes']:,} training scenes from `{card['data']}`; metrics on {card['eval_scenes']:,} " \
        f"scenes of the `{card['eval_split']}` split (held out by seed)."
    if data_info:
        info = json.loads(data_info.read_text())
        fam = info.get("families") or info.get("by_family")
        if fam:
            d += " Train scenes per family: " + ", ".join(f"{k} {v:,}" for k, v in fam.items()) + "."
    lines += [d + " The generator, the scenario families and the splits are described in `docs/DATA.md`.", ""]
    lines += ["## Training", ""]
    from dap_train.train.pipeline import PRESETS, default_ship

    variants = card.get("variants", ["bc", "sac_bc"])
    cmd = (f"$DAP_VENV/bin/python -m dap_train.train.pipeline --data {card['data']} --out ../models/{man['name']} "
           f"--preset {card['preset']} --variants {','.join(variants)}"
           # Under --init-from the VQ-VAE is kept, and --vq-steps would say a training it did not have.
           + "".join(f" --{k.replace('_', '-')} {card[k]}" for k in ("vq_steps", "bc_steps", "sac_steps", "batch")
                     if (k != "sac_steps" or "sac_bc" in variants) and (k != "vq_steps" or not card.get("init_from")))
           + (f" --eval-scenes {card['eval_scenes']}"
              if card['preset'] in PRESETS and card["eval_scenes"] != PRESETS[card["preset"]].eval_scenes else "")
           # A record without the key predates the option: that run trained in float32.
           + f" --ss-warmup {card.get('ss_warmup', 0.0)} --ss-full {card.get('ss_full', 1.0)}"
           + (f" --bc-lr {card['bc_lr']}" if card['preset'] in PRESETS and "bc_lr" in card
              and card["bc_lr"] != PRESETS[card["preset"]].bc_lr else "")
           + (f" --bc-tail-steps {card['bc_tail_steps']} --bc-tail-lr {card['bc_tail_lr']}"
              if card.get("bc_tail_steps") else "")
           + (" --bf16" if card.get("bf16") else " --no-bf16")
           + (f" --ss-passes {card['ss_passes']}" if card.get("ss_passes", 1) != 1 else "")
           + (f" --history-dropout {card['history_dropout']}" if card.get("history_dropout") else "")
           + (f" --device {card['device']}" if card.get("device", "cpu") != "cpu" else "")
           + (f" --curve-every {card['curve_every']}" if card.get("curve_every") else "")
           + "".join(f" --extra-data {e}" for e in card.get("extra_data", []))
           + (f" --init-from {card['init_from']}" if card.get("init_from") else "")
           + (f" --init-variant {card['init_variant']}" if card.get("init_variant") else "")
           + "".join(f" --sac {k}={v}" for k, v in _sac_overrides(card).items())
           + (f" --ship {shipped}" if shipped != default_ship(variants) else "")
           + f" --threads {card.get('threads', 2)}")
    lines += ["```sh", "cd training", cmd, "```", ""]
    if card.get("stage1_from"):
        lines += [f"This model's VQ-VAE and Stage-I planners come from an earlier run of that command with the "
                  f"same code, data and seed (`{card['stage1_from']}`, "
                  f"{(card.get('stage1_elapsed_s') or 0) / 60:.1f} min in all); "
                  + ("the Stage-I tail (`--bc-tail-steps`), " if card.get("bc_tail_steps") else "")
                  + "Stage II, the evaluation and the "
                  "export were run again on them with `--stage1-from` (`dap_train.train.pipeline`)"
                  + (f", Stage II on the first {card['stage2_train_scenes']:,} of the train scenes (`--max-train`)"
                     if card.get("stage2_train_scenes", card["train_scenes"]) != card["train_scenes"] else "")
                  + (". The one command above trains Stage I from the `--init-from` weights, then Stage II."
                     if card.get("init_from") else ". The one command above trains every stage from scratch."), ""]
    vq_text = (f"VQ-VAE and Stage-I starting weights from `--init-from {card['init_from']}` (the VQ-VAE not "
               f"trained again)" if card.get("init_from") else f"VQ-VAE {card['vq_steps']} steps")
    lines += [f"{vq_text}; each Stage-I variant {card['bc_steps']} steps of batch "
              f"{card['batch']} (AdamW, peak lr {card.get('bc_lr', 1e-3)}, cosine decay, weight decay 1e-4, gradient "
              f"clip 1.0, scheduled sampling p {_ss_text(card.get('ss_warmup', 0.0), card.get('ss_full', 1.0))}, MoE balance loss"
              + (f"; then {card['bc_tail_steps']} more steps at p = 1 with a constant lr {card['bc_tail_lr']}"
                 if card.get("bc_tail_steps") else "")
              + f"{', bfloat16 autocast' if card.get('bf16') else ''})"
              + (f"; SAC-BC {card['sac_steps']} steps on the BC planner{_pretrain_text(card)}"
                 f"{_warmup_text(card.get('critic_warmup'))}{_sac_text(card)}" if "sac_bc" in variants else
                 "; no Stage II")
              + ". The future "
              f"action targets are fitted in closed loop to the logged poses (`docs/DATA.md`, \"Action tokens of a "
              f"sample\"). Seed {card['seed']}, {card.get('threads', '?')} torch threads "
              f"({_device_words(card.get('device', 'cpu'))}).", ""]
    if wall:
        lines += ["Wall time: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in wall.items())
                  + f"; total {card['elapsed_s'] / 60:.1f} min"
                  + (f" (the stages' sum, over the runs that continued from the stage cache with `--resume`; the "
                     f"last run took {card['last_run_s'] / 60:.1f} min)" if "last_run_s" in card else "") + ".", ""]
    vq = card["vqvae"]
    lines += [f"VQ-VAE on {vq.get('frames', '?'):,} frames: perplexity {vq['perplexity']:.1f}, "
              f"{vq['dead_codes']} dead codes of {man['codebook_size']}; reconstruction IoU "
              + ", ".join(f"{k} {v:.2f}" for k, v in vq["iou"].items()) + ".", ""]
    if vq.get("val_iou"):
        vf = vq.get("val_vehicles_found") or {}
        lines += [f"On 2,000 val frames: reconstruction IoU " + ", ".join(f"{k} {v:.2f}" for k, v in vq["val_iou"].items())
                  + f"; of the {vf.get('vehicles', 0):,} other vehicles within {vf.get('vehicles_within_m', 40):.0f} m "
                  f"of the ego, the reconstruction finds {_f(vf.get('share_found'), True)} (at least half of each "
                  f"vehicle's pixels), and {_f(vf.get('precision'), True)} of the vehicles it draws there lie on one "
                  "(`train.bc.vehicles_found`).", ""]
    lines += curves_section(card, out)
    lines += ["## Open-loop metrics", ""]
    lines += [f"`{card['eval_split']}` split, {card['eval_scenes']:,} scenes; metres for L2/ADE/FDE (`L2@h` at the "
              "step, `avg@h` the ST-P3 mean up to h); the definitions are in `dap_train/eval/open_loop/metrics.py`. "
              "Planner rows are the greedy decode in PyTorch, before post-tuning, under "
              + RULE_TEXT[rule] + "; it is the manifest's `decoding.action`, which the server follows.", ""]
    if card.get("reshipped"):
        r = card["reshipped"]
        lines += [f"The run shipped {LABELS.get(r['from'], r['from'])} at first; `--rescore --ship {r['to']}` made "
                  f"{LABELS.get(r['to'], r['to'])} the model (the same weights, exported again), and "
                  f"{LABELS.get(r['from'], r['from'])} is in `ablations/{r['from']}/`.", ""]
    if card.get("rescored"):
        lines += [f"These rows were scored again on the same weights with `python -m dap_train.train.pipeline --data "
                  f"{card['data']} --out ../models/{man['name']} --rescore --eval-scenes {card['eval_scenes']}` "
                  f"({card['rescored']['wall_s'] / 60:.1f} min).", ""]
    if card.get("scores_reused"):
        r = card["scores_reused"]
        lines += ["The " + ", ".join(LABELS.get(v, v) for v in r["variants"]) + " rows are those of the earlier "
                  f"record (`{r['from']}/training.json`), the same weights scored on the same scenes"
                  + "".join(f"; {LABELS.get(v, v)} was decoded again under the model's rule, for its paired "
                            "comparisons" for v in r.get("decoded_again", []))
                  + ".", ""]
    sm = served_metrics(served, card) if served else None
    lines += [metrics_table({**ol, "served": sm} if sm else ol, order + (["served"] if sm else [])), ""]
    if sm:
        lines += [f"The last row is what a client gets: the exported graphs in the Rust server, each plan post-tuned "
                  f"(Frenet least squares), scored by `dap-cli score --scenes <the {card['eval_split']} shards> "
                  f"--out DIR` on the same scenes ({sm['scored']:,} scored, {sm['failed']} failed; definitions in "
                  "`docs/SCORING.md`: the same box-overlap collision test; off-road there is outside every lane polygon, "
                  "here beyond half a lane width from every centreline; no BEV tokens are returned).", ""]
    lines += [f"L2 at 4 s: {_gain_text(LABELS.get(shipped, shipped) + ' in PyTorch', dap4, cv4)}"
              + (f"; {_gain_text('served', sm['l2_4s'], cv4)}" if sm else "") + ".", ""]
    pt = paired_table(card.get("paired", {}))
    if pt:
        lines += ["Paired differences on the same scenes (b − a; negative is better for all three), with 95% "
                  "intervals from 2,000 bootstrap resamples of whole episodes: the scenes of one episode are "
                  "consecutive frames of one drive, far from independent, so the episodes, not the scenes, are "
                  "the sample (`dap_train.eval.open_loop.metrics.paired_difference`).", "", pt, ""]
    ft = family_table(ol, order)
    if ft:
        lines += ["Per scenario family:", "", ft, ""]
    other = card.get("open_loop_other_rule")
    if other and other.get("metrics"):
        om = {**{b: ol[b] for b in BASELINES if b in ol}, **other["metrics"]}
        lines += [f"The same planners under {RULE_TEXT[other['action_decode']]}; a request asks for it with "
                  f"`sampling.action_decode` (`dap-cli score --action-decode {other['action_decode']}`):", "",
                  metrics_table(om, order), ""]
        oft = family_table(om, order, counts=False)
        if oft:
            lines += [oft, ""]
    if latency:
        b = json.loads(latency.read_text())
        lat = b.get("latency_ms", {})
        lines += ["## Serving latency", ""]
        lines += [f"The Rust server (`dap-server`, 2 CPU cores, `intra_threads = 2`) on this model, "
                  f"`dap-cli bench --scenes tests/fixtures/dap-small/parity.json --requests {b.get('requests')} "
                  f"--concurrency 1` ({b.get('load')}): client latency p50 {lat.get('p50', float('nan')):.1f} ms, "
                  f"p90 {lat.get('p90', float('nan')):.1f} ms, p99 {lat.get('p99', float('nan')):.1f} ms; server "
                  f"p50 {b.get('server_total_ms_p50', float('nan')):.1f} ms of which ONNX Runtime "
                  f"{b.get('runtime_ms_p50', float('nan')):.1f} ms; {b.get('plans_per_s', float('nan')):.1f} plans/s, "
                  f"{b.get('errors')} errors. The target is 40 ms or less at batch 1.", ""]
    if (out / "closed_loop" / "card.json").exists():
        from dap_train.eval.closed_loop import card as closed_loop_card

        # A model whose rows were not run by bench/closed_loop.sh: its section names its command.
        named = json.loads((out / "closed_loop" / "card.json").read_text()).get("command")
        intro = CLOSED_LOOP_INTRO.format(how="the command at the end of the section" if named
                                         else "`bench/closed_loop.sh`")
        lines += ["## Closed-loop", "", intro, "", closed_loop_card.section(out).strip(), ""]
        if (out / "closed_loop" / "collision.png").exists():
            lines += ["One of the shipped model's at-fault collisions, tick by tick (`bench/closed_loop.sh` draws the "
                      "first one among its records with `python -m dap_train.eval.closed_loop.render --pick collision`):",
                      "", "![An at-fault collision of the shipped model](closed_loop/collision.png)", ""]
    par = card["parity"]
    lines += ["## Parity", "", f"Greedy tokens of the exported planner in ONNX Runtime against PyTorch on "
              f"{par['scenes']} scenes: {par['equal']} equal, {par['near_ties']} near ties; max |Δ action logit| "
              f"{par['max_action_logit_diff']:.1e}. The Rust server's parity test on this model is "
              f"`tests/e2e_server.rs` (fixtures in `tests/fixtures/{man['name']}/`).", ""]
    if notes:
        lines += [notes.read_text().strip(), ""]
    given = zip(INPUTS, (latency, data_info, notes, served))
    lines += ["## This card", "", "Rendered from the files above by `cd training && $DAP_VENV/bin/python -m "
              f"dap_train.export.model_card ../models/{man['name']}"
              + "".join(f" {_flag(k)} {v}" for k, v in given if v is not None) + "`.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", type=Path)
    helps = {"served": "report.json of `dap-cli score --out DIR` on the card's scenes"}
    for name in INPUTS:
        ap.add_argument(_flag(name), type=Path, help=helps.get(name))
    a = ap.parse_args(argv)
    given = {name: getattr(a, name) for name in INPUTS}
    for name, path in given.items():
        if path is not None and not path.is_file():
            raise SystemExit(f"{_flag(name)} {path}: no such file")
    text = render(a.model, **given)
    (a.model / "MODEL_CARD.md").write_text(text)
    print(f"wrote {a.model / 'MODEL_CARD.md'}")


if __name__ == "__main__":
    main()
