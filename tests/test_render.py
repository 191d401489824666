"""``tunnel-marl render``: a GIF of a few frames, and the one-line errors for bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tunnel_marl import cli
from tunnel_marl.envs.render import render_rgb
from tunnel_marl.evaluation import video
from tunnel_marl.model import core
from tunnel_marl.model.params import make_params

WAIT_S = 600
"""s a subprocess of a test may take: about 10 s alone, generous for a busy 2-core machine."""

imageio = pytest.importorskip("imageio.v2")


def test_render_writes_a_gif_with_one_frame_per_every_ticks(tmp_path, capsys):
    out = tmp_path / "robots.gif"
    argv = ["render", "--policy", "active", "--policy", "adaptive", "--seed", "3", "--start", "30",
            "--seconds", "40", "--every", "4", "--fps", "8", "--out", str(out)]
    assert cli.main(argv) == 0
    frames = imageio.mimread(out)
    assert len(frames) == 40 // 4
    panel = video.CAPTION_H + video.HEIGHT
    legend_h = video.legend().shape[0]
    assert frames[0].shape[:2] == (2 * panel + legend_h, video.WIDTH)
    assert "10 frames" in capsys.readouterr().out


def test_frames_draw_the_state_of_the_trial():
    """Each frame's panel is render_rgb of evaluate's state at that tick, under its caption."""
    params = make_params(trial_duration=120.0)
    frames = video.record_frames("reversal", "Reversal", params, seed=5, start_s=0.0, end_s=20.0, every=10)
    assert [f.shape for f in frames] == [(video.CAPTION_H + video.HEIGHT, video.WIDTH, 3)] * 2
    state = core.init_state(params, 1, 5, np.arange(1))
    from tunnel_marl.policies import make_policy

    policy = make_policy("reversal")
    pstate = policy.initial_state(1, params.n_robots, seed=5, trials=np.arange(1))
    go = np.full((1, params.n_robots), 0, np.int64)
    for tick in range(1, 21):
        actions = go
        if (state.decision != 0).any():
            obs, mask = core.observe(params, state)
            actions, pstate = policy.act(obs, mask, pstate)
        core.tick(params, state, actions)
        if tick % 10 == 0:
            drawn = frames[tick // 10 - 1][video.CAPTION_H:]
            assert np.array_equal(drawn, render_rgb(params, state, 0)), tick


@pytest.mark.parametrize("extra, needle", [
    (["--policy", "nosuch"], "unknown policy"),
    (["--fps", "0"], "--fps must be in"),
    (["--fps", "1e9"], "--fps must be in"),       # a GIF cannot play faster than 50 frames per second
    (["--fps", "0.001"], "--fps must be in"),
    (["--every", "0"], "--every"),
    (["--seconds", "-5"], "--seconds"),
    (["--hours", "1000"], "window"),
    (["--seconds", "10800", "--every", "1", "--robots", "3"], "frames"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, extra, needle):
    assert cli.main(["render", *extra, "--out", str(tmp_path / "x.gif")]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "x.gif").exists()


def test_missing_directory_and_bad_suffix(tmp_path, capsys):
    assert cli.main(["render", "--out", str(tmp_path / "no" / "x.gif")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["render", "--out", str(tmp_path / "x.avi")]) == 2
    assert ".gif" in capsys.readouterr().err


def no_work(*args, **kwargs):
    raise AssertionError("frames were drawn before --out was checked")


@pytest.mark.parametrize("case", ["not writable", "a directory"])
def test_out_that_cannot_be_written_is_refused_before_any_frame(tmp_path, monkeypatch, capsys, case):
    """``/proc`` accepts no new file, and a directory named like a GIF cannot be replaced by one:
    one line, exit 2, before the trial runs (not a traceback from imageio, or a temporary file's name,
    after it)."""
    monkeypatch.setattr(video, "record_frames", no_work)
    if case == "a directory":
        out = tmp_path / "existing.gif"
        out.mkdir()
    else:
        out = Path("/proc/r.gif")
    assert cli.main(["render", "--seconds", "10", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"tunnel-marl: error: --out {out}:"), err
    assert err.count("\n") == 1 and "Traceback" not in err and ".tmp-" not in err


def test_import_does_not_need_imageio():
    import subprocess
    import sys

    code = ("import sys, tunnel_marl, tunnel_marl.cli, tunnel_marl.evaluation.video; "
            "assert 'imageio' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=WAIT_S)
