"""`tactful distill | export-student | run`: the hardware student and its loop.

distill         DAgger from a teacher (a training run, a BC folder or 'heuristic') into a small
                student that sees only what the robot gives; writes the student's checkpoint,
                `distill_metrics.jsonl`, the NumPy artefact (`student/`) and `distill_eval.json`
                (student vs teacher, with and without sensor randomisation). Each round and each
                evaluation is kept as it ends: the same command on the same --out resumes
export-student  re-export the NumPy artefact from a distill run's checkpoint
run             drive the fixed-rate hardware loop with an artefact against the simulated robot
"""

from __future__ import annotations

import json
from pathlib import Path


def _distill_config(args):
    from tactful_jax.agents.distill import DistillConfig
    from tactful_jax.cli.config import load_config

    return load_config(args.distill_config, json.loads(args.distill_set) if args.distill_set else {}, cls=DistillConfig)


def eval_rollout(exp, student, teacher, dcfg, envs: int, randomised: bool):
    """(env, rollout) for evaluating a student and its teacher on `envs` scenes, with or without the
    sensor model's randomisation (and then the latency too, if `dcfg.randomize_latency`)."""
    from tactful_jax.agents import distill as ds
    from tactful_jax.cli.learn import _env

    env = _env(exp, {"randomize_sensor": randomised})
    return env, ds.make_rollout(env, student, teacher, envs, randomised and dcfg.randomize_latency)


def compare(exp, student, params, teacher, tstate, dcfg, seed: int = 7, parts: Path | None = None) -> list[dict]:
    """Student vs teacher success and Chamfer, with and without sensor randomisation (same scenes).
    With `parts`, each evaluation's row is kept there as it ends (`sensor_randomisation_<r>_<who>.json`)
    and reused by a later call for the same evaluation (eval_envs, eval_steps, seed, and the
    experiment's heuristic tuning where it is not the default) and, for the student's, the same
    student (rounds), so a cut-off run evaluates only what is missing.
    Each row names the code and device that measured it (`measured_commit`, `measured_device`)."""
    import dataclasses

    import jax

    from tactful_jax.agents import distill as ds
    from tactful_jax.agents.heuristic import HeuristicTuning
    from tactful_jax.provenance import code_revision, device_name

    # a heuristic teacher's knobs change its episodes, the default's too (explore_steps' default went
    # from 480 to 240): parts kept without them in their tag are from an older default, evaluated again
    tuning = getattr(exp, "heuristic", None)
    tuned = {"heuristic": dataclasses.asdict(tuning)} if isinstance(tuning, HeuristicTuning) else {}
    measured = {"measured_commit": code_revision(), "measured_device": device_name()}
    rows = []
    for randomised in (False, True):
        env = rollout = None
        res = {}
        for who in ("teacher", "student"):
            tag = {"eval_envs": dcfg.eval_envs, "eval_steps": dcfg.eval_steps, "seed": seed, **tuned}
            if who == "student":  # the teacher's episodes do not depend on the student
                tag["rounds"] = dcfg.rounds
            name = f"sensor_randomisation_{str(randomised).lower()}_{who}.json"
            part = parts / name if parts is not None else None
            kept = json.loads(part.read_text()) if part is not None and part.is_file() else None
            if kept is not None and kept["for"] == tag:
                res[who] = kept["row"]
                continue
            if rollout is None:
                env, rollout = eval_rollout(exp, student, teacher, dcfg, dcfg.eval_envs, randomised)
            steps = dcfg.eval_steps or env.config.horizon
            got = ds.evaluate(rollout, params, tstate, steps, jax.random.PRNGKey(seed), drive_teacher=who == "teacher")
            row = {"method": who, "sensor_randomisation": randomised, "steps": steps, **got, **measured}
            if part is not None:
                part.parent.mkdir(parents=True, exist_ok=True)
                part.write_text(json.dumps({"for": tag, "row": row}, indent=2))
            res[who] = row
        t, s = res["teacher"]["success_rate"], res["student"]["success_rate"]
        rows += [res["teacher"], res["student"]]
        rows.append({"method": "student", "sensor_randomisation": randomised, "metric": "student_success_ratio",
                     "value": s / t if t > 0 else None, "teacher_success_rate": t, "steps": res["student"]["steps"],
                     "episodes": res["student"]["episodes"]})  # fmt: skip
    return rows


def cmd_distill(args) -> int:
    from tactful_jax import checkpoints
    from tactful_jax.agents import distill as ds
    from tactful_jax.cli.config import config_from_dict
    from tactful_jax.cli.learn import HEURISTIC, heuristic_memory, load_policy

    out = Path(args.out)
    exp, env, teacher, tstate, kind = load_policy(args.teacher, args)
    dcfg = _distill_config(args)
    provenance = {"teacher": args.teacher, "teacher_kind": kind, "task": exp.task}
    # a call ran here before (its rounds, or a round's samples saved before its fit, go on): ds.distill
    # checks the distill config; the teacher and task are checked here
    resuming = (out / "checkpoint" / "manifest.json").is_file()
    if resuming:
        saved = checkpoints.read_manifest(out / "checkpoint")
        saved_exp = json.loads((out / "experiment.json").read_text()) if (out / "experiment.json").is_file() else None
        if saved_exp is not None:  # through today's config: a field added since (with its default) is no change
            saved_exp = checkpoints.config_to_dict(config_from_dict(type(exp), saved_exp))
        if saved.get("teacher") != args.teacher or saved_exp != checkpoints.config_to_dict(exp):
            raise ValueError(f"{out} holds a distillation from another teacher or experiment "
                             f"({saved.get('teacher')!r}); use another --out")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    (out / "experiment.json").write_text(json.dumps(checkpoints.config_to_dict(exp), indent=2))
    (out / "checkpoint").mkdir(exist_ok=True)
    (out / "checkpoint" / "manifest.json").write_text(json.dumps(provenance, indent=2))
    log = (out / "distill_metrics.jsonl").open("a" if resuming else "w")

    def record(row):  # distill_metrics.jsonl: one line per round (a resumed run's note is printed only)
        if "round" in row:
            log.write(json.dumps(row) + "\n")
            log.flush()
        print(json.dumps(row), flush=True)

    memory = heuristic_memory(env, exp) if kind == HEURISTIC and dcfg.student.memory_targets else None
    student, params, history = ds.distill(env, teacher, tstate, dcfg, log=record, run_dir=out, teacher_memory=memory)
    log.close()
    # the saved rounds are the record: a call cut off between saving a round and logging it left a gap
    (out / "distill_metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in history))
    ds.export(out / "student", env, student, params, provenance)
    rows = compare(exp, student, params, teacher, tstate, dcfg, parts=out / "distill_eval_parts")
    (out / "distill_eval.json").write_text(json.dumps(rows, indent=2))
    print(json.dumps({"student": str(out / "student"), "eval": rows}, indent=2))
    return 0


def _restore(run: Path):
    import jax

    from tactful_jax import checkpoints
    from tactful_jax.agents import distill as ds
    from tactful_jax.agents.experiment import ExperimentConfig
    from tactful_jax.cli.learn import _env
    from tactful_jax.config_utils import build_config

    if not (run / "experiment.json").is_file():
        raise ValueError(f"{run} is not a distill run (no experiment.json; run `tactful distill` first)")
    exp = build_config(ExperimentConfig, json.loads((run / "experiment.json").read_text()))
    dcfg = build_config(ds.DistillConfig, checkpoints.read_config(run / "checkpoint"))
    env = _env(exp)
    student = ds.make_student(env, dcfg.student)
    _, state = checkpoints.restore_latest(
        run / "checkpoint", {"params": ds.init_params(student, jax.random.PRNGKey(0))}
    )
    return exp, env, student, state["params"], checkpoints.read_manifest(run / "checkpoint")


def heuristic_taught_rollout(run: Path, envs: int = 0, randomised: bool = False, guard=False):
    """(experiment, env, rollout, student, params, teacher state, distill config) to evaluate again
    a finished heuristic-taught distill run's newest student beside its teacher on `envs` scenes
    (0: the run's eval_envs), with or without the sensor randomisation, with `guard` (True: the
    default `GuardConfig`, or a `GuardConfig`) the contact reflexes instead of its own
    (`distill.with_guard`). Another teacher is refused."""
    from tactful_jax import checkpoints
    from tactful_jax.agents import distill as ds
    from tactful_jax.cli.learn import _env, _heuristic_policy
    from tactful_jax.config_utils import build_config

    exp, run_env, student, params, manifest = _restore(run)
    if manifest.get("teacher") != "heuristic":
        raise ValueError(f"{run} was taught by {manifest.get('teacher')!r}: only heuristic-taught runs are "
                         "evaluated again")  # fmt: skip
    if guard:
        config = guard if isinstance(guard, ds.GuardConfig) else ds.GuardConfig(enabled=True)
        student = ds.with_guard(run_env, student, config)
    dcfg = build_config(ds.DistillConfig, checkpoints.read_config(run / "checkpoint"))
    teacher, tstate = _heuristic_policy(_env(exp), exp)  # its config does not depend on the sensor's randomisation
    env, rollout = eval_rollout(exp, student, teacher, dcfg, envs or dcfg.eval_envs, randomised)
    return exp, env, rollout, student, params, tstate, dcfg


def cmd_export_student(args) -> int:
    from tactful_jax.agents import distill as ds

    _, env, student, params, provenance = _restore(Path(args.run))
    if args.guard:  # a student trained without the reflexes exported with them
        student = ds.with_guard(env, student)
    path = ds.export(args.out, env, student, params, provenance)
    if args.onnx:
        from tactful_jax.deploy import student as nps
        from tactful_jax.deploy.onnx_export import to_onnx

        to_onnx(nps.load_artefact(path), path)
    print(json.dumps({"student": str(path), "files": sorted(p.name for p in path.iterdir())}))
    return 0


def cmd_run(args) -> int:
    import jax
    import numpy as np

    from tactful_jax.cli.config import load_config
    from tactful_jax.deploy import runtime as rt
    from tactful_jax.deploy import student as nps
    from tactful_jax.deploy.interfaces import RobotStop
    from tactful_jax.deploy.sim_robot import SimRobot
    from tactful_jax.envs import BinSearchEnv

    student = nps.load_artefact(args.student)
    task = load_config(args.config, json.loads(args.set) if args.set else {})
    env = BinSearchEnv(task)
    for name in ("workspace_lower", "workspace_upper"):
        if not np.allclose(student.config[name], getattr(env, name), atol=1e-6):
            raise ValueError(f"the student was exported for another workspace ({name} {student.config[name]} "
                             f"vs the task's {getattr(env, name).tolist()})")  # fmt: skip
    if not np.isclose(student.config["control_dt_s"], task.scene.control_dt_s):
        raise ValueError(f"the student acts every {student.config['control_dt_s']} s, the task's control step is "
                         f"{task.scene.control_dt_s} s")  # fmt: skip
    robot = SimRobot(env, jax.random.PRNGKey(args.seed))
    loop = rt.ControlLoop(student, robot.arm, robot.hand, robot.tactile, robot.kinematics, rate_hz=args.rate,
                          clock=robot.clock)  # fmt: skip
    stopped = None
    try:
        loop.run(args.ticks or task.horizon, done=lambda: robot.done)
    except RobotStop as e:
        stopped = str(e)
    rep = loop.report
    ms = np.asarray(rep.step_ms) if rep.step_ms else np.zeros(1)
    summary = {"ticks": rep.ticks, "stopped": rep.stopped, "episode_done": robot.done,
               "step_ms_mean": round(float(ms.mean()), 3), "step_ms_max": round(float(ms.max()), 3),
               "new_points": rep.new_points, "clipped_hand_targets": rep.clipped_hand_targets,
               "episode": {k: robot.metrics[k] for k in ("success", "failure_safety", "failure_misidentified",
                                                          "timeout", "chamfer_m", "points")}}  # fmt: skip
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "run_report.json").write_text(json.dumps({**summary, "step_ms": rep.step_ms}, indent=2))
    print(json.dumps(summary, indent=2))
    return 1 if stopped else 0


def add_parsers(sub, cache_arg) -> None:
    d = sub.add_parser("distill", help="DAgger a hardware student from a teacher; export it for NumPy")
    d.add_argument("--teacher", default="heuristic", help="a training run, a BC folder (…/bc) or 'heuristic'")
    d.add_argument("--config", default="experiment_smoke", help="experiment config (for the heuristic teacher)")
    d.add_argument("--set", default="", help="JSON overrides of the experiment config")
    d.add_argument("--distill-config", default="distill_smoke", help="distill config in configs/ or a JSON path")
    d.add_argument("--distill-set", default="", help="JSON overrides, e.g. '{\"rounds\": 2}'")
    d.add_argument("--out", default="runs/distill", help="run folder")
    cache_arg(d)
    d.set_defaults(fn=cmd_distill)
    e = sub.add_parser("export-student", help="write the NumPy artefact of a distill run")
    e.add_argument("--run", default="runs/distill")
    e.add_argument("--out", default="runs/distill/student")
    e.add_argument("--onnx", action="store_true", help="also write student.onnx (needs the onnx extra)")
    e.add_argument("--guard", action="store_true",
                   help="add the contact reflexes (distill.GuardConfig) if the run's student has none")  # fmt: skip
    cache_arg(e)
    e.set_defaults(fn=cmd_export_student)
    r = sub.add_parser("run", help="drive the hardware loop with a student artefact against the simulated robot")
    r.add_argument("--student", default="runs/distill/student", help="artefact folder (tactful export-student)")
    r.add_argument("--config", default="smoke", help="task config of the simulated robot")
    r.add_argument("--set", default="", help="JSON overrides of the task config")
    r.add_argument("--ticks", type=int, default=0, help="ticks at most (default: the task's horizon)")
    r.add_argument(
        "--rate",
        type=float,
        default=None,
        help="loop rate in Hz (default: the student's control rate; another is refused)",
    )
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--out", default="", help="folder for run_report.json")
    cache_arg(r)
    r.set_defaults(fn=cmd_run)
