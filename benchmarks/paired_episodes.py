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
    s0 = [("success" in e["ended"]) for e in base]
    s1 = [("success" in e["ended"]) for e in other]
    won = sum(b and not a for a, b in zip(s0, s1, strict=True))
    lost = sum(a and not b for a, b in zip(s0, s1, strict=True))
    return {"won": won, "lost": lost, "p": mcnemar_exact(won, lost), "success": sum(s1) / len(s1),
            "baseline_success": sum(s0) / len(s0), "scenes": len(s1)}  # fmt: skip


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
    args = p.parse_args(argv)
    for name in ("device", "commit"):
        if len(getattr(args, name)) not in (1, len(args.dir)):
            p.error(f"--{name}: give one for all folders or one for each of the {len(args.dir)}")
    if args.against is not None and (len(args.dir) != 1 or not args.against_device or not args.against_commit):
        p.error("--against compares one --dir folder with it and needs --against-device and --against-commit")
    folders = [load_folder(Path(d)) for d in args.dir]
    if args.against is not None:
        ref = load_folder(Path(args.against))
        if args.baseline not in ref:
            p.error(f"{args.against}: no episodes of the baseline {args.baseline!r} (methods: {sorted(ref)})")
        base = ref[args.baseline]
        for method, eps in folders[0].items():
            n = min(len(eps), len(base))
            check_same_scenes(eps[:n], base[:n], f"{args.dir[0]}: episode {{i}} of {method} is another scene than "
                                                 f"{args.against}'s {args.baseline}")  # fmt: skip
            cmp = compare(base[:n], eps[:n])
            _emit(args, cmp, method, args.device[0], args.commit[0], args.dir[0],
                  baseline_episodes=args.against, baseline_device=args.against_device,
                  baseline_commit=args.against_commit)  # fmt: skip
        return 0
    for d, f in zip(args.dir, folders, strict=True):
        if args.baseline not in f:
            p.error(f"{d}: no episodes of the baseline {args.baseline!r} (methods: {sorted(f)})")

    emit = lambda *a: _emit(args, *a)  # noqa: E731
    each = lambda xs, i: xs[0] if len(xs) == 1 else xs[i]  # noqa: E731
    for i, (d, f) in enumerate(zip(args.dir, folders, strict=True)):
        for method in sorted(f):
            if method != args.baseline:
                emit(compare(f[args.baseline], f[method]), method, each(args.device, i), each(args.commit, i), d)
    if len(folders) > 1:
        shared = set.intersection(*(set(f) for f in folders)) - {args.baseline}
        for method in sorted(shared):
            base = [e for f in folders for e in f[args.baseline]]
            other = [e for f in folders for e in f[method]]
            emit(compare(base, other), method, ",".join(sorted(set(args.device))), ",".join(args.commit),
                 " + ".join(args.dir))  # fmt: skip
    return 0


def _emit(args, cmp: dict, method: str, device: str, commit: str, where: str, **extra):
    for metric, unit in (("won", "scenes"), ("lost", "scenes"), ("mcnemar_p", "probability"),
                         ("success_rate", "fraction"), ("baseline_success_rate", "fraction")):  # fmt: skip
        value = {"mcnemar_p": cmp["p"], "success_rate": cmp["success"],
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
