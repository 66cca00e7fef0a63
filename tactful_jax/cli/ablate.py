"""`tactful ablate`: the paper's Tables I-III from one command.

One experiment config (`--config`, `--set`) gives every variant; each differs from it only in what
its table varies:

- **main** (Table I): `heuristic`, `bc` (the BC actor alone), `rl_no_bc` (PPO from scratch, which
  learns its own normaliser: `NO_BC`),
  `ours` (PPO from the BC actor).
- **rewards** (Table II): PPO from the BC actor with each pair of the three rewards; the row with
  all three is `ours`.
- **completion** (Table III): PPO from the BC actor scored (reward, success) on the raw cloud; the
  row with completion is `ours`.

Stages go into `--out`: `demos/` (the heuristic's demonstrations), `bc/`, one run folder per
trained variant, `evals/<variant>.json` and `evals/chamfer_<variant>.npy`; and the tables
`table_<name>.md` / `.csv` with `chamfer_<name>.png` (Chamfer over the episode, mean +- std per
variant) and, for trained variants, `training_chamfer.png` (episode Chamfer per target object
over training). A stage already done is kept and reused: a stopped ablation continues where it
stopped (a partly trained variant resumes from its newest checkpoint); pass `--fresh-eval` to
evaluate again with other `--envs` / `--steps`. With `--objects` (another bin: the held-out
objects, say) the same variants (trained in the config's bin, reused) are evaluated in that bin,
and its evaluations, tables and plots go into `evals_<name>+<name>.../` instead.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
import time
from pathlib import Path

TABLES = ("main", "rewards", "completion")
PAIRS = (("recon", "contact"), ("recon", "explore"), ("contact", "explore"))


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    """Row label and folder name."""
    kind: str
    """'heuristic', 'bc' or 'ppo'."""
    from_bc: bool = False
    overrides: dict = dataclasses.field(default_factory=dict)
    """Experiment config overrides on top of the ablation's."""
    label: str = ""
    """What the row shows in its table (the varied setting)."""


NO_BC = {"ppo": {"update_normalizer": True}}
"""RL w/o BC's overrides: its normaliser starts as the identity, so it always learns its statistics, also where
the config keeps BC's for the variants trained from it (`ppo.update_normalizer` false)."""


def variants(table: str) -> list[Variant]:
    ours = Variant("ours", "ppo", from_bc=True, label="Ours")
    if table == "main":
        return [Variant("heuristic", "heuristic", label="Heuristic"), Variant("bc", "bc", label="BC only"),
                Variant("rl_no_bc", "ppo", overrides=NO_BC, label="RL w/o BC"), ours]  # fmt: skip
    if table == "rewards":
        pairs = [Variant("rewards_" + "_".join(p), "ppo", True, {"reward_pair": list(p)},
                         " + ".join(f"r_{t}" for t in p)) for p in PAIRS]  # fmt: skip
        return pairs + [dataclasses.replace(ours, label="r_recon + r_contact + r_explore")]
    if table == "completion":
        return [Variant("no_completion", "ppo", True, {"shape_completion": False}, "without completion"),
                dataclasses.replace(ours, label="with completion")]  # fmt: skip
    raise ValueError(f"unknown table {table!r}: known {list(TABLES)}")


def _namespace(args, **kw) -> argparse.Namespace:
    base = {"config": args.config, "set": "", "devices": args.devices, "distributed": False, "cache_dir": None,
            "max_minutes": 0.0}  # fmt: skip
    return argparse.Namespace(**{**base, **kw})


def _set(args, extra: dict) -> str:
    from tactful_jax.cli.config import _deep_merge

    return json.dumps(_deep_merge(json.loads(args.set) if args.set else {}, extra))


def _trained(run: Path, total_updates: int) -> bool | None:
    """True when the run has its last checkpoint, False when it has some, None when none."""
    from tactful_jax import checkpoints

    step = checkpoints.latest_step(run)
    return None if step is None else step >= total_updates


def _has_checkpoint(run: Path) -> bool:
    from tactful_jax import checkpoints

    return checkpoints.latest_step(run) is not None


class Stopped(Exception):
    """A variant's training stopped before its last update (`--max-minutes`, SIGTERM, Ctrl-C), its
    checkpoint kept: the same `tactful ablate` again goes on."""


def _prepare(args, out: Path, needed: list[Variant], deadline: float | None = None) -> dict[str, str]:
    """Demos, BC and the trainings the variants need; returns variant name -> what `eval` loads.
    `deadline` (time.monotonic()): a training still running then stops, its checkpoint saved (`Stopped`)."""
    from tactful_jax.cli import learn

    exp = learn._experiment(args)
    where = {}
    if any(v.kind == "bc" or v.from_bc for v in needed):
        demos = out / "demos" / "demos.npz"
        if not demos.is_file():
            _stage("collect-demos", out / "demos")
            learn.cmd_collect_demos(_namespace(args, set=args.set, out=str(out / "demos")))
        bc = out / "bc"
        if not _has_checkpoint(bc / "bc"):
            _stage("pretrain-bc", bc)
            learn.cmd_pretrain_bc(_namespace(args, set=args.set, out=str(bc), demos=str(demos)))
    for v in needed:
        if v.kind == "heuristic":
            where[v.name] = learn.HEURISTIC
        elif v.kind == "bc":
            where[v.name] = str(out / "bc" / "bc")
        else:
            run = out / v.name
            done = _trained(run, exp.ppo.total_updates)
            if done is not True:
                _stage("train" + (" (resumed)" if done is False else ""), run)
                resume = done is False
                left = 0.0  # minutes; 0: no limit
                if deadline is not None:
                    left = (deadline - time.monotonic()) / 60
                    if left <= 0:
                        raise Stopped(f"the time limit was reached before the training of {v.name} ({run}): "
                                      "the same `tactful ablate` again goes on")  # fmt: skip
                rc = learn.cmd_train(_namespace(args, set="" if resume else _set(args, v.overrides), out=str(run),
                                                bc=str(out / "bc" / "bc") if v.from_bc else "", resume=resume,
                                                max_minutes=left))  # fmt: skip
                if rc == learn.STOPPED:
                    raise Stopped(f"the training of {v.name} ({run}) stopped before update {exp.ppo.total_updates}, "
                                  "its checkpoint kept: the same `tactful ablate` again goes on")  # fmt: skip
            where[v.name] = str(run)
    return where


def _stage(what: str, where: Path) -> None:
    print(f"[ablate] {what} -> {where}", file=sys.stderr, flush=True)


def eval_dir(out: Path, objects) -> Path:
    """Where the evaluations go: `evals/` in the config's bin, `evals_<a>+<b>.../` in the bin `objects`
    (`--objects`, whose tables and plots go there too)."""
    from tactful_jax.sim.objects import check_distinct

    return out / ("evals_" + "+".join(check_distinct(objects)) if objects else "evals")


def _evaluate(args, folder: Path, v: Variant, run: str) -> list[dict]:
    """Variant `v` (loaded from `run`) evaluated into `folder` (`eval_dir`), or its result kept there."""
    import numpy as np

    from tactful_jax.cli import learn

    path, curve_path = folder / f"{v.name}.json", folder / f"chamfer_{v.name}.npy"
    if path.is_file() and curve_path.is_file() and not args.fresh_eval:
        return json.loads(path.read_text())
    _stage("eval", path)
    ns = _namespace(args, set=_set(args, v.overrides), objects=args.objects)
    env, results, _, _ = learn.evaluate(run, ns, args.envs, args.steps, args.seed)
    rows = learn.evaluation_table(env, results, v.name)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows, indent=2))
    np.save(curve_path, results.chamfer_curve)
    return rows


TABLE_FIELDS = ("variant", "setting", "object", "episodes", "success_rate", "chamfer_m", "chamfer_std_m",
                "init_distance_m", "failure_rate", "misidentified_rate", "safety_rate")  # fmt: skip


def table_fields() -> tuple[str, ...]:
    """TABLE_FIELDS, then each safety rule's rate (of all episodes, those a safety stop ended that broke
    the rule; a stop may break several). The env is imported here, not at the top: `ablate` stays light."""
    from tactful_jax.envs.bin_search import SAFETY_RULES

    return TABLE_FIELDS + tuple(f"safety_{rule}_rate" for rule in SAFETY_RULES)


def table_rows(rows_by_variant: dict[str, list[dict]], labels: dict[str, str]) -> list[dict]:
    """One row per (variant, target object) plus an `all` row per variant (episode-weighted)."""
    out, fields = [], table_fields()
    for name, rows in rows_by_variant.items():
        for r in rows:
            out.append({"variant": name, "setting": labels[name], **{k: r.get(k) for k in fields[2:]}})
        n = sum(r["episodes"] for r in rows)
        if n and len(rows) > 1:
            summary = {k: _weighted_mean(rows, k) for k in fields[4:] if k != "chamfer_std_m"}
            out.append({"variant": name, "setting": labels[name], "object": "all", "episodes": n, **summary,
                        "chamfer_std_m": None})  # fmt: skip
    return out


def _weighted_mean(rows: list[dict], key: str) -> float | None:
    """Episode-weighted mean of `key` over the rows that have it (None where none has)."""
    vals = [(r[key], r["episodes"]) for r in rows if r.get(key) is not None]
    w = sum(e for _, e in vals)
    return sum(x * e for x, e in vals) / w if w else None


def write_table(rows: list[dict], path_md: Path, title: str) -> tuple[Path, Path]:
    """Markdown (success, Chamfer mean +- std, Init Δ, failures) and CSV of the same rows."""

    def f(v, d=3):
        return "-" if v is None else f"{v:.{d}f}"

    fields = table_fields()
    by_rule_fields = fields[len(TABLE_FIELDS) :]
    rules = " / ".join(k.removeprefix("safety_").removesuffix("_rate").replace("_", "-") for k in by_rule_fields)
    lines = [f"### {title}", "", "| Variant | Object | Episodes | Success | Chamfer-L2 (m) | Init Δ (m) | Failure "
             f"(misid. / safety) | Safety stops ({rules}) |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        ch = f(r["chamfer_m"]) + ("" if r["chamfer_std_m"] is None else f" ± {f(r['chamfer_std_m'])}")
        fail = f"{f(r['failure_rate'], 2)} ({f(r['misidentified_rate'], 2)} / {f(r['safety_rate'], 2)})"
        by_rule = " / ".join(f(r.get(k), 2) for k in by_rule_fields)
        lines.append(f"| {r['setting']} | {r['object']} | {r['episodes']} | {f(r['success_rate'], 2)} | {ch} "
                     f"| {f(r['init_distance_m'])} | {fail} | {by_rule} |")  # fmt: skip
    path_md.write_text("\n".join(lines) + "\n")
    path_csv = path_md.with_suffix(".csv")
    with path_csv.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    return path_md, path_csv


TITLES = {"main": "Table I: methods", "rewards": "Table II: reward terms",
          "completion": "Table III: shape completion"}  # fmt: skip


def run_ablation(args) -> dict:
    import numpy as np

    from tactful_jax.viz import plots

    tables = [t.strip() for t in args.tables.split(",") if t.strip()]
    unknown = sorted(set(tables) - set(TABLES))
    if unknown or not tables:
        raise ValueError(f"--tables: unknown {unknown or tables}; known {list(TABLES)}")
    if args.envs < 0 or args.steps < 0:
        raise ValueError("--envs and --steps must be >= 0 (0: the config's)")
    from tactful_jax.cli.learn import check_max_minutes

    limit = getattr(args, "max_minutes", 0.0)
    check_max_minutes(limit)
    deadline = time.monotonic() + 60 * limit if limit else None
    out = Path(args.out)
    evals_dir = eval_dir(out, args.objects)  # checks the names before anything is trained
    tables_dir = evals_dir if args.objects else out
    bin_note = f" (bin: {', '.join(args.objects)})" if args.objects else ""
    out.mkdir(parents=True, exist_ok=True)
    per_table = {t: variants(t) for t in tables}
    needed = list({v.name: v for vs in per_table.values() for v in vs}.values())
    where = _prepare(args, out, needed, deadline)
    evals = {v.name: _evaluate(args, evals_dir, v, where[v.name]) for v in needed}
    written = {}
    for t, vs in per_table.items():
        rows = table_rows({v.name: evals[v.name] for v in vs}, {v.name: v.label for v in vs})
        md, csv_path = write_table(rows, tables_dir / f"table_{t}.md", TITLES[t] + bin_note)
        curves = {v.name: np.load(evals_dir / f"chamfer_{v.name}.npy") for v in vs}
        written[t] = {"markdown": str(md), "csv": str(csv_path),
                      "chamfer": str(plots.chamfer_bands(curves, tables_dir / f"chamfer_{t}.png"))}  # fmt: skip
    trained = {v.name: out / v.name / "metrics.jsonl" for v in needed if v.kind == "ppo"}
    if trained:
        series = {n: plots.read_jsonl(p) for n, p in trained.items() if p.is_file()}
        written["training_chamfer"] = str(plots.training_chamfer(series, out / "training_chamfer.png"))
    (tables_dir / "ablation.json").write_text(json.dumps(written, indent=2))
    return written


def cmd_ablate(args) -> int:
    from tactful_jax.cli.learn import STOPPED

    try:
        written = run_ablation(args)
    except Stopped as e:
        print(f"[ablate] {e}", file=sys.stderr)
        return STOPPED
    print(json.dumps(written, indent=2))
    return 0


def add_parsers(sub, cache_arg) -> None:
    a = sub.add_parser("ablate", help="Tables I-III: each method / reward pair / completion variant trained, evaluated")
    a.add_argument("--config", default="experiment_smoke", help="experiment config in configs/ or a JSON path")
    a.add_argument("--set", default="", help="JSON overrides of the experiment config, for every variant")
    a.add_argument("--tables", default=",".join(TABLES), help=f"comma-separated subset of {','.join(TABLES)}")
    a.add_argument("--out", default="runs/ablate", help="ablation folder (stages already in it are reused)")
    a.add_argument("--envs", type=int, default=0, help="evaluation episodes per variant (default: eval_envs)")
    a.add_argument("--steps", type=int, default=0, help="steps per evaluation episode (default: eval_steps)")
    a.add_argument("--seed", type=int, default=123, help="evaluation seed (the same scenes for every variant)")
    a.add_argument("--fresh-eval", action="store_true", help="evaluate again even where evals/ has a result")
    a.add_argument("--objects", nargs="+", default=None, metavar="NAME",
                   help="evaluate the variants (trained in the config's bin) in a bin of these objects, e.g. the "
                        "held-out sphere bottle torus; evaluations and tables go into evals_<names>/")  # fmt: skip
    a.add_argument("--devices", type=int, default=0, help="shard the scenes over this many devices (0: all)")
    a.add_argument("--max-minutes", type=float, default=0.0,
                   help="stop the training running this long after the start, its checkpoint saved (exit status "
                        "3); 0 = no limit; the same command again goes on (a GPU call's limit)")  # fmt: skip
    cache_arg(a)
    a.set_defaults(fn=cmd_ablate)
