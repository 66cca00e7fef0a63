"""`tactful view` on a short CPU episode: the recording reads back with the expected entities, the
video has one frame per step at the asked size, the plots are real images; figures from eval rows."""

import json

import numpy as np
import pytest
from PIL import Image

from tactful_jax.cli.main import main
from tactful_jax.viz import plots, recording, video

STEPS = 5


def _is_image(path, min_size=(100, 100)):
    im = np.asarray(Image.open(path).convert("RGB"))
    return im.shape[1] >= min_size[0] and im.shape[0] >= min_size[1] and im.std() > 1.0  # not blank


@pytest.fixture(scope="module")
def viewed(tmp_path_factory):
    out = tmp_path_factory.mktemp("view")
    args = ["view", "--steps", str(STEPS), "--out", str(out), "--width", "160", "--height", "120",
            "--set", json.dumps({"task": "smoke"})]  # fmt: skip
    assert main(args) == 0
    return out, json.loads((out / "view.json").read_text())


def test_recording_has_the_episode(viewed):
    out, summary = viewed
    n = summary["steps"] + 1  # the reset state and every step after it
    assert 1 < n <= STEPS + 1
    entities = recording.read_entities(out / "episode.rrd")
    for name in recording.ENTITIES:
        assert name in entities, (name, sorted(entities))
    assert "world/objects/cube" in entities and "plots/chamfer_m" in entities and "plots/reward" in entities
    assert entities["world/hand/taxels"] == n and entities["plots/reward"] == n
    assert entities["world/reconstruction"] == 1 and entities["world/ground_truth"] == 1


def test_video_has_one_frame_per_step(viewed):
    out, summary = viewed
    frames, size = video.read_video(out / "episode.mp4")
    assert frames == summary["steps"] + 1 and size == (160, 120)
    assert _is_image(out / "episode_frame.png", (160, 120))
    assert _is_image(out / "episode.png")


def test_bands_and_table_from_eval_outputs(tmp_path):
    rng = np.random.default_rng(0)
    for method in ("ours", "heuristic"):
        rows = [{"method": method, "object": "cube", "episodes": 4, "success_rate": 0.5, "chamfer_m": 0.012,
                 "chamfer_std_m": 0.003, "init_distance_m": 0.2}]  # fmt: skip
        (tmp_path / f"eval_{method}.json").write_text(json.dumps(rows))
        curve = np.abs(rng.normal(0.05, 0.01, (4, 30))) * np.linspace(1, 0.3, 30)
        curve[:, :3] = np.nan  # no points yet
        np.save(tmp_path / f"chamfer_{method}.npy", curve)
    assert main(["plot-results", str(tmp_path), "--out", str(tmp_path / "plots")]) == 0
    assert _is_image(tmp_path / "plots" / "chamfer_bands.png") and _is_image(tmp_path / "plots" / "results_table.png")
    assert main(["plot-results", str(tmp_path / "empty")]) == 2  # no eval outputs: a clear error
    with pytest.raises(ValueError, match="no metrics"):
        plots.training_curves([], tmp_path / "x.png")
