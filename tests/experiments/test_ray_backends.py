"""Tests of :mod:`cnet_env.experiments.backends`: local processes always, Ray where it is installed (the ``[ray]``
extra).

* results come back in the order of the tasks, whatever order they finish in;
* a task that raises, or whose worker dies, is retried with the same arguments; one that fails on every attempt
  is reported with its error (after the others finished), never dropped;
* ``python -m baselines.reproduce --quick --backend ray`` (a local Ray with 2 workers) writes the same
  ``fig1_points.csv`` as the local backend: the same columns, the same values, wall and CPU times aside.
"""

from __future__ import annotations

import csv
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cnet_env.experiments import backends
from cnet_env.experiments.backends import TaskFailedError, run_tasks

REPO = Path(__file__).resolve().parents[2]
HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="ray is not installed (the optional [ray] extra)")


# ------------------------------------------------------------------------------------------- task functions
def square(x: int) -> int:
    return x * x


def flaky(task: tuple[int, str]) -> int:
    """Fails on the first attempt of every third task (a marker file says it was tried)."""
    x, folder = task
    marker = Path(folder) / f"tried_{x}"
    if x % 3 == 0 and not marker.exists():
        marker.write_text("")
        raise RuntimeError(f"flaky {x}")
    return x


def always_bad(x: int) -> int:
    if x == 2:
        raise ValueError("point 2 is bad")
    return x


def dies_once(task: tuple[int, str]) -> int:
    """Kills its worker process on the first attempt of task 1."""
    x, folder = task
    marker = Path(folder) / "died"
    if x == 1 and not marker.exists():
        marker.write_text("")
        os._exit(3)
    return x


def slow_first(x: int) -> int:
    import time

    time.sleep(0.3 if x == 0 else 0.0)
    return -x


BACKENDS = ["inline", "local"] + (["ray"] if HAVE_RAY else [])


def _run(backend: str, fn, tasks, **kwargs):
    if backend == "inline":
        return run_tasks(fn, tasks, backend="local", workers=1, progress=False, **kwargs)
    if backend == "ray":
        return run_tasks(fn, tasks, backend="ray", workers=2, progress=False, **kwargs)
    return run_tasks(fn, tasks, backend="local", workers=2, progress=False, **kwargs)


@pytest.fixture(scope="module", autouse=True)
def _ray_workers_see_this_module():
    """Ray's workers cannot import this test module (pytest puts tests/ on the path of this process only): its
    functions travel by value. The local Ray started for the tests is shut down after them."""
    if HAVE_RAY:
        from ray import cloudpickle

        cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    backends.shutdown_ray()


# ------------------------------------------------------------------------------------------- behaviour
@pytest.mark.parametrize("backend", BACKENDS)
def test_results_in_task_order(backend):
    assert _run(backend, square, list(range(7))) == [x * x for x in range(7)]
    # the first task finishes last and starts last: the results are still in task order
    assert _run(backend, slow_first, [0, 1, 2], order=[2, 1, 0]) == [0, -1, -2]
    assert _run(backend, square, []) == []


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_failed_attempt_is_retried(backend, tmp_path, capsys):
    tasks = [(x, str(tmp_path)) for x in range(7)]
    assert _run(backend, flaky, tasks) == list(range(7))
    err = capsys.readouterr().err
    for x in (0, 3, 6):
        assert f"task {x} " in err and "failed on attempt 1/3" in err and f"flaky {x}" in err


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_task_failing_every_attempt_is_reported_not_dropped(backend, capsys):
    with pytest.raises(TaskFailedError) as info:
        _run(backend, always_bad, [0, 1, 2, 3], retries=1)
    error = info.value
    assert [f.position for f in error.failures] == [2]
    assert error.failures[0].attempts == 2
    assert "ValueError: point 2 is bad" in str(error) and "2 attempt(s)" in str(error)
    assert "Traceback" in error.details() and "always_bad" in error.details()
    assert error.results == {0: 0, 1: 1, 3: 3}  # the others finished


@pytest.mark.parametrize("backend", ["local"] + (["ray"] if HAVE_RAY else []))
def test_a_dead_worker_is_retried(backend, tmp_path):
    tasks = [(x, str(tmp_path)) for x in range(4)]
    assert _run(backend, dies_once, tasks) == [0, 1, 2, 3]
    assert (tmp_path / "died").exists()


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="backend must be one of"):
        run_tasks(square, [1], backend="dask")
    with pytest.raises(ValueError, match="workers"):
        run_tasks(square, [1], workers=0)
    with pytest.raises(ValueError, match="retries"):
        run_tasks(square, [1], retries=-1)
    with pytest.raises(ValueError, match="needs backend='ray'"):
        run_tasks(square, [1], ray_address="auto")
    with pytest.raises(ValueError, match="permutation"):
        run_tasks(square, [1, 2], order=[0, 0])


@pytest.mark.skipif(HAVE_RAY, reason="ray is installed here: the missing-ray message cannot be seen")
def test_ray_backend_without_ray_says_how_to_install():
    with pytest.raises(backends.BackendUnavailableError, match=r"cnet_env\[ray\]"):
        run_tasks(square, [1], backend="ray", progress=False)


def test_point_seed_is_the_index_th_child():
    import numpy as np

    children = np.random.SeedSequence(7).spawn(5)
    for i, child in enumerate(children):
        assert backends.point_seed(7, i).generate_state(4).tolist() == child.generate_state(4).tolist()


# ------------------------------------------------------------------------------------------- reproduce
def _reproduce(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "baselines.reproduce", "--quick", "--no-progress", "--out", str(out),
                           *extra], cwd=REPO, capture_output=True, text=True, timeout=600)


def test_reproduce_ray_address_needs_ray_backend(tmp_path):
    done = _reproduce(tmp_path / "x", "--ray-address", "auto", "--n-rho", "2")
    assert done.returncode == 2 and "--ray-address auto needs --backend ray" in done.stderr


@needs_ray
def test_reproduce_quick_on_ray_writes_the_local_csv(tmp_path):
    """The issue's check: the same fig1_points.csv from a local Ray with 2 workers as from the local backend."""
    local, on_ray = tmp_path / "B", tmp_path / "A"
    done = _reproduce(local, "--workers", "2")
    assert done.returncode == 0, done.stderr[-3000:]
    done = _reproduce(on_ray, "--workers", "2", "--backend", "ray")
    assert done.returncode == 0, done.stderr[-3000:]
    with open(local / "fig1_points.csv", newline="") as a, open(on_ray / "fig1_points.csv", newline="") as b:
        rows_local, rows_ray = list(csv.reader(a)), list(csv.reader(b))
    assert rows_local[0] == rows_ray[0]  # the same columns, in the same order
    assert len(rows_local) == len(rows_ray) > 1
    timing = {rows_local[0].index(name) for name in ("wall_time", "cpu_time")}
    for row_local, row_ray in zip(rows_local[1:], rows_ray[1:], strict=True):
        assert [v for i, v in enumerate(row_local) if i not in timing] == \
               [v for i, v in enumerate(row_ray) if i not in timing]


# ------------------------------------------------------------------------------------- the search's slices
def _search_slices(**where):
    """Five candidate rules scored in 2 slices (training.search.sharded_scores), calibrated to load 0.4."""
    import numpy as np

    from cnet_env.policies.shaped import ShapedThreshold
    from cnet_env.sim.config import ConsensusConfig
    from training.search import sharded_scores

    config = ConsensusConfig(n_agents=2, mac="aloha")
    params = np.random.default_rng(2).normal(scale=0.1, size=(5, ShapedThreshold(0.0).n_params))
    params[:, 0] += np.log(0.7)
    return config, params, sharded_scores(config, params, 0.05, copies=4, warmup_steps=100, measure_steps=300,
                                          seed=11, target_load=0.4, **where)


def test_search_slices_are_the_same_inline_and_on_worker_processes():
    """The population cut into 2 slices: scored inline, on 2 worker processes, and slice by slice with
    population_scores at the same seed, every number is the same (the answer depends on the slices only). One
    slice is population_scores itself."""
    import numpy as np

    from training.search import Scores, population_scores

    config, params, inline = _search_slices(shards=2, workers=1)
    _, _, processes = _search_slices(shards=2, workers=2)
    by_hand = [population_scores(config, part, 0.05, copies=4, warmup_steps=100, measure_steps=300, seed=11,
                                 target_load=0.4) for part in np.array_split(params, 2)]
    for field in Scores._fields:
        np.testing.assert_array_equal(getattr(inline, field), getattr(processes, field))
        np.testing.assert_array_equal(getattr(inline, field), np.concatenate([getattr(p, field) for p in by_hand]))
    _, _, whole = _search_slices(shards=1)
    np.testing.assert_array_equal(whole.cost, population_scores(config, params, 0.05, copies=4, warmup_steps=100,
                                                                measure_steps=300, seed=11, target_load=0.4).cost)
    assert inline.cost.shape == (5,) and np.all(inline.load > 0)


@needs_ray
def test_search_slices_on_ray_are_the_same_as_locally():
    """``--backend ray`` (a local Ray with 2 workers) scores the 2 slices to the same numbers as one process."""
    import numpy as np

    from training.search import Scores

    _, _, inline = _search_slices(shards=2, workers=1)
    _, _, on_ray = _search_slices(shards=2, workers=2, backend="ray")
    for field in Scores._fields:
        np.testing.assert_array_equal(getattr(on_ray, field), getattr(inline, field))
