"""Bad numbers and bad addresses are refused up front, with an error that names them (issue 22, items 8 and 9).

Library-only where it can be (no torch, no SB3, no Ray: the oldest-versions venv of ``.ci/run``):

* :func:`training.hyperparameters.check_real` / :func:`~training.hyperparameters.check_integer`, the checks of every
  float and integer field of both trainers' configs: NaN, ±inf and values out of range are refused naming the field;
* ``graph="edges:0-1,1-²"`` is an error naming ``graph`` (``str.isdigit`` accepts ``²``, ``int`` does not), and a
  non-ASCII digit is not read as a node;
* ``tdma_reuse=True`` off TDMA or on the complete graph is refused, as ``radius`` on another family is;
* :func:`cnet_env.experiments.backends.check_ray_address`: an address where nothing listens, or where something that
  is not Ray listens, is refused within its bound with a message naming the address (Ray itself retries for minutes).

Where SB3 is installed: ``training.train``'s config refuses bad numbers, the command line turns ``--seed -1`` and
``--output-dir FILE`` into usage errors (status 2), and a start that fails before training leaves no ``config.json``.
The RLlib side and the Ray-backed checks are in ``tests/experiments/test_ray_limits.py``.
"""

from __future__ import annotations

import math
import re
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from cnet_env.experiments import backends
from cnet_env.experiments.backends import BackendUnavailableError, check_ray_address
from cnet_env.sim.config import ConsensusConfig
from training.hyperparameters import MAX_SEED, check_integer, check_real


# ------------------------------------------------------------------------------------------- number checks
@pytest.mark.parametrize(("value", "bounds", "allowed"), [
    (math.nan, {"low": 0.0, "low_open": True}, "finite"),
    (math.inf, {"low": 0.0, "low_open": True}, "finite"),
    (-math.inf, {}, "finite"),
    (0.0, {"low": 0.0, "low_open": True}, "> 0"),
    (-1.0, {"low": 0.0}, ">= 0"),
    (2.0, {"high": 1.0, "high_open": True}, "< 1"),
    (1.5, {"low": 0.0, "high": 1.0}, "in [0, 1]"),
    (1.0, {"low": 0.0, "high": 1.0, "high_open": True}, "in [0, 1)"),
])
def test_check_real_refuses_non_finite_and_out_of_range(value: float, bounds: dict, allowed: str) -> None:
    """One wording (cnet_env.theory.checks): the name, what is allowed, what was given."""
    said = rf"^learning_rate must be {re.escape(allowed)}, got {re.escape(repr(value))}$"
    with pytest.raises(ValueError, match=said):
        check_real("learning_rate", value, **bounds)


def test_one_range_check_for_the_formulas_and_the_configs() -> None:
    """cnet_env.theory.checks is the one helper: an array argument of a formula is refused in the words of a scalar
    one; importing it leaves the formulas (scipy) unloaded."""
    import subprocess
    import sys

    from cnet_env import theory
    with pytest.raises(ValueError, match=r"^loss_prob must be in \[0, 1\), got 1\.5$"):
        theory.cost_with_loss_and_delay(1.0, np.array([0.1, 1.5]), 2.0, 0.1, 2)
    with pytest.raises(ValueError, match=r"^loss_prob must be in \[0, 1\), got 1\.5$"):
        check_real("loss_prob", 1.5, low=0.0, high=1.0, high_open=True)
    code = "import sys, cnet_env, cnet_env.theory.checks; assert 'scipy' not in sys.modules, 'scipy loaded'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_check_real_types_and_none() -> None:
    assert check_real("x", 3, low=0.0) == 3.0 and isinstance(check_real("x", np.float32(0.5)), float)
    assert check_real("time_cap", None, optional=True) is None
    with pytest.raises(TypeError, match="^time_cap must be a real number, got NoneType"):
        check_real("time_cap", None)
    with pytest.raises(TypeError, match="^gamma must be .* got bool True"):
        check_real("gamma", True)
    with pytest.raises(TypeError, match="^gamma must be .* got str"):
        check_real("gamma", "0.9")


def test_check_integer_refuses_negative_seeds_floats_and_bools() -> None:
    assert check_integer("seed", 0, low=0, high=MAX_SEED) == 0
    assert check_integer("seed", np.int64(MAX_SEED), low=0, high=MAX_SEED) == 2**32 - 1
    for bad in (-1, 2**32):
        with pytest.raises(ValueError, match=rf"^seed must be an integer in \[0, {MAX_SEED}\], got {bad}$"):
            check_integer("seed", bad, low=0, high=MAX_SEED)
    for bad in (2.0, True, "3"):
        with pytest.raises(TypeError, match="^n_copies must be an integer >= 1"):
            check_integer("n_copies", bad, low=1)


# ------------------------------------------------------------------------------------------- the system's config
@pytest.mark.parametrize("edge", ["1-²", "1-٢", "1-2.0", "1- "])
def test_an_unreadable_edge_is_an_error_naming_graph(edge: str) -> None:
    """'²' passes str.isdigit() and then failed inside int() with "invalid literal for int()"; the Arabic-Indic
    '٢' passes both and was read as node 2."""
    with pytest.raises(ValueError, match=rf"^graph: cannot read edge '{re.escape(edge.strip())}' of "):
        ConsensusConfig(n_agents=3, graph=f"edges:0-1,{edge}")


def test_tdma_reuse_is_refused_where_it_would_change_nothing() -> None:
    with pytest.raises(ValueError, match="^tdma_reuse is used only with mac='tdma'.*mac='aloha'"):
        ConsensusConfig(n_agents=8, graph="ring", mac="aloha", tdma_reuse=True)
    with pytest.raises(ValueError, match="^tdma_reuse needs a graph other than the complete one.*graph='complete'$"):
        ConsensusConfig(n_agents=4, mac="tdma", tdma_reuse=True)
    # a graph given in another form that holds every pair is the complete graph too: the message says so
    with pytest.raises(ValueError, match="holds every pair"):
        ConsensusConfig(n_agents=3, graph="edges:0-1,0-2,1-2", mac="tdma", tdma_reuse=True)
    with pytest.raises(ValueError, match="holds every pair"):
        ConsensusConfig(n_agents=3, graph=np.ones((3, 3), dtype=int) - np.eye(3, dtype=int), mac="tdma",
                        tdma_reuse=True)
    ring = ConsensusConfig(n_agents=16, graph="ring", mac="tdma", tdma_reuse=True)  # where it does reuse slots
    assert ring.tdma_slots == 4 and ConsensusConfig(n_agents=4, mac="tdma").tdma_slots == 4



def test_the_complete_graph_by_name_builds_no_edge_list(monkeypatch) -> None:
    """``graph="complete"`` (the default) must not list its N(N - 1)/2 pairs: that made a config quadratic in N
    (5 s at N = 1000), so a large N hung before any size check could refuse it. Any edge-building call fails here."""
    from cnet_env.sim import graphs

    def no_edges(*args, **kwargs):
        raise AssertionError("the complete graph built an edge list")

    monkeypatch.setattr(graphs, "family_edges", no_edges)
    monkeypatch.setattr(graphs, "components", no_edges)
    assert graphs.normalize_graph("complete", 10**6) == ("complete", None)
    assert ConsensusConfig(n_agents=10**5, mac="aloha").graph == "complete"
    with pytest.raises(AssertionError, match="edge list"):  # the other families still build theirs
        graphs.normalize_graph("ring", 8)

# ------------------------------------------------------------------------------------------- Ray addresses
@pytest.fixture
def closed_port() -> int:
    """A local port where nothing listens (bound, then closed: the OS refuses connections to it)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _serve_once(reply: bytes | None) -> Iterator[int]:
    """A local TCP server for one connection: it reads what comes, answers ``reply`` (``None``: nothing, until the
    client gives up), then closes. Yields its port."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(30)
    done = threading.Event()

    def serve() -> None:
        try:
            connection, _ = server.accept()
        except OSError:
            return
        with connection:
            connection.settimeout(30)
            try:
                connection.recv(64)
                if reply is not None:
                    connection.sendall(reply)
                else:
                    done.wait(30)
            except OSError:
                pass

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield server.getsockname()[1]
    finally:
        done.set()
        server.close()
        thread.join(timeout=30)


@pytest.fixture
def http_port() -> Iterator[int]:
    """What the dashboard's port (8265) answers to a gRPC client: HTTP/1.1."""
    yield from _serve_once(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")


@pytest.fixture
def silent_port() -> Iterator[int]:
    yield from _serve_once(None)


@pytest.fixture
def grpc_port() -> Iterator[int]:
    """What a Ray GCS answers (measured on Ray 2.61: a 24-byte SETTINGS frame, in about a millisecond)."""
    yield from _serve_once(bytes([0, 0, 24, 4, 0, 0, 0, 0, 0]) + bytes(24))


def test_an_address_where_nothing_listens_is_refused(closed_port: int) -> None:
    """Before: Ray retried such an address for about 12 minutes (20 attempts of about 36 s, when a token is set)."""
    address = f"127.0.0.1:{closed_port}"
    with pytest.raises(BackendUnavailableError, match=rf"^cannot reach the Ray cluster at '{address}' within 5 s: "):
        check_ray_address(address, timeout=5.0)
    with pytest.raises(BackendUnavailableError, match=rf"at 'ray://{address}' \({address}\) within"):
        check_ray_address(f"ray://{address}", timeout=5.0)


def test_an_address_that_is_not_ray_is_refused(http_port: int) -> None:
    with pytest.raises(BackendUnavailableError, match="accepts connections but does not answer as Ray does .*8265"):
        check_ray_address(f"127.0.0.1:{http_port}", timeout=5.0)


def test_an_address_that_never_answers_is_refused_at_the_bound(silent_port: int) -> None:
    with pytest.raises(BackendUnavailableError, match=r"no gRPC reply within 0\.5 s"):
        check_ray_address(f"127.0.0.1:{silent_port}", timeout=0.5)


def test_a_grpc_server_passes_the_check(grpc_port: int) -> None:
    check_ray_address(f"localhost:{grpc_port}", timeout=5.0)


def test_ray_address_forms_and_bad_arguments() -> None:
    endpoint = backends._ray_endpoint
    assert endpoint("ray://head:10001") == ("head", 10001)
    assert endpoint(" 10.0.0.2:6379 ") == ("10.0.0.2", 6379)
    assert endpoint("[::1]:6379") == ("::1", 6379)
    assert endpoint("local") is None and endpoint("head:port") is None and endpoint("head:٦٣٧٩") is None
    with pytest.raises(ValueError, match="^timeout must be a finite number of seconds > 0, got nan"):
        check_ray_address("127.0.0.1:1", timeout=math.nan)
    with pytest.raises(TypeError, match="^ray_address must be a string"):
        check_ray_address(6379)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="^ray_address must be a Ray address"):
        check_ray_address("  ")


# ------------------------------------------------------------------------------------------- training.train (SB3)
@pytest.fixture
def train_module():
    pytest.importorskip("stable_baselines3", reason="training.train needs the [train] extra (SB3, torch)")
    from training import train

    return train


@pytest.mark.parametrize(("field", "value", "error"), [
    ("learning_rate", math.nan, ValueError),
    ("learning_rate", math.inf, ValueError),
    ("learning_rate", 0.0, ValueError),
    ("gamma", math.nan, ValueError),
    ("gae_lambda", 1.5, ValueError),
    ("clip_range", -0.2, ValueError),
    ("ent_coef", math.nan, ValueError),
    ("vf_coef", -1.0, ValueError),
    ("max_grad_norm", math.inf, ValueError),
    ("time_cap", math.nan, ValueError),
    ("init_transmit_prob", 1.0, ValueError),
    ("eval_rel_stderr", math.inf, ValueError),
    ("reward_scale", math.nan, ValueError),
    ("target_load", math.nan, ValueError),
    ("load_price_lr", math.nan, ValueError),
    ("load_price_init", math.inf, ValueError),
    ("imitation_backoff", math.nan, ValueError),
    ("seed", -1, ValueError),
    ("seed", 2**32, ValueError),
    ("n_copies", 0, ValueError),
    ("keep_checkpoints", 1.5, TypeError),
    ("net_arch", (64, 0), ValueError),
])
def test_train_config_refuses_bad_numbers(train_module, field: str, value, error: type[Exception]) -> None:
    """Before, NaN learning rates reached torch (a raw 'Invalid learning rate: nan') and -1 seeds numpy."""
    with pytest.raises(error, match=f"^{field} must be "):
        train_module.TrainConfig(**{field: value})


def test_train_command_line_bad_values_are_usage_errors(train_module, tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    for argv, says in ((["--learning-rate", "nan"], "learning_rate must be finite, got nan"),
                       (["--seed", "-1"], "seed must be an integer in [0, 4294967295], got -1")):
        with pytest.raises(SystemExit) as exit_info:
            train_module.run_command([*argv, "--output-dir", str(run)])
        assert exit_info.value.code == 2
        assert says in " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert not run.exists()  # refused before any folder was made
    afile = tmp_path / "afile"
    afile.write_text("a bystander")
    with pytest.raises(SystemExit) as exit_info:
        train_module.run_command(["--output-dir", str(afile), "--no-progress-bar"])
    assert exit_info.value.code == 2
    assert f"--output-dir {afile} is a file, not a folder" in capsys.readouterr().err
    assert afile.read_text() == "a bystander"
    with pytest.raises(SystemExit) as exit_info:  # a file on the way
        train_module.run_command(["--output-dir", str(afile / "run"), "--no-progress-bar"])
    assert exit_info.value.code == 2 and "cannot create the run folder" in capsys.readouterr().err


def test_a_start_that_fails_before_training_leaves_no_config(train_module, tmp_path: Path, monkeypatch) -> None:
    """Before, config.json was written first: a start that failed (a bad value, a broken environment) left a folder
    that the next try refused as "already holds a run"."""
    from training.checkpoints import run_artefacts

    def broken(cfg):
        raise RuntimeError("the environment cannot be built")

    cfg = train_module.TrainConfig(output_dir=str(tmp_path / "run"), progress_bar=False, algo="sb3_ppo")
    monkeypatch.setattr(train_module, "make_env", broken)
    with pytest.raises(RuntimeError, match="cannot be built"):
        train_module.train(cfg)
    assert run_artefacts(tmp_path / "run") == []
