"""numba's disk cache is emptied when any compiled source of the package changed (model/jit_cache.py)."""

from __future__ import annotations

from types import SimpleNamespace

from tunnel_marl.model import jit_cache, kernel
from tunnel_marl.policies import adaptive, compiled, fixed


def fake_dispatcher(directory):
    return SimpleNamespace(_cache=SimpleNamespace(_cache_path=str(directory)))


def test_a_stale_stamp_empties_the_cache_directory_and_a_fresh_one_keeps_it(tmp_path):
    for name in ("kernel.advance-1.py311.nbi", "kernel.advance-1.py311.1.nbc", "keep.txt"):
        (tmp_path / name).write_text("x")
    (tmp_path / jit_cache.STAMP_NAME).write_text("an older fingerprint\n")
    jit_cache.ensure_fresh(fake_dispatcher(tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["keep.txt", jit_cache.STAMP_NAME])
    assert (tmp_path / jit_cache.STAMP_NAME).read_text().strip() == jit_cache.sources_fingerprint()
    (tmp_path / "compiled.run_trials-9.py311.nbi").write_text("x")
    jit_cache.ensure_fresh(fake_dispatcher(tmp_path))     # stamped with the current sources: kept
    assert (tmp_path / "compiled.run_trials-9.py311.nbi").exists()


def test_the_fingerprint_covers_every_file_with_compiled_code():
    names = {p.name for p in jit_cache.compiled_sources()}
    for module in (kernel, compiled, fixed, adaptive):
        assert module.__file__.rsplit("/", 1)[-1] in names
    assert "stream.py" in names and "learned.py" not in names


def test_a_compilation_is_announced_on_stderr_and_a_cache_load_is_silent(tmp_path):
    """A fresh process with an empty numba cache compiles the stream's keys and says so, with the
    duration; a second process loads them from the cache and says nothing."""
    import os
    import subprocess
    import sys

    code = "from tunnel_marl.model.stream import keys_for; print(int(keys_for(3, [0, 1])[1]))"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}

    def run() -> subprocess.CompletedProcess:
        argv = [sys.executable, "-c", code]
        return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600)

    first = run()
    assert first.returncode == 0, first.stderr
    lines = first.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tunnel-marl: compiling model.stream.stream_keys for this "
                                                   "machine (first use; cached afterwards) ... done in ")
    # the bench's cold start reads these lines back (perf/throughput.py)
    from tunnel_marl.model.jit_cache import compile_notices

    assert [name for name, _ in compile_notices(first.stderr)] == ["model.stream.stream_keys"]
    second = run()
    assert second.returncode == 0 and second.stderr == "" and second.stdout == first.stdout
