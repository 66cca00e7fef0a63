"""How much one evaluation's success moves when the same method runs again on the same scenes: the
noise floor under every paired comparison (paired_episodes.py). Each (--dir folder, --method) present
is one run; every run must hold the same scenes in the same order (checked like paired_episodes.py).
Over the runs: the success rate's mean, standard deviation (n - 1), lowest and highest; over every
pair of runs, the mean fraction of scenes whose success agrees (`pair_agreement`), the mean fraction
of episodes that came out identical (the same outcome, steps and cloud points: `identical_episodes`)
and the smallest exact McNemar p between two runs (`min_pair_mcnemar_p`: how decisive a difference
pure repetition can look); over the scenes, the fractions every run won, no run won, and some but not
all won (`scenes_always_won`, `scenes_never_won`, `scenes_mixed`).

`--outcomes` says what the scenes of each kind lost to: for the scenes every run won, none won and
some won (`scenes` always_won / never_won / mixed), over all targets and per target object, the
fraction of their episodes (over all runs) that ended in each of episode_outcomes.py's outcomes
(metric `outcome_fraction`, with `outcome` and `object`; `batch` is the number of those scenes), and
the fraction of those scenes whose every run ended the same way (`same_outcome_fraction`, with
`outcome` all): whether a never-won scene fails one way every time (a hole in the method) or
differently each run.

    python benchmarks/repeat_runs.py --dir benchmarks/results/raw_heuristic_h200_aec0572_repeats/call1 \\
        --dir benchmarks/results/raw_heuristic_h200_aec0572_repeats/call3 \\
        --method heuristic_deflect_backoff_m_0.0012_sweep_stall_steps_40_wall_touch_m_0.01 \\
        --device "gpu:NVIDIA H200" --commit aec0572 --out benchmarks/results/repeat_runs.jsonl

A method's repeats in a folder (`tactful eval --repeats`: `<method>_repeat_<r>`) are its runs too;
several --method names pool runs of tunings taken as the same (e.g. one that differs by a knob's
last digit). The episodes were measured elsewhere (--device, --commit); `analysed_commit` names
this script's code.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
from pathlib import Path

from _common import commit as analysed
from episode_outcomes import ALL, OUTCOMES, outcome
from paired_episodes import check_same_scenes, compare, load_folder, repeats, won

BENCH = "repeat_runs"


def repeats_of(methods: list[str], folder: dict) -> list[str]:
    """Each of `methods`, followed by its repeats in `folder` (`tactful eval --repeats`:
    `<method>_repeat_<r>`, in order of r)."""
    return [k for m in methods for k in (m, *repeats(m, folder))]


def identical(a: dict, b: dict) -> bool:
    """The same outcome, length and cloud: the two runs of the scene did not diverge in anything scored."""
    return a["ended"] == b["ended"] and a["steps"] == b["steps"] and a["points"] == b["points"]


def spread(runs: list[list[dict]]) -> dict:
    """The statistics above for runs of the same scenes (at least two)."""
    if len(runs) < 2:
        raise ValueError(f"repeat runs: {len(runs)} run(s) given; the spread needs at least 2")
    wins = [won(r) for r in runs]
    rates = [sum(w) / len(w) for w in wins]
    pairs = list(itertools.combinations(range(len(runs)), 2))
    agree = [sum(x == y for x, y in zip(wins[i], wins[j], strict=True)) / len(wins[i]) for i, j in pairs]
    same = [sum(identical(x, y) for x, y in zip(runs[i], runs[j], strict=True)) / len(runs[i]) for i, j in pairs]
    ps = [compare(runs[i], runs[j])["p"] for i, j in pairs]
    per_scene = [sum(col) for col in zip(*wins, strict=True)]
    n = len(per_scene)
    return {"success_mean": statistics.fmean(rates), "success_std": statistics.stdev(rates),
            "success_min": min(rates), "success_max": max(rates), "pair_agreement": statistics.fmean(agree),
            "identical_episodes": statistics.fmean(same), "min_pair_mcnemar_p": min(ps),
            "scenes_always_won": sum(c == len(runs) for c in per_scene) / n,
            "scenes_never_won": sum(c == 0 for c in per_scene) / n,
            "scenes_mixed": sum(0 < c < len(runs) for c in per_scene) / n, "scenes": n}  # fmt: skip


KINDS = ("always_won", "never_won", "mixed")


def kind(wins: int, runs: int) -> str:
    return KINDS[0] if wins == runs else KINDS[1] if wins == 0 else KINDS[2]


def scene_outcomes(runs: list[list[dict]]) -> list[dict]:
    """--outcomes' rows (without the run's fields): for each kind of scene present and each object
    (ALL and every target among those scenes), each outcome's fraction of the scenes' episodes over
    all runs, and the fraction of the scenes that ended the same way in every run."""
    per_scene = list(zip(*runs, strict=True))
    ends = [[outcome(e) for e in scene] for scene in per_scene]
    rows = []
    for k in KINDS:
        scenes = [i for i, o in enumerate(ends) if kind(o.count("success"), len(runs)) == k]
        objects = [ALL, *sorted({per_scene[i][0]["target"] for i in scenes})]
        for obj in objects if scenes else ():
            group = [i for i in scenes if obj == ALL or per_scene[i][0]["target"] == obj]
            episodes = [o for i in group for o in ends[i]]
            for name in OUTCOMES:
                share = episodes.count(name) / len(episodes)
                rows.append({"metric": "outcome_fraction", "value": share, "unit": "fraction", "scenes": k,
                             "object": obj, "outcome": name, "batch": len(group)})  # fmt: skip
            same = sum(len(set(ends[i])) == 1 for i in group) / len(group)
            rows.append({"metric": "same_outcome_fraction", "value": same, "unit": "fraction", "scenes": k,
                         "object": obj, "outcome": ALL, "batch": len(group)})  # fmt: skip
    return rows


UNITS = {"success_mean": "fraction", "success_std": "fraction", "success_min": "fraction", "success_max": "fraction",
         "pair_agreement": "fraction", "identical_episodes": "fraction", "min_pair_mcnemar_p": "probability",
         "scenes_always_won": "fraction", "scenes_never_won": "fraction", "scenes_mixed": "fraction"}  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dir", action="append", required=True, help="an evaluation folder (repeat)")
    p.add_argument("--method", action="append", required=True, help="a method whose runs count (repeat: pooled)")
    p.add_argument("--device", required=True, help="the device that ran the episodes")
    p.add_argument("--commit", required=True, help="the code that ran them")
    p.add_argument("--out", help="append the rows to this JSON-lines file")
    p.add_argument("--outcomes", action="store_true", help="also what each kind of scene lost to (see above)")
    args = p.parse_args(argv)
    runs, names = [], []
    for d in args.dir:
        folder = load_folder(Path(d))
        if not any(m in folder for m in repeats_of(args.method, folder)):
            p.error(f"{d}: none of the methods {args.method} (methods: {sorted(folder)})")
        for m in (m for m in repeats_of(args.method, folder) if m in folder):
            eps = folder[m]
            if runs and len(eps) != len(runs[0]):
                p.error(f"{d}: {m} has {len(eps)} episodes, {names[0]} {len(runs[0])}: not the same scenes")
            if runs:
                check_same_scenes(eps, runs[0], f"{d}: episode {{i}} of {m} is another scene than {names[0]}'s")
            runs.append(eps)
            names.append(f"{d}:{m}")
    if len(runs) < 2:
        p.error(f"{len(runs)} run found ({names}); the spread needs at least 2")
    stats = spread(runs)
    rows = [{"metric": m, "value": stats[m], "unit": unit, "batch": stats["scenes"]} for m, unit in UNITS.items()]
    for r in [*rows, *(scene_outcomes(runs) if args.outcomes else ())]:
        row = {"benchmark": BENCH, **r, "device": args.device, "commit": args.commit, "analysed_commit": analysed(),
               "method": args.method[0], "methods": args.method, "runs": names}  # fmt: skip
        line = json.dumps(row)
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as fh:
                fh.write(line + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
