"""Attack the command-line tools from outside: bad inputs, extreme loads, broken model folders, dead Ray addresses.

Each case runs one command in a fresh process, with a wall-clock limit and a memory limit, and is classified by
what a user sees:

* ``clear error``: exit code not 0, a message on stderr and no Python traceback;
* ``answer``: exit code 0 (with ``--json``: a JSON object on stdout);
* ``traceback``: a raw Python traceback (exit 1 or any other code): a bug;
* ``hang``: still running at the wall-clock limit (killed): a bug;
* ``out of memory``: killed at the memory limit: a bug.

Each case says which outcomes it accepts (an extreme load may answer or refuse; a NaN learning rate must refuse).
The table printed at the end is the one of ``docs/reliability.md`` ("The attack, rerun"), with the peak memory
(RSS) and the wall time of each case.

Run ``python -m benchmarks.attack`` (a few minutes on 2 cores), ``--only evaluate`` for one group, ``--markdown``
for the table only. Cases that need an extra that is not installed (Ray) are listed as skipped.
"""

from __future__ import annotations

import importlib.util
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks.common import REPO_ROOT
from cnet_env.experiments import cli

#: every case's limits: what "ends" means for the issue's must-show (60 s, 2 GB)
WALL_LIMIT_S = 60.0
MEMORY_LIMIT_BYTES = 2 * 2**30
SHIPPED_MODEL = REPO_ROOT / "models" / "ppo_n2_aloha_load0.6"
EVALUATE = [sys.executable, "-m", "baselines.evaluate", "--json", "--no-progress"]

ANSWER, CLEAR, TRACEBACK, HANG, OOM = "answer", "clear error", "traceback", "hang", "out of memory"


@dataclass
class Case:
    """One attack: a command (built in a scratch folder) and the outcomes it accepts."""

    group: str
    name: str
    build: Callable[[Path], list[str]]
    accepts: tuple[str, ...] = (CLEAR,)
    needs: str | None = None  # a module that must be importable, else the case is skipped
    extra_env: dict[str, str] = field(default_factory=dict)


@dataclass
class Outcome:
    case: Case
    verdict: str
    exit_code: int | None
    wall_s: float
    peak_rss_mb: float
    message: str

    @property
    def ok(self) -> bool:
        return self.verdict in self.case.accepts


def _evaluate(*args: str) -> Callable[[Path], list[str]]:
    return lambda scratch: [*EVALUATE, *args]


def _train(*args: str) -> Callable[[Path], list[str]]:
    def build(scratch: Path) -> list[str]:
        return [sys.executable, "-m", "training.train", "--total-timesteps", "2048", "--torch-threads", "1",
                "--output-dir", str(scratch / "run"), *args]
    return build


def _rllib(*args: str) -> Callable[[Path], list[str]]:
    def build(scratch: Path) -> list[str]:
        return [sys.executable, "-m", "training.rllib", "--output-dir", str(scratch / "run"), *args]
    return build


def _output_dir_is_a_file(trainer: str) -> Callable[[Path], list[str]]:
    def build(scratch: Path) -> list[str]:
        (scratch / "file").write_text("not a folder\n")
        return [sys.executable, "-m", trainer, "--output-dir", str(scratch / "file")]
    return build


def _broken_model(mutate: Callable[[Path], None]) -> Callable[[Path], list[str]]:
    """``training.evaluate`` on a copy of a shipped model, broken by ``mutate`` (given the copy's ``final/``)."""
    def build(scratch: Path) -> list[str]:
        copy = scratch / "model"
        shutil.copytree(SHIPPED_MODEL, copy)
        mutate(copy / "final")
        return [sys.executable, "-m", "training.evaluate", str(copy), "--json", "-", "--max-steps", "2000"]
    return build


def _remove(name: str) -> Callable[[Path], None]:
    def mutate(final: Path) -> None:
        for path in final.glob(name):
            path.unlink()
    return mutate


def _decision(value: object) -> Callable[[Path], None]:
    def mutate(final: Path) -> None:
        path = final / "decision.json"
        decision = json.loads(path.read_text())
        decision["logit_offset"] = value
        # json.dumps writes NaN for float("nan"), the way a careless writer would
        path.write_text(json.dumps(decision))
    return mutate


def _frame_stack_one(final: Path) -> None:
    path = final.parent / "config.json"
    config = json.loads(path.read_text())
    config["train"]["frame_stack"] = 1
    path.write_text(json.dumps(config))


def _truncate_model(final: Path) -> None:
    path = final / "model.zip"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _export_to_parent(scratch: Path) -> list[str]:
    """The export behind ``training.models export RUN .. --overwrite``, into a scratch models/ with a bystander file
    beside it (never the repository's own models/: before the fix this deleted the folder above it)."""
    (scratch / "models").mkdir()
    (scratch / "bystander.txt").write_text("must survive\n")
    code = ("import sys\nfrom training.models import export_run\ntry:\n"
            "    export_run(sys.argv[1], '..', models_dir=sys.argv[2], overwrite=True)\n"
            "except ValueError as error:\n    sys.exit(f'error: {error}')")
    return [sys.executable, "-c", code, str(SHIPPED_MODEL), str(scratch / "models")]


CASES: tuple[Case, ...] = (
    # the event-by-event evaluator and the point builder at extreme loads and times
    Case("evaluate", "et/aloha N=2 rho=5", _evaluate("--policy", "et", "--mac", "aloha", "--n-agents", "2",
                                                     "--rho", "5"), (ANSWER, CLEAR)),
    Case("evaluate", "et/bernoulli N=2 rho=5", _evaluate("--policy", "et", "--mac", "bernoulli", "--n-agents", "2",
                                                         "--rho", "5"), (ANSWER, CLEAR)),
    Case("evaluate", "random/aloha N=2 rho=5", _evaluate("--policy", "random", "--mac", "aloha", "--n-agents", "2",
                                                         "--rho", "5"), (ANSWER, CLEAR)),
    Case("evaluate", "et/aloha N=2 rho=50", _evaluate("--policy", "et", "--mac", "aloha", "--n-agents", "2",
                                                      "--rho", "50"), (ANSWER, CLEAR)),
    Case("evaluate", "et/bernoulli N=2 rho=50", _evaluate("--policy", "et", "--mac", "bernoulli", "--n-agents", "2",
                                                          "--rho", "50"), (ANSWER, CLEAR)),
    Case("evaluate", "et/aloha N=200 rho=5", _evaluate("--policy", "et", "--mac", "aloha", "--n-agents", "200",
                                                       "--rho", "5"), (ANSWER, CLEAR)),
    Case("evaluate", "et/aloha N=200 rho=50", _evaluate("--policy", "et", "--mac", "aloha", "--n-agents", "200",
                                                        "--rho", "50"), (ANSWER, CLEAR)),
    Case("evaluate", "tau=1e-300", _evaluate("--policy", "et", "--mac", "aloha", "--n-agents", "2", "--rho", "0.5",
                                             "--tau", "1e-300")),
    Case("evaluate", "tau=1e300", _evaluate("--policy", "et", "--mac", "aloha", "--n-agents", "2", "--rho", "0.5",
                                            "--tau", "1e300")),
    Case("evaluate", "rho=nan", _evaluate("--policy", "et", "--mac", "aloha", "--n-agents", "2", "--rho", "nan")),
    Case("evaluate", "n-agents=1", _evaluate("--policy", "et", "--mac", "aloha", "--n-agents", "1", "--rho", "0.5")),
    Case("evaluate", "tt/tdma rho=1.5", _evaluate("--policy", "tt", "--mac", "tdma", "--n-agents", "2",
                                                  "--rho", "1.5")),
    # the trainers' configurations
    Case("train", "train --learning-rate nan", _train("--learning-rate", "nan"), needs="torch"),
    Case("train", "train --seed -1", _train("--seed", "-1"), needs="torch"),
    Case("train", "train --output-dir FILE", _output_dir_is_a_file("training.train"), needs="torch"),
    Case("train", "rllib --learning-rate nan", _rllib("--learning-rate", "nan"), needs="ray"),
    Case("train", "rllib --seed -1", _rllib("--seed", "-1"), needs="ray"),
    Case("train", "rllib --output-dir FILE", _output_dir_is_a_file("training.rllib"), needs="ray"),
    # model folders
    Case("models", "export RUN .. --overwrite", _export_to_parent, needs="torch"),
    Case("models", "no vecnormalize statistics", _broken_model(_remove("vecnormalize*")), needs="torch"),
    Case("models", "no decision.json", _broken_model(_remove("decision.json")), needs="torch"),
    Case("models", "logit_offset NaN", _broken_model(_decision(float("nan"))), needs="torch"),
    Case("models", 'logit_offset "abc"', _broken_model(_decision("abc")), needs="torch"),
    Case("models", "frame_stack 1 for a model trained with 8", _broken_model(_frame_stack_one), needs="torch"),
    Case("models", "truncated model.zip, no older checkpoint", _broken_model(_truncate_model), needs="torch"),
    # Ray addresses that do not answer
    Case("ray", "evaluate --ray-address 127.0.0.1:1",
         _evaluate("--policy", "et", "--mac", "aloha", "--n-agents", "2", "--rho", "0.5", "0.6",
                   "--backend", "ray", "--ray-address", "127.0.0.1:1"), needs="ray"),
    Case("ray", "rllib --ray-address 127.0.0.1:1", _rllib("--ray-address", "127.0.0.1:1"), needs="ray"),
    # paired: issue 31 items 18c, 20 (training.plane compares run folders, --workers at a time)
    Case("plane", "plane RUN --workers 0",
         lambda scratch: [sys.executable, "-m", "training.plane", str(SHIPPED_MODEL), "--workers", "0"],
         needs="torch"),
)


def _limit_memory() -> None:  # pragma: no cover - runs in the child
    resource.setrlimit(resource.RLIMIT_AS, (4 * MEMORY_LIMIT_BYTES, 4 * MEMORY_LIMIT_BYTES))


def run_case(case: Case) -> Outcome:
    """Run ``case`` in a scratch folder and classify what a user would see.

    The child's address space is capped at 4× the memory limit (numpy and torch reserve far more virtual memory
    than they touch), so a runaway allocation ends as a ``MemoryError`` instead of taking the machine; the
    memory limit itself is judged on the child's peak RSS (``wait4``).
    """
    if case.needs is not None and importlib.util.find_spec(case.needs) is None:
        return Outcome(case, f"skipped ({case.needs} not installed)", None, 0.0, float("nan"), "")
    with tempfile.TemporaryDirectory(prefix="cnet-attack-") as folder:
        logs, scratch = Path(folder), Path(folder) / "work"  # logs outside what the command may touch
        scratch.mkdir()
        command = case.build(scratch)
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **case.extra_env}
        with open(logs / "stdout", "wb") as out, open(logs / "stderr", "wb") as err:
            start = time.perf_counter()
            process = subprocess.Popen(command, cwd=REPO_ROOT, env=env, stdout=out, stderr=err,
                                       stdin=subprocess.DEVNULL, preexec_fn=_limit_memory, start_new_session=True)
            status, usage, timed_out = 0, None, False
            while True:  # reap it ourselves: wait4 gives this child's own peak RSS
                pid, status, usage = os.wait4(process.pid, os.WNOHANG)
                if pid:
                    break
                if time.perf_counter() - start > WALL_LIMIT_S:
                    os.killpg(process.pid, 9)
                    _, status, usage = os.wait4(process.pid, 0)
                    timed_out = True
                    break
                time.sleep(0.05)
            wall = time.perf_counter() - start
            process.returncode = os.waitstatus_to_exitcode(status)
        try:  # the process group: Ray or worker processes a failed child left behind
            os.killpg(process.pid, 9)
        except ProcessLookupError:
            pass
        text = (logs / "stderr").read_text(errors="replace")
        stdout = (logs / "stdout").read_text(errors="replace")
        bystander_lost = case.name.startswith("export") and not (scratch / "bystander.txt").exists()
    peak_mb = usage.ru_maxrss / 1024 if usage is not None else float("nan")  # Linux: KiB
    if bystander_lost:
        verdict = "deleted a bystander"
    elif timed_out:
        verdict = HANG
    elif "MemoryError" in text or peak_mb * 2**20 > MEMORY_LIMIT_BYTES:
        verdict = OOM
    elif "Traceback (most recent call last)" in text:
        verdict = TRACEBACK
    elif process.returncode == 0:
        verdict = ANSWER
    elif process.returncode < 0:
        verdict = f"killed by signal {-process.returncode}"
    else:
        verdict = CLEAR if text.strip() else "silent failure"
    lines = [line.strip(" │╭╰─") for line in text.splitlines()]
    lines = [line for line in lines if line]
    message = next((line for line in reversed(lines) if "error" in line.lower() or "warning" in line.lower()),
                   lines[-1] if lines else stdout.strip()[:160])
    if verdict == ANSWER and stdout.lstrip().startswith("{"):
        record = json.loads(stdout)
        message = f"J = {record.get('normalized_cost')}, {message}" if "normalized_cost" in record else message
    return Outcome(case, verdict, process.returncode, wall, peak_mb, message[:160])


def markdown(outcomes: Sequence[Outcome]) -> str:
    """The table of ``docs/reliability.md``: one row a case, then the counts."""
    rows = ["| group | case | outcome | accepted | exit | wall (s) | peak RSS (MB) | what the user reads |",
            "|---|---|---|---|---|---|---|---|"]
    for o in outcomes:
        message = o.message.replace("|", "\\|")
        rows.append(f"| {o.case.group} | {o.case.name} | {o.verdict} | {'yes' if o.ok else '**no**'} | "
                    f"{'' if o.exit_code is None else o.exit_code} | {o.wall_s:.1f} | "
                    f"{'' if o.peak_rss_mb != o.peak_rss_mb else round(o.peak_rss_mb)} | {message} |")
    ran = [o for o in outcomes if not o.verdict.startswith("skipped")]
    counts = {verdict: sum(o.verdict == verdict for o in ran) for verdict in (ANSWER, CLEAR, TRACEBACK, HANG, OOM)}
    rows.append("")
    rows.append(f"{len(ran)} cases ran ({len(outcomes) - len(ran)} skipped): {sum(o.ok for o in ran)} as accepted; "
                + ", ".join(f"{n} {verdict}" for verdict, n in counts.items()) + ".")
    return "\n".join(rows)


@dataclass
class AttackArgs:
    """Run every case, print one line per case, then the markdown table of docs/reliability.md."""

    only: str | None = None
    """Comma-separated groups to run (default: all): evaluate, models, ray, train."""
    markdown: bool = False
    """Print only the table."""
    repo: str | None = None
    """Run the commands in another checkout (e.g. a git worktree of an older commit: before/after)."""


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point (``python -m benchmarks.attack``): 0 if every case is as accepted."""
    args = cli.parse(AttackArgs, argv, prog="python -m benchmarks.attack", description=__doc__.split("\n\n")[0])
    if args.repo is not None:  # `python -m` puts the working folder first on sys.path: that checkout's code runs
        global REPO_ROOT, SHIPPED_MODEL
        repo = Path(args.repo).resolve()
        REPO_ROOT, SHIPPED_MODEL = repo, repo / "models" / SHIPPED_MODEL.name
    groups = set(args.only.split(",")) if args.only else None
    outcomes = []
    for case in CASES:
        if groups is not None and case.group not in groups:
            continue
        outcome = run_case(case)
        outcomes.append(outcome)
        if not args.markdown:
            print(f"{case.group:9s} {case.name:42s} {outcome.verdict:14s} {outcome.wall_s:6.1f} s  "
                  f"{outcome.peak_rss_mb:7.0f} MB  {outcome.message}", flush=True)
    print()
    print(markdown(outcomes))
    return 0 if all(o.ok or o.verdict.startswith("skipped") for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
