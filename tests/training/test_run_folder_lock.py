"""One run per run folder: every trainer that writes one (training.train with PPO, A2C or the search,
training.generalist, training.rllib through the same helper) locks it for its process
(:func:`training.checkpoints.lock_run_folder`), and a second run into it is refused with one line, before any work.
Before, both ran and the last writer won."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from training.checkpoints import LOCK_FILE, RunFolderError, lock_run_folder  # noqa: E402

REPO = Path(__file__).resolve().parents[2]

#: Holds the lock of the folder argv[1] in its own process, says so, and waits to be killed.
HOLDER = """
import sys
import time
from pathlib import Path

from training.checkpoints import lock_run_folder

lock_run_folder(Path(sys.argv[1]))
Path(sys.argv[1], "held").write_text("yes")
time.sleep(600)
"""


@pytest.fixture
def held(tmp_path):
    """A run folder whose lock another process holds (killed at the end, with SIGKILL: as a crash)."""
    folder = tmp_path / "run"
    folder.mkdir()
    process = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder)], cwd=REPO)
    deadline = time.monotonic() + 120
    while not (folder / "held").exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert (folder / "held").exists()
    yield folder, process
    process.kill()
    process.wait()


def test_a_second_run_into_a_locked_folder_is_refused(held, capsys):
    """PPO and the search through training.train (one line, exit 2, nothing written), the generalist; the message
    names the folder and the process holding it."""
    from training.generalist import GeneralistConfig, train_generalist
    from training.train import main, train
    from training.train_config import TrainConfig

    folder, process = held
    for extra in ({"algo": "sb3_ppo"}, {"target_load": 0.5, "generations": 1}):
        cfg = TrainConfig.from_flat(n_agents=2, total_timesteps=512, output_dir=str(folder), progress_bar=False,
                                    **extra)
        with pytest.raises(RunFolderError, match=rf"in use by another run \(process {process.pid} holds"):
            train(cfg)
    with pytest.raises(SystemExit) as exit_info:
        main(["--n-agents", "2", "--target-load", "0.5", "--output-dir", str(folder), "--no-progress-bar"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "in use by another run" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    with pytest.raises(RunFolderError, match="in use by another run"):
        train_generalist(GeneralistConfig(output_dir=str(folder), generations=1))
    assert sorted(p.name for p in folder.iterdir()) == sorted([LOCK_FILE, "held"])


def test_the_lock_ends_with_its_process(held):
    """Killed (SIGKILL, as a crash), the holder leaves no lock behind: the next run takes it."""
    folder, process = held
    with pytest.raises(RunFolderError):
        lock_run_folder(folder)
    process.kill()
    process.wait()
    assert lock_run_folder(folder) == folder / LOCK_FILE
    assert lock_run_folder(folder) == folder / LOCK_FILE  # the same process may take it again
