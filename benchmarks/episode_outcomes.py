"""How evaluated episodes ended, split finely enough to say what limits a policy: per method (each
`episodes_<method>.jsonl` of an evaluation folder, `tactful eval --eval-out`), per target object and
over all, the fractions that succeeded, were stopped by a safety limit, misidentified the target,
timed out with a point on the target (`timeout_touched`) and timed out never touching it
(`timeout_untouched`); for the touched time-outs the lowest target Chamfer any step reached and
the fraction of all episodes whose lowest came within --near of success (`near_miss_fraction`);
the step of the first point on the target, for the successes and the touched time-outs. With
several folders, each method the folders share is pooled over them too.

    python benchmarks/episode_outcomes.py --dir benchmarks/results/raw_heuristic_h200_4f8ca08_static_sweep_seed19 \\
        --dir benchmarks/results/raw_heuristic_h200_4f8ca08_static_sweep_seed21 --device "gpu:NVIDIA H200" \\
        --commit 4f8ca08 --out benchmarks/results/episode_outcomes.jsonl --markdown

The episodes were measured elsewhere (--device, --commit: one for all folders or one each); the rows
carry those, and `analysed_commit` names this script's code. `--markdown` also prints a table per
folder (and pooled) to stderr, the one the README's heuristic tables are made from.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from _common import commit as analysed
from paired_episodes import load_folder

BENCH = "episode_outcomes"
OUTCOMES = ("success", "safety", "misidentified", "timeout_touched", "timeout_untouched")
ALL = "all"
NEEDED = ("target", "ended", "first_target_point_step", "chamfer_min_m")


def outcome(episode: dict) -> str:
    """One of OUTCOMES: how the episode ended, a time-out split by whether any step's cloud held a
    point on the target."""
    for k in NEEDED:
        if k not in episode:
            raise ValueError(f"episode {episode.get('episode', '?')} has no {k!r} (evaluated before that field "
                             "existed): its time-outs cannot be split")  # fmt: skip
    if len(episode["ended"]) != 1:
        raise ValueError(f"episode {episode.get('episode', '?')} ended {episode['ended']!r}: one ending expected")
    (ended,) = episode["ended"]
    if ended == "timeout":
        return "timeout_untouched" if episode["first_target_point_step"] is None else "timeout_touched"
    if ended not in OUTCOMES:
        raise ValueError(f"episode {episode.get('episode', '?')} ended {ended!r}, not one of {OUTCOMES[:3]} or timeout")
    return ended


def summarise(episodes: list[dict], near_m: float) -> dict[str, dict]:
    """{object or ALL: {metric: value}} (a median is None where there are no such episodes)."""
    groups = {ALL: episodes}
    for e in episodes:
        groups.setdefault(e["target"], []).append(e)
    out = {}
    for name, eps in groups.items():
        kinds = [outcome(e) for e in eps]
        n = len(eps)
        touched = [e for e, k in zip(eps, kinds, strict=True) if k == "timeout_touched"]
        first = {k: [e["first_target_point_step"] for e, kk in zip(eps, kinds, strict=True) if kk == k]
                 for k in ("success", "timeout_touched")}  # fmt: skip
        med = lambda xs: statistics.median(xs) if xs else None  # noqa: E731
        out[name] = {
            "episodes": n,
            **{f"{k}_fraction": kinds.count(k) / n for k in OUTCOMES},
            "near_miss_fraction": sum(e["chamfer_min_m"] <= near_m for e in touched) / n,
            "timeout_touched_chamfer_min_median_m": med([e["chamfer_min_m"] for e in touched]),
            "success_first_touch_median_steps": med(first["success"]),
            "timeout_touched_first_touch_median_steps": med(first["timeout_touched"]),
        }
    return out


UNITS = {"_fraction": "fraction", "_m": "m", "_steps": "steps"}


def rows(summary: dict[str, dict], **fields) -> list[dict]:
    out = []
    for obj, metrics in summary.items():
        for metric, value in metrics.items():
            if metric == "episodes":
                continue
            unit = next(u for suffix, u in UNITS.items() if metric.endswith(suffix))
            out.append({"benchmark": BENCH, "metric": metric, "value": value, "unit": unit,
                        "batch": metrics["episodes"], "object": obj, **fields})  # fmt: skip
    return out


def markdown(title: str, per_method: dict[str, dict]) -> str:
    head = ["method", "success", "safety stops", "misidentified", "time-outs touched", "time-outs never touched",
            "near misses"]  # fmt: skip
    lines = [f"| {title} | " + " | ".join(head[1:]) + " |", "|" + "---|" * len(head)]
    for method, s in per_method.items():
        a = s[ALL]
        cells = [a[f"{k}_fraction"] for k in OUTCOMES] + [a["near_miss_fraction"]]
        lines.append(f"| {method} | " + " | ".join(f"{100 * c:.1f} %" for c in cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dir", action="append", required=True, help="an evaluation folder (repeat: pooled too)")
    p.add_argument("--device", nargs="+", required=True, help="the device that ran the episodes (one, or one a folder)")
    p.add_argument("--commit", nargs="+", required=True, help="the code that ran them (one, or one a folder)")
    p.add_argument("--near", type=float, default=0.025,
                   help="a touched time-out whose lowest target Chamfer reached this (m) is a near miss")  # fmt: skip
    p.add_argument("--out", help="append the rows to this JSON-lines file")
    p.add_argument("--markdown", action="store_true",
                   help="also print a Markdown table per folder (and pooled) to stderr")  # fmt: skip
    args = p.parse_args(argv)
    for name in ("device", "commit"):
        if len(getattr(args, name)) not in (1, len(args.dir)):
            p.error(f"--{name}: give one for all folders or one for each of the {len(args.dir)}")
    if not args.near > 0:
        p.error(f"--near must be a Chamfer distance > 0 (m), got {args.near}")
    folders = [load_folder(Path(d)) for d in args.dir]
    each = lambda xs, i: xs[0] if len(xs) == 1 else xs[i]  # noqa: E731
    sets = [(d, each(args.device, i), each(args.commit, i), f)
            for i, (d, f) in enumerate(zip(args.dir, folders, strict=True))]  # fmt: skip
    if len(folders) > 1:
        shared = sorted(set.intersection(*(set(f) for f in folders)))
        pooled = {m: [e for f in folders for e in f[m]] for m in shared}
        sets.append((" + ".join(args.dir), ",".join(sorted(set(args.device))), ",".join(args.commit), pooled))
    found = []
    for where, device, commit, methods in sets:
        summaries = {}
        for method, eps in methods.items():
            try:
                summaries[method] = summarise(eps, args.near)
            except ValueError as e:
                raise ValueError(f"{where}: {method}: {e}") from None
            for row in rows(summaries[method], device=device, commit=commit, analysed_commit=analysed(),
                            method=method, episodes=where, near_m=args.near):  # fmt: skip
                found.append(row)
                print(json.dumps(row), flush=True)
        if args.markdown:
            print("\n" + markdown(f"{where} ({device}, {commit})", summaries) + "\n", file=sys.stderr, flush=True)
    if args.out:
        with open(args.out, "a") as fh:
            fh.writelines(json.dumps(r) + "\n" for r in found)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
