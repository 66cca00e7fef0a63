"""`tactful view | plot-results`: recordings, videos and figures.

view          one episode of a training run, a BC folder or the heuristic (default) written as a
              Rerun recording (episode.rrd), an MP4 from a fixed camera (episode.mp4, plus a
              frame as episode_frame.png) and its rewards and Chamfer (episode.png)
plot-results  the eval outputs of several runs (eval_<method>.json, chamfer_<method>.npy)
              as one Chamfer-vs-time figure with a band per method and a results table
"""

from __future__ import annotations

import json
from pathlib import Path


def cmd_view(args) -> int:
    import jax

    from tactful_jax.cli.learn import load_policy
    from tactful_jax.cli.progress import progress
    from tactful_jax.viz import plots, recording, trace, video

    exp, env, policy, pstate, kind = load_policy(args.run, args)
    steps = args.steps or env.config.horizon
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with progress(total=steps + 1, desc="episode", unit="step") as bar:
        tr = trace.collect_trace(env, policy, pstate, jax.random.PRNGKey(args.seed), steps, lambda i: bar.update(1))
    rrd = recording.write_recording(tr, out / "episode.rrd", env.config.scene.bin, every=args.every)
    summary = {"run": args.run, "policy": kind, "steps": tr.steps - 1, "outcome": tr.outcome, "recording": str(rrd),
               "plot": str(plots.episode_series(tr.series, out / "episode.png", tr.control_dt_s))}  # fmt: skip
    if not args.no_video:
        v = video.render_video(tr, tr.objects, out / "episode.mp4", args.width, args.height,
                               frame_png=str(out / "episode_frame.png"))  # fmt: skip
        summary["video"] = v
    (out / "view.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


def cmd_plot_results(args) -> int:
    import numpy as np

    from tactful_jax.viz import plots

    rows, curves = [], {}
    for run in args.runs:
        run = Path(run)
        found = sorted(run.glob("eval_*.json"))
        if not found:
            raise ValueError(f"{run} has no eval_<method>.json (run `tactful eval --out {run}` first)")
        for f in found:
            method = f.stem[len("eval_") :]
            rows += json.loads(f.read_text())
            c = run / f"chamfer_{method}.npy"
            if c.is_file():
                curves[method] = np.load(c)
    out = Path(args.out)
    written = [str(plots.results_table(rows, out / "results_table.png", plots.TABLE_COLUMNS))]
    if curves:
        written.append(str(plots.chamfer_bands(curves, out / "chamfer_bands.png")))
    print(json.dumps({"plots": written, "methods": sorted({r["method"] for r in rows})}))
    return 0


def add_parsers(sub, cache_arg) -> None:
    v = sub.add_parser("view", help="record one episode: Rerun .rrd, MP4 video, reward/Chamfer plot")
    v.add_argument("--run", default="heuristic", help="a training run, a BC folder (…/bc) or 'heuristic'")
    v.add_argument("--config", default="experiment_smoke", help="experiment config (for the heuristic)")
    v.add_argument("--set", default="", help="JSON overrides of the experiment config")
    v.add_argument("--steps", type=int, default=0, help="steps at most (default: the task's horizon)")
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--every", type=int, default=1, help="log one step in n to the recording")
    v.add_argument("--no-video", action="store_true", help="skip the MP4 (rendering needs EGL or OSMesa)")
    v.add_argument("--width", type=int, default=480)
    v.add_argument("--height", type=int, default=360)
    v.add_argument("--out", default="runs/view", help="output folder")
    cache_arg(v)
    v.set_defaults(fn=cmd_view)
    p = sub.add_parser("plot-results", help="Chamfer bands per method and a results table from eval outputs")
    p.add_argument("runs", nargs="+", help="folders holding eval_<method>.json (tactful eval --out)")
    p.add_argument("--out", default="runs/plots")
    p.set_defaults(fn=cmd_plot_results)
