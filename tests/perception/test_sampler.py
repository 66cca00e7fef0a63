"""The distilled in-loop sampler: it learns the teacher's many-step map, resumes exactly, ships
inside a weights folder and is what the env's completer runs (CPU, the shipped smoke weights)."""

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactful_jax import perception as pc
from tactful_jax.cli.main import main
from tactful_jax.perception import sampler as sm
from tactful_jax.perception.hooks import env_hooks
from tactful_jax.perception.networks import GLOBAL_SIZE, LOCAL_SIZE
from tactful_jax.perception.pretrained import load_pretrained, load_sampler, weights_path

TINY_RUN = {"steps": 4, "pairs": 16, "pair_chunk": 8, "batch_size": 4, "teacher_steps": 2, "warmup_steps": 1}


@pytest.fixture(scope="module")
def smoke():
    return load_pretrained("smoke")


def test_sampler_config_rejects_bad_values():
    for bad, message in (
        ({"student_steps": 0}, "student_steps"),
        ({"pairs": 100, "pair_chunk": 64}, "multiple of pair_chunk"),
        ({"pairs": 8, "pair_chunk": 8, "batch_size": 16}, "exceeds pairs"),
        ({"chamfer_weight": -1.0}, "chamfer_weight"),
        ({"denoiser_dtype": "float16"}, "denoiser_dtype"),
    ):
        with pytest.raises(ValueError, match=message):
            sm.SamplerConfig(**bad)
    with pytest.raises(ValueError, match="denoiser_dtype"):
        pc.NetworkConfig(denoiser_dtype="int8")


def test_merge_swaps_only_the_denoiser(smoke):
    _, params = smoke
    student = jax.tree.map(lambda a: a + 1.0, sm.student_subtree(params))
    merged = sm.merge(params, student)
    leaves = lambda tree, part: jax.tree.leaves(tree["params"][part])  # noqa: E731
    for a, b in zip(leaves(merged, "encoder"), leaves(params, "encoder"), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(leaves(merged, "denoiser"), leaves(params, "denoiser"), strict=True):
        np.testing.assert_allclose(a, b + 1.0)
    with pytest.raises(ValueError, match="denoiser"):
        sm.merge(params, params)


def test_distillation_moves_the_one_step_sampler_onto_the_teachers_samples(smoke):
    """Pure distillation (no Chamfer term): after training, the student's one-step cloud is much
    closer, point for point, to the teacher's 8-step cloud from the same noise than the teacher's
    own one-step DDIM (the student's starting point) is."""
    pconfig, teacher = smoke
    cfg = sm.SamplerConfig(teacher_steps=8, pairs=32, pair_chunk=16, batch_size=8, steps=120, learning_rate=1e-3,
                           warmup_steps=5, chamfer_weight=0.0, ema_decay=0.0)  # fmt: skip
    pairs = sm.teacher_pairs(pconfig, teacher, cfg, jax.random.PRNGKey(3))
    assert pairs.sample.shape == (32, pconfig.completion_points, 3) and pairs.features.shape == (
        32,
        GLOBAL_SIZE + LOCAL_SIZE,
    )
    model = pc.CompletionModel(pconfig.network)

    def error(params):
        out = pc.diffusion.ddim_from(model, params, pairs.noise, pairs.features, 1)
        return float(jnp.mean((out - pairs.sample) ** 2))

    state = sm.init_state(cfg, teacher)
    before = error(sm.merge(teacher, state.params))
    state, logs = sm.make_train_step(pconfig, cfg)(state, teacher, pairs, cfg.steps)
    after = error(sm.merge(teacher, state.params))
    assert int(state.step) == cfg.steps and np.all(np.isfinite(np.asarray(logs)))
    assert after < 0.5 * before, (before, after)


def test_bfloat16_denoiser_stays_within_a_millimetre_of_float32(smoke):
    pconfig, params = smoke
    bank = pc.make_object_bank(("cube",))
    views = pc.sample_views(jax.random.PRNGKey(0), bank, pconfig.views, 4)
    key = jax.random.PRNGKey(1)
    f32 = pc.complete(pconfig.network, params, key, views.points, views.mask, 256, 4)
    bf16_net = dataclasses.replace(pconfig.network, denoiser_dtype="bfloat16")
    bf16 = pc.complete(bf16_net, params, key, views.points, views.mask, 256, 4)
    assert bf16.dtype == jnp.float32
    err = np.abs(np.asarray(bf16) - np.asarray(f32))
    assert 0 < np.max(err) < 3e-3 and np.mean(err) < 1e-3, (np.max(err), np.mean(err))


def test_distill_cli_resumes_exactly_and_ships_the_sampler_the_env_runs(tmp_path, smoke):
    straight, split = tmp_path / "straight", tmp_path / "split"
    base = ["perception-distill", "--weights", "smoke", "--log-every", "2", "--cache-dir", ""]
    assert main([*base, "--out", str(straight), "--set", json.dumps(TINY_RUN)]) == 0
    half = {**TINY_RUN, "steps": 2}
    assert main([*base, "--out", str(split), "--set", json.dumps(half)]) == 0
    assert main([*base, "--out", str(split), "--set", json.dumps(half)]) == 2  # refuses to overwrite
    assert main([*base, "--out", str(split), "--resume", "--set", '{"steps": 4}']) == 0
    logs = [json.loads(line) for line in (split / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logs] == [2, 4] and all(np.isfinite(r["chamfer"]) for r in logs)
    made = json.loads((split / "manifest.json").read_text())
    assert len(made["commands"]) == 2 and made["teacher"] == str(weights_path("smoke"))

    weights = tmp_path / "weights"
    shutil.copytree(weights_path("smoke"), weights)
    assert load_sampler(weights, smoke[1]) is None
    assert main(["perception-export-sampler", "--run", str(split), "--out", str(weights)]) == 0
    scfg, student = load_sampler(weights, smoke[1])
    assert scfg == sm.SamplerConfig(**{**json.loads((split / "config.json").read_text()), "steps": 4})
    other = tmp_path / "weights2"
    shutil.copytree(weights_path("smoke"), other)
    assert main(["perception-export-sampler", "--run", str(straight), "--out", str(other)]) == 0
    _, student_straight = load_sampler(other, smoke[1])
    for a, b in zip(jax.tree.leaves(student), jax.tree.leaves(student_straight), strict=True):
        np.testing.assert_array_equal(a, b)  # 2 + resume 2 == 4 straight

    pconfig, teacher = smoke
    hooks = env_hooks(pconfig, teacher, sampler=(scfg, student))
    bank = pc.make_object_bank(("deformed_cup",))
    view = pc.sample_view(jax.random.PRNGKey(4), bank, pconfig.views)
    key = jax.random.PRNGKey(5)
    want = pc.complete(pconfig.network, sm.merge(teacher, student), key, view.points, view.mask,
                       pconfig.completion_points, scfg.student_steps)  # fmt: skip
    np.testing.assert_array_equal(hooks.completer(key, view.points, view.mask), want)
    # Without a sampler the completer is the teacher's few-step DDIM.
    ddim = env_hooks(pconfig, teacher).completer(key, view.points, view.mask)
    assert not np.allclose(ddim, want)


def test_perception_train_cli_resumes_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "run"
    net = {"encoder_widths": [8], "denoiser_width": 8, "denoiser_blocks": 1, "time_features": 4}
    views = {"partial_points": 32, "gt_points": 32}
    tiny = {"steps": 2, "batch_size": 2, "warmup_steps": 1, "views": views, "network": net}
    base = ["perception-train", "--out", str(out), "--log-every", "1", "--cache-dir", ""]
    assert main([*base, "--set", json.dumps(tiny)]) == 0
    assert main([*base, "--set", json.dumps(tiny)]) == 2
    assert main([*base, "--resume", "--set", '{"steps": 3}']) == 0
    assert main([*base, "--resume", "--set", '{"batch_size": 3}']) == 2
    logs = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logs] == [1, 2, 3] and all(np.isfinite(r["loss"]) for r in logs)


def test_the_default_weights_ship_a_distilled_sampler_with_its_provenance():
    config, params = load_pretrained("default")
    scfg, student = load_sampler(weights_path("default"), params)
    assert scfg.student_steps == 1
    made = json.loads((weights_path("default") / "sampler" / "manifest.json").read_text())
    assert "perception-distill" in " ".join(made["trained_by"]["commands"]) and made["steps"] > 0
    shapes = jax.tree.map(jnp.shape, sm.student_subtree(params))
    assert jax.tree.map(jnp.shape, student) == shapes
