"""PNG plots the train, eval and view commands write (matplotlib, headless `Agg`)."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

TABLE_COLUMNS = ("method", "object", "episodes", "success_rate", "chamfer_m", "chamfer_std_m", "init_distance_m")
METHOD_COLOURS = {"ours": "tab:red", "rl_no_bc": "tab:orange", "bc": "tab:blue", "heuristic": "tab:gray",
                  "teacher": "tab:purple", "student": "tab:green"}  # fmt: skip


def read_jsonl(path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path} not found")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def training_curves(rows: list[dict], path, x: str = "update", keys: tuple[str, ...] | None = None) -> Path:
    """One panel per metric over `x` (from metrics.jsonl rows)."""
    if not rows:
        raise ValueError("no metrics to plot")
    keys = keys or tuple(k for k, v in rows[-1].items() if k != x and isinstance(v, int | float))[:9]
    n = len(keys)
    cols = min(3, n)
    fig, axes = plt.subplots((n + cols - 1) // cols, cols, figsize=(4 * cols, 2.8 * ((n + cols - 1) // cols)),
                             squeeze=False)  # fmt: skip
    xs = [r.get(x, i) for i, r in enumerate(rows)]
    for ax, k in zip(axes.flat, keys, strict=False):
        ys = [r.get(k, np.nan) for r in rows]
        ax.plot(xs, [np.nan if y is None else y for y in ys], color="tab:red")
        ax.set_title(k, fontsize=9)
        ax.set_xlabel(x, fontsize=8)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    return _save(fig, path)


def chamfer_bands(curves: dict[str, np.ndarray], path, dt_s: float | None = None) -> Path:
    """The paper-style figure: Chamfer over the episode, mean and a +- std band per method.

    curves: method -> [episodes, T] Chamfer (m), NaN where an episode had no points yet."""
    if not curves:
        raise ValueError("no Chamfer curves to plot")
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for method, c in curves.items():
        c = np.asarray(c, float)
        t = np.arange(c.shape[1]) * (dt_s or 1.0)
        with warnings.catch_warnings():  # steps where no episode has points yet are NaN: fine
            warnings.simplefilter("ignore", RuntimeWarning)
            mean, std = np.nanmean(c, 0), np.nanstd(c, 0)
        colour = METHOD_COLOURS.get(method)
        ax.plot(t, mean, label=f"{method} ({c.shape[0]} episodes)", color=colour)
        ax.fill_between(t, mean - std, mean + std, alpha=0.2, color=colour)
    ax.set_xlabel("time (s)" if dt_s else "step")
    ax.set_ylabel("Chamfer-L2 to the target (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def results_table(rows: list[dict], path, columns: tuple[str, ...], title: str = "") -> Path:
    """A results table as an image (rows: dicts with the given columns)."""
    if not rows:
        raise ValueError("no rows for the table")

    def fmt(v):
        if v is None:
            return "-"
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    fig, ax = plt.subplots(figsize=(1.6 * len(columns), 0.45 * (len(rows) + 2)))
    ax.axis("off")
    table = ax.table(cellText=[[fmt(r.get(c)) for c in columns] for r in rows], colLabels=list(columns),
                     loc="center", cellLoc="center")  # fmt: skip
    table.auto_set_font_size(False)
    table.set_fontsize(8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def training_chamfer(runs: dict[str, list[dict]], path) -> Path:
    """The paper's Fig. 5(a): episode-end Chamfer over training, one panel per target object, a
    line per run (metrics.jsonl rows with `episode_chamfer_m/<object>`), against the episodes
    completed so far."""
    prefix = "episode_chamfer_m/"
    objects = sorted({k[len(prefix) :] for rows in runs.values() for r in rows for k in r if k.startswith(prefix)})
    if not objects:
        raise ValueError("no per-object episode Chamfer in these runs' metrics (episode_chamfer_m/<object>)")
    fig, axes = plt.subplots(1, len(objects), figsize=(3.4 * len(objects), 3.0), squeeze=False, sharey=True)
    for ax, obj in zip(axes[0], objects, strict=True):
        for name, rows in runs.items():
            episodes = np.cumsum([r.get("episodes_done", 0.0) for r in rows])
            v = np.asarray([r.get(prefix + obj, np.nan) for r in rows], float)
            ok = np.isfinite(v)
            ax.plot(episodes[ok], v[ok], marker=".", label=name, color=METHOD_COLOURS.get(name))
        ax.set_title(obj, fontsize=9)
        ax.set_xlabel("training episodes")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("episode Chamfer-L2 (m)")
    axes[0, -1].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def episode_series(series: dict[str, np.ndarray], path, dt_s: float) -> Path:
    """Rewards, Chamfer and counts of one episode (the view command)."""
    keys = [k for k in series if len(series[k])]
    fig, axes = plt.subplots(len(keys), 1, figsize=(6, 1.5 * len(keys)), sharex=True, squeeze=False)
    for ax, k in zip(axes[:, 0], keys, strict=True):
        v = np.asarray(series[k], float)
        if k == "chamfer_m":
            v = np.where(v < 0, np.nan, v)
        ax.plot(np.arange(len(v)) * dt_s, v, color="tab:red" if k == "chamfer_m" else "tab:blue")
        ax.set_ylabel(k, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
