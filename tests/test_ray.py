"""The Ray backend of evaluate (tunnel_marl.evaluation.ray_backend) on a local Ray of 2 CPUs, and how
the commands pass it to every evaluation.

Every test that needs Ray is in the xdist group "ray" (``make test`` runs pytest with
``--dist loadgroup``), so one pytest worker runs them all against one local Ray, started
once by the ``local_ray`` fixture of conftest.py.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tunnel_marl.cli import main
from tunnel_marl.evaluation import ray_backend
from tunnel_marl.evaluation.evaluate import EvalResult, evaluate
from tunnel_marl.evaluation.ray_backend import RayBackend
from tunnel_marl.model.params import make_params
from tunnel_marl.policies import Adaptive, make_policy

WAIT_S = 600
"""s a subprocess of a test may take: about 10 s alone, generous for a busy 2-core machine."""

PARAMS = make_params(trial_duration=1800.0)
ray_group = pytest.mark.xdist_group("ray")


def assert_same_result(a: EvalResult, b: EvalResult) -> None:
    """Every per-trial array of two results equal (the batch size aside)."""
    for f in dataclasses.fields(EvalResult):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "batch_size":
            continue
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        elif isinstance(x, dict):
            assert x.keys() == y.keys(), f.name
            for k in x:
                np.testing.assert_array_equal(x[k], y[k], err_msg=f"{f.name}[{k}]")
        else:
            assert x == y, f.name


class DiesOnce(Adaptive):
    """The Adaptive rule, whose first task kills its own worker process (a lost node, in small)."""

    def __init__(self, marker: str) -> None:
        super().__init__()
        self.marker = marker

    def initial_state(self, num_envs, n_robots, seed=None, trials=None):
        if not os.path.exists(self.marker):
            Path(self.marker).write_text(str(os.getpid()))
            os._exit(1)
        return super().initial_state(num_envs, n_robots, seed, trials)


class FailsAlways(Adaptive):
    """Raises in the simulation itself: an error the backend must not retry."""

    def __init__(self, counter: str) -> None:
        super().__init__()
        self.counter = counter

    def initial_state(self, num_envs, n_robots, seed=None, trials=None):
        with open(self.counter, "a") as f:
            f.write("x")
        raise ValueError("policy refused the batch")


@ray_group
@pytest.mark.parametrize("name, kw", [("adaptive", {}), ("reversal", {"compiled": False}),
                                      ("active", {"log_decisions": True})])
def test_ray_evaluate_equals_local_trial_by_trial(local_ray, name, kw):
    local = evaluate(make_policy(name), PARAMS, num_trials=7, seed=5, **kw)
    on_ray = evaluate(make_policy(name), PARAMS, num_trials=7, seed=5, backend="ray", **kw)
    chunked = evaluate(make_policy(name), PARAMS, num_trials=7, seed=5, backend="ray", batch_size=3, **kw)
    assert on_ray.batch_size == 2 and chunked.batch_size == 3   # 7 trials over 2 CPUs x 2 chunks: 4 tasks
    assert_same_result(local, on_ray)
    assert_same_result(local, chunked)


@ray_group
def test_only_the_backend_argument_moves_a_call_onto_ray(local_ray, monkeypatch):
    calls = []
    real = ray_backend.run_chunks
    monkeypatch.setattr(ray_backend, "run_chunks", lambda *a: calls.append(len(a[3])) or real(*a))
    local = evaluate("adaptive", PARAMS, num_trials=4, seed=2)
    on_ray = evaluate("adaptive", PARAMS, num_trials=4, seed=2, backend=RayBackend())
    by_name = evaluate("adaptive", PARAMS, num_trials=4, seed=2, backend="ray")
    forced_local = evaluate("adaptive", PARAMS, num_trials=4, seed=2, backend="local")
    assert calls == [4, 4]                    # the two calls that asked for Ray, with their 4 chunks each
    for other in (on_ray, by_name, forced_local):
        assert_same_result(local, other)
    assert not hasattr(ray_backend, "use")    # no block that moves every evaluation onto Ray unasked


class Captured(Exception):
    """Raised by a stand-in for the work of a command, once it has seen what it was given."""


def test_ray_flag_is_passed_to_every_evaluation_of_the_command(tmp_path, monkeypatch):
    """``--ray`` becomes a RayBackend that simulate passes to evaluate, benchmark puts in its config and
    reproduce sets on the config of every script that evaluates (none starts Ray here)."""
    pytest.importorskip("ray")
    from tunnel_marl import cli, reproduce
    from tunnel_marl.evaluation import benchmark

    seen: dict[str, object] = {}

    def simulate_evaluate(*args, **kwargs):
        seen["simulate"] = kwargs["backend"]
        raise Captured

    def run_benchmark(cfg, *args, **kwargs):
        seen["benchmark"] = cfg.backend
        raise Captured

    monkeypatch.setattr(cli, "evaluate", simulate_evaluate)
    monkeypatch.setattr(benchmark, "run_benchmark", run_benchmark)
    for extra, expected in (([], None), (["--ray"], RayBackend())):
        for argv in (["simulate", "--trials", "1", "--hours", "0.01"],
                     ["benchmark", "--quick", "--no-shipped"]):
            with pytest.raises(Captured):
                main([*argv, "--no-progress", "--out", str(tmp_path / "o"), *extra])
            assert seen.pop(argv[0]) == expected, (argv, extra)

    configs: dict[str, object] = {}
    for script in reproduce.SCRIPTS:
        module = __import__(f"tunnel_marl.experiments.{script.module}", fromlist=["main"])

        def record(cfg, name=script.module):
            configs[name] = getattr(cfg, "backend", "no backend field")
            raise ValueError("stopped by the test")

        monkeypatch.setattr(module, "main", record)
    assert main(["reproduce", "--quick", "--no-progress", "--ray", "--out", str(tmp_path / "r")]) == 1
    assert configs == {s.module: "no backend field" if s.module == "fig7_space_time" else RayBackend()
                       for s in reproduce.SCRIPTS}   # fig7 records every tick here, so it runs here


def test_a_script_takes_ray_from_its_own_flag_checked_before_any_work(free_port, capsys):
    pytest.importorskip("ray")
    from tunnel_marl.experiments import common, fig6_excavation, fig7_space_time, sensitivity

    assert common.parse_config(fig6_excavation.Config, argv=["--ray"]).backend == RayBackend()
    assert common.parse_config(fig6_excavation.Config, argv=[]).backend is None
    assert not hasattr(common.parse_config(fig7_space_time.Config, argv=[]), "backend")
    cfg = common.parse_config(sensitivity.Config, argv=["--ray", "--workers", "2"])
    assert common.local_workers(cfg) == 1 and common.local_workers(sensitivity.Config(workers=2)) == 2
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        common.local_workers(sensitivity.Config(workers=0, backend=RayBackend()))
    with pytest.raises(SystemExit) as exc:
        common.parse_config(fig6_excavation.Config, argv=["--ray", f"127.0.0.1:{free_port}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and "cannot reach a Ray cluster" in err[0]


@ray_group
def test_a_figure_script_on_ray_writes_what_it_writes_locally(local_ray, tmp_path, capsys):
    from tunnel_marl.experiments import common, fig6_excavation

    data = {}
    for where, backend in (("local", None), ("ray", RayBackend())):
        common.clear_cache()   # the cache would hand the second run the first one's results
        cfg = dataclasses.replace(fig6_excavation.Config.quick(out=str(tmp_path / where)), progress=False,
                                  backend=backend)
        data[where] = fig6_excavation.main(cfg)
    common.clear_cache()
    assert json.dumps(data["ray"]["data"]) == json.dumps(data["local"]["data"])
    assert data["ray"]["findings"] == data["local"]["findings"]


@ray_group
def test_killed_worker_chunk_is_retried_and_the_result_is_unchanged(local_ray, tmp_path):
    marker = tmp_path / "died"
    start = time.perf_counter()
    on_ray = evaluate(DiesOnce(str(marker)), PARAMS, num_trials=6, seed=9, backend="ray", batch_size=2)
    assert marker.exists(), "no worker died: the test did not exercise a retry"
    assert int(marker.read_text()) != os.getpid()          # it was a worker, not this process
    assert time.perf_counter() - start < 120
    local = evaluate(DiesOnce(str(marker)), PARAMS, num_trials=6, seed=9)   # the marker is there: no death
    assert_same_result(local, on_ray)
    assert on_ray.mass_g.shape == (6,)                      # each chunk once: nothing lost or doubled


@ray_group
def test_error_in_the_simulation_is_raised_once_not_retried(local_ray, tmp_path):
    counter = tmp_path / "calls"
    with pytest.raises(ValueError, match="policy refused the batch"):
        evaluate(FailsAlways(str(counter)), PARAMS, num_trials=2, seed=0, backend="ray", batch_size=2)
    assert counter.read_text() == "x"


@ray_group
def test_cli_simulate_on_ray_writes_what_the_local_run_writes(local_ray, tmp_path, capsys):
    args = ["simulate", "--trials", "3", "--hours", "0.25", "--seed", "4", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "local")]) == 0
    # the --ray run as a user runs it, in a process of its own that starts its own local Ray (inside this
    # test process, which already holds the fixture's Ray, the xdist worker died twice in full runs)
    argv = [sys.executable, "-m", "tunnel_marl.cli", *args, "--ray", "--out", str(tmp_path / "ray")]
    res = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    for k in range(3):
        name = f"trial_{k:03d}.csv"
        assert (tmp_path / "ray" / name).read_text() == (tmp_path / "local" / name).read_text()


@pytest.mark.parametrize("command", [["simulate", "--out", "OUT"], ["benchmark", "--quick", "--out", "OUT"],
                                     ["reproduce", "--quick", "--out", "OUT"]])
def test_unreachable_address_is_a_one_line_error_at_once(tmp_path, command, free_port):
    address = f"127.0.0.1:{free_port}"
    argv = [a.replace("OUT", str(tmp_path / "o")) for a in command]
    start = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "tunnel_marl.cli", *argv, "--ray", address],
                         capture_output=True, text=True, timeout=60)
    assert time.perf_counter() - start < 30
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"tunnel-marl: error: cannot reach a Ray cluster at {address}")
    assert not (tmp_path / "o").exists()


@pytest.fixture
def silent_port() -> Iterator[int]:
    """A port of 127.0.0.1 where a plain TCP listener (not Ray) accepts connections and holds them
    open without ever answering: the TCP check passes, only a Ray call can tell it is no Ray head."""
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(0.1)
    held: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        while not stop.is_set():
            try:
                held.append(server.accept()[0])
            except TimeoutError:
                continue
            except OSError:
                return

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    yield server.getsockname()[1]
    stop.set()
    thread.join()
    for conn in held:
        conn.close()
    server.close()


@pytest.fixture
def grpc_port() -> Iterator[int]:
    """A port of 127.0.0.1 where a gRPC server with no services answers every call (UNIMPLEMENTED):
    a peer that speaks Ray's transport (gRPC over HTTP/2) but is not Ray."""
    grpc = pytest.importorskip("grpc")
    from concurrent.futures import ThreadPoolExecutor

    server = grpc.server(ThreadPoolExecutor(max_workers=1))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield port
    server.stop(0)


@pytest.mark.parametrize("peer", ["silent_port", "grpc_port"])
@pytest.mark.parametrize("scheme", ["", "ray://"])
def test_an_open_port_that_is_not_ray_is_refused(request, peer, scheme, monkeypatch):
    address = f"{scheme}127.0.0.1:{request.getfixturevalue(peer)}"
    pytest.importorskip("ray")
    monkeypatch.setattr(ray_backend, "PROBE_TIMEOUT_S", 2.0)   # the silent peer never answers: any wait does
    with pytest.raises(ValueError, match=f"cannot reach a Ray cluster at {address}: ") as exc:
        ray_backend.check_address(address)
    assert "\n" not in str(exc.value)


def test_cli_with_a_plain_tcp_listener_as_address_is_a_one_line_error(tmp_path, silent_port):
    pytest.importorskip("ray")
    address = f"127.0.0.1:{silent_port}"
    argv = [sys.executable, "-m", "tunnel_marl.cli", "simulate", "--trials", "1", "--hours", "0.01",
            "--out", str(tmp_path / "o"), "--ray", address]
    # the check gives up after CONNECT_TIMEOUT_S + PROBE_TIMEOUT_S (15 s); the rest of the 120 s is for
    # the start of Python and Ray's imports on a busy machine (Ray itself retried for over 600 s)
    res = subprocess.run(argv, capture_output=True, text=True, timeout=WAIT_S)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr[-2000:]
    assert lines[0].startswith(f"tunnel-marl: error: cannot reach a Ray cluster at {address}: ")
    assert not (tmp_path / "o").exists()


@ray_group
def test_a_real_ray_head_passes_the_check_and_its_gcs_is_no_ray_client_server(local_ray):
    gcs = local_ray.get_runtime_context().gcs_address
    assert ray_backend.check_address(gcs) == gcs
    with pytest.raises(ValueError, match=f"cannot reach a Ray cluster at ray://{gcs}: "):
        ray_backend.check_address(f"ray://{gcs}")


@ray_group
def test_a_real_ray_client_server_passes_the_check(local_ray, free_port):
    from ray.util.client.server.server import serve

    server = serve("127.0.0.1", free_port)
    try:
        address = f"ray://127.0.0.1:{free_port}"
        assert ray_backend.check_address(address) == address
    finally:
        server.stop(0)


@pytest.mark.parametrize("address, word", [("nohost", "HOST:PORT"), ("http://h:1", "HOST:PORT"),
                                           ("h:notaport", "HOST:PORT")])
def test_malformed_address(address, word):
    with pytest.raises(ValueError, match=word):
        ray_backend.check_address(address)


def test_bad_backend_name():
    with pytest.raises(ValueError, match="backend must be local or ray or a RayBackend, got 'dask'"):
        evaluate("adaptive", PARAMS, num_trials=2, seed=0, backend="dask")
    with pytest.raises(ValueError, match="a Ray address must be a str or None, got 5"):
        RayBackend(5)


def test_import_tunnel_marl_and_the_env_do_not_import_ray():
    code = ("import sys\n"
            "sys.modules['ray'] = None\n"
            "import tunnel_marl, tunnel_marl.evaluation.evaluate as E, tunnel_marl.evaluation.ray_backend\n"
            "import tunnel_marl.policies.learned, tunnel_marl.evaluation.tune_sweep\n"
            "env = tunnel_marl.parallel_env(trial_duration=600.0); env.reset(seed=0)\n"
            "E.evaluate('adaptive', tunnel_marl.TunnelParams(), 2, 0, duration=600.0)\n"
            "try:\n"
            "    E.evaluate('adaptive', tunnel_marl.TunnelParams(), 2, 0, backend='ray')\n"
            "except ValueError as e:\n"
            "    print('MISSING', e)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=WAIT_S)
    assert res.returncode == 0, res.stderr
    assert "MISSING running on Ray needs the ray extra" in res.stdout


@ray_group
def test_calibrate_search_on_ray_tune_writes_the_search_files(local_ray, tmp_path, capsys):
    from tunnel_marl.experiments import calibrate as C

    out = tmp_path / "cal"
    summary = C.run_search(["--quick", "--ray", "--no-progress", "--out", str(out)])
    records = C.scored(out)
    assert summary["scored"] == len(records) == C.QUICK.candidates
    assert sorted(records) == list(range(C.QUICK.candidates))       # numbered in the order TPE drew them
    assert records[0]["model"] == pytest.approx(C.split(C.defaults_as_values())[0])   # the defaults first
    for rec in records.values():
        assert set(rec["losses"]) == set(C.WEIGHTS) and rec["score"] == pytest.approx(C.score(rec["losses"]))
        for name, (lo, hi, _) in C.MODEL_RANGES.items():
            assert lo <= rec["model"]["speed_in" if name == "speed" else name] <= hi
    saved = json.loads((out / "calibration.json").read_text())
    assert saved["best"][0]["score"] == min(r["score"] for r in records.values())
    assert (out / C.TUNE_DIR / "sweep.json").is_file() and (out / C.RAY_CANDIDATES).is_file()
    again = C.run_search(["--quick", "--ray", "--no-progress", "--out", str(out)])   # resumed: nothing to run
    assert C.scored(out) == records and again["scored"] == summary["scored"]
    with pytest.raises(ValueError, match="other settings"):
        C.search_on_ray(str(out), dataclasses.replace(C.QUICK, seed=5), progress=False)
    stored = json.loads((out / C.SETTINGS).read_text())   # scored on another model version: refused
    (out / C.SETTINGS).write_text(json.dumps({**stored, "env_version": stored["env_version"] + 1}))
    with pytest.raises(ValueError, match="its candidates would mix two models"):
        C.search_on_ray(str(out), C.QUICK, progress=False)
    (tmp_path / "optuna").mkdir()
    (tmp_path / "optuna" / C.JOURNAL).write_text("")
    with pytest.raises(ValueError, match="holds a search run without --ray"):
        C.search_on_ray(str(tmp_path / "optuna"), C.QUICK, progress=False)


def test_calibrate_search_unreachable_ray_is_a_usage_error_before_any_file(tmp_path, capsys, free_port):
    from tunnel_marl.experiments import calibrate

    with pytest.raises(SystemExit) as exc:
        calibrate.run_search(["--quick", "--out", str(tmp_path / "cal"), "--ray", f"127.0.0.1:{free_port}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and "cannot reach a Ray cluster" in err[-1]
    assert not (tmp_path / "cal").exists()


@ray_group
def test_cli_benchmark_on_ray_measures_what_the_local_run_measures(local_ray, tmp_path, capsys):
    runs = {}
    for where, extra in (("local", []), ("ray", ["--ray"])):
        out = tmp_path / where
        assert main(["benchmark", "--quick", "--no-shipped", "--no-progress", "--out", str(out), *extra]) == 0
        data = json.loads((out / "benchmark.json").read_text())
        runs[where] = [{k: v for k, v in r.items() if k != "wall_time_s"} for r in data["records"]]
    assert runs["ray"] == runs["local"] and len(runs["ray"]) > 5


@ray_group
def test_bench_ray_page_is_its_data_formatted(local_ray, tmp_path, capsys):
    from tunnel_marl.perf.pages import SCALING_PNG, SPEED_JSON, SPEED_MD, speed_page
    from tunnel_marl.perf.ray_scaling import format_table

    out = tmp_path / "speed"
    assert main(["bench", "--ray", "--quick", "--out", str(out)]) == 0
    data = json.loads((out / SPEED_JSON).read_text())
    rays = [r for r in data["records"] if r.get("backend") == "ray"]
    assert sorted({r["workers"] for r in rays}) == [1, 2]
    assert {r["workload"] for r in rays} == {"adaptive", "learned"}
    one = {r["workload"]: r["trials_per_s"] for r in rays if r["workers"] == 1}
    assert all(r["speedup"] == pytest.approx(r["trials_per_s"] / one[r["workload"]]) for r in rays)
    assert data["figure"] == SCALING_PNG
    page = speed_page(data, format_table(data["records"]))
    assert (out / SPEED_MD).read_text() == page
    assert page.endswith(f"\n![trials per second against workers]({SCALING_PNG})\n")
    assert (out / SCALING_PNG).read_bytes()[:4] == b"\x89PNG"
    assert main(["bench", "--ray", "--quick", "--threads", "2"]) == 2
    assert "--threads does not apply with --ray" in capsys.readouterr().err


def test_cluster_page_states_the_bound_of_the_address_check():
    page = (Path(__file__).resolve().parents[1] / "docs" / "cluster.md").read_text()
    text = " ".join(page.split())
    for seconds in (ray_backend.CONNECT_TIMEOUT_S, ray_backend.PROBE_TIMEOUT_S, ray_backend.CHECK_BOUND_S):
        assert f"within {seconds:g} s" in text, seconds
