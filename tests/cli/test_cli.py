import pytest

from tactful_jax.cli.main import main


def test_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("demo", "rollout", "build-assets", "ablate", "collect-demos", "train", "eval"):
        assert cmd in out


@pytest.mark.parametrize(
    "argv,message",
    [
        (["demo", "--objects", "cube", "teapot"], "unknown object name"),
        (["demo", "--batch", "0"], "--batch must be >= 1"),
        (["rollout", "--set", '{"horizn": 3}'], "unknown config key 'horizn'"),
        (["rollout", "--config", "nope"], "named configs"),
        (["rollout", "--set", '{"target": "sphere"}'], "not in the scene"),
    ],
)
def test_bad_input_is_a_clear_error_not_a_trace(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err
