"""Batched episodes with any policy: evaluation results and demonstration datasets.

A policy is `(policy_state, obs_state [k*D + k], key) -> (action, policy_state)`; the heuristic
carries memory, a learned actor carries none. `run_episodes` steps `num_envs` scenes for `steps`
control steps (no auto-reset: each scene runs one episode and then holds), returning each
episode's outcome and, with `record=True`, a compact demonstration record.

Demonstrations store each step's *newest* observation o_t (2171) and the critic's extra values,
not the k-long windows (10x smaller); `Demos.rows` rebuilds exactly the env's flat
observations from them (inside BC's jitted step, a minibatch at a time), so BC trains on what
the policy will see.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from tactful_jax import sim
from tactful_jax.envs.bin_search import OBS_SIZE, SAFETY_RULES


@struct.dataclass
class EpisodeResults:
    """One episode per scene, [num_envs] each."""

    success: jax.Array
    failure: jax.Array  # misidentified or safety
    chamfer_m: jax.Array  # target reconstruction Chamfer at the episode's end (-1: no points)
    init_distance_m: jax.Array
    target: jax.Array
    steps: jax.Array
    points: jax.Array
    chamfer_curve: np.ndarray | None = None  # [num_envs, T] target Chamfer per step (NaN: no points / done)
    misidentified: jax.Array | None = None  # a distractor identified with confidence (part of failure)
    safety: jax.Array | None = None  # a safety violation ended it (part of failure)
    timeout: jax.Array | None = None  # the task's horizon ended it
    unstable: jax.Array | None = None  # the physics became unstable
    # which safety rule held at the stop (more than one may): the tool outside the workspace box, an
    # arm link into the bin's walls, a hand link's force over the limit
    safety_workspace: jax.Array | None = None
    safety_arm_bin: jax.Array | None = None
    safety_force: jax.Array | None = None
    link_force_max_n: jax.Array | None = None  # the largest hand-link force at the episode's last step (N)
    # how far the target's frame (its footprint centre) moved from its reset pose by the episode's end
    # (m; `run_episodes`): a pushed, rolled or tipped target leaves its earlier points off it
    target_moved_m: np.ndarray | None = None


def episode_results(m: dict, target, chamfer_curve: np.ndarray | None = None) -> EpisodeResults:
    """The outcome of each episode from the env's final metrics `m` ({name: [B]}) and targets [B]."""
    return EpisodeResults(
        success=np.asarray(m["success"]),
        failure=np.asarray(m["failure_misidentified"] + m["failure_safety"]),
        chamfer_m=np.asarray(m["chamfer_m"]),
        init_distance_m=np.asarray(m["init_distance_m"]),
        target=np.asarray(target).astype(int),
        steps=np.asarray(m["steps"]),
        points=np.asarray(m["points"]),
        chamfer_curve=chamfer_curve,
        misidentified=np.asarray(m["failure_misidentified"]),
        safety=np.asarray(m["failure_safety"]),
        timeout=np.asarray(m["timeout"]),
        unstable=np.asarray(m["unstable"]),
        **{f"safety_{k}": np.asarray(m[f"safety_{k}"]) for k in SAFETY_RULES},
        link_force_max_n=np.asarray(m["link_force_max_n"]),
    )


ENDINGS = ("success", "misidentified", "safety", "timeout", "unstable")


def target_reach(curve: np.ndarray):
    """From the per-step target Chamfer [B, T] (NaN: no target point yet, or the episode over):
    whether each episode stored a point on the target [B] bool, the steps taken when the first came
    [B] (0 where none did) and its lowest Chamfer [B] (NaN where none did)."""
    seen = np.isfinite(curve)
    touched = seen.any(axis=1)
    if curve.shape[1] == 0:
        return touched, np.zeros(len(curve), int), np.full(len(curve), np.nan)
    first = np.where(touched, np.argmax(seen, axis=1) + 1, 0)
    low = np.where(touched, np.min(np.where(seen, curve, np.inf), axis=1), np.nan)
    return touched, first, low


def episode_rows(results: EpisodeResults, objects: tuple[str, ...]) -> list[dict]:
    """One row per episode (scene): its target object, how it ended (`ended`: the outcomes that
    held at its last step, usually one; none for an episode cut off by the caller's steps), the
    safety rules a stop broke, its length, the target's Chamfer (None: no points), points, Init Δ
    and the largest hand-link force at its last step. With the per-step Chamfer curve also when the
    target's first point was stored (`first_target_point_step`: the steps taken by then, None if
    never) and the lowest target Chamfer of the episode (`chamfer_min_m`: how near success, < 0.02 m
    held for 10 steps, it came), which tell a time-out that never touched the target from one that
    touched it late or did not cover it. From `run_episodes` also how far the target moved from its
    reset pose by the episode's end (`target_moved_m`)."""
    flag = lambda name, i: bool(np.asarray(getattr(results, name))[i] > 0)  # noqa: E731
    reach = None if results.chamfer_curve is None else target_reach(results.chamfer_curve)
    rows = []
    for i, t in enumerate(np.asarray(results.target).astype(int)):
        chamfer = float(results.chamfer_m[i])
        extra = {}
        if reach is not None:
            touched, first, low = (r[i] for r in reach)
            extra = {"first_target_point_step": int(first) if touched else None,
                     "chamfer_min_m": float(low) if touched else None}  # fmt: skip
        rows.append({
            "episode": i, "target": objects[t], "ended": [e for e in ENDINGS if flag(e, i)],
            "safety_rules": [k for k in SAFETY_RULES if flag(f"safety_{k}", i)], "steps": int(results.steps[i]),
            "chamfer_m": chamfer if chamfer >= 0 else None, "points": int(results.points[i]),
            "init_distance_m": float(results.init_distance_m[i]),
            "link_force_max_n": float(results.link_force_max_n[i]), **extra,
            **({} if results.target_moved_m is None else {"target_moved_m": float(results.target_moved_m[i])}),
        })  # fmt: skip
    return rows


def summarise(results: EpisodeResults, sel: np.ndarray) -> dict:
    """The episodes `sel` ([B] bool) of `results`: how many, success, Chamfer mean and std over those
    that gathered points (None where none did), Init Δ, how the others ended (failure = misidentified
    + safety stop; the horizon reached; unstable physics; an episode cut off by the caller's own
    steps is none of these), which safety rules stopped them (`safety_<rule>_rate`, of all the
    episodes; a stop may break several) and the mean episode length. With the per-step Chamfer curve
    also how the target was reached: the share of episodes that stored a point on it
    (`target_touched_rate`), of those that timed out without one (`timeout_untouched_rate`), the
    median step of the target's first point over the episodes that touched it and the mean of their
    lowest target Chamfer (`chamfer_min_m`; None where none touched it). From `run_episodes` also the
    median distance the target moved from its reset pose (`target_moved_m_median`)."""
    ch = results.chamfer_m[sel]
    ch = ch[ch >= 0]
    rate = lambda x: float(np.mean(x[sel] > 0))  # noqa: E731
    reached = {}
    if results.chamfer_curve is not None and results.chamfer_curve.shape[1] > 0:
        touched, first, low = target_reach(results.chamfer_curve[sel])
        first, low = first[touched], low[touched]
        reached = {
            "target_touched_rate": float(touched.mean()),
            "timeout_untouched_rate": float(np.mean((results.timeout[sel] > 0) & ~touched)),
            "first_target_point_step_median": float(np.median(first)) if len(first) else None,
            "chamfer_min_m": float(low.mean()) if len(low) else None,
        }  # fmt: skip
    return {
        "episodes": int(sel.sum()), "success_rate": rate(results.success),
        "chamfer_m": float(ch.mean()) if len(ch) else None, "chamfer_std_m": float(ch.std()) if len(ch) else None,
        "init_distance_m": float(results.init_distance_m[sel].mean()), "failure_rate": rate(results.failure),
        "misidentified_rate": rate(results.misidentified), "safety_rate": rate(results.safety),
        "timeout_rate": rate(results.timeout), "unstable_rate": rate(results.unstable),
        "steps_mean": float(results.steps[sel].mean()),
        **{f"safety_{k}_rate": rate(getattr(results, f"safety_{k}")) for k in SAFETY_RULES}, **reached,
        **({} if results.target_moved_m is None else
           {"target_moved_m_median": float(np.median(results.target_moved_m[sel])) if sel.any() else None}),
    }  # fmt: skip


@struct.dataclass
class Demos:
    """Steps of finished-or-running episodes, flattened over (scene, time) in time order per scene."""

    obs: np.ndarray  # [N, 2171] newest observation
    extra: np.ndarray  # [N, E] privileged extras (target pose)
    action: np.ndarray  # [N, A]
    episode: np.ndarray  # [N] int episode id
    t: np.ndarray  # [N] int step within the episode (0 = first action)
    history: int = struct.field(pytree_node=False)

    @property
    def window_size(self) -> int:
        """The length of a flat privileged observation: k*2171 + k + E."""
        return self.history * OBS_SIZE + self.history + self.extra.shape[1]

    def rows(self, index: jax.Array) -> jax.Array:
        """The env's flat privileged observations [n, k*2171 + k + E] of the samples `index` [n]
        (traceable: a jitted BC step builds its minibatch's windows from the newest observations
        on the device, so a dataset needs N x 2171 floats there, not N x k x 2171)."""
        k = self.history
        lag = k - 1 - jnp.arange(k)  # slot 0 is the oldest, slot k-1 the sample's own step
        src = index[:, None] - lag[None, :]
        ok = (jnp.asarray(self.t)[index][:, None] - lag[None, :] >= 0) & (src >= 0)
        src = jnp.maximum(src, 0)
        episode = jnp.asarray(self.episode)
        ok &= episode[src] == episode[index][:, None]
        hist = jnp.where(ok[..., None], jnp.asarray(self.obs, jnp.float32)[src], 0.0)
        extra = jnp.asarray(self.extra, jnp.float32)[index]
        return jnp.concatenate([hist.reshape(len(index), k * OBS_SIZE), ok.astype(jnp.float32), extra], axis=1)

    def windows(self, index: np.ndarray | None = None) -> np.ndarray:
        """`rows` on the host: all samples, or the given ones."""
        index = np.arange(len(self.t)) if index is None else np.asarray(index)
        return np.asarray(_rows(self, jnp.asarray(index)))

    def save(self, path) -> None:
        np.savez_compressed(path, obs=self.obs, extra=self.extra, action=self.action, episode=self.episode, t=self.t,
                            history=self.history)  # fmt: skip

    @staticmethod
    def load(path) -> Demos:
        with np.load(path) as z:
            missing = {"obs", "extra", "action", "episode", "t", "history"} - set(z.files)
            if missing:
                raise ValueError(f"{path} is not a demonstration file (missing {sorted(missing)})")
            return Demos(z["obs"], z["extra"], z["action"], z["episode"], z["t"], int(z["history"]))


_rows = jax.jit(Demos.rows)  # one wrapper: `windows` compiles once per index length


def broadcast_batch(tree, num_envs: int):
    """One scene's pytree (a policy's memory) repeated for `num_envs` scenes."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (num_envs, *jnp.shape(x))), tree)


def hold_finished(finished: jax.Array, new, old):
    """`old` for the scenes whose episode has finished ([B] bool), `new` for the others (per scene:
    under MuJoCo Warp the batch's contact buffer is not a per-scene leaf, `sim.where`)."""
    return jax.vmap(sim.where)(finished, new, old)


def chunk_sizes(steps: int, chunk: int) -> list[int]:
    """How a run's `steps` go in chunks of at most `chunk` steps, one compiled scan each: the
    largest divisor d of `steps` up to `chunk` where d is at least half as long as a chunk could be
    (min(steps, chunk)), so that one compile serves every chunk; otherwise (a prime count, say)
    full chunks and a shorter last one, which compiles once more."""
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    longest = min(steps, chunk)
    d = max((d for d in range(1, longest + 1) if steps % d == 0), default=0)
    if 2 * d >= longest:
        return [d] * (steps // d) if d else []
    return [longest] * (steps // longest) + [steps % longest]


def chunked(one: Callable, many: Callable, carry, keys: jax.Array, chunk: int, fetch: Callable,
            each: Callable | None = None):  # fmt: skip
    """Step a rollout over `keys` [T, 2], yielding (t, carry, record on the host) for each step t
    (the caller may stop after any). `one(carry, key)` -> (carry, record) is a step and
    `many(carry, keys [K, 2])` -> (carry, records [K, ...]) K of them in one compiled scan;
    `fetch(records)` picks what the host needs of them. With `each(t, carry, record, host record)`
    (the device's record and what `fetch` brought of it, one transfer) called after every step,
    the steps go one at a time; without it, in chunks (`chunk_sizes`), a chunk's records coming to
    the host in one transfer, each of its steps yielded with the chunk's last carry (a rollout
    holds its finished scenes, so a stop inside a chunk keeps their end)."""
    if each is not None:
        for t in range(len(keys)):
            carry, rec = one(carry, keys[t])
            host = jax.device_get(fetch(rec))
            each(t, carry, rec, host)
            yield t, carry, host
        return
    t0 = 0
    for size in chunk_sizes(len(keys), chunk):
        carry, recs = many(carry, keys[t0 : t0 + size])
        recs = jax.device_get(fetch(recs))
        for j in range(size):
            yield t0 + j, carry, {n: v[j] for n, v in recs.items()}
        t0 += size


def run_episodes(env, policy, policy_state, num_envs: int, steps: int, key: jax.Array, record: bool = False,
                 mesh=None, on_step=None, chunk: int = 50, on_progress=None, label=None,
                 batched_state: bool = False, scene_repeats: int = 1):  # fmt: skip
    """(EpisodeResults, Demos | None). `policy_state` is one scene's (broadcast to the batch), or with
    `batched_state` the batch's own ([num_envs, ...] leaves: scenes that differ, as DAgger's mixture).
    `label(policy_state) -> [num_envs, A]`, when given, is what the demonstrations record as each step's
    action in place of the action taken, read from the policy's state after the step (DAgger: the
    expert's action where the learner acts, `agents.dagger`).
    `scene_repeats`: the batch is that many groups of the same num_envs / scene_repeats scenes (the
    same reset keys, so the same bins, targets and sensor draws): with a batched state that differs
    between the groups, policies compared on the same scenes in one rollout (`heuristic.sweep`).
    `mesh` (`agents.sharding.data_mesh()`): split the scenes over its devices.
    `on_step(t, state, policy_state, action, done)`, when given, is called on the host after each step t
    (from 0) with the batch's env state and policy state after it, the actions taken and which episodes
    have ended [B] (NumPy): a diagnostic reads what it wants there; it steps one at a time. Without it
    the steps run `chunk` at most at a time (`chunk_sizes`) in one compiled scan whose records
    come to the host at once: the same episodes as stepping one at a time, to float rounding
    (tested), without a host round trip a step. `on_progress(n)`: n steps are done (a progress bar;
    a chunk's steps come together)."""
    sim.check_batch(getattr(env, "scene", None), num_envs)
    chunk_sizes(steps, chunk)  # a bad chunk fails before the reset compiles
    if scene_repeats < 1 or num_envs % scene_repeats:
        raise ValueError(f"scene_repeats {scene_repeats} must be >= 1 and divide the {num_envs} scenes")
    k_reset, k_run = jax.random.split(key)
    reset = jax.jit(jax.vmap(env.reset))
    state = reset(jnp.tile(jax.random.split(k_reset, num_envs // scene_repeats), (scene_repeats, 1)))
    pstate = policy_state if batched_state else broadcast_batch(policy_state, num_envs)
    if batched_state:
        bad = [jnp.shape(x) for x in jax.tree.leaves(pstate) if jnp.ndim(x) < 1 or jnp.shape(x)[0] != num_envs]
        if bad:
            raise ValueError(f"batched_state: every leaf of the policy state needs a leading axis of {num_envs} "
                             f"scenes, got shapes {bad}")  # fmt: skip
    if mesh is not None:
        from tactful_jax.agents import sharding

        sharding.check_divisible(num_envs, mesh, "the number of scenes")
        state, pstate = (jax.device_put(t, sharding.batch_shardings(t, num_envs, mesh)) for t in (state, pstate))
    k = env.config.history
    n_extra = env.observation_size["privileged_state"][0] - env.observation_size["state"][0]

    @jax.jit
    def one(carry, key):
        state, pstate, finished, last = carry
        action, pstate = jax.vmap(policy)(pstate, state.obs["state"], jax.random.split(key, num_envs))
        nxt = jax.vmap(env.step)(state, action)
        # A finished scene holds: keep its state and outcome.
        nxt = hold_finished(finished, nxt, state)
        done = (nxt.done > 0) | finished
        record_t = {
            "obs": state.obs["state"][:, (k - 1) * OBS_SIZE : k * OBS_SIZE],
            "extra": state.obs["privileged_state"][:, -n_extra:] if n_extra else jnp.zeros((num_envs, 0)),
            "action": action if label is None else label(pstate),
            **({} if label is None else {"taken": action}),  # the action taken, for on_step
            "active": ~finished,
            "done": done,
            "chamfer_m": nxt.metrics["chamfer_m"],
        }
        return (nxt, pstate, done, nxt.metrics), record_t

    @jax.jit
    def many(carry, keys):
        return jax.lax.scan(one, carry, keys)

    carry = start = (state, pstate, jnp.zeros(num_envs, bool), state.metrics)
    records, curve = [], []
    active = np.ones(num_envs, bool)  # on the host: done and Chamfer come each step (or chunk)
    keys = jax.random.split(k_run, steps)

    light = ("done", "chamfer_m")
    fetch = (lambda rec: {n: v for n, v in rec.items() if n != "taken"}) if record else (  # noqa: E731
        lambda rec: {n: rec[n] for n in light})  # fmt: skip
    each = None if on_step is None else (
        lambda t, c, rec, host: on_step(t, c[0], c[1], rec["taken" if label is not None else "action"],
                                        host["done"]))  # fmt: skip
    for t, carry, rec in chunked(one, many, start, keys, chunk, fetch, each):  # noqa: B007 (read after it)
        if on_progress is not None:
            on_progress(t + 1)
        done, c = rec.pop("done"), rec.pop("chamfer_m")
        curve.append(np.where(active & (c >= 0), c.astype(np.float64), np.nan))
        active = ~done
        if record:
            records.append(rec)
        if not active.any():
            break
    results = episode_results(carry[3], carry[0].pipeline_state.target,
                              np.stack(curve, axis=1) if curve else np.zeros((num_envs, 0)))  # fmt: skip
    scene = getattr(env, "scene", None)
    if scene is not None:  # the target's frame at the episode's end (a finished scene's state is held) and reset
        end, begin, target = carry[0].pipeline_state.sim, start[0].pipeline_state.sim, carry[0].pipeline_state.target
        pick = lambda s: np.take_along_axis(np.asarray(sim.object_positions(scene, s)),  # noqa: E731
                                            np.asarray(target).astype(int)[:, None, None], axis=1)[:, 0]  # fmt: skip
        results = results.replace(target_moved_m=np.linalg.norm(pick(end) - pick(begin), axis=-1))
    if not record:
        return results, None
    active = np.stack([r["active"] for r in records], axis=1)  # [B, T]
    stack = lambda name: np.stack([r[name] for r in records], axis=1)[active]  # noqa: E731
    t_idx = np.broadcast_to(np.arange(active.shape[1]), active.shape)[active]
    ep = np.broadcast_to(np.arange(num_envs)[:, None], active.shape)[active]
    demos = Demos(stack("obs"), stack("extra"), stack("action"), ep, t_idx, k)
    return results, demos
