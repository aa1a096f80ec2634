"""Ray addresses that answer, interrupts under Ray, RLlib's config and warnings (issue 22, items 8, 9 and 10):
skipped where ray is not installed (the optional ``[ray]`` extra); the RLlib tests where ray[rllib] is not.

* SIGINT while tasks run on Ray ends the process by SIGINT (status 130), as with the local backend: before, Ray
  still connected at exit turned it into a raw ``KeyboardInterrupt`` and status 1;
* ``baselines.evaluate`` with one ``--rho`` and ``--backend ray`` runs on Ray (before, silently in this process):
  an unreachable ``--ray-address`` is an error, and a local Ray gives the record the local backend gives;
* the address check accepts a real Ray GCS;
* ``training.rllib`` with an unreachable ``--ray-address`` is a usage error (status 2, the address named) within
  the bound, and leaves no ``config.json`` that would make the folder refuse the next try; its config refuses NaN
  and out-of-range numbers (before, ``--learning-rate nan`` trained NaN weights and exited 0);
* building the RLlib module logs no ``RLModule(config=…)`` DeprecationWarning.

At most two local Rays of one CPU each run at once (one in this process, one in the interrupted child).
"""

from __future__ import annotations

import json
import logging
import math
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("ray", reason="ray is not installed (the optional [ray] extra)")

from cnet_env.experiments import backends  # noqa: E402

REPO = Path(__file__).resolve().parents[2]

#: Started by :func:`test_sigint_under_ray_exits_by_sigint` as a script: one Ray task that says it started, then
#: waits (its function travels by value: Ray's workers cannot import a script's ``__main__``).
INTERRUPTED_SCRIPT = """
import sys
import time
from pathlib import Path

from cnet_env.experiments import backends


def wait(marker: str) -> None:
    Path(marker).write_text("started")
    time.sleep(600)


backends.run_tasks(wait, [sys.argv[1]], backend="ray", workers=1, progress=False)
"""


@pytest.fixture
def closed_port() -> int:
    """A local port where nothing listens (bound, then closed: the OS refuses connections to it)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray with one CPU, shut down after this module's tests."""
    ray = backends.ensure_ray(None, 1)
    yield ray
    backends.shutdown_ray()


def _run(*argv: str, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *argv], cwd=REPO, capture_output=True, text=True, timeout=timeout)


# ------------------------------------------------------------------------------------------- SIGINT
def test_sigint_under_ray_exits_by_sigint(tmp_path: Path) -> None:
    script, marker = tmp_path / "interrupted.py", tmp_path / "started"
    script.write_text(INTERRUPTED_SCRIPT)
    with open(tmp_path / "stderr.txt", "w") as stderr:
        process = subprocess.Popen([sys.executable, str(script), str(marker)], cwd=REPO, stdout=subprocess.DEVNULL,
                                   stderr=stderr, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            deadline = time.monotonic() + 240  # Ray's start and the task's: seconds, more on a busy machine
            while not marker.exists() and process.poll() is None and time.monotonic() < deadline:
                time.sleep(0.2)
            assert marker.exists(), (tmp_path / "stderr.txt").read_text()[-3000:]
            process.send_signal(signal.SIGINT)
            returncode = process.wait(timeout=120)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    # killed by SIGINT: a shell shows 128 + 2 = 130, as after SIGINT with the local backend
    assert returncode == -signal.SIGINT, (returncode, (tmp_path / "stderr.txt").read_text()[-3000:])


# ------------------------------------------------------------------------------------------- baselines.evaluate
EVALUATE = ["-m", "baselines.evaluate", "--policy", "tt", "--mac", "tdma", "--n-agents", "2", "--rho", "0.5",
            "--max-steps", "2000", "--n-copies", "8", "--target-rel-stderr", "0.5", "--no-progress", "--json"]


def test_one_load_with_backend_ray_goes_to_ray(closed_port: int) -> None:
    """Before, one --rho ran in this process whatever --backend and --ray-address said (status 0)."""
    done = _run(*EVALUATE, "--backend", "ray", "--ray-address", f"127.0.0.1:{closed_port}")
    assert done.returncode == 2, done.stderr[-3000:]
    assert f"cannot reach the Ray cluster at '127.0.0.1:{closed_port}'" in done.stderr


def test_one_load_on_ray_gives_the_local_record(local_ray, capsys) -> None:
    from baselines import evaluate

    records = []
    for backend in ("local", "ray"):
        assert evaluate.main([*EVALUATE[2:], "--backend", backend]) == 0
        records.append(json.loads(capsys.readouterr().out))
    local, on_ray = records
    assert local.keys() == on_ray.keys()
    for key, value in local.items():
        if key == "wall_time":
            continue
        if isinstance(value, float):  # the same seed: the same numbers, up to BLAS threads' summation order
            assert on_ray[key] == pytest.approx(value, rel=1e-12, abs=1e-300), key
        else:
            assert on_ray[key] == value, key


def test_the_address_check_accepts_a_real_gcs(local_ray) -> None:
    backends.check_ray_address(local_ray.get_runtime_context().gcs_address, timeout=5.0)


# ------------------------------------------------------------------------------------------- training.rllib
TINY = ["--n-agents", "3", "--mac", "aloha", "--iterations", "1", "--n-copies", "2", "--n-steps", "16",
        "--minibatch-size", "64", "--num-epochs", "1", "--net-arch", "16", "--no-progress-bar", "--torch-threads",
        "1", "--max-cycles", "100", "--no-eval-after"]


@pytest.fixture
def rllib():
    pytest.importorskip("ray.rllib", reason="ray[rllib] is not installed (the optional [ray] extra)")
    from training import rllib

    return rllib


def test_rllib_unreachable_address_is_a_usage_error_and_leaves_no_config(rllib, closed_port: int,
                                                                          tmp_path: Path) -> None:
    """Before, Ray retried the address for minutes; and config.json was written first, so that the folder then
    refused the next start as "already holds a run"."""
    run = tmp_path / "run"
    done = _run("-m", "training.rllib", *TINY, "--output-dir", str(run), "--ray-address", f"127.0.0.1:{closed_port}")
    assert done.returncode == 2, done.stderr[-3000:]
    assert f"error: cannot reach the Ray cluster at '127.0.0.1:{closed_port}' within 10 s" in done.stderr
    # nothing but the lock the trainer held while it ran (training.checkpoints.lock_run_folder, released at exit)
    assert not (run / "config.json").exists() and [p.name for p in run.iterdir()] in ([], [".lock"])


@pytest.mark.parametrize(("field", "value", "error"), [
    ("learning_rate", math.nan, ValueError),
    ("learning_rate", -1e-3, ValueError),
    ("gamma", math.inf, ValueError),
    ("vf_coef", math.nan, ValueError),
    ("reward_scale", math.nan, ValueError),
    ("eval_rel_stderr", math.nan, ValueError),
    ("seed", -1, ValueError),
    ("num_env_runners", -1, ValueError),
    ("iterations", 2.5, TypeError),
])
def test_rllib_config_refuses_bad_numbers(rllib, field: str, value, error: type[Exception]) -> None:
    from training import rllib_config

    with pytest.raises(error, match=f"^{field} must be "):
        rllib_config.RLlibConfig(**{field: value})


def test_rllib_command_line_bad_values_are_usage_errors(rllib, tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        rllib.run_command(["--learning-rate", "nan", "--output-dir", str(tmp_path / "run")])
    assert exit_info.value.code == 2
    assert "learning_rate must be finite, got nan" in " ".join(
        capsys.readouterr().err.replace("│", " ").split())
    afile = tmp_path / "afile"
    afile.write_text("a bystander")
    with pytest.raises(SystemExit) as exit_info:
        rllib.run_command(["--output-dir", str(afile)])
    assert exit_info.value.code == 2 and "is a file, not a folder" in capsys.readouterr().err
    assert afile.read_text() == "a bystander" and not (tmp_path / "run").exists()


def test_building_the_module_logs_no_deprecation(rllib) -> None:
    """RLlib 2.61's RLModule.__init__ builds its deprecated RLModuleConfig itself and logged, once per process,
    "`RLModule(config=[RLModuleConfig object])` has been deprecated" (training.rllib filters that one line)."""
    import gymnasium as gym
    import numpy as np
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.util import debug

    from cnet_env.sim.core import OBS_DIM
    from training import rllib_env

    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    logger = logging.getLogger("ray._common.deprecation")
    handler = Keep(level=logging.DEBUG)
    logger.addHandler(handler)
    debug._logged.discard("RLModule(config=[RLModuleConfig object])")  # RLlib logs it once per process
    try:
        RLModuleSpec(module_class=rllib_env.TriggerPPOModule,
                     observation_space=gym.spaces.Box(-1, 1, (OBS_DIM,), np.float32),
                     action_space=gym.spaces.Discrete(2),
                     model_config={"fcnet_hiddens": [8], "fcnet_activation": "tanh", "head_fcnet_hiddens": [],
                                   "vf_share_layers": False, "init_transmit_prob": 0.1}).build()
    finally:
        logger.removeHandler(handler)
    assert "RLModule(config=[RLModuleConfig object])" in debug._logged  # RLlib did try to log it
    assert [r.getMessage() for r in records if "deprecated" in r.getMessage()] == []
