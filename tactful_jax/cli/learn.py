"""`tactful collect-demos | pretrain-bc | train | eval`: the learning pipeline's jobs.

Each writes into `--out` (a run folder): the resolved `experiment.json`, its outputs, and for
`train` orbax checkpoints every `checkpoint_every` updates plus `metrics.jsonl` (one line per
update: losses, episode outcomes, env steps/s, `train_s` the wall time of the run's training
commands so far and the `device`) and TensorBoard event files; `train --resume` continues
exactly from the newest checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

from tactful_jax.cli.progress import progress

HEURISTIC = "heuristic"


def _experiment(args):
    from tactful_jax.agents.experiment import ExperimentConfig
    from tactful_jax.cli.config import load_config

    overrides = json.loads(args.set) if args.set else {}
    return load_config(args.config, overrides, cls=ExperimentConfig)


def _env(exp, task_overrides: dict | None = None):
    from tactful_jax.agents import make_env
    from tactful_jax.cli.config import load_config

    overrides = {"shape_completion": exp.shape_completion and exp.perception is not None, **(task_overrides or {})}
    task = load_config(exp.task, overrides)
    weights = exp.reward.weights(task.taxels.max_points, exp.reward_pair)
    env = make_env(task, perception=exp.perception, reward_weights=weights)
    if exp.guard.enabled:  # every policy of the experiment acts through the reflexes
        from tactful_jax.agents.guard import GuardedEnv

        env = GuardedEnv(env, exp.guard)
    return env


def _save_config(out: Path, exp) -> None:
    from tactful_jax.checkpoints import config_to_dict

    out.mkdir(parents=True, exist_ok=True)
    (out / "experiment.json").write_text(json.dumps(config_to_dict(exp), indent=2))


def _heuristic_policy(env, exp):
    from tactful_jax.agents import heuristic

    hcfg = heuristic.make_heuristic(env, exp.heuristic)
    return (lambda s, obs, key: heuristic.act(hcfg, s, obs)), heuristic.init_state(hcfg)


def heuristic_memory(env, exp):
    """The heuristic's memory as a student's targets: state -> [heuristic.MEMORY_FEATURES]."""
    from functools import partial

    from tactful_jax.agents import heuristic

    return partial(heuristic.memory_features, heuristic.make_heuristic(env, exp.heuristic))


def _advance(bar):
    """`run_episodes`' on_progress for a progress bar: n steps done."""
    return lambda n: bar.update(n - bar.n)


def cmd_collect_demos(args) -> int:
    import jax

    from tactful_jax.agents.rollout import run_episodes

    exp = _experiment(args)
    out = Path(args.out)
    _save_config(out, exp)
    env = _env(exp)
    policy, pstate = _heuristic_policy(env, exp)
    t0 = time.perf_counter()
    with progress(total=exp.demo_steps, desc="demonstrations", unit="step") as bar:
        results, demos = run_episodes(env, policy, pstate, exp.demo_envs, exp.demo_steps, jax.random.PRNGKey(exp.seed),
                                      record=True, mesh=_mesh(args), on_progress=_advance(bar))  # fmt: skip
    demos.save(out / "demos.npz")
    summary = {"samples": int(len(demos.t)), "episodes": exp.demo_envs, "success_rate": float(results.success.mean()),
               "wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip
    (out / "demos.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))
    return 0


def _networks(env, exp):
    from tactful_jax.envs.bin_search import OBS_SIZE
    from tactful_jax.networks import make_policy_networks

    extra = env.observation_size["privileged_state"][0] - env.observation_size["state"][0]
    return make_policy_networks(exp.ppo.policy, env.config.history, OBS_SIZE, env.action_size, extra)


def cmd_pretrain_bc(args) -> int:
    from tactful_jax.agents.rollout import Demos

    exp = _experiment(args)
    out = Path(args.out)
    demos_path = Path(args.demos)
    if not demos_path.is_file():
        raise ValueError(f"demonstrations {demos_path} not found (run `tactful collect-demos` first)")
    demos = Demos.load(demos_path)
    _save_config(out, exp)
    env = _env(exp)
    if demos.history != env.config.history:
        raise ValueError(f"demos were recorded with k = {demos.history}, the task has k = {env.config.history}")
    nets = _networks(env, exp)
    bc_cfg = dataclasses.replace(exp.bc, policy=exp.ppo.policy)
    rounds = bc_cfg.dagger_rounds
    if rounds:
        _check_dagger_resume(out, exp)
    res, log = _bc_stage(out, nets, demos, bc_cfg, 0, rounds)
    parts = [demos]
    for r in range(1, rounds + 1):  # DAgger: the expert labels the states the last fit's actor reaches
        parts.append(_dagger_round(out, env, exp, nets, bc_cfg, res, r, args))
        res, log = _bc_stage(out, nets, parts, bc_cfg, r, rounds, init=res if bc_cfg.dagger_warm_start else None)
    _save_bc(out / "bc", res, exp)
    (out / "bc_metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log))
    print(json.dumps({"bc": str(out / "bc"), **log[-1], **({"dagger_rounds": rounds} if rounds else {})}))
    return 0


def _check_dagger_resume(out: Path, exp) -> None:
    """DAgger's kept fits and rounds (out/dagger) go on only under the setting that made them (its
    `experiment.json` there; `bc.dagger_rounds` may grow): else refused, naming what differs. That file
    is also the experiment of the BC folders beside it (`tactful eval --run out/dagger/bc_0`: the fit on
    the demonstrations alone, the paper's BC)."""
    from tactful_jax.checkpoints import config_to_dict

    now = config_to_dict(exp)
    now["bc"] = {k: v for k, v in now["bc"].items() if k != "dagger_rounds"}
    path = out / "dagger" / "experiment.json"
    if path.is_file():
        saved = json.loads(path.read_text())
        diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
        if diff:
            raise ValueError(f"{out / 'dagger'} holds DAgger rounds of another setting (differs in {diff}): "
                             "use another --out, or remove that folder to start the rounds again")  # fmt: skip
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(now, indent=2))


def _save_bc(path: Path, res, exp) -> None:
    """The fit as a BC folder (one checkpoint, step 0). One already there (a command run again, DAgger
    with more rounds) is replaced once the new one is written whole."""
    import shutil

    from tactful_jax import checkpoints

    part = path.with_name(path.name + ".part")
    shutil.rmtree(part, ignore_errors=True)
    checkpoints.save(part, 0, {"params": res.params, "normalizer": res.normalizer}, exp)
    if path.exists():
        old = path.with_name(path.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        path.rename(old)
        part.rename(path)
        shutil.rmtree(old)
    else:
        part.rename(path)


def _bc_stage(out: Path, nets, data, bc_cfg, r: int, rounds: int, init=None):
    """BC fitted on `data` (the demonstrations, or a list: them and DAgger's rounds 1..r): (a result with
    `params` and `normalizer`, its per-epoch log); with `init` (the last fit: `bc.dagger_warm_start`) from
    it, for `bc.dagger_warm_epochs`. With DAgger rounds to come, each fit is kept in
    out/dagger/bc_<r> with its log, and a fit already kept is restored instead (a resumed command goes on
    from the last one; the rounds' samples are kept too). A fit on several parts logs, in its last epoch's
    row, `val_loss_parts`: its validation loss within each (the demonstrations, round 1, ...)."""
    import jax
    import jax.numpy as jnp

    from tactful_jax.agents import dagger
    from tactful_jax.agents.bc import BCResult, train_bc, validation_loss_by_part

    keep = out / "dagger" / f"bc_{r}" if rounds else None
    if keep is not None and (keep.parent / f"bc_{r}.jsonl").is_file():
        actor, normalizer = _bc_init(str(keep), nets)
        log = [json.loads(x) for x in (keep.parent / f"bc_{r}.jsonl").read_text().splitlines()]
        print(f"DAgger: BC fit {r} restored from {keep}", file=sys.stderr)
        return BCResult({**nets.init(jax.random.PRNGKey(0)), **actor}, normalizer, None, None), log
    sizes = [len(p.t) for p in data] if isinstance(data, list) else None
    data = dagger.concat(data) if sizes else data
    warm = init is not None
    desc = f"BC (DAgger fit {r} of {rounds}, {len(data.t)} samples{', warm' if warm else ''})" if rounds else "BC"
    epochs = bc_cfg.dagger_warm_epochs if warm else bc_cfg.epochs
    with progress(total=epochs, desc=desc, unit="epoch") as bar:

        def on_epoch(i, train_loss, val_loss):
            bar.update()
            bar.set_postfix(train=f"{train_loss:.4f}", val=f"{val_loss:.4f}")

        res = train_bc(nets, data, jnp.asarray(data.action), bc_cfg, on_epoch=on_epoch, init=init, epochs=epochs)
    log = [{"epoch": i, "train_loss": float(a), "val_loss": float(b), **({"dagger_fit": r} if rounds else {})}
           for i, (a, b) in enumerate(zip(res.train_loss, res.val_loss, strict=True))]  # fmt: skip
    if sizes and len(sizes) > 1:
        log[-1]["val_loss_parts"] = validation_loss_by_part(nets, res, data, sizes, bc_cfg)
    if keep is not None:
        _save_bc(keep, res, None)
        (keep.parent / f"bc_{r}.jsonl").write_text("".join(json.dumps(x) + "\n" for x in log))
    return res, log


def _dagger_round(out: Path, env, exp, nets, bc_cfg, res, r: int, args):
    """DAgger's round r: `demo_envs` scenes for `demo_steps` (new scenes each round), the expert
    driving each with probability dagger_beta ** r and the last fit's actor the others, the heuristic's
    action recorded at every step. Kept in out/dagger/round_<r>.npz and a row in
    out/dagger_metrics.jsonl (success by who drove; the last fit's L_BC on the states its actor reached,
    before it is fitted on them); a kept round is loaded instead."""
    import jax
    import numpy as np

    from tactful_jax.agents import dagger
    from tactful_jax.agents.bc import actor_policy, imitation_loss
    from tactful_jax.agents.rollout import Demos, run_episodes

    path = out / "dagger" / f"round_{r}.npz"
    if path.is_file():
        print(f"DAgger: round {r}'s samples loaded from {path}", file=sys.stderr)
        return Demos.load(path)
    beta = dagger.round_beta(bc_cfg.dagger_beta, r)
    expert, expert_state = _heuristic_policy(env, exp)
    learner = actor_policy(nets, res.params["actor"], res.normalizer, bc_cfg.policy.obs_clip)
    k_run, k_drive = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(exp.seed), r))
    start = dagger.init_mixture(expert_state, exp.demo_envs, env.action_size, beta, k_drive)
    t0 = time.perf_counter()
    with progress(total=exp.demo_steps, desc=f"DAgger round {r} (beta {beta:g})", unit="step") as bar:
        results, demos = run_episodes(env, dagger.mixture(learner, expert), start, exp.demo_envs, exp.demo_steps,
                                      k_run, record=True, mesh=_mesh(args), on_progress=_advance(bar),
                                      label=dagger.label, batched_state=True)  # fmt: skip
    drive, success = np.asarray(start.drive), np.asarray(results.success) > 0
    learner_steps = ~drive[demos.episode]
    row = {"round": r, "beta": beta, "samples": int(len(demos.t)), "expert_driven": int(drive.sum()),
           "success": float(success.mean()),
           "success_expert_driven": float(success[drive].mean()) if drive.any() else None,
           "success_learner_driven": float(success[~drive].mean()) if (~drive).any() else None,
           "learner_samples": int(learner_steps.sum()),
           "loss_on_learner_states": imitation_loss(nets, res.params["actor"], res.normalizer,
                                                    _select(demos, learner_steps), bc_cfg.policy.obs_clip,
                                                    bc_cfg.target_max) if learner_steps.any() else None,
           "wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    part = path.with_suffix(".part.npz")
    demos.save(part)
    part.replace(path)
    with (out / "dagger_metrics.jsonl").open("a") as f:
        f.write(json.dumps(row) + "\n")
    print(json.dumps(row), file=sys.stderr)
    return demos


def _select(demos, keep):
    """The samples `keep` ([N] bool) of `demos`, whole episodes (a window reads its episode's earlier steps)."""
    from tactful_jax.agents.rollout import Demos

    return Demos(demos.obs[keep], demos.extra[keep], demos.action[keep], demos.episode[keep], demos.t[keep],
                 demos.history)  # fmt: skip


def _bc_init(path: str, nets):
    import jax

    from tactful_jax import checkpoints
    from tactful_jax.agents.ppo import init_normalizer

    template = {"params": nets.init(jax.random.PRNGKey(0)), "normalizer": init_normalizer(nets.critic_obs_size)}
    _, restored = checkpoints.restore_latest(path, template)
    return {"actor": restored["params"]["actor"]}, restored["normalizer"]


def _mesh(args):
    """The data-parallel mesh for --devices (0: every device of every host; 1: none, plain jit)."""
    import jax

    from tactful_jax.agents import sharding

    if args.distributed:
        sharding.initialize_distributed()
    devices = jax.devices()
    if args.devices < 0 or args.devices > len(devices):
        raise ValueError(f"--devices {args.devices}: this run sees {len(devices)} device(s)")
    n = args.devices or len(devices)
    return sharding.data_mesh(devices[:n]) if n > 1 else None


CURVES = ("reward_per_step", "episode_success", "episode_chamfer_m", "episode_failure_safety",
          "episodes_ended", "rollout_contact_frac", "rollout_points",
          "approx_kl", "normalizer_kl", "obs_abs_max", "applied", "learning_rate", "entropy",
          "value_loss", "policy_loss", "env_steps_per_s")  # fmt: skip
"""What `training_curves.png` shows (those a run's last update logged)."""


def cmd_train(args) -> int:
    import jax
    import numpy as np

    from tactful_jax import checkpoints
    from tactful_jax.agents.ppo import make_ppo
    from tactful_jax.config_utils import build_config
    from tactful_jax.envs.bin_search import OBS_SIZE
    from tactful_jax.provenance import device_name
    from tactful_jax.viz import plots

    stop = _Stop(getattr(args, "max_minutes", 0.0))  # the limit counts from here, compiles included
    t_cmd = time.monotonic()
    out = Path(args.out)
    if args.resume:
        from tactful_jax.agents.experiment import ExperimentConfig
        from tactful_jax.cli.config import _deep_merge

        if not (out / "experiment.json").is_file():
            raise ValueError(f"{out} is not a training run (no experiment.json) to resume")
        extra = json.loads(args.set) if args.set else {}
        if set(extra) - {"ppo", "checkpoint_every"} or set(extra.get("ppo", {})) - {"total_updates"}:
            raise ValueError(f"--resume takes only ppo.total_updates and checkpoint_every in --set, got {extra}")
        raw = _deep_merge(json.loads((out / "experiment.json").read_text()), extra)
        exp = build_config(ExperimentConfig, raw)
        _save_config(out, exp)
    else:
        if checkpoints.latest_step(out) is not None:
            raise ValueError(f"{out} already holds checkpoints: pass --resume, or another --out")
        exp = _experiment(args)
        if exp.ppo.normalize_observations and not exp.ppo.update_normalizer and not args.bc:
            raise ValueError("ppo.update_normalizer false keeps the normaliser PPO starts from, and without --bc "
                             "that is the identity (mean 0, std 1): the observations would never be normalised. "
                             "Pass --bc, or set ppo.update_normalizer true")  # fmt: skip
        _save_config(out, exp)
    env = _env(exp)
    nets = _networks(env, exp)
    init_params, init_norm = _bc_init(args.bc, nets) if args.bc else (None, None)
    mesh = _mesh(args)
    ppo = make_ppo(env, exp.ppo, env.config.history, OBS_SIZE, init_params=init_params,
                   init_normalizer_state=init_norm, mesh=mesh)  # fmt: skip
    state = ppo.init(jax.random.PRNGKey(exp.seed))
    if args.resume:
        step, state = checkpoints.restore_latest(out, state)
        print(f"resumed {out} at update {step}", file=sys.stderr)
    writer = _tensorboard(out)
    t0, start, stopped = time.perf_counter(), int(state.update), None
    # train_s: the wall time of this run's training commands so far (the earlier ones' from the log)
    logged = plots.read_jsonl(out / "metrics.jsonl") if (out / "metrics.jsonl").is_file() else []
    before_s, device = max((r.get("train_s", 0.0) for r in logged), default=0.0), device_name()
    n_steps = exp.ppo.epochs * exp.ppo.num_minibatches  # minibatch steps an update; taken: not KL-stopped
    t_loop = time.monotonic()
    with stop, (out / "metrics.jsonl").open("a") as log:
        while int(state.update) < exp.ppo.total_updates:
            state, metrics = ppo.update(state)
            u = int(state.update)
            rec = {"update": u, "env_steps": float(state.env_steps), **{k: float(v) for k, v in metrics.items()}}
            if u == start + 1:  # the first update includes compilation: time from its end
                t0 = time.perf_counter()
                # this command's fixed costs: env, networks, BC restore, init / resume; the first update (its
                # compile, or the persistent cache's load, and one update)
                rec["startup_s"], rec["first_update_s"] = t_loop - t_cmd, time.monotonic() - t_loop
            rate = (u - start - 1) * exp.ppo.num_envs * exp.ppo.unroll_length / max(time.perf_counter() - t0, 1e-9)
            rec["env_steps_per_s"] = rate if u > start + 1 else float("nan")
            rec["train_s"], rec["device"] = before_s + time.monotonic() - t_cmd, device
            log.write(json.dumps(rec) + "\n")
            log.flush()
            for k, v in rec.items():
                if writer is not None and isinstance(v, float) and np.isfinite(v):
                    writer.add_scalar(k, v, u)
            msg = (f"[{u}/{exp.ppo.total_updates}] reward/step {rec['reward_per_step']:.4f} kl {rec['approx_kl']:.4f} "
                   f"lr {rec['learning_rate']:.2e} steps {round(rec['applied'] * n_steps)}/{n_steps}")  # fmt: skip
            if "rollout_contact_frac" in rec:  # is the policy touching anything (no episode need have ended)
                msg += f" touching {rec['rollout_contact_frac']:.1%} of steps, {rec['rollout_points']:.0f} points"
            print(f"\r{msg} {rec['env_steps_per_s']:.0f} env steps/s", end="", file=sys.stderr)
            stopped = stop.reason() if u < exp.ppo.total_updates else None
            if u % exp.checkpoint_every == 0 or u == exp.ppo.total_updates or stopped:
                checkpoints.save(out, u, state, exp)
            if stopped:
                print(f"\nstopped after update {u} of {exp.ppo.total_updates} ({stopped}), checkpoint saved: "
                      f"`tactful train --out {out} --resume` goes on", file=sys.stderr)  # fmt: skip
                break
    if writer is not None:
        writer.close()
    print(file=sys.stderr)
    rows = plots.read_jsonl(out / "metrics.jsonl")
    curves = plots.training_curves(rows, out / "training_curves.png", keys=tuple(k for k in CURVES if k in rows[-1]))
    print(json.dumps({"run": str(out), "updates": int(state.update), "env_steps": float(state.env_steps),
                      "curves": str(curves), "stopped": stopped}))  # fmt: skip
    return STOPPED if stopped else 0


STOPPED = 3
"""`tactful train`'s exit status when it stopped before its last update (`--max-minutes`, SIGTERM,
Ctrl-C), its checkpoint saved: `--resume` goes on."""


def check_max_minutes(max_minutes: float | None) -> None:
    """`--max-minutes` (train, ablate): a duration, 0 or None for no limit."""
    if max_minutes is not None and not max_minutes >= 0:
        raise ValueError(f"--max-minutes must be >= 0 (0: no limit), got {max_minutes}")


class _Stop:
    """When a training should stop early, its checkpoint saved: after `max_minutes` (0 or None: no
    limit; an update that has begun finishes), or at SIGTERM (`timeout`, a cluster's preemption) or
    SIGINT (Ctrl-C) while it is held (a `with` block; main thread only: elsewhere signals are left
    as they were). `reason()`: why, or None."""

    def __init__(self, max_minutes: float | None):
        check_max_minutes(max_minutes)
        self.max_minutes, self.t0, self.signal, self._old = max_minutes or None, time.monotonic(), None, {}

    def __enter__(self):
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old[sig] = signal.signal(sig, self._on_signal)
        return self

    def __exit__(self, *exc):
        import signal

        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}
        return False

    def _on_signal(self, signum, frame):
        import signal

        if self.signal is not None:  # a second one: stop now, as without this handler
            raise KeyboardInterrupt
        self.signal = signal.Signals(signum).name

    def reason(self) -> str | None:
        if self.signal is not None:
            return self.signal
        if self.max_minutes is not None and time.monotonic() - self.t0 >= 60 * self.max_minutes:
            return f"--max-minutes {self.max_minutes:g}"
        return None


def _tensorboard(out: Path):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:  # optional: metrics.jsonl is always written
        return None
    return SummaryWriter(str(out / "tb"))


def run_experiment(run_arg: str, args):
    """(experiment config, is_bc) of a training run, a BC folder (…/bc) or 'heuristic' (which
    uses --config/--set)."""
    from tactful_jax.agents.experiment import ExperimentConfig
    from tactful_jax.config_utils import build_config

    if run_arg == HEURISTIC:
        return _experiment(args), False
    run = Path(run_arg)
    is_bc = not (run / "experiment.json").is_file() and (run.parent / "experiment.json").is_file()
    path = run.parent / "experiment.json" if is_bc else run / "experiment.json"
    if not path.is_file():
        raise ValueError(f"{run_arg} is not a training or BC run (no experiment.json); or pass 'heuristic'")
    return build_config(ExperimentConfig, json.loads(path.read_text())), is_bc


def load_policy(run_arg: str, args):
    """(experiment, env, policy, policy_state, method) for a training run, a BC folder (…/bc) or
    'heuristic' (which uses --config/--set). The policy is `(state, obs_state, key) -> (action, state)`."""
    import jax

    from tactful_jax import checkpoints
    from tactful_jax.agents.ppo import make_ppo

    exp, is_bc = run_experiment(run_arg, args)
    objects = getattr(args, "objects", None)  # eval --objects: another bin (the held-out objects, say)
    env = _env(exp, {"scene": {"objects": list(objects)}} if objects else None)
    if run_arg == HEURISTIC:
        policy, pstate = _heuristic_policy(env, exp)
        return exp, env, policy, pstate, HEURISTIC
    from tactful_jax.envs.bin_search import OBS_SIZE

    nets = _networks(env, exp)  # observation and action sizes do not depend on the bin's objects
    if is_bc:  # the actor as BC fitted it (its normaliser and clip), as a DAgger round runs it
        from tactful_jax.agents.bc import actor_policy

        actor, norm = _bc_init(run_arg, nets)
        return exp, env, actor_policy(nets, actor["actor"], norm, exp.ppo.policy.obs_clip), jax.numpy.zeros(()), "bc"
    # A PPO checkpoint holds its training scenes (every object's bodies): its template (shapes only,
    # `jax.eval_shape`: no scenes are reset) comes from the run's own env, and the policy acts in `env`.
    run_env = _env(exp) if objects else env
    ppo = make_ppo(run_env, exp.ppo, env.config.history, OBS_SIZE)  # the template matches the run
    _, state = checkpoints.restore_latest(run_arg, jax.eval_shape(ppo.init, jax.random.PRNGKey(0)))
    params, norm = state.params, state.normalizer

    def policy(s, obs, key):
        priv_like = jax.numpy.concatenate([obs, jax.numpy.zeros(nets.critic_obs_size - obs.shape[-1])])
        return nets.mode(params, ppo.policy_obs(norm, priv_like)), s

    return exp, env, policy, jax.numpy.zeros(()), "ppo"


def evaluate(run: str, args, envs: int, steps: int, seed: int):
    """(env, episode results, experiment, policy kind) of `envs` episodes of at most `steps` steps (0: the
    config's eval sizes) of a run, a BC folder or the heuristic (configured by args.config/set)."""
    import jax

    from tactful_jax.agents.rollout import run_episodes

    if envs < 0 or steps < 0:
        raise ValueError("--envs and --steps must be >= 0 (0: the config's)")
    exp, env, policy, pstate, kind = load_policy(run, args)
    steps = steps or exp.eval_steps
    with progress(total=steps, desc="evaluation", unit="step") as bar:
        results, _ = run_episodes(env, policy, pstate, envs or exp.eval_envs, steps, jax.random.PRNGKey(seed),
                                  mesh=_mesh(args), on_progress=_advance(bar))  # fmt: skip
    return env, results, exp, kind


def sweep_tunings(base, sweep: str) -> list:
    """The heuristic tunings of `eval --sweep`: the experiment's own (`base`), then each of the JSON
    list's objects applied over it (`HeuristicTuning` fields, validated as the experiment's are)."""
    import dataclasses

    from tactful_jax.agents import heuristic

    try:
        variants = json.loads(sweep)
    except json.JSONDecodeError as e:
        raise ValueError(f"--sweep must be a JSON list of heuristic overrides, got {sweep!r}: {e}") from None
    if not isinstance(variants, list) or not variants or not all(isinstance(v, dict) for v in variants):
        raise ValueError(f"--sweep must be a non-empty JSON list of objects (heuristic overrides), got {sweep!r}")
    names = {f.name for f in dataclasses.fields(heuristic.HeuristicTuning)}
    tunings = [base]
    for v in variants:
        unknown = sorted(set(v) - names)
        if unknown:
            raise ValueError(f"--sweep: unknown heuristic field(s) {unknown} (known: {sorted(names)})")
        tunings.append(dataclasses.replace(base, **v))
    labels = [heuristic.label(t) for t in tunings]
    if len(set(labels)) < len(labels):
        raise ValueError(f"--sweep: tunings repeat ({labels}): each variant must differ from the experiment's and "
                         "from the others")  # fmt: skip
    return tunings


def repeated_methods(tunings: list, repeats: int) -> list[tuple[str, object]]:
    """[(method, tuning)] of `eval --repeats`: every tuning `repeats` times over, the first time under
    its own label, the r-th time after under `<label>_repeat_<r>` (r from 1)."""
    from tactful_jax.agents import heuristic

    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"--repeats must be an integer >= 1 (1: each method once), got {repeats!r}")
    return [(heuristic.label(t) + (f"_repeat_{r}" if r else ""), t) for r in range(repeats) for t in tunings]


def evaluate_sweep(args, envs: int, steps: int, seed: int) -> tuple:
    """(env, [(method, episode results)], experiment): the experiment's heuristic and each tuning of
    `args.sweep` on the same `envs` scenes each, in one compiled rollout (`heuristic.sweep`: they may
    differ only in its SWEEP_KNOBS); with `args.repeats` R, every one of them R times over on those
    scenes (`repeated_methods`): one run's spread (benchmarks/repeat_runs.py) in the same rollout."""
    import jax
    import jax.numpy as jnp

    from tactful_jax.agents import heuristic
    from tactful_jax.agents.rollout import run_episodes

    if envs < 0 or steps < 0:
        raise ValueError("--envs and --steps must be >= 0 (0: the config's)")
    repeats = getattr(args, "repeats", 1)
    if args.run != HEURISTIC:
        what = "--sweep" if args.sweep else "--repeats"
        raise ValueError(f"{what} evaluates tunings of the heuristic (--run heuristic), not {args.run!r}")
    base = run_experiment(HEURISTIC, args)[0].heuristic
    methods = repeated_methods(sweep_tunings(base, args.sweep) if args.sweep else [base], repeats)  # before any env
    tunings = [t for _, t in methods]
    exp, env, *_ = load_policy(HEURISTIC, args)
    hcfg, states = heuristic.sweep([heuristic.make_heuristic(env, t) for t in tunings])
    n, steps = envs or exp.eval_envs, steps or exp.eval_steps
    pstate = jax.tree.map(lambda x: jnp.repeat(x, n, axis=0), states)  # scenes [i*n, (i+1)*n): tuning i
    with progress(total=steps, desc="evaluation", unit="step") as bar:
        results, _ = run_episodes(env, lambda s, obs, key: heuristic.act(hcfg, s, obs), pstate, n * len(tunings),
                                  steps, jax.random.PRNGKey(seed), mesh=_mesh(args), on_progress=_advance(bar),
                                  batched_state=True, scene_repeats=len(tunings))  # fmt: skip
    part = lambda i: jax.tree.map(lambda x: x[i * n : (i + 1) * n], results)  # noqa: E731
    return env, [(method, part(i)) for i, (method, _) in enumerate(methods)], exp


def cmd_eval(args) -> int:
    from tactful_jax.agents import heuristic

    if getattr(args, "sweep", None) or getattr(args, "repeats", 1) != 1:
        env, evaluated, _ = evaluate_sweep(args, args.envs, args.steps, args.seed)
    else:
        env, results, exp, kind = evaluate(args.run, args, args.envs, args.steps, args.seed)
        evaluated = [(heuristic.label(exp.heuristic) if kind == HEURISTIC else args.method, results)]
    out = Path(args.out) if args.out else None
    tables = []
    for method, results in evaluated:
        rows = evaluation_table(env, results, method)
        tables += rows
        if out:
            _write_evaluation(out, env, results, method, rows)
    print(json.dumps(tables, indent=2))
    return 0


def _write_evaluation(out: Path, env, results, method: str, rows: list[dict]) -> None:
    """eval_<method>.json (the table), episodes_<method>.jsonl, chamfer_<method>.npy and the plots."""
    import numpy as np

    from tactful_jax.agents import rollout
    from tactful_jax.viz import plots

    out.mkdir(parents=True, exist_ok=True)
    (out / f"eval_{method}.json").write_text(json.dumps(rows, indent=2))
    episodes = rollout.episode_rows(results, tuple(env.config.scene.objects))
    (out / f"episodes_{method}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in episodes))
    np.save(out / f"chamfer_{method}.npy", results.chamfer_curve)
    plots.chamfer_bands({method: results.chamfer_curve}, out / f"chamfer_{method}.png",
                        env.config.scene.control_dt_s)  # fmt: skip
    plots.results_table(rows, out / f"eval_{method}.png", plots.TABLE_COLUMNS)


def evaluation_table(env, results, method: str) -> list[dict]:
    """Per target object: success rate, Chamfer mean/std over episodes that gathered points, Init Δ;
    with the bin's objects and whether the target is one of the library's held-out objects (which no
    perception model or default config is trained on)."""
    from tactful_jax.agents.rollout import summarise
    from tactful_jax.sim.objects import HELD_OUT_OBJECTS

    objects = list(env.config.scene.objects)
    return [{"method": method, "object": name, **summarise(results, results.target == i), "bin": objects,
             "held_out": name in HELD_OUT_OBJECTS}
            for i, name in enumerate(objects) if (results.target == i).any()]  # fmt: skip


def add_parsers(sub, cache_arg) -> None:
    def common(p, default_config="experiment_smoke"):
        p.add_argument("--config", default=default_config, help="experiment config in configs/ or a JSON path")
        p.add_argument("--set", default="", help='JSON overrides, e.g. \'{"ppo": {"total_updates": 5}}\'')
        p.add_argument("--out", default="runs/experiment", help="run folder")
        p.add_argument("--devices", type=int, default=0, help="shard the scenes over this many devices (0: all)")
        p.add_argument("--distributed", action="store_true", help="join a multi-host run (jax.distributed.initialize)")
        cache_arg(p)

    d = sub.add_parser("collect-demos", help="record the heuristic expert in parallel scenes (demos.npz)")
    common(d)
    d.set_defaults(fn=cmd_collect_demos)
    b = sub.add_parser("pretrain-bc", help="behaviour cloning on recorded demonstrations")
    common(b)
    b.add_argument("--demos", default="runs/experiment/demos.npz")
    b.set_defaults(fn=cmd_pretrain_bc)
    t = sub.add_parser("train", help="PPO (asymmetric transformer critic), optionally from a BC actor")
    common(t)
    t.add_argument("--bc", default="", help="BC folder (…/bc) whose actor and normaliser initialise PPO")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its newest checkpoint")
    t.add_argument("--max-minutes", type=float, default=0.0,
                   help="stop after the update that passes this long from the start, saving a checkpoint; 0 = "
                        f"no limit (SIGTERM and Ctrl-C stop it the same way; exit status {STOPPED}); --resume goes "
                        "on")  # fmt: skip
    t.set_defaults(fn=cmd_train)
    e = sub.add_parser("eval", help="per-object success, Chamfer mean/std, Init Δ for a run or the heuristic")
    common(e)
    e.add_argument("--run", default=HEURISTIC, help="a training run folder, a BC folder (…/bc), or 'heuristic'")
    e.add_argument("--method", default="ours", help="label in the table (ours, bc, rl_no_bc)")
    e.add_argument("--envs", type=int, default=0, help="episodes (default: the config's eval_envs)")
    e.add_argument("--steps", type=int, default=0, help="steps per episode at most (default: eval_steps)")
    e.add_argument("--seed", type=int, default=123)
    e.add_argument("--objects", nargs="+", default=None, metavar="NAME",
                   help="the bin's objects for this evaluation (default: the run's task's), e.g. the held-out "
                        "sphere bottle torus; any library object")  # fmt: skip
    e.add_argument("--sweep", default="", metavar="JSON",
                   help="with --run heuristic: also these tunings (a JSON list of heuristic overrides, e.g. "
                        "'[{\"explore_steps\": 480}, {\"stall_steps\": 80}]'), each on the same --envs scenes, "
                        "in one compiled rollout (they may differ only in heuristic.SWEEP_KNOBS)")  # fmt: skip
    e.add_argument("--repeats", type=int, default=1,
                   help="with --run heuristic: evaluate it (and each --sweep tuning) this many times over on the "
                        "same scenes in that rollout, the repeats named <method>_repeat_<r>: GPU runs of the same "
                        "scenes differ (benchmarks/repeat_runs.py reads the spread)")  # fmt: skip
    e.set_defaults(fn=cmd_eval)
