"""Where results go: --out checked before any work, user files kept, a run replaced as one step."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tunnel_marl import cli

WAIT_S = 600
"""s a subprocess of a test may take: about 10 s alone, generous for a busy 2-core machine."""

SMALL = ["--trials", "2", "--hours", "0.05", "--param", "dt=1", "--record-every", "60", "--no-progress"]


def snapshot(directory: Path) -> dict[str, bytes]:
    """Every file under ``directory`` (relative name -> content)."""
    return {str(p.relative_to(directory)): p.read_bytes()
            for p in sorted(directory.rglob("*")) if p.is_file()}


def leftovers(directory: Path) -> list[str]:
    """Temporary files or directories (``.tmp`` in the name) in ``directory`` and beside it."""
    return sorted(p.name for d in (directory, directory.parent) if d.is_dir()
                  for p in d.iterdir() if ".tmp" in p.name)


def results(directory: Path) -> dict[str, bytes]:
    """The run's own files: the trial CSVs and summary.json."""
    return {k: v for k, v in snapshot(directory).items() if k == "summary.json" or k.startswith("trial_")}


# ---------------------------------------------------------------------------
# item 4: --out is checked before any work starts
# ---------------------------------------------------------------------------
def no_work(*args, **kwargs):
    raise AssertionError("work started before --out was checked")


def bad_outs(tmp_path: Path) -> dict[str, str]:
    a_file = tmp_path / "a_file"
    a_file.write_text("not a directory\n")
    return {"empty": "", "under a file": str(a_file / "B"), "a file": str(a_file),
            "deeper under a file": str(a_file / "B" / "C")}


COMMANDS = [["simulate", *SMALL], ["reproduce", "--quick", "--no-progress"],
            ["benchmark", "--quick", "--no-progress", "--no-shipped"],
            ["train", "--recipe", "ppo", "--timesteps", "64", "--quick", "--no-progress"]]
"""Every command with an ``--out DIR`` (but ``bench``), with small settings."""


@pytest.mark.parametrize("case", ["empty", "under a file", "a file", "deeper under a file"])
@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: c[0])
def test_unwritable_out_is_a_usage_error_before_any_work(tmp_path, monkeypatch, capsys, command, case):
    from tunnel_marl import reproduce
    from tunnel_marl.evaluation import benchmark

    monkeypatch.setattr(cli, "evaluate", no_work)
    monkeypatch.setattr(reproduce, "_run_script", no_work)
    monkeypatch.setattr(benchmark, "run_benchmark", no_work)
    monkeypatch.setattr(cli, "get_recipe", no_work)
    monkeypatch.chdir(tmp_path)
    out = bad_outs(tmp_path)[case]
    before = snapshot(tmp_path)
    assert cli.main([*command, "--out", out]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tunnel-marl: error: --out") and err.count("\n") == 1 and "Traceback" not in err
    if case == "empty":   # named as what it is, not as the current directory it would become
        assert "empty string" in err, err
    assert snapshot(tmp_path) == before and sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: c[0])
def test_existing_out_that_cannot_be_written_is_a_usage_error_before_any_work(tmp_path, monkeypatch, capsys,
                                                                               immutable, command):
    """The run must write in DIR itself (and rename it): an immutable DIR in a writable parent is
    refused up front, not after the trials."""
    from tunnel_marl import reproduce
    from tunnel_marl.evaluation import benchmark

    monkeypatch.setattr(cli, "evaluate", no_work)
    monkeypatch.setattr(reproduce, "_run_script", no_work)
    monkeypatch.setattr(benchmark, "run_benchmark", no_work)
    monkeypatch.setattr(cli, "get_recipe", no_work)
    locked = tmp_path / "D"
    locked.mkdir()
    (locked / "old.txt").write_text("old\n")
    immutable(locked)
    assert cli.main([*command, "--out", str(locked)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"tunnel-marl: error: --out {locked}: cannot write in {locked}"), err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["D"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through directory permissions")
def test_read_only_parent_is_a_usage_error_before_any_work(tmp_path, monkeypatch, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    monkeypatch.setattr(cli, "evaluate", no_work)
    try:
        assert cli.main(["simulate", *SMALL, "--out", str(locked / "out")]) == 2
    finally:
        locked.chmod(0o700)
    assert "--out" in capsys.readouterr().err


def test_out_of_another_command_is_refused(tmp_path, monkeypatch, capsys):
    assert cli.main(["simulate", *SMALL, "--out", str(tmp_path / "sim")]) == 0
    from tunnel_marl import reproduce

    monkeypatch.setattr(reproduce, "_run_script", no_work)
    assert cli.main(["reproduce", "--quick", "--no-progress", "--out", str(tmp_path / "sim")]) == 2
    assert "holds the results of `tunnel-marl simulate`" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# item 5: only files the project's previous run listed are ever removed
# ---------------------------------------------------------------------------
def test_rerun_with_fewer_trials_keeps_files_the_user_put_there(tmp_path):
    out = tmp_path / "run"
    assert cli.main(["simulate", *SMALL, "--trials", "3", "--out", str(out)]) == 0
    assert (out / "trial_002.csv").is_file()
    mine = {"trial_0007.csv": b"my own numbers\n", "trial_005.csv": b"kept by hand\n", "notes.txt": b"n\n",
            "plots/trial_009.csv": b"nested\n"}
    for name, content in mine.items():
        (out / name).parent.mkdir(exist_ok=True)
        (out / name).write_bytes(content)
    assert cli.main(["simulate", *SMALL, "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["files"] == ["trial_000.csv", "trial_001.csv"]
    assert not (out / "trial_002.csv").exists()      # the project's own file of the earlier run
    for name, content in mine.items():
        assert (out / name).read_bytes() == content, name
    # and again: files the user added stay through any number of runs
    assert cli.main(["simulate", *SMALL, "--trials", "1", "--out", str(out)]) == 0
    assert all((out / name).read_bytes() == content for name, content in mine.items())
    assert not (out / "trial_001.csv").exists() and leftovers(out) == []


def test_files_a_run_would_replace_are_kept_aside_and_reported(tmp_path, capsys):
    """A directory the project did not write: the user's files of the names the run writes are
    kept under new names (and said so), none is replaced; so are the user's files added later to a
    directory the project did write."""
    out = tmp_path / "d"
    out.mkdir()
    mine = {"summary.json": b"mine\n", "trial_001.csv": b"my trial\n", "notes.txt": b"n\n"}
    for name, content in mine.items():
        (out / name).write_bytes(content)
    assert cli.main(["simulate", *SMALL, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert (out / "summary.kept.json").read_bytes() == b"mine\n"
    assert (out / "trial_001.kept.csv").read_bytes() == b"my trial\n"
    assert (out / "notes.txt").read_bytes() == b"n\n"
    assert json.loads((out / "summary.json").read_text())["trials"] == 2   # the run's own files
    line = next(line for line in err.splitlines() if "kept" in line)
    assert "summary.json -> summary.kept.json" in line and "trial_001.csv -> trial_001.kept.csv" in line
    manifest = json.loads((out / ".tunnel-marl-manifest.json").read_text())
    assert manifest["kept_aside"] == {"summary.json": "summary.kept.json",
                                      "trial_001.csv": "trial_001.kept.csv"}
    # the kept files stay through later runs, and a file added later under a name of the run is kept too
    (out / "trial_002.csv").write_bytes(b"added by hand\n")
    assert cli.main(["simulate", *SMALL, "--trials", "3", "--out", str(out)]) == 0
    assert (out / "trial_002.kept.csv").read_bytes() == b"added by hand\n"
    assert "kept 1 file(s)" in capsys.readouterr().err
    assert (out / "summary.kept.json").read_bytes() == b"mine\n"
    assert not (out / "summary.kept-2.json").exists()
    assert cli.main(["simulate", *SMALL, "--out", str(out)]) == 0
    assert "kept" not in capsys.readouterr().err and not (out / "trial_002.csv").exists()
    assert sorted(p.name for p in out.iterdir()) == [
        ".tunnel-marl-manifest.json", "notes.txt", "summary.json", "summary.kept.json", "trial_000.csv",
        "trial_001.csv", "trial_001.kept.csv", "trial_002.kept.csv"]


def test_kept_aside_names_never_collide(tmp_path, capsys):
    from tunnel_marl.util import outputs

    target = tmp_path / "res"
    (target / "figs").mkdir(parents=True)
    for name, text in {"a.txt": "mine", "a.kept.txt": "also mine", "figs/x.png": "drawn by hand",
                       outputs.MANIFEST_NAME: "{\"written_by\": \"someone else\"}"}.items():
        (target / name).write_text(text)
    with outputs.replace_dir(target, "simulate") as tx:
        for name in ("a.txt", "a.kept-2.txt", "figs"):
            (tx.path / name).write_text("new")
    assert tx.kept_aside == {"a.txt": "a.kept-3.txt", "figs": "figs.kept",
                             outputs.MANIFEST_NAME: ".tunnel-marl-manifest.kept.json"}
    assert (target / "a.kept-3.txt").read_text() == "mine"
    assert (target / "a.kept.txt").read_text() == "also mine"
    assert (target / "figs.kept" / "x.png").read_text() == "drawn by hand"
    assert (target / ".tunnel-marl-manifest.kept.json").read_text() == "{\"written_by\": \"someone else\"}"
    assert outputs.read_manifest(target)["files"] == ["a.kept-2.txt", "a.txt", "figs"]
    assert "3 file(s)" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# item 6: an interrupted run leaves the old complete run or the new complete one
# ---------------------------------------------------------------------------
DRIVER = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path

    sig, when = int(sys.argv[1]), sys.argv[2]
    real_replace = os.replace

    def replace(src, dst, *args, **kwargs):   # every result file goes through os.replace
        real_replace(src, dst, *args, **kwargs)
        if Path(dst).name.startswith(when):
            # to this thread, at once: os.kill of the process may reach a kernel thread first,
            # and on a busy machine the main thread could finish before the signal is seen
            signal.raise_signal(sig)

    os.replace = replace
    from tunnel_marl import cli
    sys.exit(cli.main(sys.argv[3:]))
""")


@pytest.mark.parametrize("when", ["trial_000", "trial_001", "summary"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_interrupted_rerun_leaves_the_previous_run_whole(tmp_path, sig, when):
    out = tmp_path / "run"
    assert cli.main(["simulate", *SMALL, "--seed", "1", "--out", str(out)]) == 0
    (out / "mine.txt").write_text("the user's\n")
    before = snapshot(out)
    argv = ["simulate", *SMALL, "--trials", "3", "--seed", "2", "--out", str(out)]
    proc = subprocess.run([sys.executable, "-c", DRIVER, str(int(sig)), when, *argv],
                          capture_output=True, text=True, timeout=WAIT_S)
    assert proc.returncode == (130 if sig == signal.SIGINT else -signal.SIGKILL), proc.stderr
    assert "Traceback" not in proc.stderr
    assert snapshot(out) == before                    # the old run, complete, and the user's file
    assert [p.name for p in out.iterdir() if ".tmp" in p.name] == []
    # the next run finds the killed run's staging directory, recognises it and removes it
    assert cli.main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["seed"] == 2 and summary["files"] == sorted(k for k in results(out) if k != "summary.json")
    assert (out / "mine.txt").read_text() == "the user's\n" and leftovers(out) == []


def test_failure_after_the_first_file_keeps_the_previous_run(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    assert cli.main(["simulate", *SMALL, "--out", str(out)]) == 0
    before = snapshot(out)
    from tunnel_marl.evaluation import records

    real = records.write_text_atomic
    written = []

    def fail_after_first(path, text):
        if written:
            raise OSError(28, "No space left on device", str(path))
        real(path, text)
        written.append(path)

    monkeypatch.setattr(records, "write_text_atomic", fail_after_first)
    assert cli.main(["simulate", *SMALL, "--seed", "5", "--out", str(out)]) == 1
    assert "No space left" in capsys.readouterr().err
    assert written and snapshot(out) == before and leftovers(out) == []


# ---------------------------------------------------------------------------
# the writer itself
# ---------------------------------------------------------------------------
def test_stale_staging_directories_are_recognised_by_name_and_manifest(tmp_path):
    from tunnel_marl.util import outputs

    target = tmp_path / "res"
    dead = 2**22 + 12345   # above the default pid_max: no such process
    stale = tmp_path / f".res.tmp-{dead}-0123abcd"
    stale.mkdir()
    (stale / outputs.MANIFEST_NAME).write_text(json.dumps(
        {"written_by": "tunnel-marl", "state": "staging", "pid": dead, "host": os.uname().nodename}))
    (stale / "trial_000.csv").write_text("half a run\n")
    foreign = tmp_path / ".res.tmp-1-0123abcd"     # right name, no manifest: not ours, left alone
    foreign.mkdir()
    (foreign / "x").write_text("x")
    with outputs.replace_dir(target, "simulate") as tx:
        outputs.write_text_atomic(tx.path / "a.txt", "new\n")
    assert not stale.exists() and (foreign / "x").read_text() == "x"
    assert (target / "a.txt").read_text() == "new\n"
    assert outputs.read_manifest(target)["files"] == ["a.txt"]


def test_swap_without_renameat2_and_its_recovery(tmp_path, monkeypatch):
    from tunnel_marl.util import outputs

    target = tmp_path / "res"
    for text in ("old\n", "new\n"):
        with outputs.replace_dir(target, "simulate") as tx:
            outputs.write_text_atomic(tx.path / "a.txt", text)
        (target / "mine.txt").write_text("mine\n")
        monkeypatch.setattr(outputs, "_exchange", lambda a, b: False)   # two renames from now on
    assert (target / "a.txt").read_text() == "new\n" and (target / "mine.txt").read_text() == "mine\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res"]
    # killed between the two renames: the next run puts the previous directory back first
    os.rename(target, tmp_path / ".res.old-99-0123abcd")
    with outputs.replace_dir(target, "simulate") as tx:
        assert (target / "a.txt").read_text() == "new\n"
        outputs.write_text_atomic(tx.path / "a.txt", "newer\n")
    assert (target / "a.txt").read_text() == "newer\n" and (target / "mine.txt").read_text() == "mine\n"


def test_stale_temporary_files_of_a_killed_writer_are_removed(tmp_path):
    from tunnel_marl.util import outputs

    dead = 2**22 + 12345
    (tmp_path / f".curve.csv.tmp-{dead}-0123abcd.csv").write_text("half")
    (tmp_path / f".model.zip.tmp-{os.getpid()}-0123abcd.zip").write_text("being written")
    (tmp_path / "curve.csv.tmp").write_text("the user's")
    assert outputs.remove_stale_temp_files(tmp_path) == [f".curve.csv.tmp-{dead}-0123abcd.csv"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [f".model.zip.tmp-{os.getpid()}-0123abcd.zip", "curve.csv.tmp"])
