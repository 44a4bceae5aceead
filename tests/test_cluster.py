"""Ray (cluster.py) on a local cluster of 2 CPUs started inside the tests: a match played as Ray
tasks is the match played in one process, game for game, also when a worker is killed mid-task."""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

import cluster
import evaluate
import hasp

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.slow  # each test waits on Ray's workers starting


@pytest.fixture(scope="module")
def local_ray():
    """Ray on 2 CPUs of this machine, for the module's tests."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="warning")
    yield
    ray.shutdown()


def test_a_match_on_ray_is_the_match_in_one_process(tiny_generals_run, local_ray, tmp_path, one_thread):
    a, b = str(tiny_generals_run / "csp_0.pt"), f"random-ens:{tiny_generals_run}"   # both sample their moves
    kwargs = dict(games=7, seed=4, max_ticks=60, batch=2)   # 4 shards on 2 workers
    here = evaluate.match(a, b, **kwargs, replays=tmp_path / "here")
    on_ray = evaluate.match(a, b, **kwargs, replays=tmp_path / "ray", ray=cluster.LOCAL)
    assert on_ray == here and here["games"] == 7
    replays = sorted(p.name for p in (tmp_path / "here").iterdir())
    assert len(replays) == 7 and replays == sorted(p.name for p in (tmp_path / "ray").iterdir())
    assert all((tmp_path / "here" / n).read_bytes() == (tmp_path / "ray" / n).read_bytes() for n in replays)
    meta = str(tiny_generals_run / "hasp_0.pt")   # a HASP A's picks are summed over the shards
    assert evaluate.match(meta, "flobot", **kwargs, ray=cluster.LOCAL) == evaluate.match(meta, "flobot", **kwargs)


def test_the_match_command_prints_the_same_json_with_and_without_ray(tiny_generals_run, local_ray, capsys):
    args = ["match", str(tiny_generals_run / "csp_1.pt"), "random", "--games", "3", "--seed", "2",
            "--max-ticks", "40", "--json"]
    assert evaluate.main(args) == 0
    here = capsys.readouterr().out
    assert evaluate.main(args + ["--ray"]) == 0
    assert capsys.readouterr().out == here and json.loads(here)["games"] == 3
    assert evaluate.main(args + ["--ray", "--gif", "game.gif"]) == 1
    assert "--gif draws game 0 in this process" in capsys.readouterr().err


def ray_task_pids() -> list[int]:
    """The processes running a task of cluster.ordered (Ray names each after the function it runs)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and (proc / "cmdline").read_bytes().startswith(b"ray::call_with_threads"):
                pids.append(int(proc.name))
        except OSError:
            continue
    return pids


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds Ray's worker processes in /proc")
def test_a_worker_killed_mid_task_gets_its_task_retried_and_the_match_completes(tiny_generals_run, local_ray):
    a, b = str(tiny_generals_run / "csp_2.pt"), "flobot"
    kwargs = dict(games=8, seed=5, max_ticks=300, batch=2)
    killed = []

    def kill_one_worker():
        deadline = time.monotonic() + 120
        while not killed and time.monotonic() < deadline:
            pids = ray_task_pids()
            if pids:
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one_worker)
    killer.start()
    on_ray = evaluate.match(a, b, **kwargs, ray=cluster.LOCAL)
    killer.join()
    assert killed, "no Ray task was seen running"
    assert on_ray == evaluate.match(a, b, **kwargs) and on_ray["games"] == 8


def test_without_ray_the_error_says_how_to_get_it_and_a_bare_flag_follows_ray_address(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)   # import ray now fails, as where it is not installed
    with pytest.raises(cluster.RayError, match="--ray needs Ray: pip install -r requirements.txt"):
        cluster.connect(cluster.LOCAL)
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.1:6379")
    assert cluster.default_address() == "10.0.0.1:6379"
    monkeypatch.delenv("RAY_ADDRESS")
    assert cluster.default_address() == cluster.LOCAL


def without_timings(data):
    """A manifest, results or evaluations file with what depends on the machine's speed left out,
    and each file digest as "<digest>": a checkpoint's bytes hold its training time (the weights
    are compared by themselves)."""
    if isinstance(data, dict):
        return {k: without_timings(v) for k, v in data.items()
                if not any(word in k for word in ("seconds", "per_s", "minutes"))}
    if isinstance(data, list):
        return [without_timings(v) for v in data]
    if isinstance(data, str) and len(data) == 64 and all(c in "0123456789abcdef" for c in data):
        return "<digest>"
    return data


def test_a_quick_generals_run_with_ray_is_the_run_without_it(local_ray, tmp_path):
    """Every stage a Ray task, the sections side by side: the same records, results, evaluations
    and weights as the run in one process. That one is a fresh process of its own, as the command
    is: after other work in a process (here, other tests), a stage's float arithmetic can come out
    different in the last bit, which a bitwise comparison of weights would count."""
    import csp
    alone, run_dir = tmp_path / "alone", tmp_path / "on_ray"
    subprocess.run([sys.executable, "csp.py", "--game", "generals", "--quick", "--no-progress", "--run-dir",
                    str(alone)], cwd=Path(csp.__file__).parent, check=True, stdout=subprocess.DEVNULL)
    assert csp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir), "--ray"]) == 0
    for name in ("manifest.json", "results.json", "evaluations.json"):
        ours, theirs = (json.loads((d / name).read_text()) for d in (run_dir, alone))
        assert without_timings(ours) == without_timings(theirs), name
    checkpoints = sorted(p.name for p in alone.glob("*.pt"))
    assert checkpoints and sorted(p.name for p in run_dir.glob("*.pt")) == checkpoints
    for name in checkpoints:
        ours, theirs = (torch.load(d / name, weights_only=True)["state_dict"] for d in (run_dir, alone))
        assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours), name


def test_a_sweep_on_ray_is_the_sweep_in_one_process(quick_generals_run, local_ray, monkeypatch):
    """hasp.py sweep: 2 arms x 2 seeds as Ray tasks side by side give the bench.json and hasp.pt of
    the same sweep run in a fresh process, arm by arm; a rerun finds every arm finished."""
    monkeypatch.chdir(quick_generals_run.parent)   # the sweep's folders are relative: a task rebuilds them
    arms = ["--arm", "k4=--hasp-interval 4", "--arm", "pool=--hasp-opponent pool"]
    shared = ["--", "--sub-run", quick_generals_run.name, "--n-envs", "4", "--n-steps", "4", "--max-ticks", "60",
              "--eval-games", "2", "--eval-samples", "0", "--samples", "256", "--no-progress", "--precision", "fp32"]
    subprocess.run([sys.executable, str(Path(hasp.__file__)), "sweep", "--root", "sweep_alone", "--seeds",
                    "0,1", *arms, *shared], check=True, stdout=subprocess.DEVNULL)
    assert hasp.main(["sweep", "--root", "sweep_ray", "--seeds", "0,1", "--ray", *arms, *shared]) == 0
    folders = sorted(p.name for p in Path("sweep_alone").iterdir())
    assert folders == ["k4_s0", "k4_s1", "pool_s0", "pool_s1"] == sorted(p.name for p in Path("sweep_ray").iterdir())
    for name in folders:
        alone, on_ray = Path("sweep_alone") / name, Path("sweep_ray") / name
        assert sorted(p.name for p in on_ray.rglob("*")) == sorted(p.name for p in alone.rglob("*"))
        ours, theirs = (without_timings(json.loads((d / "bench.json").read_text())) for d in (on_ray, alone))
        assert ours == theirs and ours["final"]["ticks"] >= 256, name
        ours, theirs = (torch.load(d / "hasp.pt", weights_only=True)["state_dict"] for d in (on_ray, alone))
        assert all(torch.equal(ours[k], theirs[k]) for k in ours), name
    trained = []
    monkeypatch.setattr(hasp.ppo, "train", lambda *a, **k: trained.append(1))
    assert hasp.main(["sweep", "--root", "sweep_ray", "--seeds", "0,1", *arms, *shared]) == 0 and not trained


def test_a_stage_killed_here_resumes_on_ray_from_the_state_it_saved(local_ray, tmp_path, monkeypatch, capsys,
                                                                     ppo_killed_in_iteration_3):
    """A generation killed part-way in one process leaves its resume state; the same command with
    --ray sends that state to the task, which goes on from it (the log keeps the first iterations
    as they were) and the state is gone once the stage is built."""
    import csp
    import ppo
    run_dir = tmp_path / "killed"
    flags = ["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir), "--iterations", "4",
             "--until", "csp_1"]
    original = ppo_killed_in_iteration_3
    assert csp.main(flags) == 130
    assert (run_dir / "csp_0.state.pt").is_file() and not (run_dir / "csp_0.pt").exists()
    before = (run_dir / "logs" / "csp_0.csv").read_text().splitlines()
    assert len(before) == 3   # the header and iterations 1-2
    monkeypatch.setattr(ppo, "train", original)
    capsys.readouterr()
    assert csp.main(flags + ["--ray"]) == 0
    assert "csp_0: building as a Ray task" in capsys.readouterr().out
    after = (run_dir / "logs" / "csp_0.csv").read_text().splitlines()
    assert after[:3] == before and len(after) == 5 and not (run_dir / "csp_0.state.pt").exists()
    assert json.loads((run_dir / "manifest.json").read_text())["stages"]["csp_0"]["samples"] > 0


def test_an_address_where_nothing_listens_fails_in_seconds_naming_it(capsys):
    import time
    started = time.perf_counter()
    assert evaluate.main(["match", "flobot", "random", "--games", "2", "--ray", "127.0.0.1:1"]) == 1
    assert time.perf_counter() - started < 15
    assert "--ray 127.0.0.1:1: nothing answers there" in capsys.readouterr().err
