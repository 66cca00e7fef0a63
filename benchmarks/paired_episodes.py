"""Paired comparison of methods evaluated on the same scenes (`tactful eval --sweep`, or evaluations
with the same seed and --envs): per method against a baseline, the scenes it won and lost, the exact
McNemar p (two-sided binomial on the discordant pairs) and both success rates; with several folders
(other seeds), the same pooled over them too. Episode i of every `episodes_<method>.jsonl` in a folder
must be the same scene: its target and initial distance are checked, and a folder whose episodes
differ is refused.

    python benchmarks/paired_episodes.py --dir benchmarks/results/raw_heuristic_h200_ae67612_sweep \\
        --dir benchmarks/results/raw_heuristic_h200_4f87e34_sweep_seed7 --device "gpu:NVIDIA H200" \\
        --commit ae67612 4f87e34 --out benchmarks/results/paired_episodes.jsonl

The episodes were measured elsewhere (the device and code that ran them: --device, --commit, one for
all folders or one each); the rows carry those, and `analysed_commit` names this script's code.

`--against FOLDER` takes the baseline from another evaluation of the same seed (another task, commit
or device): every method of the one --dir folder is compared with FOLDER's --baseline, on the scenes
both ran. An evaluation with fewer --envs ran the first scenes of one with more (the reset keys of n
scenes are the first n of a larger split), so the first min(n, m) episodes pair up; they are checked
like a folder's. Its rows carry the baseline's device and commit (--against-device, --against-commit).

A method's repeats in a folder (`tactful eval --repeats R`: `<method>_repeat_<r>`) are its runs, not
methods of their own: a method with repeats (or a baseline with them) is compared over all its runs on
each scene. Its rows then give the success rates averaged over the runs, won and lost as the scenes
where the method's fraction of won runs is above or below the baseline's, and `stratified_p` in place
of `mcnemar_p`: the exact conditional test stratified by scene (`stratified_exact`), which is McNemar's
with one run each. Its rows carry `runs` and `baseline_runs`, the runs per scene.

`--same-scenes`: the --dir folders ran the same scenes (separate calls of one command and seed, as
repeats): every method's runs in all of them are its runs, compared as above in one set of rows over
all the folders (`same_scenes` true), each folder's scenes checked against the first's.

    python benchmarks/paired_episodes.py --same-scenes --baseline \
        heuristic_deflect_backoff_m_0.0012_sweep_stall_steps_40_wall_touch_m_0.01 \
        --dir benchmarks/results/raw_heuristic_h200_aec0572_repeats/call1 ... --dir .../call6 \
        --device "gpu:NVIDIA H200" --commit aec0572

    python benchmarks/paired_episodes.py --dir benchmarks/results/raw_heuristic_h100_3ef089f_static_seed13 \
        --device "gpu:NVIDIA H100 80GB HBM3" --commit 3ef089f --against \
        benchmarks/results/raw_heuristic_h200_bdd5384_sweep_seed13 --against-device "gpu:NVIDIA H200" \
        --against-commit bdd5384
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
import re
from fractions import Fraction
from pathlib import Path

from _common import commit as analysed

BENCH = "paired_episodes"


def mcnemar_exact(won: int, lost: int) -> float:
    """Two-sided exact McNemar p: the chance, under no difference, of a split of the won + lost
    discordant scenes at least as uneven as this one (binomial, p = 1/2)."""
    n = won + lost
    if n == 0:
        return 1.0
    k = min(won, lost)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)


def stratified_exact(tables: list[tuple[int, int, int, int]]) -> float:
    """Two-sided exact test that a method and a baseline succeed alike, stratified by scene (the exact
    conditional, Mantel-Haenszel, test). Each scene is `(x, n, y, m)`: the method won x of its n runs
    there, the baseline y of its m. Under no difference the scene's n + m runs are exchangeable: every
    choice of which n of them are the method's is equally likely, so x is hypergeometric given x + y,
    and the total T = sum x is their convolution. p = 2 min(P(T <= t), P(T >= t)), at most 1, for the
    observed t: with one run each, McNemar's exact p (`mcnemar_exact`)."""
    dist = [1]  # integer weights of T = 0, 1, ...; the scenes' weights multiply (their totals: `total`)
    total, t = 1, 0
    for x, n, y, m in tables:
        if not (0 <= x <= n and 0 <= y <= m and n > 0 and m > 0):
            raise ValueError(f"stratified_exact: a scene with {x} of {n} and {y} of {m} runs won")
        k = x + y
        w = [math.comb(k, j) * math.comb(n + m - k, n - j) for j in range(n + 1)]
        dist = [sum(dist[i - j] * w[j] for j in range(len(w)) if 0 <= i - j < len(dist))
                for i in range(len(dist) + n)]  # fmt: skip
        total *= math.comb(n + m, n)
        t += x
    lower, upper = Fraction(sum(dist[: t + 1]), total), Fraction(sum(dist[t:]), total)
    return float(min(Fraction(1), 2 * min(lower, upper)))


def repeats(method: str, folder) -> list[str]:
    """`method`'s repeats among `folder`'s methods (`tactful eval --repeats`: `<method>_repeat_<r>`), in
    order of r."""
    pattern = re.compile(re.escape(method) + r"_repeat_(\d+)")
    found = {int(hit.group(1)): k for k in folder if (hit := pattern.fullmatch(k))}
    return [found[r] for r in sorted(found)]


def runs_of(folder: dict[str, list[dict]]) -> dict[str, list[list[dict]]]:
    """{method: its runs}: each method of a folder with its repeats (`repeats`) as further runs; a
    repeat is no method of its own."""
    rep = {k for m in folder for k in repeats(m, folder)}
    return {m: [folder[m], *(folder[k] for k in repeats(m, folder))] for m in folder if m not in rep}


def load_folder(folder: Path) -> dict[str, list[dict]]:
    """{method: episodes} of an evaluation folder (`episodes_<method>.jsonl`, or gzipped as committed:
    `.jsonl.gz`), checked to be the same scenes in the same order."""
    files = sorted([*folder.glob("episodes_*.jsonl"), *folder.glob("episodes_*.jsonl.gz")])
    if not files:
        raise ValueError(f"{folder}: no episodes_<method>.jsonl (an evaluation folder: tactful eval --eval-out)")
    out = {}
    for f in files:
        method = f.name[len("episodes_") :].removesuffix(".gz").removesuffix(".jsonl")
        if method in out:
            raise ValueError(f"{folder}: episodes of {method} twice (.jsonl and .jsonl.gz)")
        with gzip.open(f, "rt") if f.suffix == ".gz" else f.open() as fh:
            out[method] = [json.loads(line) for line in fh]
    first, ref = next(iter(out.items()))
    for method, eps in out.items():
        if len(eps) != len(ref):
            raise ValueError(f"{folder}: {method} has {len(eps)} episodes, {first} {len(ref)}: not the same scenes")
        check_same_scenes(eps, ref, f"{folder}: episode {{i}} of {method} is another scene than {first}'s")
    return out


def check_same_scenes(eps: list[dict], ref: list[dict], what: str) -> None:
    """Refuse episodes whose targets or initial distances differ from `ref`'s, episode by episode
    (`what` names the pair, with {i} for the episode)."""
    for i, (a, b) in enumerate(zip(eps, ref, strict=True)):
        if a["target"] != b["target"] or not math.isclose(a["init_distance_m"], b["init_distance_m"], abs_tol=1e-6):
            raise ValueError(what.format(i=i) + f" (target {a['target']} vs {b['target']}): not a paired evaluation")


def compare(base: list[dict], other: list[dict]) -> dict:
    """One run of a method against one of the baseline on the same scenes."""
    return summarise(scene_tables([base], [other]))


def won(episodes: list[dict]) -> list[bool]:
    """Whether each episode succeeded."""
    return [("success" in e["ended"]) for e in episodes]


def scene_tables(base: list[list[dict]], other: list[list[dict]]) -> list[tuple[int, int, int, int]]:
    """Per scene `(x, n, y, m)` (`stratified_exact`) of runs of a method (`other`) and of the baseline."""
    wins = lambda runs: [sum(col) for col in zip(*map(won, runs), strict=True)]  # noqa: E731
    return [(x, len(other), y, len(base)) for x, y in zip(wins(other), wins(base), strict=True)]


def summarise(tables: list[tuple[int, int, int, int]]) -> dict:
    """The rows' numbers of the scenes' tables: the scenes won and lost (the method's fraction of runs
    won above or below the baseline's), the exact p (`stratified_exact`; with one run each, McNemar's)
    and the success rates averaged over each scene's runs."""
    ahead = sum(x * m > y * n for x, n, y, m in tables)
    behind = sum(x * m < y * n for x, n, y, m in tables)

    def count(i):  # the runs per scene: one number, or the sorted distinct counts where scenes differ
        v = sorted({t[i] for t in tables})
        return v[0] if len(v) == 1 else v

    return {"won": ahead, "lost": behind, "p": stratified_exact(tables),
            "success": sum(x / n for x, n, _, _ in tables) / len(tables),
            "baseline_success": sum(y / m for _, _, y, m in tables) / len(tables), "scenes": len(tables),
            "runs": count(1), "baseline_runs": count(3)}  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dir", action="append", required=True, help="an evaluation folder (repeat: pooled too)")
    p.add_argument("--baseline", default="heuristic", help="the method the others are compared with")
    p.add_argument("--device", nargs="+", required=True, help="the device that ran the episodes (one, or one a folder)")
    p.add_argument("--commit", nargs="+", required=True, help="the code that ran them (one, or one a folder)")
    p.add_argument("--out", help="append the rows to this JSON-lines file")
    p.add_argument("--against", help="take the baseline from this folder (the same seed; see above)")
    p.add_argument("--against-device", help="the device that ran --against's episodes")
    p.add_argument("--against-commit", help="the code that ran them")
    p.add_argument("--same-scenes", action="store_true", help="the folders are repeats of the same scenes (see above)")
    args = p.parse_args(argv)
    for name in ("device", "commit"):
        if len(getattr(args, name)) not in (1, len(args.dir)):
            p.error(f"--{name}: give one for all folders or one for each of the {len(args.dir)}")
    if args.against is not None and (len(args.dir) != 1 or not args.against_device or not args.against_commit):
        p.error("--against compares one --dir folder with it and needs --against-device and --against-commit")
    if args.same_scenes and (args.against is not None or len(args.dir) < 2):
        p.error("--same-scenes pools the runs of two or more --dir folders, without --against")
    folders = [runs_of(load_folder(Path(d))) for d in args.dir]
    if args.against is not None:
        ref = runs_of(load_folder(Path(args.against)))
        if args.baseline not in ref:
            p.error(f"{args.against}: no episodes of the baseline {args.baseline!r} (methods: {sorted(ref)})")
        base = ref[args.baseline]
        for method, runs in folders[0].items():
            n = min(len(runs[0]), len(base[0]))
            check_same_scenes(runs[0][:n], base[0][:n], f"{args.dir[0]}: episode {{i}} of {method} is another "
                                                        f"scene than {args.against}'s {args.baseline}")  # fmt: skip
            cmp = summarise(scene_tables([r[:n] for r in base], [r[:n] for r in runs]))
            _emit(args, cmp, method, args.device[0], args.commit[0], args.dir[0],
                  baseline_episodes=args.against, baseline_device=args.against_device,
                  baseline_commit=args.against_commit)  # fmt: skip
        return 0
    for d, f in zip(args.dir, folders, strict=True):
        if args.baseline not in f:
            p.error(f"{d}: no episodes of the baseline {args.baseline!r} (methods: {sorted(f)})")

    if args.same_scenes:
        return _same_scenes(args, folders)
    emit = lambda *a: _emit(args, *a)  # noqa: E731
    each = lambda xs, i: xs[0] if len(xs) == 1 else xs[i]  # noqa: E731
    for i, (d, f) in enumerate(zip(args.dir, folders, strict=True)):
        for method in sorted(f):
            if method != args.baseline:
                cmp = summarise(scene_tables(f[args.baseline], f[method]))
                emit(cmp, method, each(args.device, i), each(args.commit, i), d)
    if len(folders) > 1:
        shared = set.intersection(*(set(f) for f in folders)) - {args.baseline}
        for method in sorted(shared):
            tables = [t for f in folders for t in scene_tables(f[args.baseline], f[method])]
            emit(summarise(tables), method, ",".join(sorted(set(args.device))), ",".join(args.commit),
                 " + ".join(args.dir))  # fmt: skip
    return 0


def _same_scenes(args, folders: list[dict[str, list[list[dict]]]]) -> int:
    """--same-scenes: every method's runs over all the folders, each checked to hold the first's scenes."""
    merged: dict[str, list[list[dict]]] = {}
    ref = folders[0][args.baseline][0]
    for d, f in zip(args.dir, folders, strict=True):
        for method, runs in f.items():
            if len(runs[0]) != len(ref):
                raise ValueError(
                    f"{d}: {method} has {len(runs[0])} episodes, {args.dir[0]} {len(ref)}: not the same scenes"
                )
            check_same_scenes(runs[0], ref, f"{d}: episode {{i}} of {method} is another scene than {args.dir[0]}'s")
            merged.setdefault(method, []).extend(runs)
    for method in sorted(merged.keys() - {args.baseline}):
        cmp = summarise(scene_tables(merged[args.baseline], merged[method]))
        _emit(args, cmp, method, ",".join(sorted(set(args.device))), ",".join(args.commit), " + ".join(args.dir),
              same_scenes=True)  # fmt: skip
    return 0


def _emit(args, cmp: dict, method: str, device: str, commit: str, where: str, **extra):
    single = cmp["runs"] == 1 and cmp["baseline_runs"] == 1  # else: repeats, the stratified test's p
    p_metric = "mcnemar_p" if single else "stratified_p"
    if not single:
        extra = {**extra, "runs": cmp["runs"], "baseline_runs": cmp["baseline_runs"]}
    for metric, unit in (("won", "scenes"), ("lost", "scenes"), (p_metric, "probability"),
                         ("success_rate", "fraction"), ("baseline_success_rate", "fraction")):  # fmt: skip
        value = {p_metric: cmp["p"], "success_rate": cmp["success"],
                 "baseline_success_rate": cmp["baseline_success"]}.get(metric, cmp.get(metric))  # fmt: skip
        row = {"benchmark": BENCH, "metric": metric, "value": value, "unit": unit, "device": device,
               "batch": cmp["scenes"], "commit": commit, "analysed_commit": analysed(), "method": method,
               "baseline": args.baseline, "episodes": where, **extra}  # fmt: skip
        line = json.dumps(row)
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as fh:
                fh.write(line + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
